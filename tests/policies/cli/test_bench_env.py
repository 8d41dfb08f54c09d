"""``lobby-sim bench env``'s 1-process against 2-process turns (no timing is asserted:
benchmarks print, tests check behaviour)."""

from __future__ import annotations

import multiprocessing as mp

from policies.cli.bench.env import process_scaling


def test_process_scaling_times_both_envs_and_leaves_no_worker():
    one, two, ratio = process_scaling(10, 2, rounds=1, steps=2)
    assert one > 0 and two > 0
    assert ratio == two / one  # one round: its ratio is the median
    assert mp.active_children() == []  # the 2-process env's workers were closed
