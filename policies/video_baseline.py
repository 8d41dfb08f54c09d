"""The R(2+1)D clip-classifier baseline of paper §IV-B ("Offline Evaluation"), in plain torch.

The paper fine-tunes an R(2+1)D (pre-trained on IG-65M) end to end as a (K+1)-way classifier over
the action space, where the extra NULL action (id 0) means "do not trigger". Its trigger score is
therefore ``1 - p(NULL)``, which makes it comparable with TFVT's trigger-only AP / F1.

Here the network is a small R(2+1)D-style model trained from scratch on the low-resolution camera
renderings that :func:`envs.dataset.generate` stores with ``video=True`` (no pre-training exists
for these synthetic images, and torchvision is not a dependency):

* input uint8 clips (B, N, H, W, 3) -> float, scaled to [0, 1] and normalised per channel;
* stem: spatial conv (1,3,3) stride (1,2,2) -> BN -> ReLU -> temporal conv (3,1,1) -> BN -> ReLU;
* ``blocks`` (2+1)D residual blocks: spatial conv (1,3,3) -> BN -> ReLU -> temporal conv (3,1,1)
  -> BN, plus the shortcut (a strided 1×1×1 conv + BN where the shape changes), then ReLU. Block 0
  keeps the stem's width and resolution; every later block doubles the channels and halves H and W;
* global average pool over (N, H, W) -> dropout -> Linear -> K+1 logits (index 0 = NULL).

Training (:func:`train_video_baseline`) samples as TFVT's behaviour cloning does: every positive
and as many fresh negatives per epoch on the training shards; on the validation shards every
positive and as many fixed negatives.
The label is the expert's action id (0 = NULL for negatives); the loss is cross-entropy over K+1.
``best.pt`` is the epoch with the highest validation trigger AP. Outputs are written atomically,
and epochs are seeded from ``(seed, epoch)`` as in :mod:`policies.bc`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from envs.dataset import EpisodeDataset, WindowSamples
from policies.bc import _atomic_write_text, _json_safe  # shared, not copied
from policies.metrics import average_precision, max_f1_threshold
from policies.tfvt import atomic_torch_save

__all__ = [
    "R2Plus1D",
    "VideoBaselineConfig",
    "VideoSamples",
    "collate_video",
    "load_video_baseline",
    "train_video_baseline",
    "video_scores",
]

CHECKPOINT_FORMAT = "lobby-sim/video-baseline"
CHECKPOINT_VERSION = 1

# Per-channel statistics used to normalise [0, 1] pixels (the Kinetics values of torchvision's
# video models); the exact values matter little since BN follows every conv.
_MEAN = (0.43216, 0.394666, 0.37645)
_STD = (0.22803, 0.22145, 0.216989)


@dataclass(frozen=True)
class VideoBaselineConfig:
    """Hyper-parameters of :class:`R2Plus1D`.

    Attributes:
        num_actions: K+1 output classes (the action library size, NULL included at id 0).
        width: channels of the stem and of block 0; block i has ``width * 2**i``.
        blocks: (2+1)D residual blocks (3-4 suit 36×64 inputs: each block after the first halves
            the resolution).
        history: N, frames per clip (the latest frame is index N-1).
        dropout: dropout probability before the classifier.
    """

    num_actions: int
    width: int = 32
    blocks: int = 3
    history: int = 10
    dropout: float = 0.2

    def __post_init__(self) -> None:
        if self.num_actions < 2:
            raise ValueError(f"num_actions must be >= 2 (NULL + 1 action), got {self.num_actions}")
        if self.width < 1 or self.blocks < 1 or self.history < 1:
            raise ValueError("width, blocks and history must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> VideoBaselineConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a version mismatch)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown VideoBaselineConfig fields: {sorted(unknown)}")
        return cls(**dict(data))


# ------------------------------------------------------------------------------------------
# model


class _Block(nn.Module):
    """One (2+1)D residual block: spatial conv -> BN -> ReLU -> temporal conv -> BN, + shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.spatial = nn.Conv3d(c_in, c_out, (1, 3, 3), stride=(1, stride, stride),
                                 padding=(0, 1, 1), bias=False)
        self.bn1 = nn.BatchNorm3d(c_out)
        self.temporal = nn.Conv3d(c_out, c_out, (3, 1, 1), padding=(1, 0, 0), bias=False)
        self.bn2 = nn.BatchNorm3d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv3d(c_in, c_out, 1, stride=(1, stride, stride), bias=False),
                nn.BatchNorm3d(c_out))

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.bn1(self.spatial(x)))
        y = self.bn2(self.temporal(y))
        return F.relu(y + self.shortcut(x))


class R2Plus1D(nn.Module):
    """Small R(2+1)D-style clip classifier over K+1 actions (index 0 = NULL, "don't trigger").

    Args:
        config: the hyper-parameters.
    """

    def __init__(self, config: VideoBaselineConfig):
        super().__init__()
        self.config = config
        w = config.width
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1, 1), persistent=False)
        self.stem = nn.Sequential(
            nn.Conv3d(3, w, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1), bias=False),
            nn.BatchNorm3d(w), nn.ReLU(inplace=True),
            nn.Conv3d(w, w, (3, 1, 1), padding=(1, 0, 0), bias=False),
            nn.BatchNorm3d(w), nn.ReLU(inplace=True))
        blocks = []
        c = w
        for i in range(config.blocks):
            c_out = w * 2**i
            blocks.append(_Block(c, c_out, stride=1 if i == 0 else 2))
            c = c_out
        self.blocks = nn.Sequential(*blocks)
        self.dropout = nn.Dropout(config.dropout)
        self.head = nn.Linear(c, config.num_actions)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        # Each residual branch starts as (nearly) nothing, so the deep net trains like a
        # shallow one at first (the "zero-init last BN" trick of Goyal et al.).
        for blk in self.blocks:
            nn.init.zeros_(blk.bn2.weight)
        nn.init.normal_(self.head.weight, std=0.01)
        # Prior initialisation: p(NULL) = 1/2 at the start, as in the balanced training set, and
        # the rest spread evenly over the K actions. A uniform start (p(NULL) = 1/(K+1)) would
        # spend the first hundreds of Adam steps only on moving this one bias (K = 1440).
        nn.init.zeros_(self.head.bias)
        with torch.no_grad():
            self.head.bias[0] = math.log(self.config.num_actions - 1)

    def normalise(self, clips: Tensor) -> Tensor:
        """(B, N, H, W, 3) uint8 (or float in [0, 255]) -> (B, 3, N, H, W) float32, normalised."""
        if clips.dim() != 5 or clips.shape[-1] != 3:
            raise ValueError(f"expected clips of shape (B, N, H, W, 3), got {tuple(clips.shape)}")
        x = clips.permute(0, 4, 1, 2, 3).to(torch.float32) / 255.0
        return (x - self.mean) / self.std

    def features(self, clips: Tensor) -> Tensor:
        """(B, N, H, W, 3) uint8 clips -> (B, C) pooled features."""
        x = self.blocks(self.stem(self.normalise(clips)))
        return x.mean(dim=(2, 3, 4))

    def forward(self, clips: Tensor) -> Tensor:
        """Logits of the K+1 actions.

        Args:
            clips: (B, N, H, W, 3) uint8 camera frames, oldest first.

        Returns:
            (B, K+1) float32 logits; index 0 is NULL.
        """
        return self.head(self.dropout(self.features(clips)))

    @staticmethod
    def trigger_score(logits: Tensor) -> Tensor:
        """(B, K+1) logits -> (B,) trigger score ``1 - p(NULL)`` in [0, 1]."""
        # -expm1(log p0) = 1 - p0, exact also when p0 is close to 1 (tiny scores stay distinct).
        return -torch.expm1(F.log_softmax(logits.float(), dim=-1)[:, 0])

    def save_checkpoint(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None
                        ) -> None:
        """Write config and weights to ``path`` atomically (``extra``: optimizer state etc.)."""
        state = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "extra": dict(extra) if extra is not None else {},
        }
        atomic_torch_save(state, path)


def load_video_baseline(path: str | os.PathLike, map_location: str | torch.device = "cpu"
                        ) -> R2Plus1D:
    """Load a model written by :meth:`R2Plus1D.save_checkpoint` (``best.pt``, ``last.pt``).

    Args:
        path: the checkpoint file.
        map_location: device for the tensors.

    Returns:
        The model, in eval mode.
    """
    state = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a lobby-sim video-baseline checkpoint")
    if state.get("version", 0) > CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {state['version']} is newer than this code")
    model = R2Plus1D(VideoBaselineConfig.from_dict(state["config"]))
    model.load_state_dict(state["state_dict"])
    model.to(map_location)
    model.eval()
    return model


# ------------------------------------------------------------------------------------------
# data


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


# ------------------------------------------------------------------------------------------
# evaluation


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


# ------------------------------------------------------------------------------------------
# training


def _epoch_seed(seed: int, epoch: int) -> int:
    # Same scheme as policies.bc: one reproducible stream per (seed, epoch).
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
        _atomic_write_text(os.path.join(out, "video_baseline_config.json"), json.dumps(
            {"model": cfg.to_dict(), "epochs": epochs, "batch_size": batch_size, "lr": lr,
             "seed": seed, "weight_decay": weight_decay, "grad_clip": grad_clip,
             "train_shards": None if train_shards is None else [int(i) for i in train_shards],
             "val_shards": None if val_shards is None else [int(i) for i in val_shards]},
            indent=2))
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
            entry = _json_safe(entry)
            history.append(entry)
            if best_key is None or key > best_key:
                best_key, best_epoch = key, epoch
                best_ap = entry.get("val_trigger_ap")
                model.save_checkpoint(paths["best_path"], extra={"epoch": epoch,
                                                                 "metrics": entry})
            model.save_checkpoint(paths["last_path"], extra={
                "epoch": epoch, "optimizer": opt.state_dict(), "history": history,
                "best_epoch": best_epoch})
            _atomic_write_text(paths["history_path"], json.dumps(history, indent=2))
    finally:
        torch.set_num_threads(old_threads)
    return {"history": history, "best_epoch": best_epoch, "best_val_trigger_ap": best_ap,
            "config": cfg.to_dict(), **paths}
