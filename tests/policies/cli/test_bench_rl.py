"""``lobby-sim bench rl --suite stock`` runs end to end at a tiny size and prints its table
(no timing is asserted: benchmarks print, tests check behaviour)."""

from __future__ import annotations

import pytest
import torch

from policies.cli.bench.rl import main


def test_stock_suite_prints_its_rows_and_the_ratios(capsys):
    threads = torch.get_num_threads()
    validate = torch.distributions.Distribution._validate_args
    out = main(["--suite", "stock", "--feature-dim", "16", "--n-steps", "32", "--repeats", "1",
                "--stock-envs", "4", "--no-validate-args"])
    text = capsys.readouterr().out
    assert "| SB3 default (CombinedExtractor) | 1 |" in text
    assert "| TokenFeaturesExtractor | 4 |" in text
    assert "| extractor alone, 4 lobbies: token / default |" in text
    assert "| shipped recipe (token, 4 lobbies) / today's stock (default, 1 lobby) |" in text
    default, token = out["stock/default"], out["stock/token"]
    # every row collects the same rollout: 32 env-steps, over 1 or 4 lobbies
    for row in (default, token, out["stock/default_vec"], out["stock/token_vec"]):
        assert row["steps"] == 32
    assert token["params"] < default["params"]
    assert out["stock/token_vec"]["params"] == token["params"]
    assert out["collect_ratio"] == token["collect_rate"] / default["collect_rate"]
    assert out["shipped_learn_ratio"] == out["stock/token_vec"]["learn_rate"] / default[
        "learn_rate"]
    # the suite's torch settings do not leak into the caller
    assert torch.get_num_threads() == threads
    assert torch.distributions.Distribution._validate_args == validate


def test_stock_suite_refuses_lobbies_that_do_not_divide_the_rollout():
    with pytest.raises(ValueError, match="--stock-envs: expected at least 2 lobbies that "
                                         "divide --n-steps"):
        main(["--suite", "stock", "--feature-dim", "16", "--n-steps", "30", "--stock-envs", "4"])
