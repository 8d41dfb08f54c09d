"""The clip-level video baseline's rows of Table I (R(2+1)D-style, (K+1)-way over pixels)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from envs.dataset import EpisodeDataset, split_by_seed
from lobby_sim.atomic_write import save_json
from policies.common.metrics import (
    average_precision,
    average_recall,
    max_f1_threshold,
    precision_recall_f1,
)
from policies.experiments.reuse import check_video_run
from policies.video.model import VideoBaselineConfig, load_video_baseline
from policies.video.train import finished_video_run, train_video_baseline, video_scores

CLIP_CANDIDATES: tuple[tuple[int, int], ...] = ((10, 1), (5, 1), (10, 2), (16, 2))
"""(frames per clip, spatial downsampling) the video baseline chooses from on validation: the
paper's 10 frames (2.5 s) at the stored 64x36 px, half and 1.6x the clip length, half the
resolution. The first is the default (and the run folder ``video_<lobby>``)."""

CURVE_KEYS = ("train_loss", "val_loss", "val_trigger_ap", "val_trigger_f1")
"""What the video baseline's learning curve keeps per epoch (validation: balanced clips)."""


def learning_curve(history: list[dict[str, Any]]) -> list[dict[str, float]]:
    """Per epoch (1-based): train loss and validation loss, trigger AP and F1 (NaN if none)."""
    return [{"epoch": i + 1, **{k: float(h.get(k, float("nan"))) for k in CURVE_KEYS}}
            for i, h in enumerate(history)]


def format_curve(details: dict[str, dict[str, Any]]) -> str:
    """A markdown table of the video baseline's per-epoch curve, one column group per lobby."""
    lobbies = list(details)
    head = "| epoch | " + " | ".join(f"{lob} train loss | {lob} val loss | {lob} val AP | "
                                      f"{lob} val F1" for lob in lobbies) + " |"
    sep = "|---:|" + "---:|" * (4 * len(lobbies))
    lines = [head, sep]
    for e in range(max(len(details[lob]["curve"]) for lob in lobbies)):
        cells = []
        for lob in lobbies:
            curve = details[lob]["curve"]
            c = curve[e] if e < len(curve) else {}
            cells += [f"{c.get(k, float('nan')):.3f}" for k in CURVE_KEYS]
        lines.append(f"| {e + 1} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _run_name(lob: str, clip: tuple[int, int]) -> str:
    history, downsample = clip
    return f"video_{lob}" if clip == CLIP_CANDIDATES[0] else f"video_{lob}_h{history}_d{downsample}"


def _clips_folder(out: Path, lob: str) -> Path:
    """Where the clip choice of lobby ``lob`` trains its candidates."""
    return out / "runs" / f"video_{lob}_clips"


def _candidate_run(folder: Path, clip: tuple[int, int]) -> Path:
    """The run folder of candidate ``clip`` in a clip choice's ``folder``."""
    return folder / f"h{clip[0]}_d{clip[1]}"


def _config(train: EpisodeDataset, clip: tuple[int, int]) -> VideoBaselineConfig:
    return VideoBaselineConfig(num_actions=int(train.manifest["action_library"]["size"]),
                               history=clip[0], downsample=clip[1])


def check_video_runs(out: Path, lobbies: Sequence[str], scale, seed: int) -> None:
    """Refuse ``out`` if a finished video run in it was trained at other epochs or seed.

    The runs :func:`video_baseline_rows` would reuse: each lobby's baseline at any candidate
    clip (``scale.video_epochs``) and the clip choice's candidates (``scale.video_sweep_epochs``).
    """
    for lob in lobbies:
        for clip in CLIP_CANDIDATES:
            check_video_run(out, out / "runs" / _run_name(lob, clip), scale.video_epochs, seed)
            check_video_run(out, _candidate_run(_clips_folder(out, lob), clip),
                            scale.video_sweep_epochs, seed)


def choose_clip(train: EpisodeDataset, tr: list[int], va: list[int], folder: Path,
                epochs: int, seed: int, progress: bool,
                default: tuple[int, int] = CLIP_CANDIDATES[0],
                ) -> tuple[tuple[int, int], list[dict]]:
    """The clip (frames, downsampling) of :data:`CLIP_CANDIDATES` with the best validation F1.

    Each candidate trains ``epochs`` epochs (into ``folder/h<N>_d<k>``, reused when there) and
    is scored on every step of the validation episodes ``va`` (as the threshold is chosen: the
    test's class balance, not the balanced clips of the training curve); max F1 decides, AP
    breaks ties. ``epochs`` 0 keeps ``default`` (a clip chosen earlier) without training
    anything.

    Returns:
        The chosen clip and one record per candidate (frames, downsample, val F1, val AP,
        training seconds).
    """
    if epochs <= 0:
        return default, []
    records = []
    for clip in CLIP_CANDIDATES:
        run = _candidate_run(folder, clip)
        if finished_video_run(run) is None:  # absent, or interrupted: trained from the start
            train_video_baseline(train, tr, va, run, cfg=_config(train, clip), epochs=epochs,
                                 seed=seed, progress=progress, num_threads=2)
        history = json.loads((run / "history.json").read_text())
        val = video_scores(load_video_baseline(run / "best.pt"), train, va, progress=progress)
        s, y = val["scores"], val["labels"].astype(float)
        f1 = max_f1_threshold(s, y)[3] if y.any() else float("nan")
        seconds = sum(h.get("train_time_s", 0.0) + h.get("val_time_s", 0.0) for h in history)
        records.append({"frames": clip[0], "downsample": clip[1], "val_f1": float(f1),
                        "val_ap": average_precision(s, y), "train_seconds": float(seconds)})
    best = max(range(len(records)), key=lambda i: (
        records[i]["val_f1"] if records[i]["val_f1"] == records[i]["val_f1"] else -1.0,
        records[i]["val_ap"]))
    return CLIP_CANDIDATES[best], records


def format_clip_choice(details: dict[str, dict[str, Any]]) -> str:
    """A markdown table of the clip candidates' validation scores, per lobby."""
    lines = ["| lobby | frames | downsample | val F1 | val AP | train [s] | chosen |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for lob, d in details.items():
        for r in d.get("clip_candidates", []):
            chosen = (r["frames"], r["downsample"]) == tuple(d["clip"])
            lines.append(f"| {lob} | {r['frames']} | {r['downsample']} | {r['val_f1']:.3f} | "
                         f"{r['val_ap']:.3f} | {r['train_seconds']:.0f} | "
                         f"{'yes' if chosen else ''} |")
    return "\n".join(lines)


def video_baseline_rows(out: Path, data: dict[str, dict[str, Path]], scale, seed: int,
                        progress: bool, choose: bool = True) -> tuple[dict, dict]:
    """Choose the clip, train, threshold and score the video baseline for each lobby.

    It is trained per lobby (it sees only its lobby's clips): the clip length and resolution
    are chosen on validation (:func:`choose_clip`, ``scale.video_sweep_epochs`` each; with
    ``choose`` False the clip chosen earlier, ``scale.video_clip``), then the chosen clip trains
    ``scale.video_epochs``, is thresholded at max F1 on the validation episodes, and scored on
    the held-out test episodes.

    Returns:
        ``({("R(2+1)D-style", "-"): {lobby: metrics}}, details)``.
    """
    rows: dict[str, dict[str, float]] = {}
    details: dict[str, Any] = {}
    for lob, splits in data.items():
        train = EpisodeDataset(splits["train"], verify=False)
        tr, va = split_by_seed(train, 0.2, seed)
        clip, candidates = choose_clip(train, tr, va, _clips_folder(out, lob),
                                       scale.video_sweep_epochs if choose else 0, seed,
                                       progress, default=scale.video_clip)
        run = out / "runs" / _run_name(lob, clip)
        if finished_video_run(run) is None:
            train_video_baseline(train, tr, va, run, cfg=_config(train, clip),
                                 epochs=scale.video_epochs, seed=seed, progress=progress,
                                 num_threads=2)
        model = load_video_baseline(run / "best.pt")
        history = json.loads((run / "history.json").read_text())
        val = video_scores(model, train, va, progress=progress)
        threshold = max_f1_threshold(val["scores"], val["labels"])[0]
        test_ds = EpisodeDataset(splits["test"], verify=False)
        test = video_scores(model, test_ds, None, progress=progress)
        s, y = test["scores"], test["labels"].astype(float)
        if threshold != threshold:  # no validation positive: choose on test, and say so
            threshold = max_f1_threshold(s, y)[0]
        p, r, f = precision_recall_f1(s, y, threshold)
        rows[lob] = {"precision": p, "recall": r, "f1": f, "ap": average_precision(s, y),
                     "ar": average_recall(s, y)}
        details[lob] = {"threshold": threshold, **rows[lob], "curve": learning_curve(history),
                        "clip": list(clip), "clip_candidates": candidates}
        save_json(run / f"eval_{lob}.json", details[lob])
    return {("R(2+1)D-style", "-"): rows}, details
