"""The ``lobby-sim`` command line: one console script, one subcommand per job.

It lives in ``policies`` (the top of the import stack: lobby_sim <- envs <- policies), so that
every subcommand can reach what it needs; heavy imports happen inside each command.

Bad input (the project's own input errors, :data:`INPUT_ERRORS`, and a file named on the
command line that cannot be opened) exits with status 2 and a one-line reason; any other
exception is a bug and propagates with its traceback. Ctrl-C exits with status 130 and SIGTERM
with 143 (a scheduler's stop, ``kill``), each with one line saying what was kept.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import sys
import threading
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lobby_sim import stops
from policies.cli.bench import NAMES as BENCHMARKS
from policies.cli.bench import OPTIONAL as OPTIONAL_BENCHMARKS

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 128 + signal.SIGTERM  # 143, what a shell reports for a SIGTERM-ed process


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a job stops as on Ctrl-C (cleanly, one line).

    A ``KeyboardInterrupt`` so that every ``finally`` and ``except KeyboardInterrupt`` that
    closes workers or marks a run INCOMPLETE on Ctrl-C does the same on SIGTERM.
    """


def _raise_terminated(signum: int, frame: object) -> None:
    stops.stop(Terminated())  # at once, or once the file being written is whole


def _raise_interrupt(signum: int, frame: object) -> None:
    """Ctrl-C as Python's own handler, but held back while a file is being written."""
    stops.stop(KeyboardInterrupt())


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


INPUT_ERRORS = (
    ("lobby_sim.config", "ConfigError"),
    ("lobby_sim.actions", "ActionLibraryError"),
    ("envs.dataset", "DatasetError"),
    ("envs.executors", "MissingExtra"),
    ("envs.executors", "RayUnavailable"),
    ("envs.minari_export", "ExportError"),
    ("policies.train.run_manifest", "RunError"),
    ("policies.experiments.learning_curve", "LearningCurveError"),
)
"""(module, class) of the project's input errors besides :class:`CliError`.

Looked up in ``sys.modules`` when an exception arrives: an instance of one of them can only
exist once its module has been imported, so ``lobby-sim --help`` imports none of them.
"""


def _is_input_error(exc: BaseException, argv: Sequence[str]) -> bool:
    """Whether ``exc`` is bad input: a project input error, or an argument file not opened."""
    if isinstance(exc, CliError):
        return True
    for module, name in INPUT_ERRORS:
        mod = sys.modules.get(module)
        if mod is not None and isinstance(exc, getattr(mod, name)):
            return True
    if isinstance(exc, (FileNotFoundError, NotADirectoryError, IsADirectoryError,
                        PermissionError)) and exc.filename is not None:
        named = Path(os.fsdecode(exc.filename)).absolute()
        return any(Path(a.split("=", 1)[-1]).absolute() == named for a in argv if a)
    return False


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{os.fsdecode(exc.filename)}: {exc.strerror}"
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _interrupted(args: argparse.Namespace) -> str:
    """The line printed on Ctrl-C or SIGTERM: what was kept and how to finish it."""
    out = getattr(args, "out", None)
    if args.command == "generate":
        return (f"interrupted; {out} keeps the finished episodes: run the same command with "
                "--resume to finish it")
    if args.command == "train-bc" and not args.dagger:
        return (f"interrupted; {out} keeps the finished epochs (last.pt) and is marked "
                "INCOMPLETE: run the same command with --resume to finish it")
    if args.command == "finetune":
        return (f"interrupted; {out} keeps its latest checkpoint and is marked INCOMPLETE: "
                "run the same command with --resume to finish it")
    if args.command in ("table1", "demo", "learning-curve", "make-pretrained"):
        return "interrupted; running the same command again reuses the finished steps"
    return "interrupted"


def _close_progress_bars() -> None:
    """Close open tqdm bars (else one redraws itself after the last line, at exit)."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ())):
        with contextlib.suppress(Exception):
            bar.close()


_RST = (re.compile(r":[a-z]+:`~?([^`]+)`"), re.compile(r"``([^`]+)``"))


def _plain(text: str | None) -> str:
    """A docstring without reStructuredText markup (``x`` and :func:`x` become x)."""
    import inspect

    text = inspect.cleandoc(text or "")
    for pattern in _RST:
        text = pattern.sub(r"\1", text)
    return text.strip()


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows every option's default as "(default: X)", unless its help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text or action.required or default is None
                or default is argparse.SUPPRESS):
            return text
        if isinstance(default, (list, tuple)):
            shown = " ".join(map(str, default)) or "none"
        elif isinstance(default, bool):
            shown = "on" if default else "off"
        else:
            shown = str(default)
        return f"{text} (default: {shown.replace('%', '%%')})"


def _command_line(args: argparse.Namespace) -> str:
    """The command as typed (recorded in manifests)."""
    import shlex

    return shlex.join(["lobby-sim", *getattr(args, "argv", [])])


def _scenario_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="a_lobby",
                   help="a preset (a_lobby, b_lobby) or a scenario YAML path")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a scenario field, e.g. --set sensor.feature_dim=64 "
                        "(repeatable)")


def _ray_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help=f"{what} on a Ray cluster: --ray alone starts a local one, --ray auto "
                        "joins this machine's, or HOST:PORT (needs lobby-sim[ray]; default: "
                        "no Ray, this process)")


def _positive_float(text: str) -> float:
    """Parse a number > 0 (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def _non_negative_float(text: str) -> float:
    """Parse a finite number >= 0 (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def _probability(text: str) -> float:
    """Parse a number in (0, 1] (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text}")
    return value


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
    from envs.dataset import DEFAULT_LOBBIES, generate

    if args.episodes < 1:
        raise CliError(f"--episodes: expected at least 1, got {args.episodes}")
    if args.workers < 1:
        raise CliError(f"--workers: expected at least 1, got {args.workers}")
    lobbies = DEFAULT_LOBBIES if args.lobbies is None else args.lobbies
    if lobbies < 1:
        raise CliError(f"--lobbies: expected at least 1, got {lobbies}")
    m = generate(args.out, args.scenario, args.episodes, args.seed, policy=args.policy,
                 workers=args.workers, resume=args.resume, history=args.history,
                 overrides=_overrides(args.set), video=args.video,
                 command=_command_line(args), ray=args.ray, self_memory=args.self_memory,
                 features=args.features, lobbies=lobbies)
    g = m["generation"]
    rate = g["steps_per_second"]
    print(f"{args.out}: {len(m['seeds'])} episodes, {m['rows']['steps']} steps, "
          f"{m['rows']['positives']} expert triggers, {m['rows']['tokens']} tokens; "
          f"made {g['steps']} steps in {g['wall_seconds']:.1f} s"
          + (f" ({rate:.0f} steps/s)" if rate else ""))
    return 0



# ------------------------------------------------------------------------------------------
# train-bc / evaluate


def _check_lead_in_alone(args: argparse.Namespace) -> None:
    """Refuse --lead-in with --near-negatives (train-bc, make-pretrained), before any work."""
    if args.lead_in and args.near_negatives:
        raise CliError("--near-negatives: not with --lead-in (the steps before a greeting would "
                       "be labelled both 'greet this way' and 'wait'): give --near-negatives 0 "
                       "with --lead-in")


def cmd_train_bc(args: argparse.Namespace) -> int:
    """Behaviour-clone TFVT on one or more datasets (optionally with DAgger rounds).

    The run folder --out must be new or empty, unless --resume continues it or --overwrite
    replaces it (clearing every old output first). It is marked INCOMPLETE until its
    manifest.json, written last, is there.
    """
    from policies.train.dagger import dagger
    from policies.train.runs import train_run

    if args.epochs < 1:
        raise CliError(f"--epochs: expected at least 1, got {args.epochs}")
    if args.batch_size < 1:
        raise CliError(f"--batch-size: expected at least 1, got {args.batch_size}")
    if args.dagger < 0:
        raise CliError(f"--dagger: expected a number of rounds >= 0, got {args.dagger}")
    if args.processes is not None and args.processes < 1:
        raise CliError(f"--processes: expected at least 1, got {args.processes}")
    if args.dagger and args.resume:
        raise CliError("--resume: not supported with --dagger (use --overwrite to redo a run)")
    _check_lead_in_alone(args)
    if args.dagger and args.dagger_episodes < 1:
        raise CliError(f"--dagger-episodes: expected at least 1, got {args.dagger_episodes}")
    kwargs = dict(preset=args.preset, ablate=args.ablate, history=args.history,
                  batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule,
                  seed=args.seed, device=args.device,
                  negatives_per_positive=args.negatives_per_positive, dropout=args.dropout,
                  weight_decay=args.weight_decay, action_targets=args.action_targets,
                  processes=args.processes, lead_in=args.lead_in,
                  near_negatives=args.near_negatives, command=_command_line(args))
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise CliError("--device cuda: no CUDA device is available here")
    if args.dagger:
        m = dagger(args.data, args.out, args.dagger, args.scenario, epochs=args.epochs,
                   episodes_per_round=args.dagger_episodes, overwrite=args.overwrite, **kwargs)
    else:
        m = train_run(args.data, args.out, epochs=args.epochs, resume=args.resume,
                      overwrite=args.overwrite, **kwargs)
    print(f"{args.out}: best epoch {m['best_epoch']}, validation trigger AP "
          f"{m['best_val_trigger_ap']:.3f}, {m['wall_seconds']:.0f} s")
    return 0


def _check_bc_run(run: str) -> dict:
    """The manifest of a finished train-bc run folder, or a RunError naming what is missing."""
    import json

    from policies.train.pretrained import resolve_run
    from policies.train.run_dir import check_complete
    from policies.train.run_manifest import RunError

    path = check_complete(resolve_run(run))  # `pretrained`: the shipped model's run
    manifest = path / "manifest.json"
    if not manifest.is_file():
        raise RunError(f"--run {run}: no {manifest} (expected a finished train-bc run)")
    try:
        data = json.loads(manifest.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise RunError(f"--run {run}: {manifest} is corrupt (not JSON)") from None
    if not (path / "best.pt").is_file():
        raise RunError(f"--run {run}: no best.pt (expected a train-bc run)")
    return data


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Offline metrics (Table I) of a BC run on a test dataset, or on its validation episodes."""
    from envs.dataset import DatasetError, EpisodeDataset
    from policies.eval.offline import evaluate_run, evaluate_validation, format_report

    if (args.data is None) == (not args.validation):
        raise CliError("--data / --validation: expected exactly one (a test dataset, or the "
                       "run's own validation episodes)")
    manifest = _check_bc_run(args.run)
    if args.validation:
        for name, res in evaluate_validation(args.run).items():
            seeds = res["episodes"]
            print(format_report(res, args.run, None, on=f"its {len(seeds)} validation "
                                f"episodes of {name} (seeds {min(seeds)}-{max(seeds)})"))
        return 0
    dim = EpisodeDataset(args.data, verify=False).feature_dim
    expected = manifest.get("model_config", {}).get("feature_dim", dim)
    if dim != expected:
        raise DatasetError(f"--data {args.data}: features are {dim}-d, the model of --run "
                           f"{args.run} expects {expected}")
    res = evaluate_run(args.run, args.data)
    print(format_report(res, args.run, args.data))
    return 0


def cmd_probe(args: argparse.Namespace) -> int:
    """The action head against linear probes on its frozen features, at the expert's greetings."""
    from lobby_sim.atomic_write import save_text
    from policies.eval.probe import format_probe, probe_run

    if not 0 < args.test_fraction < 1:
        raise CliError(f"--test-fraction: expected a fraction in (0, 1), got {args.test_fraction}")
    _check_bc_run(args.run)
    res = probe_run(args.run, args.data, args.test_fraction, args.offsets)
    report = format_probe(res, args.run, args.data)
    if args.out:
        save_text(args.out, report)
    print(report)
    return 0


def cmd_ppo_summary(args: argparse.Namespace) -> int:
    """A finetune run's progress.csv in parts: trigger rate, KL to BC, critic, category mix."""
    from lobby_sim.atomic_write import save_text
    from policies.eval.ppo_progress import format_summary, summarize

    if args.parts < 1:
        raise CliError(f"--parts: expected at least 1, got {args.parts}")
    if not (Path(args.run) / "progress.csv").is_file():
        raise CliError(f"--run: expected a finetune run folder with a progress.csv, got "
                       f"{args.run}")
    try:
        summary = summarize(args.run, args.parts)
    except ValueError as exc:  # an empty or foreign CSV: the message names the file
        raise CliError(str(exc)) from None
    report = format_summary(summary, args.run)
    if args.out:
        save_text(args.out, report)
    print(report, end="")
    return 0


# ------------------------------------------------------------------------------------------
# finetune / evaluate-online


def cmd_finetune(args: argparse.Namespace) -> int:
    """PPO fine-tuning from a BC run.

    PPO runs whole rollouts of --n-steps x --envs steps: --steps is rounded up to a whole
    number of them (said on stderr before training; the manifest records both counts). The
    run folder --out follows train-bc's rules (--resume, --overwrite, INCOMPLETE).
    """
    from policies.train.finetune import finetune

    for name in ("steps", "envs", "n_steps", "batch_size", "epochs"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name.replace('_', '-')}: expected at least 1, "
                           f"got {getattr(args, name)}")
    if args.keep_checkpoints < 0:
        raise CliError(f"--keep-checkpoints: expected a number >= 0 (0: keep all), "
                       f"got {args.keep_checkpoints}")
    if not 0 <= args.kl_coef_min <= max(args.kl_coef, 0.0):
        raise CliError(f"--kl-coef-min: expected between 0 and --kl-coef ({args.kl_coef}), "
                       f"got {args.kl_coef_min}")
    m = finetune(args.run, args.scenario, args.steps, args.envs, args.out, seed=args.seed,
                 overrides=_overrides(args.set), bc_coef=args.bc_coef, n_steps=args.n_steps,
                 batch_size=args.batch_size, n_epochs=args.epochs,
                 lr=args.lr, resume=args.resume, trigger_temperature=args.temperature,
                 action_temperature=args.action_temperature,
                 action_sampling=args.action_sampling, trainable=args.trainable,
                 gamma=args.gamma, gae_lambda=args.gae_lambda, overwrite=args.overwrite,
                 command=_command_line(args), ray=args.ray, envs_per_actor=args.envs_per_actor,
                 tensorboard=args.tensorboard, vec_env=args.vec_env,
                 val_every=args.val_every, val_episodes=args.val_episodes,
                 kl_coef=args.kl_coef, kl_target=args.kl_target, kl_coef_min=args.kl_coef_min,
                 keep_checkpoints=args.keep_checkpoints)
    print(f"{args.out}: {m['steps']} steps in {m['wall_seconds']:.0f} s "
          f"({m['steps_per_second']:.1f} steps/s)")
    return 0


def cmd_evaluate_online(args: argparse.Namespace) -> int:
    """The simulated user study: policies on the same seeded episodes."""
    from policies.eval.online import evaluate_online

    if args.episodes < 1:
        raise CliError(f"--episodes: expected at least 1, got {args.episodes}")
    if args.workers < 1:
        raise CliError(f"--workers: expected at least 1, got {args.workers}")
    if not 0.0 <= args.category_confidence <= 1.0:
        raise CliError(f"--category-confidence: expected a share in [0, 1], got "
                       f"{args.category_confidence}")
    _, table = evaluate_online(args.policy, args.scenario, args.episodes, args.seed,
                               out_dir=args.out, overrides=_overrides(args.set),
                               threshold=args.threshold, command=_command_line(args),
                               ray=args.ray, workers=args.workers,
                               category_confidence=args.category_confidence)
    print(table)
    if args.out:
        print(f"\nwritten: {args.out}/online.md, online.png, online.json, manifest.json")
    return 0


def cmd_choose_threshold(args: argparse.Namespace) -> int:
    """The threshold a BC robot acts at, chosen online on validation seeds, per lobby.

    Each candidate H and the run's own max-F1 point run the simulated user study on the same
    validation seeds (--seed, --episodes); the highest mean episode reward wins and is recorded
    where the policy acts from (a pretrained model's record, a run's threshold cache), so
    evaluate-online, visualize and finetune use it from then on. Table I's offline metrics keep
    the max-F1 point. About 2 minutes per candidate and lobby at the defaults on 2 cores.
    """
    from envs.executors import make_executor
    from lobby_sim.atomic_write import save_text
    from policies.eval.acting import (
        check_candidates,
        choose_acting_threshold,
        format_choice,
        record_choice,
    )

    if args.episodes < 1:
        raise CliError(f"--episodes: expected at least 1, got {args.episodes}")
    if args.workers < 1:
        raise CliError(f"--workers: expected at least 1, got {args.workers}")
    try:
        candidates = check_candidates(args.candidates)
    except ValueError as exc:
        raise CliError(f"--{exc}") from None
    reports = []
    with make_executor(args.workers, None) as executor:
        for scenario in args.scenario:
            choice = choose_acting_threshold(args.policy, scenario, candidates, args.episodes,
                                             args.seed, executor, progress=not args.no_progress,
                                             overrides=_overrides(args.set))
            where = record_choice(args.policy, choice) if not args.dry_run else None
            text = format_choice(choice)
            reports.append(text)
            print(text + (f"\nrecorded in {where}\n" if where else "\n(not recorded: "
                                                                  "--dry-run)\n"))
    if args.out:
        save_text(args.out, f"<!-- {_command_line(args)} -->\n\n" + "\n".join(reports))
    return 0


# ------------------------------------------------------------------------------------------
# table1 / visualize / demo


def cmd_table1(args: argparse.Namespace) -> int:
    """Regenerate the paper's Table I in simulation."""
    from policies.experiments.table1 import run_table1

    r = run_table1(args.out, args.scale, seed=args.seed, video=not args.no_video,
                   command=_command_line(args), ray=args.ray, methods=args.methods,
                   slow_rows=args.slow_rows)
    print(r["text"])
    print(f"written: {args.out}/table1.md, table1.json, manifest.json")
    return 0


def cmd_learning_curve(args: argparse.Namespace) -> int:
    """Behaviour cloning against the number of training episodes.

    Generates one training dataset per lobby (max(--sizes) episodes) and one test dataset
    per lobby (held-out seeds), trains one TFVT per size on the first n episodes of every
    lobby together (nested: a smaller run's episodes are among a larger run's), scores each
    on each lobby's test set (trigger F1, AP) and in the simulated user study (success and
    annoyance rates, 95% intervals), and writes OUT/results.json, learning_curve.md,
    learning_curve.png and manifest.json. Running it again reuses the finished datasets,
    runs and scores (add sizes up to the largest; other settings need a new --out).

    How long (an estimate from the sample counts, not a timed run; 2 free CPU cores, D 512,
    the defaults): generating 2 x (640 + 30) episodes of ~241 steps, ~320k steps at ~340
    steps/s with 2 workers, ~16 min; training ~21 samples per epoch per episode per lobby
    (~2.6 expert triggers per episode, 80% of the episodes trained on, 4 negatives each)
    over 40 + ... + 640 = 1240 episodes per lobby, ~26k samples per epoch at ~225 samples/s
    with validation, 20 epochs, ~40 min; test and validation scoring and 200 user-study
    episodes ~10 min. About 1 to 1.5 hours in all; --feature-dim 16 --sizes 4 8 --epochs 1
    --test-episodes 2 --online-episodes 1 takes about a minute.
    """
    from policies.experiments.learning_curve import (
        LearningCurveError,
        check_sizes,
        run_learning_curve,
    )

    try:
        sizes = check_sizes(args.sizes)
    except LearningCurveError as exc:
        raise CliError(str(exc)) from None
    overrides = {} if args.feature_dim is None else {"sensor.feature_dim": args.feature_dim}
    r = run_learning_curve(args.out, sizes=sizes, scenarios=args.scenarios,
                           test_episodes=args.test_episodes,
                           online_episodes=args.online_episodes, epochs=args.epochs,
                           preset=args.preset, seed=args.seed, overrides=overrides,
                           progress=not args.no_progress, workers=args.workers,
                           generate_kwargs={"self_memory": not args.paper_tokens},
                           command=_command_line(args))
    print(r["text"])
    print(f"written: {args.out}/results.json, learning_curve.md, learning_curve.png, "
          "manifest.json")
    return 0


def cmd_visualize(args: argparse.Namespace) -> int:
    """Record a policy acting in the lobby to a rerun file."""
    from policies.experiments.visualize import visualize

    if args.seconds <= 0:
        raise CliError(f"--seconds: expected a positive duration, got {args.seconds}")
    r = visualize(args.scenario, args.policy, args.seconds, args.seed, args.out,
                  spawn=args.spawn, overrides=_overrides(args.set), command=_command_line(args))
    print(f"{r['path']}: {r['steps']} decisions, {r['greetings']} actions (manifest: "
          f"{r['manifest']}); open with: rerun {r['path']}")
    return 0


def cmd_make_pretrained(args: argparse.Namespace) -> int:
    """Re-make the shipped pretrained TFVT from nothing, seeded (about 100 minutes on 2 cores).

    Generates A- and B-lobby expert datasets with the robot's self-memory (--episodes per
    lobby for training, --test-episodes held out), behaviour-clones one TFVT on both (cpu
    preset, D 512), exports it as float16 files with its validation thresholds, chooses the
    thresholds it acts at on validation seeds (choose-threshold), scores it on the test
    episodes and in the user study beside the reactive policy and the expert, and writes
    OUT/pretrained.md. --install copies the files into the package (policies/weights/)
    and the report to docs/pretrained.md. Running it again reuses the finished steps.
    """
    from policies.experiments.make_pretrained import make_pretrained, restudy

    for name in ("episodes", "test_episodes", "epochs", "acting_episodes"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name.replace('_', '-')}: expected a positive integer, got "
                           f"{getattr(args, name)}")
    if args.online_episodes < 0:
        raise CliError(f"--online-episodes: expected an integer >= 0, got "
                       f"{args.online_episodes}")
    _check_lead_in_alone(args)
    if args.restudy:
        if args.train_only:
            raise CliError("--restudy / --train-only: expected at most one (--restudy scores "
                           "the installed model, --train-only trains a new one)")
        restudy(args.out, online_episodes=args.online_episodes,
                acting_episodes=args.acting_episodes, install=args.install,
                progress=not args.no_progress, command=_command_line(args))
        print(f"written: {Path(args.out) / 'pretrained.md'}"
              + (" (installed: policies/weights/, docs/pretrained.md)" if args.install else ""))
        return 0
    make_pretrained(args.out, episodes=args.episodes, test_episodes=args.test_episodes,
                    online_episodes=args.online_episodes, epochs=args.epochs, seed=args.seed,
                    install=args.install, progress=not args.no_progress,
                    command=_command_line(args), lead_in=args.lead_in, lr=args.lr,
                    lr_schedule=args.lr_schedule, train_only=args.train_only,
                    near_negatives=args.near_negatives, acting_episodes=args.acting_episodes)
    if args.train_only:
        print(f"trained and exported: {Path(args.out) / 'export'} (nothing scored on a test seed)")
        return 0
    print(f"written: {Path(args.out) / 'pretrained.md'}"
          + (" (installed into policies/weights/ and docs/pretrained.md)" if args.install
             else ""))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job end to end on a small default."""
    from policies.experiments.demo import run_demo

    report = run_demo(args.out, scale=args.scale, command=_command_line(args))
    print(f"\n{report}: done; open the recording with: rerun {Path(args.out) / 'demo.rrd'}")
    return 0


# ------------------------------------------------------------------------------------------
# bench


def cmd_bench(args: argparse.Namespace) -> int:
    """Run benchmarks and print their tables."""
    import importlib

    # The benchmarks are modules of the package, so this works from an installed wheel too.
    for name in BENCHMARKS if args.what == "all" else [args.what]:
        mod = importlib.import_module(f"policies.cli.bench.{name}")
        print(f"\n## bench {name}\n")
        mod.main(args.rest)
    return 0


# ------------------------------------------------------------------------------------------


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from lobby_sim import __version__

    try:
        installed = version("lobby-sim")
    except PackageNotFoundError:
        installed = None
    return __version__ if installed in (None, __version__) else \
        f"{__version__} (installed distribution: {installed})"


def _command(sub, name: str, func, help: str) -> argparse.ArgumentParser:
    """A subcommand whose --help shows ``help`` and the command's docstring, without markup."""
    p = sub.add_parser(name, help=help, description=_plain(func.__doc__),
                       formatter_class=HelpFormatter)
    p.set_defaults(func=func)
    return p


def _run_folder_args(p: argparse.ArgumentParser, resume_help: str) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help=resume_help)
    g.add_argument("--overwrite", action="store_true",
                   help="replace an existing run in --out: clear its old outputs first")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="lobby-sim",
                                     description=_plain(__doc__.split("\n\n")[0]),
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}",
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                help="the job to run (lobby-sim COMMAND --help: its options)")

    p = _command(sub, "simulate", cmd_simulate, "run the world alone and summarise who came")
    _scenario_arg(p)
    p.add_argument("--seconds", type=float, default=600.0, help="simulated time [s]")
    p.add_argument("--seed", type=int, default=0, help="seed of the world")

    p = _command(sub, "generate", cmd_generate, "write a dataset of tokenised episodes")
    _scenario_arg(p)
    p.add_argument("--episodes", type=int, required=True, help="episodes to record")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--policy", choices=("expert", "random"), default="expert",
                   help="who acts while recording (labels are always the expert's)")
    p.add_argument("--workers", type=int, default=1, help="processes")
    p.add_argument("--lobbies", type=int, default=None,
                   help="episodes a process runs side by side as the lobbies of one vector env"
                        " (one batched sensor call per step; 1: one at a time; the episodes"
                        " are the same either way; default: envs.dataset.DEFAULT_LOBBIES, 8)")
    p.add_argument("--resume", action="store_true",
                   help="finish an interrupted run: keep its valid episodes, make the rest")
    p.add_argument("--history", type=int, default=10, help="frames per observation N")
    p.add_argument("--video", action="store_true",
                   help="also store low-resolution camera renderings (video baseline)")
    p.add_argument("--self-memory", action="store_true",
                   help="record with LobbyGreeting-v1: also store the robot's own interaction"
                        " state (addressed, robot)")
    p.add_argument("--features", choices=("tokens", "privileged"), default="tokens",
                   help="what each token's features hold: the camera's appearance features, "
                        "or the ground-truth state of whom it shows (a ceiling; "
                        "lobby_sim/privileged.py)")
    _ray_arg(p, "one task per --lobbies episodes")

    p = _command(sub, "train-bc", cmd_train_bc, "behaviour-clone TFVT on datasets")
    p.add_argument("--data", nargs="+", required=True, help="dataset directories")
    p.add_argument("--out", required=True, help="run directory (new or empty, unless "
                                                "--resume or --overwrite)")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu",
                   help="model sizes: cpu (d 128) or the paper's (d 512)")
    p.add_argument("--ablate", nargs="*", default=[],
                   choices=("visual", "position", "class", "self_memory"),
                   help="token parts to leave out (self_memory: of a --self-memory dataset)")
    p.add_argument("--history", type=int, default=10, help="frames per window (1 = single frame)")
    p.add_argument("--epochs", type=int, default=20, help="passes over the training set")
    p.add_argument("--batch-size", type=int, default=64, help="samples per optimisation step")
    p.add_argument("--lr", type=_positive_float, default=3e-4,
                   help="Adam learning rate (the peak one under --lr-schedule cosine)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                   help="constant, or cosine: from --lr down to 0 over the run")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, shuffling, dropout")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device")
    p.add_argument("--negatives-per-positive", type=_positive_float, default=4.0,
                   help="fresh negatives per positive in each epoch")
    p.add_argument("--dropout", type=float, default=None, help="dropout (default: the preset's)")
    p.add_argument("--weight-decay", type=float, default=0.0, help="coupled L2 of Adam")
    p.add_argument("--action-targets", choices=("expert", "label"), default="expert",
                   help="action loss against the expert's choice among equivalent actions "
                        "(same category and salutation), or against the one-hot label")
    p.add_argument("--lead-in", type=_non_negative_float, default=0.0, metavar="SECONDS",
                   help="also train how to greet (the category, never when) on the steps this "
                        "long before each expert greeting (0: only at the greeting, as the paper)")
    p.add_argument("--near-negatives", type=_non_negative_float, default=0.0, metavar="K",
                   help="also K negatives per positive in each epoch from the idle steps 0.5-3 s "
                        "before an expert greeting, where greeting is early (0: none, as the "
                        "paper's random negatives)")
    p.add_argument("--processes", type=int, default=None,
                   help="data-parallel training processes, one thread each (default: 2 where "
                        "2 cores are usable and the run has >= 20000 samples, else 1)")
    _run_folder_args(p, "continue the run in --out from its last.pt")
    p.add_argument("--dagger", type=int, default=0, metavar="ROUNDS",
                   help="DAgger rounds: roll out, relabel with the expert, aggregate, retrain")
    p.add_argument("--dagger-episodes", type=int, default=10, help="learner episodes per round")
    p.add_argument("--scenario", default="a_lobby", help="scenario of the DAgger rollouts")

    p = _command(sub, "evaluate", cmd_evaluate,
                 "offline metrics (Table I) of a run on test data")
    p.add_argument("--run", required=True,
                   help="a finished train-bc run directory, `pretrained` (the shipped model) or "
                        "an exported TFVT file (.pt)")
    p.add_argument("--data", default=None,
                   help="the test dataset directory (default: none; then --validation)")
    p.add_argument("--validation", action="store_true",
                   help="instead of --data: the run's own validation episodes, per lobby (to "
                        "compare settings before any test set is touched)")

    p = _command(sub, "probe", cmd_probe,
                 "does the action head use what its features hold? (linear probes)")
    p.add_argument("--run", required=True,
                   help="a finished train-bc run directory, `pretrained` (the shipped model) or "
                        "an exported TFVT file (.pt)")
    p.add_argument("--data", required=True,
                   help="a dataset directory (the expert's greetings in it are probed)")
    p.add_argument("--test-fraction", type=float, default=0.25,
                   help="the last episodes the probes are scored on (the rest fit them)")
    p.add_argument("--offsets", type=int, nargs="*", default=[-4, 0, 4],
                   help="steps from the expert's greeting at which the head is compared")
    p.add_argument("--out", default=None, help="also write the report to this markdown file "
                                               "(default: none, print it only)")

    p = _command(sub, "ppo-summary", cmd_ppo_summary,
                 "a finetune run's progress.csv in parts (drift and collapse signals)")
    p.add_argument("--run", required=True, help="a finetune run directory (finished or not)")
    p.add_argument("--parts", type=int, default=4,
                   help="consecutive, equal parts of the run's updates, each averaged")
    p.add_argument("--out", default=None, help="also write the report to this markdown file "
                                               "(default: none, print it only)")

    p = _command(sub, "finetune", cmd_finetune, "PPO fine-tuning from a train-bc run")
    p.add_argument("--run", required=True,
                   help="the train-bc run to start from, or `pretrained` (the shipped model)")
    _scenario_arg(p)
    p.add_argument("--steps", type=int, required=True,
                   help="environment steps (rounded up to whole rollouts of --n-steps x --envs)")
    p.add_argument("--envs", type=int, default=2,
                   help="lobbies stepped together (the native vector env spreads them over one "
                        "worker process per core; --vec-env subproc: one process each)")
    p.add_argument("--out", required=True, help="run directory (new or empty, unless "
                                                "--resume or --overwrite)")
    p.add_argument("--seed", type=int, default=0, help="seed of PPO and the environments")
    p.add_argument("--bc-coef", type=float, default=0.5,
                   help="weight of a BC term that keeps the policy near the expert")
    p.add_argument("--kl-coef", type=float, default=0.0,
                   help="weight of a KL penalty to the BC start, after each rollout (0: off)")
    p.add_argument("--kl-target", type=_positive_float, default=None,
                   help="adapt --kl-coef toward this KL to the BC start, in nats (default: "
                        "fixed coefficient)")
    p.add_argument("--kl-coef-min", type=float, default=0.0,
                   help="with --kl-target: halve the coefficient no lower than this (default 0, "
                        "PPO's rule, which has no floor)")
    p.add_argument("--n-steps", type=int, default=256, help="PPO rollout length per env")
    p.add_argument("--batch-size", type=int, default=64,
                   help="PPO minibatch size [env-steps]; advantages are normalised per minibatch, "
                        "and at ~2%% greeting steps a minibatch of 64 holds one or two greetings")
    p.add_argument("--epochs", type=int, default=4, help="PPO epochs over each rollout")
    p.add_argument("--lr", type=_positive_float, default=1e-4, help="PPO learning rate")
    p.add_argument("--temperature", type=_positive_float, default=0.5,
                   help="τ of the sampled trigger σ((y - logit H) / τ); H = the run's threshold")
    p.add_argument("--action-temperature", type=_positive_float, default=1.0,
                   help="T dividing the log-probabilities of the choice once triggered and the "
                        "target logits (< 1: sample near the greedy decoding that is deployed)")
    p.add_argument("--action-sampling", choices=("softmax", "category", "greedy"),
                   default="category",
                   help="once triggered: sample the action from the action head, sample its "
                        "category and take that category's greedy action, or take the greedy "
                        "decoding's (PPO then learns when and whom, not how)")
    p.add_argument("--trainable", choices=("all", "heads", "actions"), default="heads",
                   help="which TFVT weights PPO updates: all; the trigger, target and action "
                        "heads; or the target and action heads (the trigger stays BC's)")
    p.add_argument("--gamma", type=_probability, default=0.98,
                   help="PPO discount per 0.25 s step (0.98: ~12 s ahead)")
    p.add_argument("--gae-lambda", type=_probability, default=0.9, help="PPO GAE λ")
    _run_folder_args(p, "continue the run in --out from its latest checkpoint")
    _ray_arg(p, "collect rollouts on Ray actors (the learner stays here)")
    p.add_argument("--envs-per-actor", type=int, default=1, help="envs each Ray actor steps")
    p.add_argument("--vec-env", choices=("native", "subproc"), default="native",
                   help="how the --envs lobbies step without Ray: native (one worker process "
                        "per core, shared-memory observations) or SB3's SubprocVecEnv (one "
                        "process per env); the same transitions either way")
    p.add_argument("--tensorboard", action="store_true",
                   help="also log to TensorBoard in OUT/tensorboard (the tensorboard extra)")
    p.add_argument("--val-every", type=int, default=0, metavar="STEPS",
                   help="score the policy every STEPS env-steps on validation episodes of its "
                        "own seeds and keep the best as OUT/best_val.zip (0: off)")
    p.add_argument("--val-episodes", type=int, default=32,
                   help="validation episodes per scoring, stepped together (an episode's reward "
                        "varies by ~1.5: 32 episodes give about ±0.5 at 95%%, 8 about ±1.0)")
    p.add_argument("--keep-checkpoints", type=int, default=2, metavar="N",
                   help="checkpoints (one per 2048 env-steps) kept in OUT/checkpoints, the "
                        "newest; each is ~19 MB for the cpu preset (0: keep all)")

    p = _command(sub, "evaluate-online", cmd_evaluate_online,
                 "simulated user study of policies")
    p.add_argument("--policy", nargs="+", required=True,
                   help="expert, reactive, random, silent (never acts), pretrained (the "
                        "shipped TFVT), exported TFVT files (.pt), or run directories")
    _scenario_arg(p)
    p.add_argument("--episodes", type=int, default=20, help="episodes per policy")
    p.add_argument("--seed", type=int, default=50_000, help="first episode seed (held out)")
    p.add_argument("--threshold", type=float, default=None,
                   help="TFVT trigger threshold H (default: each run's own: its acting "
                        "threshold from choose-threshold, else its max-F1 point)")
    p.add_argument("--category-confidence", type=float, default=0.0, metavar="SHARE",
                   help="TFVT policies hold a trigger until one action category holds this "
                        "share of the action mass, in [0, 1] (default: 0, never hold: the "
                        "paper's rule)")
    p.add_argument("--out", default=None,
                   help="directory for online.md / .png / .json and manifest.json "
                        "(default: none, print the table only)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes, one episode each at a time (the results do not depend on it)")
    _ray_arg(p, "one task per episode")

    p = _command(sub, "choose-threshold", cmd_choose_threshold,
                 "the threshold a BC robot acts at, chosen online on validation seeds")
    p.add_argument("--policy", required=True,
                   help="a train-bc run directory, pretrained (the shipped TFVT: its record in "
                        "the package is rewritten) or an exported TFVT file (.pt)")
    p.add_argument("--scenario", nargs="+", default=["a_lobby", "b_lobby"],
                   help="lobbies (presets or scenario YAML paths), one choice each")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a scenario field, e.g. --set sensor.feature_dim=64 "
                        "(repeatable)")
    # Literal defaults keep --help free of torch; a test holds them to policies.eval.acting's.
    p.add_argument("--candidates", nargs="+", type=float,
                   default=[0.80, 0.85, 0.90, 0.93, 0.95, 0.97],
                   metavar="H", help="thresholds to try besides the run's max-F1 point")
    p.add_argument("--episodes", type=int, default=100, help="validation episodes per candidate")
    p.add_argument("--seed", type=int, default=600_000,
                   help="first validation seed (used by no test set or user study here)")
    p.add_argument("--workers", type=int, default=2, help="processes running the episodes")
    p.add_argument("--out", default=None,
                   help="also write the tables to this markdown file (default: none)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the tables, record nothing (default: record)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = _command(sub, "table1", cmd_table1, "the paper's Table I, regenerated in simulation")
    p.add_argument("--scale", choices=("tiny", "small", "paper"), default="small",
                   help="episodes and epochs")
    p.add_argument("--out", default="table1_out", help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the training runs")
    p.add_argument("--no-video", action="store_true", help="skip the video baseline")
    p.add_argument("--methods", nargs="*", default=None, metavar="METHOD",
                   help="only these rows (default: all but the slow ones; names as in the "
                        "table, e.g. 'TFVT-HRI' 'ceiling: privileged state'; none: the video "
                        "baseline only); a rerun into the same --out reuses the finished ones")
    p.add_argument("--slow-rows", action="store_true",
                   help="also the slow rows (default: off): the ceiling on privileged state "
                        "(its own datasets; ~8 min at small) and the video baseline's clip "
                        "chosen again on validation (~15 min at small; without it, the clip "
                        "chosen earlier)")
    _ray_arg(p, "generate the datasets")

    p = _command(sub, "learning-curve", cmd_learning_curve,
                 "BC scores against training episodes per lobby (F1, AP, online success)")
    p.add_argument("--out", required=True, help="output directory (a rerun resumes it)")
    p.add_argument("--sizes", type=int, nargs="+", default=[40, 80, 160, 320, 640],
                   metavar="N", help="training episodes per lobby, one run each (increasing, "
                                     ">= 2)")
    p.add_argument("--scenarios", nargs="+", default=["a_lobby", "b_lobby"],
                   metavar="SCENARIO", help="the lobbies (every model trains on all)")
    p.add_argument("--test-episodes", type=int, default=30, help="test episodes per lobby")
    p.add_argument("--online-episodes", type=int, default=20,
                   help="user-study episodes per lobby and size (0: none)")
    p.add_argument("--epochs", type=int, default=20, help="BC epochs of each run")
    p.add_argument("--preset", choices=("cpu", "paper"), default="cpu", help="model sizes")
    p.add_argument("--seed", type=int, default=0, help="seed of the training runs")
    p.add_argument("--feature-dim", type=int, default=None, metavar="D",
                   help="override sensor.feature_dim (e.g. 16 for a quick run; default: the "
                        "scenario's, 512)")
    p.add_argument("--workers", type=int, default=2, help="processes generating the data")
    p.add_argument("--paper-tokens", action="store_true",
                   help="the paper's observation (LobbyGreeting-v0): no self-memory of the "
                        "robot's own acts (default: v1, with it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    p = _command(sub, "make-pretrained", cmd_make_pretrained,
                 "re-make the shipped pretrained TFVT from nothing (about 100 minutes)")
    p.add_argument("--out", default="pretrained_out", help="output directory (a rerun resumes)")
    p.add_argument("--episodes", type=int, default=2560,
                   help="training episodes per lobby (a fifth of them validate)")
    p.add_argument("--test-episodes", type=int, default=60, help="test episodes per lobby")
    p.add_argument("--online-episodes", type=int, default=100,
                   help="user-study episodes per lobby and policy")
    p.add_argument("--epochs", type=int, default=12, help="BC epochs")
    p.add_argument("--acting-episodes", type=int, default=100,
                   help="validation episodes per candidate when the acting thresholds are "
                        "chosen (choose-threshold --episodes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training run")
    p.add_argument("--lead-in", type=_non_negative_float, default=0.0, metavar="SECONDS",
                   help="train how to greet on the steps this long before each expert greeting "
                        "(train-bc --lead-in; 0: none, the shipped model's recipe)")
    p.add_argument("--near-negatives", type=_non_negative_float, default=1.0, metavar="K",
                   help="also K negatives per positive from the idle steps 0.5-3 s before an "
                        "expert greeting (train-bc --near-negatives; 0: none)")
    p.add_argument("--lr", type=_positive_float, default=6e-4,
                   help="Adam learning rate (the peak one under --lr-schedule cosine)")
    p.add_argument("--lr-schedule", choices=("constant", "cosine"), default="cosine",
                   help="constant, or cosine: from --lr down to 0 over the run")
    p.add_argument("--train-only", action="store_true",
                   help="stop after the export, scoring nothing on test episodes or user-study "
                        "seeds (compare a recipe on validation seeds first; a rerun resumes)")
    p.add_argument("--restudy", action="store_true",
                   help="only choose the acting thresholds (where the record has none), score "
                        "the recorded test episodes and run the user study of the installed "
                        "model again, keeping its weights and training (e.g. after the "
                        "simulated responses changed; about 6 minutes on 2 cores, 35 when the "
                        "thresholds are chosen)")
    p.add_argument("--install", action="store_true",
                   help="copy the files into policies/weights/ and the report to docs/")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    p = _command(sub, "visualize", cmd_visualize, "record a policy in the lobby to rerun (.rrd)")
    _scenario_arg(p)
    p.add_argument("--policy", default="expert",
                   help="expert, reactive, random, silent, pretrained (the shipped TFVT), an "
                        "exported TFVT file (.pt) or a run dir")
    p.add_argument("--seconds", type=float, default=60.0, help="simulated time [s]")
    p.add_argument("--seed", type=int, default=0, help="episode seed")
    p.add_argument("--out", default="lobby.rrd",
                   help="recording FILE.rrd (and FILE.manifest.json beside it)")
    p.add_argument("--spawn", action="store_true", help="also open a rerun viewer")

    p = _command(sub, "demo", cmd_demo, "generate, behaviour-clone, evaluate, user study, record")
    p.add_argument("--out", default="demo_out", help="output directory")
    p.add_argument("--scale", choices=("tiny", "small"), default="tiny",
                   help="episodes and epochs")

    from policies.cli.export import cmd_export

    p = _command(sub, "export", cmd_export, "export a dataset to Minari (offline RL)")
    p.add_argument("format", choices=("minari",), help="the target format")
    p.add_argument("data", help="the lobby-sim dataset directory")
    p.add_argument("--dataset-id", required=True, metavar="ID",
                   help="Minari id, (namespace/)name-vN, e.g. lobby/a-expert-v1")
    p.add_argument("--history", type=int, default=None,
                   help="frames per observation N (default: the dataset's); the exported "
                        "env spec uses the same N")
    p.add_argument("--datasets-path", default=None,
                   help="where Minari keeps datasets (default: $MINARI_DATASETS_PATH or "
                        "~/.minari/datasets)")
    p.add_argument("--author", default=None,
                   help="the dataset's author, Minari metadata (default: none)")
    p.add_argument("--author-email", default=None,
                   help="the author's e-mail, metadata (default: none)")
    p.add_argument("--code-permalink", default=None,
                   help="a link to the code that made the data, metadata (default: none)")

    p = _command(sub, "bench", cmd_bench, "print benchmark tables")
    p.add_argument("what", nargs="?", default="all",
                   choices=("all", *BENCHMARKS, *OPTIONAL_BENCHMARKS),
                   help="which benchmark")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the lobby-sim console script; returns the exit status.

    Exit status 2 with one line on stderr for bad input (:func:`_is_input_error`), 130 with one
    line on Ctrl-C, 143 with the same line on SIGTERM (the handlers are this call's; the previous
    ones are restored on return; both wait for a file being written to be whole, see
    :mod:`lobby_sim.stops`); any other exception propagates with its traceback.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    # Python lets only the main thread set handlers (an embedding caller may run us elsewhere).
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main else None
    # Ctrl-C's handler is replaced only where it is Python's own: an ignored SIGINT (a job
    # started in the background) stays ignored, and a caller's handler stays theirs.
    own_sigint = in_main and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if own_sigint:
        signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt as stop:
        _close_progress_bars()
        how = " (SIGTERM)" if isinstance(stop, Terminated) else ""
        print(f"\nlobby-sim {args.command}{how}: {_interrupted(args)}", file=sys.stderr)
        return EXIT_TERMINATED if isinstance(stop, Terminated) else EXIT_INTERRUPTED
    except Exception as exc:
        if not _is_input_error(exc, argv):
            raise
        print(f"lobby-sim {args.command}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        if in_main and previous is not None:  # None: a handler not set from Python
            signal.signal(signal.SIGTERM, previous)
        if own_sigint:
            signal.signal(signal.SIGINT, signal.default_int_handler)


if __name__ == "__main__":
    sys.exit(main())
