"""``lobby-sim table1``: the paper's Table I, regenerated in simulation.

Generates A- and B-lobby train and test data with the robot's self-memory (env v1; test seeds
never overlap train seeds), trains the full TFVT (ours), the paper's setting, the model without
self-memory, its three ablations (without v, without the position embedding, without the class
embedding), the single-frame TFVT (history 1), the attention-free token-GRU, the clip-level
R(2+1)D-style video baseline and a ceiling (ours on privileged ground-truth state, from datasets
of the same episodes with ``features="privileged"``) on the union of both lobbies' training data
(as the paper trained one model on both), and reports
Precision / Recall / AP / AR / F1 per inference mode and lobby, in the paper's layout, with the
paper's numbers beside for reference.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from envs.dataset import FEATURE_KINDS, EpisodeDataset, generate
from lobby_sim.atomic_write import save_json, save_text
from policies.common.provenance import provenance
from policies.eval.offline import evaluate_run
from policies.experiments.reuse import check_dataset, check_run
from policies.experiments.video_rows import (
    check_video_runs,
    format_clip_choice,
    format_curve,
    video_baseline_rows,
)
from policies.train.runs import train_run

LOBBIES = ("a_lobby", "b_lobby")

# The paper's Table I (ICRA 2021): (P, R, AP, AR, F1) per lobby; None = not reported.
PAPER: dict[tuple[str, str], tuple[tuple, tuple]] = {
    ("R(2+1)D", "-"): ((0.383, 0.837, None, None, 0.526), (0.267, 0.859, None, None, 0.407)),
    ("TFVT-HRI", "trigger_only"): ((0.905, 0.851, 0.718, 0.927, 0.877),
                                   (0.583, 0.778, 0.418, 0.949, 0.667)),
    ("TFVT-HRI", "actor_only"): ((0.894, 0.868, None, None, 0.881),
                                 (0.485, 0.876, None, None, 0.624)),
    ("TFVT-HRI", "trigger_actor"): ((0.905, 0.851, None, None, 0.877),
                                    (0.585, 0.775, None, None, 0.667)),
    ("w/o v", "trigger_only"): ((0.717, 0.930, 0.713, 0.857, 0.810),
                                (0.382, 0.989, 0.434, 0.894, 0.551)),
    ("w/o v", "actor_only"): ((1.0, 0.121, None, None, 0.216), (0.800, 0.148, None, None, 0.250)),
    ("w/o v", "trigger_actor"): ((1.0, 0.061, None, None, 0.114),
                                 (1.0, 0.041, None, None, 0.078)),
    ("w/o Pos. Emb.", "trigger_only"): ((0.782, 0.910, 0.755, 0.893, 0.841),
                                        (0.420, 0.941, 0.399, 0.929, 0.581)),
    ("w/o Pos. Emb.", "actor_only"): ((0.831, 0.790, None, None, 0.810),
                                      (0.424, 0.911, None, None, 0.579)),
    ("w/o Pos. Emb.", "trigger_actor"): ((0.864, 0.691, None, None, 0.768),
                                         (0.405, 0.757, None, None, 0.527)),
    ("w/o Cls. Emb.", "trigger_only"): ((0.855, 0.810, 0.786, 0.738, 0.832),
                                        (0.411, 0.966, 0.420, 0.861, 0.576)),
    ("w/o Cls. Emb.", "actor_only"): ((0.700, 0.212, None, None, 0.326),
                                      (0.314, 0.800, None, None, 0.451)),
    ("w/o Cls. Emb.", "trigger_actor"): ((0.714, 0.152, None, None, 0.251),
                                         (0.337, 0.648, None, None, 0.443)),
}

METHODS: dict[str, dict[str, Any]] = {
    "TFVT-HRI": {"ablate": [], "history": 10},
    "w/o self-memory": {"ablate": ["self_memory"], "history": 10},
    "paper's setting": {"ablate": ["self_memory"], "history": 10, "action_targets": "label"},
    "w/o v": {"ablate": ["visual"], "history": 10},
    "w/o Pos. Emb.": {"ablate": ["position"], "history": 10},
    "w/o Cls. Emb.": {"ablate": ["class"], "history": 10},
    "single-frame TFVT": {"ablate": [], "history": 1},
    "token-GRU (no attention)": {"ablate": [], "history": 10, "encoder": "token_gru"},
    "ceiling: privileged state": {"ablate": [], "history": 10, "features": "privileged"},
}
"""The TFVT variants of the table (the video baseline is trained separately).

``TFVT-HRI`` is ours: the paper's model reading the robot's self-memory (env v1) as well, with
the action term against the expert's choice among equivalent actions. ``paper's setting`` is
the paper's: its tokens only (no self-memory) and one-hot action labels, as a human-labelled
dataset has them. The ablations (w/o v, w/o Pos. Emb., w/o Cls. Emb., single frame) leave one
part out of *ours*. ``token-GRU (no attention)`` replaces ours' transformer by a per-token MLP,
a max-pool per frame and a GRU over the frames (same tokens, heads and loss): does attention
across tokens and frames earn its cost? ``ceiling: privileged state`` is ours trained the same
way on the ground-truth state of whom each token shows instead of its appearance features
(:mod:`lobby_sim.privileged`: positions, velocities, yaws, flags, a noise-free identity; no
intention, phase or hurried label): what perfect perception would allow."""

ROW_NOTES = (
    "Rows: **TFVT-HRI** is ours: the paper's model with the robot's self-memory of its own "
    "acts in each token (LobbyGreeting-v1) and the action loss against the expert's choice "
    "distribution among equivalent actions (the scripted expert's sampling weights, which no "
    "human-labelled dataset has). **w/o self-memory** is the same without the self-memory "
    "(the paper's tokens). **paper's setting** is the paper's: its tokens and one-hot action "
    "labels; compare it with the paper's TFVT-HRI rows. The ablations leave one part out of "
    "ours. **token-GRU (no attention)** is ours with the transformer replaced by a per-token "
    "MLP, a max-pool per frame and a GRU over the frames (same tokens, heads and loss). "
    "**ceiling: privileged state** is a ceiling, not a method: ours trained the same way on the "
    "ground-truth state of whom each token shows (positions, velocities, body and head yaw, "
    "phone / waving / talking / sitting flags, a noise-free identity code; no intention, phase "
    "or hurried label) instead of the camera's appearance features, on the same episodes: what "
    "perfect perception would allow this learner. "
    "Modes: *actor_only* is the paper's (the actor's top-5 sampled pick, NULL included, "
    "is the trigger); *actor_calibrated* initiates iff 1 - p̂(NULL) >= H_a, H_a chosen at max "
    "F1 on the validation episodes like the trigger threshold H (ours: the actor trained at 1:4 "
    "negatives and tested at ~1:60 over-fires without it).")


@dataclass(frozen=True)
class Scale:
    """How much data and training a table run uses.

    ``lr`` and ``lr_schedule`` are the behaviour-cloning rows' Adam learning rate (the peak one
    under a schedule) and :attr:`policies.train.bc.BCConfig.lr_schedule`; every token row
    trains with them (the video baseline has its own trainer).
    """

    train_episodes: int
    test_episodes: int
    epochs: int
    video_epochs: int
    video_sweep_epochs: int = 0
    video_clip: tuple[int, int] = (10, 1)
    feature_dim: int = 512
    workers: int = 2
    lr: float = 3e-4
    lr_schedule: str = "constant"


SCALES = {
    # For tests of the whole pipeline: seconds, meaningless numbers.
    "micro": Scale(train_episodes=3, test_episodes=2, epochs=1, video_epochs=1, feature_dim=32,
                   workers=1),
    # The demo's scale: minutes, to show the pipeline end to end (numbers are noisy).
    "tiny": Scale(train_episodes=10, test_episodes=4, epochs=3, video_epochs=2, feature_dim=128),
    # Under an hour on 2 idle CPU cores without the slow rows (docs/table1_small.md: each
    # row's wall time); the episodes per lobby from the learning curve
    # (docs/learning_curve.md). 12 epochs: the full model's validation AP was within 0.003 of
    # its 20-epoch best by epoch 12 (constant learning rate, so the first 12 epochs of a
    # 20-epoch run). The video baseline trains 20 (its validation AP still rose at 20); its
    # clip, 5 frames at 64x36 px, was chosen on validation at this scale (2026-12-17), and
    # ``--slow-rows`` chooses it again. The token rows' learning rate falls from 6e-4 to 0 by
    # a cosine: the full model's best validation AP was 0.935 / 0.945 (seeds 0 / 1) against
    # 0.925 / 0.937 at a constant 3e-4 (2026-12-18, docs/table1_small.md).
    "small": Scale(train_episodes=320, test_episodes=30, epochs=12, video_epochs=20,
                   video_sweep_epochs=5, video_clip=(5, 1), lr=6e-4, lr_schedule="cosine"),
    # Closer to the paper's ~3900 positives; for a GPU machine.
    "paper": Scale(train_episodes=1200, test_episodes=200, epochs=30, video_epochs=30,
                   video_sweep_epochs=5),
}

SLOW_METHODS = ("ceiling: privileged state",)
"""Rows left out unless asked for (``slow_rows``, or named in ``methods``): the ceiling needs
datasets of its own (privileged state) as well as a training; 7.5 min at ``small`` (2026-12-18)."""

TRAIN_SEED = {"a_lobby": 0, "b_lobby": 100_000}
TEST_SEED = {"a_lobby": 50_000, "b_lobby": 150_000}


def _fmt(x: float | None) -> str:
    return "-" if x is None or x != x else f"{x:.3f}"


def format_table(rows: dict[tuple[str, str], dict[str, dict[str, float]]]) -> str:
    """Markdown in the paper's layout: method x mode rows, per lobby P / R / AP / AR / F1."""
    head = ("| Method | Mode | A P | A R | A AP | A AR | A F1 | B P | B R | B AP | B AR | B F1 |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    for (method, mode), by_lobby in rows.items():
        cells = []
        for lob in LOBBIES:
            m = by_lobby.get(lob, {})
            cells += [_fmt(m.get(k)) for k in ("precision", "recall", "ap", "ar", "f1")]
        lines.append(f"| {method} | {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_events(details: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Event-level trigger-only scores per method and lobby: raw, and as the robot acts.

    Raw counts every firing step as an act; "busy" lets a firing step start the picked action
    and ignores the steps while it runs (what the robot does). Category: agreement of the picked
    action's category with the expert's at the expert's triggers.
    """
    lines = ["| Method | A event P / R / F1 (raw) | A event P / R / F1 (busy) | A category | "
             "B event P / R / F1 (raw) | B event P / R / F1 (busy) | B category |",
             "|---|---|---|---:|---|---|---:|"]
    for method, by_lobby in details.items():
        cells = []
        for lob in LOBBIES:
            res = by_lobby.get(lob, {})
            for key in ("event", "event_busy"):
                ev = res.get(key)
                cells.append("-" if not ev else " / ".join(
                    _fmt(ev[k]) for k in ("precision", "recall", "f1")))
            cells.append(_fmt(res.get("category_agreement")))
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table() -> str:
    """The paper's Table I in the same layout."""
    rows = {}
    for key, (a, b) in PAPER.items():
        rows[key] = {lob: dict(zip(("precision", "recall", "ap", "ar", "f1"), v))
                     for lob, v in zip(LOBBIES, (a, b))}
    return format_table(rows)


def _evaluation(run: Path, test: Path, progress: bool) -> dict[str, Any]:
    """``evaluate_run``'s result, reused when it is newer than the run's checkpoint."""
    saved = run / f"eval_{test.name}.json"
    if saved.is_file() and saved.stat().st_mtime > (run / "best.pt").stat().st_mtime:
        return json.loads(saved.read_text())
    return evaluate_run(run, test, progress=progress)


def _run_dir(out: Path, method: str) -> Path:
    """The folder of a method's training run under ``out``."""
    return out / "runs" / method.replace("/", "").replace(" ", "_").replace(".", "").replace(
        ":", "")


def _datasets(out: Path, methods: list[str], video: bool, sc: Scale):
    """Each dataset the table needs: (kind, lobby, split, episodes, first seed, folder)."""
    for kind in feature_kinds(methods, video):
        suffix = "" if kind == "tokens" else f"_{kind}"
        for lob in LOBBIES:
            for split, n, s0 in (("train", sc.train_episodes, TRAIN_SEED[lob]),
                                 ("test", sc.test_episodes, TEST_SEED[lob])):
                yield kind, lob, split, n, s0, out / "data" / f"{lob}_{split}{suffix}"


def _check_reusable(out: Path, methods: list[str], video: bool, sc: Scale, seed: int) -> None:
    """Refuse an ``out`` whose finished datasets or runs were made at other settings."""
    for kind, _, _, n, s0, d in _datasets(out, methods, video, sc):
        tokens = kind == "tokens"  # privileged state has its own width, and no video
        check_dataset(out, d, n, s0, feature_dim=sc.feature_dim if tokens else None,
                      video=video and tokens)
    for method in methods:
        check_run(out, _run_dir(out, method), sc.epochs, seed, lr_schedule=sc.lr_schedule,
                  lr=sc.lr)
    if video:
        check_video_runs(out, LOBBIES, sc, seed)


def default_methods(slow_rows: bool = False) -> list[str]:
    """The rows a table makes when none are named: all, or all but :data:`SLOW_METHODS`."""
    return [m for m in METHODS if slow_rows or m not in SLOW_METHODS]


def feature_kinds(methods: list[str] | None = None, video: bool = True,
                  slow_rows: bool = False) -> list[str]:
    """The dataset kinds (:data:`envs.dataset.FEATURE_KINDS`) ``methods`` and the video need."""
    kinds = {METHODS[m].get("features", "tokens")
             for m in (default_methods(slow_rows) if methods is None else methods)}
    if video:
        kinds.add("tokens")  # the video is stored with the token datasets
    return [k for k in FEATURE_KINDS if k in kinds]


def stage_count(methods: list[str] | None = None, video: bool = True,
                slow_rows: bool = False) -> int:
    """How many times :func:`run_table1` calls its ``on_stage``: datasets, methods, video."""
    datasets = 2 * len(LOBBIES) * len(feature_kinds(methods, video, slow_rows))
    return datasets + len(default_methods(slow_rows) if methods is None else methods) + int(video)


def run_table1(out: str | os.PathLike[str], scale: str = "small", seed: int = 0,
               progress: bool = True, methods: list[str] | None = None,
               video: bool = True, command: str = "", ray: str | None = None,
               on_stage: Callable[[str], None] | None = None,
               slow_rows: bool = False) -> dict[str, Any]:
    """Generate data, train every method, evaluate, and write ``OUT/table1.md``.

    ``methods`` None makes every row but :data:`SLOW_METHODS`; ``slow_rows`` adds them and
    chooses the video baseline's clip on validation again (else ``Scale.video_clip``, chosen
    so earlier), 24 min more at ``small`` (docs/table1_small.md).

    ``on_stage(name)``, if given, is called as each step starts (``generating a_lobby train``,
    ``training and evaluating w/o v``, ...; :func:`stage_count` of them), for one overall
    progress line; the steps then show no progress bars of their own.

    ``OUT/table1.json`` holds the numbers; ``OUT/manifest.json``, written last, what made them
    (command, scale, seed, methods, versions).

    Steps already done (a dataset with a manifest, a run with an evaluation) are reused, so an
    interrupted run continues where it stopped. With ``ray`` (a Ray address, ``"local"`` to
    start a local cluster; :mod:`envs.executors`) the four datasets are generated on Ray (a
    task per few episodes, as :func:`envs.dataset.generate` splits them) and are the same as
    without; training and evaluation stay here.
    """
    from envs.executors import make_executor

    def stage(name: str) -> None:
        if on_stage is not None:
            on_stage(name)

    if on_stage is not None:
        progress = False
    if scale not in SCALES:
        raise ValueError(f"--scale {scale!r}: expected one of {sorted(SCALES)}")
    unknown = [m for m in methods or [] if m not in METHODS]
    if unknown:
        raise ValueError(f"--methods: unknown {unknown}; expected some of {list(METHODS)}")
    methods = default_methods(slow_rows) if methods is None else list(methods)  # []: video only
    if not methods and not video:
        raise ValueError("--methods: no rows to make (no method given and --no-video)")
    sc = SCALES[scale]
    out = Path(out)
    _check_reusable(out, methods, video, sc, seed)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    over = {"sensor.feature_dim": sc.feature_dim}
    # data[kind][lobby][split]: the token datasets (with the video) and, for the ceiling, the
    # privileged ones: the same seeds, so the same episodes and labels.
    data: dict[str, dict[str, dict[str, Path]]] = {}
    with make_executor(sc.workers, ray) as executor:  # one cluster for all datasets
        for kind, lob, split, n, s0, d in _datasets(out, methods, video, sc):
            tail = "" if kind == "tokens" else f"_{kind}"
            stage(f"generating {lob} {split}{tail.replace('_', ' ')}")
            t = time.perf_counter()
            if not (d / "manifest.json").is_file():
                generate(d, lob, n, s0, resume=d.exists(), overrides=over,
                         progress=progress, video=video and kind == "tokens",
                         executor=executor, command=f"table1 --scale {scale}",
                         self_memory=True, features=kind)
            timings[f"generate {lob} {split}{tail}"] = time.perf_counter() - t
            data.setdefault(kind, {}).setdefault(lob, {})[split] = d
    rows: dict[tuple[str, str], dict[str, dict[str, float]]] = {}
    details: dict[str, Any] = {}
    for method in methods:
        spec = METHODS[method]
        kind_data = data[spec.get("features", "tokens")]
        train_dirs = [kind_data[lob]["train"] for lob in LOBBIES]
        run = _run_dir(out, method)
        stage(f"training and evaluating {method}")
        t = time.perf_counter()
        if not (run / "manifest.json").is_file():
            # An interrupted run (INCOMPLETE, no manifest yet) continues from its last epoch.
            train_run(train_dirs, run, ablate=spec["ablate"], history=spec["history"],
                      epochs=sc.epochs, lr=sc.lr, lr_schedule=sc.lr_schedule, seed=seed,
                      progress=progress, resume=run.exists(),
                      action_targets=spec.get("action_targets", "expert"),
                      encoder=spec.get("encoder", "transformer"),
                      command=f"table1 --scale {scale}")
        timings[f"train {method}"] = time.perf_counter() - t
        details[method] = {}
        for lob in LOBBIES:
            res = _evaluation(run, kind_data[lob]["test"], progress)
            details[method][lob] = {k: v for k, v in res.items() if k != "_curve"}
            modes = ("trigger_only",) if method == "single-frame TFVT" else (
                "trigger_only", "actor_only", "actor_calibrated", "trigger_actor")
            for mode in modes:
                rows.setdefault((method, mode), {})[lob] = res[mode]
    if video:
        stage("training and evaluating the video baseline")
        t = time.perf_counter()
        vrows, vdetails = video_baseline_rows(out, data["tokens"], sc, seed, progress,
                                              choose=slow_rows)
        timings["video baseline"] = time.perf_counter() - t
        rows = {**vrows, **rows}
        details["R(2+1)D-style"] = vdetails
    wall = time.perf_counter() - t0
    first = next(iter(data.values()))  # every kind holds the same episodes
    counts = {lob: {split: EpisodeDataset(d, verify=False).manifest["rows"]
                    for split, d in first[lob].items()} for lob in LOBBIES}
    text = "\n".join([
        f"# Table I, simulated (scale `{scale}`)", "",
        "Trained on the A- and B-lobby training episodes together, tested on held-out seeds of "
        "each lobby; every positive and all negatives of the test episodes (as the paper's "
        "135k-negative test set); threshold of maximum F1 chosen on the validation episodes of "
        "the same lobby (the video baseline is trained per lobby).", "", ROW_NOTES, "",
        format_table(rows), "",
        *(["Event level, trigger-only at the same threshold (a trigger within ±0.5 s of the "
            "expert's; *busy*: the robot is busy for the picked action's duration after it "
            "fires):", "", format_events({m: d for m, d in details.items() if m in METHODS}),
            ""] if methods else []),
        *([f"The video baseline's learning curve ({sc.video_epochs} epochs per lobby; "
           "validation on balanced clips of held-out training episodes, best.pt = the epoch of "
           "highest validation AP):", "", format_curve(details["R(2+1)D-style"]), ""]
          if "R(2+1)D-style" in details else []),
        *([f"The video baseline's clip, chosen on validation ({sc.video_sweep_epochs} epochs "
           "per candidate, max F1 over every step of the validation episodes):", "",
           format_clip_choice(details["R(2+1)D-style"]), ""]
          if "R(2+1)D-style" in details and slow_rows and sc.video_sweep_epochs > 0 else []),
        *([f"The video baseline's clip: {sc.video_clip[0]} frames at 1/{sc.video_clip[1]} of the "
           "stored resolution, chosen on validation earlier (`Scale.video_clip`; "
           "`--slow-rows` chooses it again).", ""]
          if "R(2+1)D-style" in details and not slow_rows and sc.video_sweep_epochs > 0
          else []),
        "Data (steps / expert triggers): " + "; ".join(
            f"{lob} train {counts[lob]['train']['steps']} / {counts[lob]['train']['positives']},"
            f" test {counts[lob]['test']['steps']} / {counts[lob]['test']['positives']}"
            for lob in LOBBIES) + ".",
        f"Wall time: {wall / 60:.1f} min on this machine.", "",
        "## The paper's Table I, for reference", "", paper_table(), "",
    ])
    save_text(out / "table1.md", text)
    save_text(out / "table1.json", json.dumps({
        "scale": asdict(sc), "rows": {f"{m}|{mode}": v for (m, mode), v in rows.items()},
        "details": details, "timings": timings, "wall_seconds": wall, "counts": counts},
        indent=1, default=float))
    save_json(out / "manifest.json", provenance(
        "table1", command, scale=scale, scale_settings=asdict(sc), seed=seed,
        methods=methods, video=video, slow_rows=slow_rows,
        data={kind: {lob: {split: str(d) for split, d in by_lobby[lob].items()}
                     for lob in LOBBIES} for kind, by_lobby in data.items()},
        outputs=["table1.md", "table1.json"], wall_seconds=wall))
    return {"rows": rows, "text": text, "wall_seconds": wall, "timings": timings}
