"""The acting threshold: chosen online on validation seeds, recorded, then acted at."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from policies.cli.main import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = {"sensor.feature_dim": 16, "episode.seconds": 10.0}


@pytest.fixture
def own_run(tiny_bc_run, tmp_path):
    """A copy of the session's tiny run (with its data), so recording in it touches no other
    test's run."""
    root = tmp_path / "copy"
    shutil.copytree(tiny_bc_run.parent, root)
    return root / tiny_bc_run.name


def test_choice_runs_every_candidate_and_the_max_f1_point_on_the_same_seeds(own_run):
    from policies.eval.acting import choose_acting_threshold
    from policies.eval.online import run_many, summarise
    from policies.train.validation import operating_threshold

    choice = choose_acting_threshold(own_run, "a_lobby", (0.3, 0.95), episodes=2, seed=600,
                                     overrides=SMALL)
    max_f1 = operating_threshold(own_run, "a_lobby")
    tried = [r["threshold"] for r in choice["candidates"]]
    assert tried == sorted({0.3, 0.95, round(max_f1, 4)})
    assert choice["max_f1_threshold"] == max_f1 and choice["seeds"] == [600, 601]
    rewards = {r["threshold"]: r["reward"][0] for r in choice["candidates"]}
    best = max(rewards.values())
    assert choice["threshold"] == min(h for h, r in rewards.items() if r == best)
    # Each row is the user study of that threshold on those seeds, as evaluate-online runs it.
    eps = run_many([str(own_run)], "a_lobby", 2, 600, SMALL, 0.95)[str(own_run)]
    assert [float(x) for x in summarise(eps)["reward"]] == next(
        r["reward"] for r in choice["candidates"] if r["threshold"] == 0.95)


def test_a_recorded_choice_is_the_threshold_the_run_acts_at_until_it_is_retrained(own_run):
    from policies.eval.acting import record_choice
    from policies.eval.agents import run_threshold
    from policies.train.validation import acting_threshold, operating_threshold

    max_f1 = operating_threshold(own_run, "a_lobby")
    assert run_threshold(own_run, "a_lobby") == acting_threshold(own_run, "a_lobby") == max_f1
    choice = {"scenario": "a_lobby", "threshold": 0.77, "criterion": "x", "candidates": []}
    assert record_choice(own_run, choice).endswith("val_threshold.json")
    assert run_threshold(own_run, "a_lobby") == 0.77
    assert operating_threshold(own_run, "a_lobby") == max_f1  # Table I keeps the max-F1 point
    assert acting_threshold(own_run, "b_lobby") == operating_threshold(own_run, "b_lobby")
    # A new best.pt (a retrained run) forgets the choice: it was made for the old weights.
    best = own_run / "best.pt"
    st = best.stat()
    os.utime(best, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert acting_threshold(own_run, "a_lobby") != 0.77


def test_a_pretrained_record_keeps_the_choice_and_its_run_acts_at_it(tiny_bc_run, tmp_path,
                                                                     monkeypatch):
    from policies.eval.acting import record_choice
    from policies.eval.agents import run_threshold
    from policies.train.pretrained import export_pretrained, pretrained_run

    monkeypatch.setenv("LOBBY_SIM_CACHE", str(tmp_path / "cache"))
    pt = export_pretrained(tiny_bc_run, tmp_path / "export", name="tiny")
    before = pretrained_run(pt)
    recorded = json.loads(pt.with_suffix(".json").read_text())["thresholds"]["a_lobby"]
    assert run_threshold(str(pt), "a_lobby") == recorded
    choice = {"scenario": "a_lobby", "threshold": 0.66, "criterion": "x", "candidates": [1]}
    assert record_choice(str(pt), choice) == str(pt.with_suffix(".json"))
    record = json.loads(pt.with_suffix(".json").read_text())
    assert record["thresholds"]["acting:a_lobby"] == 0.66
    assert record["acting_choice"]["acting:a_lobby"]["candidates"] == [1]
    # The record changed, so its run is made afresh (the old folder holds the old thresholds).
    after = pretrained_run(pt)
    assert after != before and run_threshold(str(pt), "a_lobby") == 0.66


def test_the_command_records_its_choice_and_refuses_bad_candidates(own_run, tmp_path, capsys):
    from policies.cli.main import build_parser
    from policies.eval import acting

    args = build_parser().parse_args(["choose-threshold", "--policy", "x"])
    assert tuple(args.candidates) == acting.CANDIDATES and args.seed == acting.VALIDATION_SEED
    small = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=10"]
    assert main(["choose-threshold", "--policy", str(own_run), "--scenario", "a_lobby",
                 "--candidates", "0.5", "--episodes", "1", "--no-progress", "--workers", "1",
                 "--out", str(tmp_path / "choice.md"), *small]) == 0
    out = capsys.readouterr().out
    assert "Acting threshold for a_lobby" in out and "recorded in" in out
    cache = json.loads((own_run / "val_threshold.json").read_text())
    chosen = cache["thresholds"]["acting:a_lobby"]
    assert f"**{chosen:.3f}**" in (tmp_path / "choice.md").read_text()
    assert cache["acting_choice"]["acting:a_lobby"]["overrides"] == {
        "sensor.feature_dim": 16, "episode.seconds": 10}
    for bad, needle in ((["--candidates", "1.5"], "--candidates: expected thresholds in (0, 1)"),
                        (["--episodes", "0"], "--episodes: expected at least 1")):
        assert main(["choose-threshold", "--policy", str(own_run), *bad]) == 2
        err = capsys.readouterr().err.strip()
        assert needle in err and "\n" not in err
