"""The ``lobby-sim`` command line: one console script, one subcommand per job.

It lives in ``policies`` (the top of the import stack: lobby_sim <- envs <- policies), so that
every subcommand can reach what it needs; heavy imports happen inside each command.
Bad input exits non-zero with a one-line reason.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def _scenario_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="a_lobby",
                   help="a preset (a_lobby, b_lobby) or a scenario YAML path")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a scenario field, e.g. --set sensor.feature_dim=64 (repeatable)")


def _overrides(items: Sequence[str]) -> dict[str, object]:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise CliError(f"--set {item!r}: expected FIELD=VALUE, e.g. sensor.light=0.5")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


# ------------------------------------------------------------------------------------------
# simulate


def cmd_simulate(args: argparse.Namespace) -> int:
    """Run the world alone and print who came, with which intention, speeds and stays."""
    from lobby_sim import World, load_scenario

    cfg = load_scenario(args.scenario, _overrides(args.set))
    if args.seconds <= 0:
        raise CliError(f"--seconds: expected a positive duration, got {args.seconds}")
    world = World(cfg, np.random.default_rng(args.seed))
    dt = 1.0 / cfg.episode.sim_hz
    for _ in range(int(round(args.seconds / dt))):
        world.step(dt)
    rows = defaultdict(list)
    for r in world.records.values():
        rows[r.intention].append(r)
    print(f"scenario {cfg.name}: {args.seconds:.0f} s simulated, seed {args.seed}, "
          f"{len(world.records)} visitors, {len(world.peds)} still inside\n")
    print("| intention | visitors | left | hurried | mean walking speed [m/s] "
          "| mean stay [s] | turns / walking min |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in sorted(rows):
        rs = rows[name]
        left = [r for r in rs if r.left_at is not None]
        walked = [r for r in rs if r.time_walking > 2]
        speed = np.mean([r.mean_walking_speed for r in walked]) if walked else float("nan")
        stay = np.mean([r.left_at - r.entered_at for r in left]) if left else float("nan")
        turns = np.mean([r.heading_changes / (r.time_walking / 60) for r in walked]) \
            if walked else float("nan")
        print(f"| {name} | {len(rs)} | {len(left)} | {sum(r.hurried for r in rs)} | "
              f"{speed:.2f} | {stay:.1f} | {turns:.1f} |")
    return 0


# ------------------------------------------------------------------------------------------
# generate


def cmd_generate(args: argparse.Namespace) -> int:
    """Write a dataset of tokenised episodes."""
    from envs.dataset import generate

    if args.episodes < 1:
        raise CliError(f"--episodes: expected at least 1, got {args.episodes}")
    if args.workers < 1:
        raise CliError(f"--workers: expected at least 1, got {args.workers}")
    m = generate(args.out, args.scenario, args.episodes, args.seed, policy=args.policy,
                 workers=args.workers, resume=args.resume, history=args.history,
                 overrides=_overrides(args.set), video=args.video,
                 command=" ".join(sys.argv))
    g = m["generation"]
    rate = g["steps_per_second"]
    print(f"{args.out}: {len(m['seeds'])} episodes, {m['rows']['steps']} steps, "
          f"{m['rows']['positives']} expert triggers, {m['rows']['tokens']} tokens; "
          f"made {g['steps']} steps in {g['wall_seconds']:.1f} s"
          + (f" ({rate:.0f} steps/s)" if rate else ""))
    return 0


# ------------------------------------------------------------------------------------------
# bench


def cmd_bench(args: argparse.Namespace) -> int:
    """Run benchmarks and print their tables."""
    import importlib.util

    root = Path(__file__).resolve().parent.parent / "benchmarks"
    names = ["world", "sensor", "env", "model", "rl"] if args.what == "all" else [args.what]
    for name in names:
        path = root / f"bench_{name}.py"
        if not path.is_file():
            raise CliError(f"{path}: benchmark not found (run from a source checkout)")
        spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        print(f"\n## bench {name}\n")
        mod.main(args.rest)
    return 0


# ------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="lobby-sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="run the world alone and summarise who came")
    _scenario_arg(p)
    p.add_argument("--seconds", type=float, default=600.0, help="simulated time [s]")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("generate", help="write a dataset of tokenised episodes")
    _scenario_arg(p)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--policy", choices=("expert", "random"), default="expert",
                   help="who acts while recording (labels are always the expert's)")
    p.add_argument("--workers", type=int, default=1, help="processes")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run")
    p.add_argument("--history", type=int, default=10, help="frames per observation N")
    p.add_argument("--video", action="store_true",
                   help="also store low-resolution camera renderings (video baseline)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("bench", help="print benchmark tables")
    p.add_argument("what", nargs="?", default="all",
                   choices=("all", "world", "sensor", "env", "model", "rl"))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    p.set_defaults(func=cmd_bench)

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lobby-sim`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"lobby-sim {args.command}: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, OSError) as exc:
        # Config, dataset and checkpoint errors carry one-line messages naming the culprit.
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"lobby-sim {args.command}: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
