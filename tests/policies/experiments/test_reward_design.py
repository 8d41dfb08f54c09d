"""The measurement behind docs/reward_design.md: when ``missed`` is paid."""

from __future__ import annotations

import numpy as np

from policies.experiments.reward_design import main, missed_delays


def test_missed_is_paid_when_an_unserved_visitor_leaves_after_entering_the_zone(capsys):
    r = missed_delays("a_lobby", episodes=3, seed=70_000,
                      overrides={"sensor.feature_dim": 16})
    d = np.asarray(r["delays_s"])
    assert 0 < r["left"] == d.size <= r["receptive"]
    assert (d > 0).all()  # leaving comes after entering the social zone
    assert r["policy_hz"] == 4
    assert r["discount_at_median"] == np.float64(0.98) ** (np.median(d) * 4)
    assert main(["--episodes", "1", "--seed", "70000"]) == 0
    row = capsys.readouterr().out.splitlines()[-1]
    assert row.startswith("| a_lobby |")
