"""``lobby-sim bench rl --suite stock`` runs end to end at a tiny size and prints its table
(no timing is asserted: benchmarks print, tests check behaviour)."""

from __future__ import annotations

import torch

from policies.cli.bench.rl import main


def test_stock_suite_prints_both_rows_and_the_ratio(capsys):
    threads = torch.get_num_threads()
    validate = torch.distributions.Distribution._validate_args
    out = main(["--suite", "stock", "--feature-dim", "16", "--n-steps", "32", "--repeats", "1",
                "--no-validate-args"])
    text = capsys.readouterr().out
    assert "| SB3 default (CombinedExtractor) |" in text
    assert "| TokenFeaturesExtractor |" in text and "| ratio token / default |" in text
    default, token = out["stock/default"], out["stock/token"]
    assert default["steps"] == token["steps"] == 32
    assert token["params"] < default["params"]
    assert out["collect_ratio"] == token["collect_rate"] / default["collect_rate"]
    # the suite's torch settings do not leak into the caller
    assert torch.get_num_threads() == threads
    assert torch.distributions.Distribution._validate_args == validate
