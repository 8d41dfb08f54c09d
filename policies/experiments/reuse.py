"""Checks on the finished steps a command reuses when it is re-run into the same folder.

``table1`` and ``make-pretrained`` skip a dataset, a training run or a user study that is
finished, so that an interrupted command continues where it stopped. One made at other
settings (another scale, ``--episodes``, ``--epochs``, ``--online-episodes`` or ``--seed``,
another learning rate) would then be used silently; these checks refuse it before any work,
with one line that names the folder and the setting.
"""

from __future__ import annotations

import json
from pathlib import Path

from envs.dataset import EpisodeDataset
from policies.train.run_manifest import read_manifest
from policies.video.train import finished_video_run


def _refuse(out: Path, what: str, key: str, there: object, wanted: object) -> None:
    if there != wanted:
        raise ValueError(f"--out {out}: its {what} has {key} {there}, this command asks for "
                         f"{wanted}; use a new --out")


def check_dataset(out: Path, d: Path, episodes: int, first_seed: int,
                  feature_dim: int | None = None, video: bool = False) -> None:
    """Refuse the finished dataset ``d`` (under ``out``) unless it holds what is asked for.

    ``episodes`` seeds from ``first_seed``; ``feature_dim`` (None: not checked) appearance
    values per token; frames for the video baseline if ``video``. An unfinished one (no
    manifest) is not checked: :func:`envs.dataset.generate` resumes it with its own checks.
    """
    if not (d / "manifest.json").is_file():
        return
    made = EpisodeDataset(d, verify=False).manifest
    what = f"dataset {d.name!r}"
    _refuse(out, what, "episodes", len(made["seeds"]), episodes)
    _refuse(out, what, "first seed", min(made["seeds"]), first_seed)
    if feature_dim is not None:
        _refuse(out, what, "feature_dim", made["feature_dim"], feature_dim)
    if video:
        _refuse(out, what, "video", bool(made.get("video")), True)


def check_run(out: Path, run: Path, epochs: int, seed: int,
              lr_schedule: str = "constant", lr: float | None = None,
              lead_in: float = 0.0, near_negatives: float = 0.0) -> None:
    """Refuse the finished training run ``run`` (under ``out``) unless trained as asked.

    ``lr_schedule``: :attr:`policies.train.bc.BCConfig.lr_schedule`; runs made before it
    existed trained at a constant rate. ``lr``: Adam's (peak) rate; None: not checked.
    ``lead_in``, ``near_negatives``: :func:`policies.train.runs.train_run`'s (runs made before
    they existed had none).
    """
    if not (run / "manifest.json").is_file():
        return
    manifest = read_manifest(run)
    trained = manifest["bc_config"]
    _refuse(out, f"run {run.name!r}", "epochs", trained["epochs"], epochs)
    _refuse(out, f"run {run.name!r}", "seed", trained["seed"], seed)
    _refuse(out, f"run {run.name!r}", "lr_schedule", trained.get("lr_schedule", "constant"),
            lr_schedule)
    if lr is not None:
        _refuse(out, f"run {run.name!r}", "lr", trained["lr"], lr)
    _refuse(out, f"run {run.name!r}", "lead_in", float(manifest.get("lead_in_s", 0.0)),
            float(lead_in))
    _refuse(out, f"run {run.name!r}", "near_negatives",
            float(manifest.get("near_negatives_per_positive", 0.0)), float(near_negatives))


def check_video_run(out: Path, run: Path, epochs: int, seed: int) -> None:
    """Refuse the finished video-baseline run ``run`` unless trained ``epochs`` with ``seed``.

    An unfinished one is not checked: it is trained again from the start
    (:func:`policies.video.train.finished_video_run`).
    """
    trained = finished_video_run(run)
    if trained is None:
        return
    _refuse(out, f"run {run.name!r}", "epochs", trained["epochs"], epochs)
    _refuse(out, f"run {run.name!r}", "seed", trained["seed"], seed)


def check_study(out: Path, study: Path, episodes: int, first_seed: int) -> None:
    """Refuse the finished user study ``study`` unless it ran ``episodes`` from ``first_seed``.

    ``study`` is an ``evaluate-online --out`` folder; an unfinished one (no manifest yet) is
    run again, not checked.
    """
    manifest = study / "manifest.json"
    if not manifest.is_file():
        return
    seeds = json.loads(manifest.read_text())["seeds"]
    what = f"user study {study.name!r}"
    _refuse(out, what, "episodes", len(seeds), episodes)
    _refuse(out, what, "first seed", min(seeds), first_seed)
