"""The R(2+1)D clip-classifier baseline of paper §IV-B ("Offline Evaluation"), in plain torch.

The paper fine-tunes an R(2+1)D (pre-trained on IG-65M) end to end as a (K+1)-way classifier over
the action space, where the extra NULL action (id 0) means "do not trigger". Its trigger score is
therefore ``1 - p(NULL)``, which makes it comparable with TFVT's trigger-only AP / F1.

Here the network is a small R(2+1)D-style model trained from scratch on the low-resolution camera
renderings that :func:`envs.dataset.generate` stores with ``video=True`` (no pre-training exists
for these synthetic images, and torchvision is not a dependency):

* input uint8 clips (B, N, H, W, 3) -> float, scaled to [0, 1] and normalised per channel, then
  average-pooled by ``downsample`` in H and W (1: none);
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
and epochs are seeded from ``(seed, epoch)`` as in :mod:`policies.train.bc`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lobby_sim.atomic_write import save_torch

__all__ = [
    "R2Plus1D",
    "VideoBaselineConfig",
    "load_video_baseline",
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
        downsample: spatial average-pooling factor of the input (1: the stored resolution,
            2: half of it in each direction); the clip resolution is chosen on validation
            (:mod:`policies.experiments.video_rows`).
    """

    num_actions: int
    width: int = 32
    blocks: int = 3
    history: int = 10
    dropout: float = 0.2
    downsample: int = 1

    def __post_init__(self) -> None:
        if self.num_actions < 2:
            raise ValueError(f"num_actions must be >= 2 (NULL + 1 action), got {self.num_actions}")
        if self.width < 1 or self.blocks < 1 or self.history < 1 or self.downsample < 1:
            raise ValueError("width, blocks, history and downsample must be >= 1")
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
        x = self.normalise(clips)
        if self.config.downsample > 1:
            d = self.config.downsample
            x = F.avg_pool3d(x, (1, d, d), ceil_mode=True)
        x = self.blocks(self.stem(x))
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
        save_torch(state, path)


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


# ------------------------------------------------------------------------------------------
# evaluation


# ------------------------------------------------------------------------------------------
# training


