"""Env and generation speed of two commits, measured alternately in the same minutes.

``python benchmarks/compare_env_speed.py OLD_COMMIT [--rounds 3] [--counts 10 30 100]``

Checks ``OLD_COMMIT`` out into a temporary git worktree and, round after round, times in the
old tree and in this one: the single env (random actions), the native vector env with
``--lobbies`` lobbies in one process, both at each pedestrian count of ``lobby-sim bench env``
(D 512, history 10), and ``generate`` of ``--lobbies`` A-lobby episodes with expert labels in
one process. It prints each round's rates and the ratio of the medians, new over old.
Nothing is written into either tree.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

from commit_trees import REPO, commit_worktree, run_in_tree  # beside this file

# Runs inside either tree (both have policies.cli.bench.env): one line of JSON.
SNIPPET = r"""
import json, sys, tempfile
from pathlib import Path
from policies.cli.bench.env import batched, single
from envs.dataset import generate
if __name__ == "__main__":
    lobbies, seconds = int(sys.argv[1]), float(sys.argv[2])
    counts = [int(c) for c in sys.argv[3:]]
    out = {}
    for n in counts:
        out[f"single env, {n} pedestrians"] = single(n, seconds)[0]
        out[f"native env, B {lobbies}, {n} pedestrians"] = batched(n, lobbies, seconds)
    with tempfile.TemporaryDirectory() as tmp:
        m = generate(Path(tmp) / "d", "a_lobby", lobbies, 0, progress=False, lobbies=lobbies)
    out[f"generate {lobbies} A-lobby episodes, 1 process"] = m["generation"]["steps_per_second"]
    print(json.dumps(out))
"""


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", help="the commit to compare with (e.g. a hash or HEAD~3)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--lobbies", type=int, default=32, help="B of the native vector env")
    ap.add_argument("--counts", type=int, nargs="+", default=[10, 30, 100],
                    help="pedestrians present (as lobby-sim bench env)")
    ap.add_argument("--seconds", type=float, default=1.5, help="timing per measurement")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from lobby_sim.atomic_write import save_text

    runs: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    with tempfile.TemporaryDirectory(prefix="env-speed-") as tmp:
        script = Path(tmp) / "env_speed_snippet.py"
        save_text(script, SNIPPET)
        with commit_worktree(args.old, Path(tmp) / "old") as old:
            for r in range(args.rounds):
                for name, tree in (("old", old), ("new", REPO)):
                    rates = json.loads(run_in_tree(tree, script, str(args.lobbies),
                                                   str(args.seconds),
                                                   *map(str, args.counts)))
                    for what, rate in rates.items():
                        runs[name].setdefault(what, []).append(rate)
                    label = args.old if name == "old" else "this tree"
                    print(f"round {r + 1}, {label}: "
                          + ", ".join(f"{k} {v:.0f}" for k, v in rates.items()), flush=True)
    print(f"\n| measurement [steps/s] | {args.old} | this tree | ratio |")
    print("|---|---:|---:|---:|")
    for what in runs["new"]:
        a, b = statistics.median(runs["old"][what]), statistics.median(runs["new"][what])
        print(f"| {what} | {a:.0f} | {b:.0f} | {b / a:.2f} |")


if __name__ == "__main__":
    main()
