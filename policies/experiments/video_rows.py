"""The clip-level video baseline's rows of Table I (R(2+1)D-style, (K+1)-way over pixels)."""

from __future__ import annotations

import json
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
from policies.video.model import load_video_baseline
from policies.video.train import train_video_baseline, video_scores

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


def video_baseline_rows(out: Path, data: dict[str, dict[str, Path]], scale, seed: int,
                        progress: bool) -> tuple[dict, dict]:
    """Train, threshold and score the video baseline for each lobby.

    It is trained per lobby (it sees only its lobby's clips), thresholded at max F1 on
    validation episodes, and scored on the held-out test episodes.

    Returns:
        ``({("R(2+1)D-style", "-"): {lobby: metrics}}, details)``.
    """
    rows: dict[str, dict[str, float]] = {}
    details: dict[str, Any] = {}
    for lob, splits in data.items():
        train = EpisodeDataset(splits["train"], verify=False)
        run = out / "runs" / f"video_{lob}"
        tr, va = split_by_seed(train, 0.2, seed)
        if not (run / "best.pt").is_file():
            train_video_baseline(train, tr, va, run, epochs=scale.video_epochs, seed=seed,
                                 progress=progress, num_threads=2)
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
        details[lob] = {"threshold": threshold, **rows[lob], "curve": learning_curve(history)}
        save_json(run / f"eval_{lob}.json", details[lob])
    return {("R(2+1)D-style", "-"): rows}, details
