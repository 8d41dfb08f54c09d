"""BC training speed of two commits, measured alternately on the same real data.

``python benchmarks/compare_bc_speed.py OLD_COMMIT [--rounds 3] [--episodes 160] [--parts]``

This machine's speed drifts by tens of percent within an hour, so a speed-up is only seen by
running both versions in turns, several times, within minutes. The script generates (or reuses)
A-lobby expert episodes with the robot's self-memory (D 512), checks ``OLD_COMMIT`` out into a
temporary git worktree, and runs ``train_bc`` of the cpu preset, 2 data-parallel processes,
balanced 1:4 windows, 3 epochs, in the old tree and in this one, round after round. It prints
each run's samples/s per epoch (what ``train_bc`` logs) and the ratio of the medians of the
later epochs (the first one warms up: process start, first allocations).
Nothing is written into either tree; the data and the worktree live in a temporary folder
(``--data DIR`` keeps the data between calls).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from commit_trees import REPO, commit_worktree, run_in_tree  # beside this file

# Runs inside either tree (the old one may lack ``packed_features``): one line of JSON.
SNIPPET = r"""
import inspect, json, sys, tempfile, torch
from envs.dataset import EpisodeDataset, WindowSamples
from policies.train.bc import BCConfig, train_bc
from policies.train.runs import build_model
if __name__ == "__main__":
    ds = EpisodeDataset(sys.argv[1])
    kw = ({"packed_features": True}
          if "packed_features" in inspect.signature(WindowSamples).parameters else {})
    data = WindowSamples(ds, None, 10, balanced=True, negatives_per_positive=4, **kw)
    torch.manual_seed(0)
    model = build_model("cpu", ds.feature_dim, 10, self_memory=ds.self_memory)
    with tempfile.TemporaryDirectory() as tmp:
        res = train_bc(model, data, None, tmp, BCConfig(epochs=3, batch_size=64,
                       progress=False, processes=2))
    print(json.dumps([h["train_samples_per_s"] for h in res["history"]]))
"""


def parts(data: Path) -> None:
    """The parts of the change, each measured alone on ``data`` (this tree's code)."""
    import time

    import numpy as np
    import torch

    from envs.dataset import EpisodeDataset, WindowSamples
    from policies.train.bc import _rank_batches, _sample_costs, collate
    from policies.train.data_parallel import Group

    ds = EpisodeDataset(data)
    windows = {packed: WindowSamples(ds, None, 10, balanced=True, negatives_per_positive=4,
                                     packed_features=packed) for packed in (False, True)}
    idx = np.random.default_rng(0).permutation(len(windows[True]))[:640]
    for packed, w in windows.items():
        t = time.perf_counter()
        for i in range(0, 640, 64):
            collate([w[int(j)] for j in idx[i:i + 64]])
        print(f"load and batch 64 windows, {'packed' if packed else 'dense'}: "
              f"{(time.perf_counter() - t) / 10 * 1e3:.1f} ms")
    costs = _sample_costs(windows[True])
    for name, c in (("every other sample", None), ("by valid tokens (LPT)", costs)):
        halves = [_rank_batches(len(costs), 64, torch.Generator().manual_seed(0), Group(r, 2), c)
                  for r in (0, 1)]
        gap = [abs(costs[a].sum() - costs[b].sum()) / (costs[a].sum() + costs[b].sum())
               for a, b in zip(*halves) if len(a) + len(b) == 64]
        print(f"2 processes' token gap, {name}: {2 * np.mean(gap):.1%} of a half")
    n, reps = 3_000_000, 5
    draws = {"one int16 draw per element (before)":
             lambda: torch.empty(n, dtype=torch.int16).random_(0, 32768),
             "one int64 draw per 4 elements (now)":
             lambda: torch.empty(n // 4, dtype=torch.int64).random_(-2**63, None)}
    for name, draw in draws.items():
        draw()
        t = time.perf_counter()
        for _ in range(reps):
            draw()
        print(f"dropout mask of {n:,} elements, {name}: "
              f"{(time.perf_counter() - t) / reps * 1e3:.1f} ms")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", help="the commit to compare with (e.g. a hash or HEAD~3)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=160,
                    help="A-lobby episodes of data (160: ~2,200 windows per epoch)")
    ap.add_argument("--data", help="dataset folder to make or reuse (default: temporary)")
    ap.add_argument("--parts", action="store_true",
                    help="also time the parts alone in this tree: loading dense vs packed "
                         "windows, the processes' token balance, the dropout mask draw")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from lobby_sim.atomic_write import save_text

    with tempfile.TemporaryDirectory(prefix="bc-speed-") as tmp:
        tmp = Path(tmp)
        data = Path(args.data) if args.data else tmp / "data"
        if not (data / "manifest.json").is_file():
            subprocess.run([sys.executable, "-m", "policies.cli", "generate", "--scenario",
                            "a_lobby", "--episodes", str(args.episodes), "--seed", "0",
                            "--out", str(data), "--self-memory", "--workers", "2"],
                           cwd=REPO, check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
        if args.parts:
            parts(data)
        script = tmp / "bc_speed_snippet.py"
        save_text(script, SNIPPET)
        runs: dict[str, list[float]] = {"old": [], "new": []}
        with commit_worktree(args.old, tmp / "old") as old:
            for r in range(args.rounds):
                for name, tree in (("old", old), ("new", REPO)):
                    sps = json.loads(run_in_tree(tree, script, str(data)))
                    runs[name] += sps[1:]
                    print(f"round {r + 1}: {name} ({args.old if name == 'old' else 'this tree'})"
                          f" {' '.join(f'{x:.0f}' for x in sps)} samples/s", flush=True)
        a, b = statistics.median(runs["old"]), statistics.median(runs["new"])
        print(f"\nmedian samples/s of epochs 2-3: {args.old} {a:.0f}, this tree {b:.0f}; "
              f"ratio {b / a:.2f}x")


if __name__ == "__main__":
    main()
