"""Training and scoring of the clip-level video baseline on a dataset's camera renders."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from envs.dataset import EpisodeDataset, WindowSamples
from lobby_sim.atomic_write import json_safe, save_json
from policies.common.metrics import average_precision, max_f1_threshold
from policies.video.model import R2Plus1D, VideoBaselineConfig


class VideoSamples(Dataset):
    """Clips of N camera frames with the expert's labels, sampled as :class:`WindowSamples`.

    The (shard, step) rows are those of ``WindowSamples(ds, shards, history, balanced, seed)``:
    1:1 positives to fresh negatives per epoch (``balanced``, call :meth:`set_epoch`) or every
    positive and negative (evaluation).

    Args:
        ds: the dataset (generated with ``video=True``).
        shards: shard indices (a split), or None for all.
        history: N frames per clip.
        balanced: training sampling (see above).
        seed: seed of the negative draws.

    Raises:
        ValueError: the dataset carries no video.
    """

    def __init__(self, ds: EpisodeDataset, shards: Sequence[int] | None, history: int,
                 balanced: bool, seed: int = 0):
        if not ds.has_video:
            raise ValueError(f"{ds.root}: dataset has no video (generate it with video=True)")
        self.ds = ds
        self.history = history
        self.windows = WindowSamples(ds, shards, history, balanced, seed)

    @property
    def items(self) -> np.ndarray:
        """(S, 2) int64 rows of (shard, step) of the current epoch."""
        return self.windows.items

    def set_epoch(self, epoch: int) -> None:
        """Draw this epoch's negatives (balanced mode)."""
        self.windows.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.windows.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        shard, step = (int(x) for x in self.windows.items[i])
        lab = self.ds.labels(shard, step)
        return {"video": self.ds.video(shard, step, self.history), "action": lab["action"],
                "trigger": lab["trigger"], "shard": np.int64(shard), "step": np.int64(step)}


def collate_video(samples: Sequence[Mapping[str, Any]]) -> dict[str, Tensor]:
    """Stack :class:`VideoSamples` items into tensors.

    Returns:
        video (B, N, H, W, 3) uint8, action (B,) int64, trigger (B,) float32, shard / step (B,)
        int64 (those of the keys present).
    """
    if not samples:
        raise ValueError("empty batch")
    video = np.stack([np.asarray(s["video"], np.uint8) for s in samples])
    out = {"video": torch.from_numpy(video)}
    for key, dtype in (("action", np.int64), ("trigger", np.float32), ("shard", np.int64),
                       ("step", np.int64)):
        if key in samples[0]:
            out[key] = torch.from_numpy(np.asarray([s[key] for s in samples], dtype))
    return out


def _score_loader(model: R2Plus1D, loader: DataLoader, device: torch.device,
                  progress: bool = False, desc: str = "score") -> dict[str, np.ndarray]:
    """Run ``model`` (eval mode, restored after) over ``loader``; gather logits-derived outputs."""
    from tqdm.auto import tqdm

    scores, nll, top, arg, act, trig, items = [], [], [], [], [], [], []
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in tqdm(loader, desc=desc, leave=False, disable=not progress):
                logits = model(batch["video"].to(device)).float()
                scores.append(R2Plus1D.trigger_score(logits).cpu().numpy())
                nll.append(F.cross_entropy(logits, batch["action"].to(device), reduction="none")
                           .cpu().numpy())
                arg.append(logits.argmax(-1).cpu().numpy())
                # The action it would take if triggered: the best non-NULL class.
                top.append((logits[:, 1:].argmax(-1) + 1).cpu().numpy())
                act.append(batch["action"].numpy())
                trig.append(batch["trigger"].numpy() > 0.5)
                items.append(torch.stack([batch["shard"], batch["step"]], 1).numpy())
    finally:
        model.train(was_training)
    if not scores:
        return {"scores": np.zeros(0, np.float32), "labels": np.zeros(0, bool),
                "actions_pred": np.zeros(0, np.int64), "actions_true": np.zeros(0, np.int64),
                "argmax": np.zeros(0, np.int64), "nll": np.zeros(0, np.float32),
                "items": np.zeros((0, 2), np.int64)}
    return {"scores": np.concatenate(scores), "labels": np.concatenate(trig),
            "actions_pred": np.concatenate(top).astype(np.int64),
            "actions_true": np.concatenate(act).astype(np.int64),
            "argmax": np.concatenate(arg).astype(np.int64), "nll": np.concatenate(nll),
            "items": np.concatenate(items).astype(np.int64)}


def video_scores(model: R2Plus1D, ds: EpisodeDataset, shards: Sequence[int] | None,
                 history: int | None = None, batch_size: int = 64, device: str | torch.device
                 = "cpu", progress: bool = False) -> dict[str, np.ndarray]:
    """Trigger scores of the baseline on ALL samples of ``shards`` (the paper's test set).

    Every positive (expert trigger step) and every negative of :func:`envs.dataset.sample_index`
    is scored, in :class:`WindowSamples` order (positives first).

    Args:
        model: the trained model (its train/eval mode is restored).
        ds: the dataset (with video).
        shards: shard indices, or None for all.
        history: N frames per clip (None: ``model.config.history``).
        batch_size: clips per forward pass.
        device: torch device.
        progress: show a tqdm bar.

    Returns:
        ``scores`` (S,) float32 ``1 - p(NULL)`` in [0, 1]; ``labels`` (S,) bool expert trigger;
        ``actions_pred`` (S,) int64 the best non-NULL action (what a trigger would play);
        ``actions_true`` (S,) int64 expert action id (0 = NULL); ``argmax`` (S,) int64 the
        (K+1)-way argmax (0 = the model itself would not trigger); ``nll`` (S,) cross-entropy;
        ``items`` (S, 2) int64 (shard, step).
    """
    device = torch.device(device)
    samples = VideoSamples(ds, shards, history or model.config.history, balanced=False)
    loader = DataLoader(samples, batch_size=batch_size, shuffle=False, collate_fn=collate_video)
    return _score_loader(model.to(device), loader, device, progress=progress)


def _summary(res: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Validation metrics from :func:`_score_loader` output."""
    n = int(len(res["scores"]))
    if n == 0:
        return {"loss": float("nan"), "trigger_ap": float("nan"), "n": 0}
    s, y = res["scores"], res["labels"]
    out: dict[str, float] = {"loss": float(np.mean(res["nll"])), "n": n,
                             "trigger_ap": average_precision(s, y),
                             "trigger_acc": float(np.mean((res["argmax"] != 0) == y))}
    if y.any():
        thr, p, r, f1 = max_f1_threshold(s, y)
        out.update({"trigger_f1": f1, "trigger_precision": p, "trigger_recall": r,
                    "trigger_threshold": thr,
                    "action_acc_pos": float(np.mean(res["actions_pred"][y]
                                                    == res["actions_true"][y]))})
    return out


def _epoch_seed(seed: int, epoch: int) -> int:
    # Same scheme as policies.train.bc: one reproducible stream per (seed, epoch).
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 12_345) % (2**63 - 1)


def _selection_key(val: Mapping[str, float] | None, train_loss: float) -> tuple[float, float]:
    """The key ``best.pt`` maximises: (validation trigger AP, -validation loss).

    The loss breaks ties and decides alone while AP is undefined (no validation positive). Without
    validation the key is (-inf, -train loss).
    """
    if val is None:
        return (-math.inf, -train_loss)
    ap, loss = val.get("trigger_ap", math.nan), val.get("loss", math.nan)
    return (ap if math.isfinite(ap) else -math.inf, -loss if math.isfinite(loss) else -math.inf)


CONFIG_FILE = "video_baseline_config.json"
"""What :func:`train_video_baseline` was asked for, written in its ``out_dir`` before epoch 1."""


def finished_video_run(out_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The settings of the finished :func:`train_video_baseline` run in ``out_dir``, or None.

    Finished: its ``history.json`` holds every epoch its settings asked for. ``best.pt``
    alone says nothing: it is written from the first epoch on, and a stopped run does not
    resume, so an interrupted one (None here) is trained again from the start.
    """
    config = os.path.join(os.fspath(out_dir), CONFIG_FILE)
    history = os.path.join(os.fspath(out_dir), "history.json")
    if not (os.path.isfile(config) and os.path.isfile(history)):
        return None
    with open(config) as f:
        settings = json.load(f)
    with open(history) as f:
        done = len(json.load(f))
    return settings if done >= int(settings["epochs"]) else None


def train_video_baseline(train_ds: EpisodeDataset, train_shards: Sequence[int] | None,
                         val_shards: Sequence[int] | None, out_dir: str | os.PathLike,
                         cfg: VideoBaselineConfig | None = None, epochs: int = 10,
                         batch_size: int = 16, lr: float = 1e-3, seed: int = 0,
                         progress: bool = True, *, weight_decay: float = 0.0,
                         grad_clip: float | None = 5.0, num_threads: int | None = None,
                         device: str = "cpu", val_batch_size: int | None = None
                         ) -> dict[str, Any]:
    """Train the R(2+1)D baseline as a (K+1)-way clip classifier.

    Each epoch draws every training positive and as many fresh negatives (seeded by ``(seed,
    epoch)``), shuffles them, and minimises cross-entropy against the expert's action id (0 = NULL
    for negatives) with Adam. After each epoch the balanced samples of ``val_shards`` (every
    positive, as many fixed negatives) are scored and the model with the highest validation
    trigger AP (score ``1 - p(NULL)``) is kept as ``best.pt``.

    Args:
        train_ds: the dataset (with video).
        train_shards: training shard indices (None: all shards).
        val_shards: validation shard indices (None or empty: no validation; ``best.pt`` then
            follows the training loss).
        out_dir: output directory (created): ``best.pt``, ``last.pt`` (with optimizer state),
            ``history.json`` and ``video_baseline_config.json``, each written atomically.
        cfg: model settings (None: defaults, ``num_actions`` from the dataset's action library).
        epochs: passes over the (re-drawn) balanced training set.
        batch_size: clips per optimisation step.
        lr: Adam learning rate.
        seed: seed of the initial weights, negative draws, shuffling and dropout.
        progress: show tqdm bars.
        weight_decay: Adam's (coupled) L2 coefficient.
        grad_clip: max global gradient norm, or None.
        num_threads: torch intra-op threads while training (restored afterwards).
        device: torch device.
        val_batch_size: validation batch size (None: 2 × batch_size).

    Returns:
        ``history`` (per-epoch dicts: train loss / accuracy / samples per second, validation loss,
        trigger AP / F1 / accuracy, action accuracy on positives), ``best_epoch``,
        ``best_val_trigger_ap``, ``config`` (dict) and the paths ``best_path``, ``last_path``,
        ``history_path``.

    Raises:
        ValueError: no video in the dataset, no training sample, or an action id the model
            cannot output.
    """
    from tqdm.auto import tqdm

    if epochs < 0 or batch_size < 1 or lr <= 0:
        raise ValueError("epochs >= 0, batch_size >= 1 and lr > 0 are required")
    if cfg is None:
        cfg = VideoBaselineConfig(num_actions=int(train_ds.manifest["action_library"]["size"]))
    out = os.fspath(out_dir)
    os.makedirs(out, exist_ok=True)
    paths = {k: os.path.join(out, f) for k, f in (("best_path", "best.pt"),
                                                  ("last_path", "last.pt"),
                                                  ("history_path", "history.json"))}
    train_set = VideoSamples(train_ds, train_shards, cfg.history, balanced=True, seed=seed)
    if len(train_set) == 0:
        raise ValueError("no training samples in train_shards")
    # Validation for model selection: every positive and as many (fixed) negatives, as TFVT's
    # BC validation; scoring all negatives every epoch cost more than the training itself.
    val_set = (VideoSamples(train_ds, val_shards, cfg.history, balanced=True, seed=seed + 1)
               if val_shards else None)
    used = [int(i) for i in (range(len(train_ds.shards)) if train_shards is None else train_shards)]
    used += [int(i) for i in (val_shards or [])]
    top = max((int(np.max(train_ds.shards[i]["expert"][:, 0], initial=0)) for i in used), default=0)
    if top >= cfg.num_actions:
        raise ValueError(f"expert action id {top} >= num_actions {cfg.num_actions}")
    dev = torch.device(device)
    old_threads = torch.get_num_threads()
    if num_threads:
        torch.set_num_threads(num_threads)
    try:
        torch.manual_seed(int(seed))  # the initial weights
        model = R2Plus1D(cfg).to(dev)
        opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
        save_json(os.path.join(out, CONFIG_FILE),
            {"model": cfg.to_dict(), "epochs": epochs, "batch_size": batch_size, "lr": lr,
             "seed": seed, "weight_decay": weight_decay, "grad_clip": grad_clip,
             "train_shards": None if train_shards is None else [int(i) for i in train_shards],
             "val_shards": None if val_shards is None else [int(i) for i in val_shards]},
            indent=2)
        val_loader = (DataLoader(val_set, batch_size=val_batch_size or 2 * batch_size,
                                 shuffle=False, collate_fn=collate_video)
                      if val_set is not None else None)
        history: list[dict[str, Any]] = []
        best_key: tuple[float, float] | None = None
        best_epoch: int | None = None
        best_ap: float | None = None
        for epoch in range(epochs):
            t0 = time.perf_counter()
            train_set.set_epoch(epoch)
            ep_seed = _epoch_seed(seed, epoch)
            torch.manual_seed(ep_seed)  # dropout
            gen = torch.Generator().manual_seed(ep_seed)
            loader = DataLoader(train_set, batch_size=batch_size, shuffle=True, generator=gen,
                                collate_fn=collate_video)
            model.train()
            loss_sum = 0.0
            correct = trig_correct = n = 0
            bar = tqdm(loader, desc=f"epoch {epoch + 1}/{epochs}", leave=False,
                       disable=not progress)
            for batch in bar:
                video, action = batch["video"].to(dev), batch["action"].to(dev)
                logits = model(video)
                loss = F.cross_entropy(logits, action)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
                opt.step()
                b = int(action.shape[0])
                n += b
                loss_sum += float(loss.detach()) * b
                with torch.no_grad():
                    pred = logits.argmax(-1)
                    correct += int((pred == action).sum())
                    trig_correct += int(((pred != 0) == (action != 0)).sum())
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            train_time = time.perf_counter() - t0
            entry: dict[str, Any] = {
                "epoch": epoch,
                "train_loss": loss_sum / max(n, 1),
                "train_acc": correct / max(n, 1),
                "train_trigger_acc": trig_correct / max(n, 1),
                "train_samples": n,
                "train_time_s": train_time,
                "train_samples_per_s": n / train_time if train_time > 0 else float("nan"),
            }
            val = None
            if val_loader is not None:
                tv = time.perf_counter()
                val = _summary(_score_loader(model, val_loader, dev, progress, desc="val"))
                entry.update({f"val_{k}": v for k, v in val.items()})
                entry["val_time_s"] = time.perf_counter() - tv
            entry["time_s"] = time.perf_counter() - t0
            key = _selection_key(val, entry["train_loss"])
            entry = json_safe(entry)
            history.append(entry)
            if best_key is None or key > best_key:
                best_key, best_epoch = key, epoch
                best_ap = entry.get("val_trigger_ap")
                model.save_checkpoint(paths["best_path"], extra={"epoch": epoch,
                                                                 "metrics": entry})
            model.save_checkpoint(paths["last_path"], extra={
                "epoch": epoch, "optimizer": opt.state_dict(), "history": history,
                "best_epoch": best_epoch})
            save_json(paths["history_path"], history, indent=2)
    finally:
        torch.set_num_threads(old_threads)
    return {"history": history, "best_epoch": best_epoch, "best_val_trigger_ap": best_ap,
            "config": cfg.to_dict(), **paths}
