"""TFVT-HRI decision model (Xue et al., ICRA 2021, §III), written in torch.

Structure (paper §III-C, numbers from the public PaddlePaddle code, HRI/TFVT_HRI):

* Visual token (eq. 1): ``v (D) ⊕ box embedding (50) ⊕ class embedding``, projected to ``d``.
  The box embedding is the public code's ``get_bbox_pos_emb``: box corners relative to the image
  centre, scaled to [-π/2, π/2], 5 points linearly spaced between x1..x2 and y1..y2, ``sin``, laid
  out on a 5×5 meshgrid, x-grid then y-grid (2·5·5 = 50 values).
* A learned relative frame-id embedding ``E[1..N]``. As in the public code it is added to the input
  of *every* block (``_with_frame_emb`` in its decoder block), not only the first.
* 6 post-LN transformer blocks (GELU FFN, LayerNorm eps 1e-6 as the public code) with a
  frame-level block-causal mask: a token of frame t attends to every valid token of frames <= t.
  Padding tokens are never attended to; each query always attends to itself so that no softmax row
  is empty (no NaN for padding queries).
* ``o`` = max-pool over the latest frame's *valid* tokens (eq. 4). When the latest frame has no
  valid token, ``o`` is a learned vector (the public code would pool -1e10 here).
* Heads (eq. 5-7): trigger ``W_y·o + b``; target ``W_h·o_i + b`` per latest-frame token (linear,
  as the paper writes them; the public code uses a 256-unit ReLU MLP for both); action logits
  ``φ(a_k)·o`` for k = 0..K with ``φ = FFN(text ⊕ EMB(expression) ⊕ EMB(motion))`` (Linear, GELU,
  Linear). The NULL action (k = 0) gets its own learned vector so that the actor-only mode can
  select "do nothing" (the public code keeps NULL as row 0 of its action table too).

Work is not wasted (DESIGN "Model"), and none of this changes the outputs beyond float rounding:

* Padding tokens are left out of the transformer (``trim=True`` = ``"pack"``): the per-token layers
  run on the flat list of valid tokens only, and attention pads each sample to the batch's largest
  valid count. ``trim="slots"`` drops only slots / frames that are padding in the whole batch;
  ``trim=False`` runs all N·M tokens (for comparison).
* The last block computes queries for the latest frame only (nothing else is read from it).
* ``φ`` for the whole action table is cached between calls when no gradient is needed (it does
  not depend on the observation).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lobby_sim.atomic_write import save_torch
from policies.model.packing import (
    GroupedLayout,
    Layout,
    attention_masks,
    build_grouped_layout,
    one_group,
    place_rows,
    take_rows,
    trim_mode,
)

__all__ = [
    "PRESETS",
    "SceneEncoding",
    "TFVT",
    "TFVTConfig",
    "TFVTOutput",
    "box_sin_embedding",
    "latest_person_slots",
    "load_checkpoint",
    "NEG_LOGIT",
    "SELF_MEMORY_DIM",
]

#: Logit given to target slots that cannot be targets (padding). Large but finite: a sigmoid of it
#: is exactly 0 in float32 and nothing downstream ever meets -inf or NaN.
NEG_LOGIT = -1e4

#: Values per token from the robot's self-memory: ``addressed`` (2) and its frame's ``robot`` (2).
SELF_MEMORY_DIM = 4

#: Bumped when the checkpoint layout changes.
CHECKPOINT_VERSION = 1


def _grid_size(box_emb_dim: int) -> int | None:
    g = int(round(math.sqrt(box_emb_dim / 2)))
    return g if g >= 2 and 2 * g * g == box_emb_dim else None


ENCODERS = ("transformer", "token_gru")
"""What turns the visual tokens into the scene vector and the per-target outputs:
``transformer`` is TFVT's (eqs. 3-4); ``token_gru`` is the attention-free baseline of Table I
(each token through its own MLP, max-pooled per frame, a GRU over the frames; the same tokens,
heads and loss), which asks whether attention across tokens and frames earns its cost."""


@dataclass(frozen=True)
class TFVTConfig:
    """Hyper-parameters of the TFVT model.

    Attributes:
        feature_dim: D, size of the appearance vector ``v`` of a token.
        d_model: d, width of the transformer.
        n_heads: attention heads (``d_model`` must be divisible by it).
        ffn_dim: hidden width of each block's feed-forward network.
        n_blocks: transformer blocks (6 in the paper).
        history: N, frames per observation window (latest frame is index N-1).
        max_tokens: M, token slots per frame.
        n_classes: token classes incl. padding (0 pad, 1 person, 2 backpack, 3 handbag,
            4 suitcase, 5 tie, 6 cell phone).
        box_emb_dim: size of the sinusoidal box embedding, 2·g² for a g×g grid (50 = 5×5).
        class_emb_dim: size of the learned class embedding.
        text_dim: size of an utterance embedding in the action table (384, all-MiniLM-L6-v2).
        action_emb_dim: size of each of the learned expression and motion embeddings.
        dropout: dropout probability of the residual branches and the FFN hidden layer.
        attention_dropout: dropout probability of the attention weights; None = ``dropout``.
            The presets use 0: on CPU, attention dropout makes
            ``scaled_dot_product_attention`` leave its fused kernel, which halves training speed
            (benchmarks/bench_model.py), and the residual and v dropouts already regularise.
        visual_dropout: dropout probability on the elements of ``v`` before the token projection
            (training only): with a few hundred positives a 512-d appearance vector lets the
            model memorise who was greeted instead of learning from pose and motion.
        visual_scale: factor on ``v`` before the projection. The sensor's features have unit
            elements (norm √D ≈ 23 at D 512) against a box embedding and class embedding of
            norm ~5: at 1.0 the projection starts, and under Adam keeps, listening mostly to
            appearance. Scaling changes the optimisation only, not what the model can
            express.
        use_visual: include ``v`` in the token (ablation "w/o v").
        use_position: include the box embedding (ablation "w/o Pos. Emb.").
        use_class: include the class embedding (ablation "w/o Cls. Emb.").
        use_self_memory: include the robot's own interaction state (``LobbyGreeting-v1``,
            :mod:`lobby_sim.self_memory`): each token gets its ``addressed`` pair (re-id match
            score, recency of the robot's address) and its frame's ``robot`` pair (busy, recency
            of the robot's last action start), 4 values in [0, 1] appended to eq. 1's token
            before the projection. Off (the paper's token) by default; the Table I row
            "w/o self-memory" is this switch off on the same data.
        encoder: :data:`ENCODERS`: ``transformer`` (TFVT) or ``token_gru`` (the attention-free
            baseline; ``n_blocks``, ``n_heads`` and the attention settings are then unused,
            ``ffn_dim`` is its per-token MLP's hidden width).
    """

    feature_dim: int = 512
    d_model: int = 512
    n_heads: int = 8
    ffn_dim: int = 2048
    n_blocks: int = 6
    history: int = 10
    max_tokens: int = 20
    n_classes: int = 7
    box_emb_dim: int = 50
    class_emb_dim: int = 16
    text_dim: int = 384
    action_emb_dim: int = 32
    dropout: float = 0.0
    attention_dropout: float | None = None
    visual_dropout: float = 0.0
    visual_scale: float = 1.0
    use_visual: bool = True
    use_position: bool = True
    use_class: bool = True
    use_self_memory: bool = False
    encoder: str = "transformer"

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_heads {self.n_heads}")
        if _grid_size(self.box_emb_dim) is None:
            raise ValueError(f"box_emb_dim must be 2*g*g for an integer grid g, got "
                             f"{self.box_emb_dim}")
        if not (self.use_visual or self.use_position or self.use_class):
            raise ValueError("at least one of use_visual, use_position, use_class must be True")
        for name in ("feature_dim", "d_model", "ffn_dim", "n_blocks", "history", "max_tokens",
                     "n_classes", "class_emb_dim", "text_dim", "action_emb_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.visual_scale > 0:
            raise ValueError(f"visual_scale must be > 0, got {self.visual_scale}")
        for name in ("dropout", "visual_dropout", "attention_dropout"):
            if name == "attention_dropout" and self.attention_dropout is None:
                continue
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")

    @property
    def token_in_dim(self) -> int:
        """Width of the concatenated visual token before the projection to ``d_model``."""
        return (self.feature_dim * self.use_visual + self.box_emb_dim * self.use_position
                + self.class_emb_dim * self.use_class + SELF_MEMORY_DIM * self.use_self_memory)

    def replace(self, **changes: Any) -> TFVTConfig:
        """Return a copy with some fields changed (e.g. an ablation flag)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (checkpoints, manifests)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TFVTConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (they mean a version mismatch)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TFVTConfig fields: {sorted(unknown)}")
        return cls(**dict(data))

    @classmethod
    def preset(cls, name: str, **changes: Any) -> TFVTConfig:
        """A named preset (see :data:`PRESETS`) with optional overrides."""
        if name not in PRESETS:
            raise KeyError(f"unknown TFVT preset {name!r}; choose from {sorted(PRESETS)}")
        return PRESETS[name].replace(**changes)


#: ``paper``: the paper / public code sizes (d 512, 8 heads, FFN 2048, 6 blocks).
#: ``cpu``: the same structure (6 post-LN blocks, 4× FFN, 32-d heads, same token, mask, pooling
#: and heads), 4× narrower, for every CPU experiment. Chosen for learning quality first: on a
#: synthetic proxy of the greeting task (trajectories, facing, phone and tie tokens, salutation ×
#: category actions, K = 999) d 128 and d 96 reached a clearly lower validation loss than d 64 at
#: equal epochs (epoch 4: 4.84 / 4.76 / 4.99, d 96 vs d 64 at epoch 14: 3.51 / 4.32), d 128 led d 96
#: in 4 of its first 5 epochs; the widest of these that trains at roughly the goal speed (≈ 300
#: samples/s at batch 64 on 2 cores, see benchmarks/bench_model.py) is d 128.
PRESETS: dict[str, TFVTConfig] = {
    # Both: v scaled to norm ~3.4 at D 512 (near the box and class embeddings') and 30%
    # dropout on it; on the Table I small data this raised the test trigger AP from 0.22 to
    # 0.46 (A) and 0.23 to 0.40 (B), where at scale 1.0 the model without v was better.
    # Dropout 0.1 on the residual branches and the FFN, none on the attention weights (which
    # would take SDPA off its fused kernel and halve training speed on CPU).
    "paper": TFVTConfig(d_model=512, n_heads=8, ffn_dim=2048, class_emb_dim=16,
                        action_emb_dim=32, dropout=0.1, attention_dropout=0.0,
                        visual_dropout=0.3, visual_scale=0.15),
    "cpu": TFVTConfig(d_model=128, n_heads=4, ffn_dim=512, class_emb_dim=16,
                      action_emb_dim=32, dropout=0.1, attention_dropout=0.0,
                      visual_dropout=0.3, visual_scale=0.15),
}


_DROPOUT_LEVELS = 65536  # resolution of the drop probability: one int16 lane per element


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """Inverted dropout, as ``F.dropout``, with a cheaper random draw.

    ``F.dropout`` draws its mask with ``bernoulli_``, which cost ~15% of a cpu-preset training
    step on CPU (19 masks per step). Here one 64-bit draw over the full int64 range gives four
    uniform int16 lanes, four elements' masks: 3x cheaper than one int16 draw per element,
    which was already half of ``bernoulli_`` (``benchmarks/compare_bc_speed.py --parts``).
    The drop probability is rounded to a multiple of 2^-16 (0.1 -> 0.100006) and the scale
    matches the rounded probability, so the expectation is exact.
    """
    if not training or p <= 0.0:
        return x
    threshold = int(round(p * _DROPOUT_LEVELS))
    n = x.numel()
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=x.device)
    lanes = words.random_(-2**63, None).view(torch.int16)[:n].view(x.shape)
    scale = _DROPOUT_LEVELS / (_DROPOUT_LEVELS - threshold)
    # A lane is uniform on [-2^15, 2^15): it drops with probability threshold / 2^16.
    return x * (lanes >= threshold - _DROPOUT_LEVELS // 2).to(x.dtype).mul_(scale)


def box_sin_embedding(boxes: Tensor, grid: int = 5) -> Tensor:
    """Sinusoidal box embedding of the public code (``get_bbox_pos_emb``, mode ``sin``).

    Args:
        boxes: (..., 4) float, (x1, y1, x2, y2) normalised to [0, 1] (image width / height).
        grid: g, points per axis; the output has 2·g² values.

    Returns:
        (..., 2·g²) float in [-1, 1]: the g×g x-grid (value depends on the column) flattened
        row-major, then the g×g y-grid (value depends on the row).
    """
    # Public code: c' = (c - W/2) / (W/2) * π/2, i.e. (2c - 1)·π/2 for c normalised to [0, 1].
    b = (boxes * 2.0 - 1.0) * (math.pi / 2.0)
    t = torch.linspace(0.0, 1.0, grid, dtype=b.dtype, device=b.device)
    x = torch.sin(b[..., 0:1] + (b[..., 2:3] - b[..., 0:1]) * t)  # (..., g)
    y = torch.sin(b[..., 1:2] + (b[..., 3:4] - b[..., 1:2]) * t)
    shape = x.shape[:-1] + (grid, grid)
    xg = x.unsqueeze(-2).expand(shape)  # [i, j] = x[j]
    yg = y.unsqueeze(-1).expand(shape)  # [i, j] = y[i]
    return torch.cat([xg.flatten(-2), yg.flatten(-2)], dim=-1)


class TFVTOutput(NamedTuple):
    """Outputs of :meth:`TFVT.forward` (B = batch, M = token slots, K+1 = actions incl. NULL).

    Attributes:
        trigger_logit: (B,) logit of ŷ (initiate now).
        target_logits: (B, M) logits of ĥ_i for the latest frame's slots; NEG_LOGIT (-1e4) on
            padding slots.
        action_logits: (B, K+1) logits φ(a_k)·o; index 0 is NULL.
        pooled: (B, d) the scene vector o.
        target_mask: (B, M) bool, valid *person* slots of the latest frame (the possible targets).
        tokens: (B, N, M, d) per-token outputs o_i^(t) (zeros on padding), only with
            ``return_tokens=True``; else None.
    """

    trigger_logit: Tensor
    target_logits: Tensor
    action_logits: Tensor
    pooled: Tensor
    target_mask: Tensor
    tokens: Tensor | None = None


class SceneEncoding(NamedTuple):
    """What the transformer computes before the heads (:meth:`TFVT.encode`).

    Attributes:
        pooled: (B, d) the scene vector o.
        slot_outputs: (B, M, d) the latest frame's per-slot outputs (zeros where not valid).
        slot_valid: (B, M) bool, valid latest-frame slots.
        target_mask: (B, M) bool, valid *person* slots of the latest frame.
        tokens: as :attr:`TFVTOutput.tokens`.
    """

    pooled: Tensor
    slot_outputs: Tensor
    slot_valid: Tensor
    target_mask: Tensor
    tokens: Tensor | None = None


class _PostLNBlock(nn.Module):
    """Post-LN transformer block: ``x = LN(x + MHA(x)); x = LN(x + FFN(x))``, GELU FFN.

    Numerically the same computation as ``nn.TransformerEncoderLayer(norm_first=False,
    activation="gelu", batch_first=True)`` (tested), written out so that the last block can compute
    queries for a subset of positions only.
    """

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float, eps: float,
                 attention_dropout: float | None = None):
        super().__init__()
        self.n_heads = n_heads
        self.dropout = dropout
        self.attention_dropout = dropout if attention_dropout is None else attention_dropout
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model, eps=eps)
        self.fc1 = nn.Linear(d_model, ffn_dim)
        self.fc2 = nn.Linear(ffn_dim, d_model)
        self.norm2 = nn.LayerNorm(d_model, eps=eps)

    def forward(self, x: Tensor, lay: Layout | GroupedLayout, attn_mask: Tensor | list[Tensor],
                last: bool = False) -> Tensor:
        """Apply the block to the active tokens.

        Args:
            x: (n, d) active tokens, flat (see :class:`Layout` / :class:`GroupedLayout`).
            lay: the token layout; a :class:`GroupedLayout` attends each length group apart.
            attn_mask: (B, 1, L, L) bool (True = may attend) or float additive mask; with
                ``last``, the (B, 1, S, L) mask of the latest frame's queries. With a grouped
                layout, one such mask per group.
            last: compute only the latest frame's tokens as queries (they still attend to every
                key): the last block, whose other outputs nobody reads.

        Returns:
            (n, d), or (n_q, d) with ``last`` (each group's ``q_sel`` order, group after group).
        """
        if isinstance(lay, Layout):
            lay, attn_mask = one_group(lay), [attn_mask]
        d = x.shape[1]
        w, b = self.qkv.weight, self.qkv.bias
        if not last:
            xq = x
            qkv = self.qkv(x)
            parts = [self._attend(qkv.narrow(0, off, g.src.numel()), None, g, m)
                     for g, off, m in zip(lay.groups, lay.offsets, attn_mask)]
        else:
            kv = F.linear(x, w[d:], b[d:])
            xqs = [take_rows(x.narrow(0, off, g.src.numel()), g.q_sel)
                   for g, off in zip(lay.groups, lay.offsets)]
            xq = xqs[0] if len(xqs) == 1 else torch.cat(xqs)
            q = F.linear(xq, w[:d], b[:d])
            parts = [self._attend(kv.narrow(0, off, g.src.numel()),
                                  q.narrow(0, q_off, g.q_sel.numel()), g, m)
                     for g, off, q_off, m in zip(lay.groups, lay.offsets, lay.q_offsets,
                                                 attn_mask)]
        a = parts[0] if len(parts) == 1 else torch.cat(parts)
        p = self.dropout if self.training else 0.0
        x = self.norm1(xq + dropout(self.proj(a), p, self.training))
        m = self.fc2(dropout(F.gelu(self.fc1(x)), p, self.training))
        return self.norm2(x + dropout(m, p, self.training))

    def _attend(self, qkv: Tensor, q: Tensor | None, lay: Layout, attn_mask: Tensor) -> Tensor:
        """Multi-head attention of one length group.

        Args:
            qkv: (n_g, 3d) projected queries, keys and values of the group's tokens, or with
                ``q`` given, (n_g, 2d) keys and values only.
            q: None, or (n_q, d) projected queries of the group's latest-frame tokens.
            lay: the group's layout.
            attn_mask: the group's mask (see :meth:`forward`).

        Returns:
            (n_g, d) or (n_q, d) attention outputs, before the output projection.
        """
        h = self.n_heads
        bsz, length = lay.batch, lay.length
        if q is None:
            d = qkv.shape[1] // 3
            qkv = place_rows(qkv, lay.pad_pos, bsz * length, lay.pad_free)
            qh, k, v = qkv.view(bsz, length, 3, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
            out_pos, n_q = lay.pad_pos, length
        else:
            d = q.shape[1]
            out_pos, n_q = lay.q_pos, lay.n_query
            qh = place_rows(q, out_pos, bsz * n_q, lay.q_free).view(bsz, n_q, h, d // h)
            qh = qh.transpose(1, 2)
            kv = place_rows(qkv, lay.pad_pos, bsz * length, lay.pad_free)
            k, v = kv.view(bsz, length, 2, h, d // h).permute(2, 0, 3, 1, 4).unbind(0)
        p_attn = self.attention_dropout if self.training else 0.0
        a = F.scaled_dot_product_attention(qh, k, v, attn_mask=attn_mask, dropout_p=p_attn)
        return take_rows(a.transpose(1, 2).reshape(bsz * n_q, d), out_pos)


def latest_person_slots(mask: Tensor, classes: Tensor) -> Tensor:
    """(B, M) bool: the latest frame's valid person tokens, the only possible targets.

    Args:
        mask: (B, N, M) bool validity.
        classes: (B, N, M) class ids (1 = person).
    """
    return mask[:, -1] & (classes[:, -1] == 1)


def _take_packed(packed: Tensor, mask: Tensor, src: Tensor, feature_dim: int) -> Tensor:
    """The active tokens' rows of packed features (valid tokens only, mask's row-major order).

    Args:
        packed: (V, D) features of the V valid tokens.
        mask: (B, N, M) bool validity.
        src: (n,) flat B·N·M index of each active token.
        feature_dim: D, for the error message.

    Returns:
        (n, D); rows of active padding tokens hold a valid token's features (callers zero them).
    """
    flat = mask.reshape(-1)
    n_valid = int(flat.sum())
    if packed.ndim != 2 or packed.shape != (n_valid, feature_dim):
        raise ValueError(f"features: packed features must be (valid tokens, D) = "
                         f"({n_valid}, {feature_dim}), got {tuple(packed.shape)}")
    if n_valid == 0:
        return packed.new_zeros(src.numel(), feature_dim)
    row = (flat.cumsum(0) - 1).clamp_(min=0)  # each valid token's row in ``packed``
    return packed.index_select(0, row.index_select(0, src))


class TFVT(nn.Module):
    """The TFVT-HRI decision model.

    Args:
        config: model hyper-parameters.
        text_emb: (K+1, text_dim) float utterance embeddings of the action table; row 0 (NULL) is
            ignored (NULL has its own learned vector).
        expression_ids: (K+1,) int64 expression id of each action, in [0, n_expressions).
        motion_ids: (K+1,) int64 motion id of each action, in [0, n_motions).
        n_expressions: size of the expression vocabulary.
        n_motions: size of the motion vocabulary.

    The action table is stored as buffers, so checkpoints carry it.
    """

    def __init__(self, config: TFVTConfig, text_emb: Tensor | np.ndarray,
                 expression_ids: Tensor | np.ndarray, motion_ids: Tensor | np.ndarray,
                 n_expressions: int, n_motions: int):
        super().__init__()
        text_emb = _owned_tensor(text_emb, torch.float32)
        expression_ids = _owned_tensor(expression_ids, torch.int64)
        motion_ids = _owned_tensor(motion_ids, torch.int64)
        n_act = text_emb.shape[0]
        if text_emb.ndim != 2 or text_emb.shape[1] != config.text_dim:
            raise ValueError(f"text_emb must be (K+1, {config.text_dim}), got "
                             f"{tuple(text_emb.shape)}")
        if n_act < 2:
            raise ValueError("the action table needs NULL plus at least one action")
        if expression_ids.shape != (n_act,) or motion_ids.shape != (n_act,):
            raise ValueError("expression_ids and motion_ids must be (K+1,) like text_emb rows")
        for name, ids, n in (("expression_ids", expression_ids, n_expressions),
                             ("motion_ids", motion_ids, n_motions)):
            if int(ids.min()) < 0 or int(ids.max()) >= n:
                raise ValueError(f"{name} out of range [0, {n})")
        self.config = config
        self.n_expressions = int(n_expressions)
        self.n_motions = int(n_motions)
        self.register_buffer("text_emb", text_emb)
        self.register_buffer("expression_ids", expression_ids)
        self.register_buffer("motion_ids", motion_ids)

        c = config
        d = c.d_model
        self._grid = _grid_size(c.box_emb_dim)
        self.class_emb = nn.Embedding(c.n_classes, c.class_emb_dim) if c.use_class else None
        self.token_proj = nn.Linear(c.token_in_dim, d)
        self.frame_emb = nn.Parameter(torch.randn(c.history, d) * 0.02)
        self.blocks = nn.ModuleList(
            _PostLNBlock(d, c.n_heads, c.ffn_dim, c.dropout, eps=1e-6,
                         attention_dropout=c.attention_dropout)
            for _ in range(c.n_blocks if c.encoder == "transformer" else 0))
        if c.encoder == "token_gru":
            # Deep sets per frame, then recurrence over frames (causal by construction).
            self.token_mlp = nn.Sequential(nn.Linear(d, c.ffn_dim), nn.GELU(),
                                           nn.Linear(c.ffn_dim, d))
            self.token_norm = nn.LayerNorm(d, eps=1e-6)
            self.empty_frame = nn.Parameter(torch.zeros(d))
            self.frame_gru = nn.GRU(d, d, batch_first=True)
            self.target_context = nn.Linear(d, d)
        # o when the latest frame holds no valid token: finite and learned.
        self.empty_pool = nn.Parameter(torch.zeros(d))
        self.trigger_head = nn.Linear(d, 1)
        self.target_head = nn.Linear(d, 1)
        # Multi-modal action encoder, eq. 2.
        self.expression_emb = nn.Embedding(self.n_expressions, c.action_emb_dim)
        self.motion_emb = nn.Embedding(self.n_motions, c.action_emb_dim)
        self.action_ffn = nn.Sequential(
            nn.Linear(c.text_dim + 2 * c.action_emb_dim, d), nn.GELU(), nn.Linear(d, d))
        self.null_action = nn.Parameter(torch.randn(d) * 0.02)
        self._phi_cache: tuple[tuple[int, ...], Tensor] | None = None
        #: Length groups attention splits a batch into (:mod:`policies.model.packing`); changes
        #: the work, not the outputs. 1 = one padded length for the whole batch.
        self.attention_groups = 4

    # ------------------------------------------------------------------ action encoder
    @property
    def n_actions(self) -> int:
        """K+1, the number of actions including NULL."""
        return int(self.text_emb.shape[0])

    def _phi_params(self) -> list[Tensor]:
        return [self.null_action, self.expression_emb.weight, self.motion_emb.weight,
                *self.action_ffn.parameters(), self.text_emb]

    def action_embeddings(self) -> Tensor:
        """φ(a_k) for k = 0..K.

        Returns:
            (K+1, d) float; row 0 is the learned NULL vector.

        When no gradient is needed the result is cached; the cache key is every input's storage
        pointer and version counter, so optimizer steps, ``load_state_dict`` and ``.to()`` all
        invalidate it.
        """
        need_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self._phi_params())
        key = tuple(v for p in self._phi_params() for v in (p.data_ptr(), p._version))
        if not need_grad and self._phi_cache is not None and self._phi_cache[0] == key:
            return self._phi_cache[1]
        rows = torch.cat([self.text_emb[1:], self.expression_emb(self.expression_ids[1:]),
                          self.motion_emb(self.motion_ids[1:])], dim=-1)
        phi = torch.cat([self.null_action[None], self.action_ffn(rows)], dim=0)
        if not need_grad:
            self._phi_cache = (key, phi.detach())
        else:
            self._phi_cache = None
        return phi

    # ------------------------------------------------------------------ forward
    def forward(self, obs: Mapping[str, Tensor], *, trim: bool | str = True,
                return_tokens: bool = False) -> TFVTOutput:
        """Run the model on a batch of observation windows: ``heads(encode(obs))``.

        Args: as :meth:`encode`.

        Returns:
            A :class:`TFVTOutput`.
        """
        return self.heads(self.encode(obs, trim=trim, return_tokens=return_tokens))

    def heads(self, enc: SceneEncoding) -> TFVTOutput:
        """The trigger, target and action heads on an encoding (eqs. 5-7).

        Split from :meth:`encode` so that a caller that keeps the transformer fixed (PPO on the
        heads only, :mod:`policies.train.ppo_policy`) can encode a batch once and run the heads
        many times.
        """
        trigger_logit = self.trigger_head(enc.pooled).squeeze(-1)
        target_logits = self.target_head(enc.slot_outputs).squeeze(-1).masked_fill(
            ~enc.slot_valid, NEG_LOGIT)
        action_logits = enc.pooled @ self.action_embeddings().t()
        return TFVTOutput(trigger_logit, target_logits, action_logits, enc.pooled,
                          enc.target_mask, enc.tokens)

    def encode(self, obs: Mapping[str, Tensor], *, trim: bool | str = True,
               return_tokens: bool = False) -> SceneEncoding:
        """Run the transformer on a batch of observation windows (everything but the heads).

        Args:
            obs: dict of tensors: ``features (B, N, M, D)`` float, ``boxes (B, N, M, 4)`` float in
                [0, 1], ``classes (B, N, M)`` int, ``mask (B, N, M)`` bool/int (1 = valid); with
                ``use_self_memory`` also ``addressed (B, N, M, 2)`` and ``robot (B, N, 2)``.
                Frame N-1 is the latest. Contents of padding slots are ignored (may be anything).
                ``features`` may be packed instead, ``(V, D)``: the V valid tokens' features in
                the row-major order of ``mask`` (what training batches hold,
                :func:`policies.train.bc.collate`); the outputs are the same.
            trim: which padding tokens to leave out of the transformer; the outputs are the same
                (up to float rounding), only the work differs. ``"slots"``: token slots (and whole
                frames) that are padding in every sample of the batch. ``"pack"``: every padding
                token (per sample; attention pads each sample to the largest valid count of
                its length group, :attr:`attention_groups`), never more work than ``"slots"``.
                ``True`` = ``"pack"``; ``False`` or ``"none"``: all N·M tokens.
            return_tokens: also return per-token outputs o_i^(t) (B, N, M, d); this makes the last
                block compute every position, so it is slower.

        Returns:
            A :class:`SceneEncoding`.
        """
        c = self.config
        mask = obs["mask"]
        if mask.ndim != 3:
            raise ValueError(f"mask must be (B, N, M), got {tuple(mask.shape)}")
        bsz, n_frames, n_slots = mask.shape
        if n_frames > c.history:
            raise ValueError(f"observation has {n_frames} frames, model history is {c.history}")
        dev = self.token_proj.weight.device
        mask = (mask if mask.dtype == torch.bool else mask != 0).to(dev)
        classes = obs["classes"].to(dev)
        lay = build_grouped_layout(mask, trim_mode(trim), self.attention_groups)
        valid = lay.valid.unsqueeze(-1)  # (n, 1)

        def take(x: Tensor) -> Tensor:
            """(B, N, M, ...) -> (n, ...) active tokens."""
            x = x.to(dev)
            return x.reshape(bsz * n_frames * n_slots, *x.shape[3:]).index_select(0, lay.src)

        # Visual tokens, eq. 1. Padding inputs are zeroed (not multiplied: NaN * 0 is NaN) so that
        # whatever a producer leaves in padded slots can never reach a valid token.
        zero = torch.zeros((), device=dev)
        parts = []
        if c.use_visual:
            feats = obs["features"]
            v = (take(feats) if feats.ndim == 4 else
                 _take_packed(feats.to(dev), mask, lay.src, c.feature_dim))
            v = torch.where(valid, v.to(torch.float32), zero)
            if c.visual_scale != 1.0:
                v = v * c.visual_scale
            if c.visual_dropout and self.training:
                v = dropout(v, c.visual_dropout, True)
            parts.append(v)
        if c.use_position:
            b = torch.where(valid, take(obs["boxes"]).to(torch.float32), zero)
            parts.append(box_sin_embedding(b, self._grid))
        if c.use_class:
            parts.append(self.class_emb(take(classes).long().masked_fill(~lay.valid, 0)))
        if c.use_self_memory:
            missing = [k for k in ("addressed", "robot") if k not in obs]
            if missing:
                raise KeyError(f"observation lacks {missing}: a model with use_self_memory "
                               "needs LobbyGreeting-v1 observations (datasets generated with "
                               "--self-memory)")
            robot = obs["robot"].to(dev, torch.float32)  # (B, N, 2): per frame, per token
            robot = robot.unsqueeze(2).expand(bsz, n_frames, n_slots, robot.shape[-1])
            mem = torch.cat([obs["addressed"].to(dev, torch.float32), robot], dim=-1)
            parts.append(torch.where(valid, take(mem), zero))
        x = self.token_proj(parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1))

        # Relative frame ids: frame n of an N-frame window gets E[n + history - N] (0-based), so
        # the latest frame always gets the last embedding, even for a shorter window.
        if c.encoder == "token_gru":
            return self._encode_token_gru(x, lay, mask, classes, bsz, n_frames, n_slots)
        fe = self.frame_emb.index_select(0, lay.frame + (c.history - n_frames))  # (n, d)
        masks = [attention_masks(g) for g in lay.groups]

        n_blocks = len(self.blocks)
        for i, block in enumerate(self.blocks):
            last = i == n_blocks - 1 and not return_tokens
            x = block(x + fe, lay, [m[1] if last else m[0] for m in masks], last=last)
        if return_tokens:
            q_sel = torch.cat([g.q_sel + off for g, off in zip(lay.groups, lay.offsets)])
            h_last = x.index_select(0, q_sel)
        else:
            h_last = x  # (n_q, d), group after group

        outs = [self._latest_frame(h_last.narrow(0, q_off, g.q_sel.numel()), g, n_slots)
                for g, q_off in zip(lay.groups, lay.q_offsets)]
        pooled, slot_outputs, slot_valid = (
            parts_[0] if len(outs) == 1 else torch.cat(parts_) for parts_ in zip(*outs))
        if lay.order is not None:  # back to the batch's order
            pooled, slot_outputs = take_rows(pooled, lay.order), take_rows(slot_outputs, lay.order)
            slot_valid = slot_valid.index_select(0, lay.order)
        any_valid = mask[:, -1].any(dim=1, keepdim=True)
        pooled = torch.where(any_valid, pooled, self.empty_pool.expand_as(pooled))
        target_mask = latest_person_slots(mask, classes)

        tokens = None
        if return_tokens:
            tokens = x.new_zeros(bsz * n_frames * n_slots, c.d_model).index_copy_(
                0, lay.src, x * valid).view(bsz, n_frames, n_slots, c.d_model)
        return SceneEncoding(pooled, slot_outputs, slot_valid, target_mask, tokens)

    def _encode_token_gru(self, x: Tensor, lay: GroupedLayout, mask: Tensor, classes: Tensor,
                          bsz: int, n_frames: int, n_slots: int) -> SceneEncoding:
        """The ``token_gru`` encoder on the projected active tokens ``x`` (n, d).

        Each token: h = LN(x + MLP(x)); each frame: the max over its valid tokens' h (a learned
        vector for a frame without any); the frames in order through a GRU, whose last output
        is the scene vector. A latest-frame token's target output is h + W·scene, so whom to
        address depends on the token and on the scene, as TFVT's attended token does.
        """
        d = self.config.d_model
        dev = x.device
        h = self.token_norm(x + self.token_mlp(x))
        valid = lay.valid
        neg = torch.finfo(h.dtype).min
        frame_of = torch.div(lay.src, n_slots, rounding_mode="floor")  # b * N + n
        grid = h.new_full((bsz * n_frames, d), neg).scatter_reduce_(
            0, frame_of.unsqueeze(-1).expand(-1, d), h.masked_fill(~valid.unsqueeze(-1), neg),
            reduce="amax")
        has_token = torch.zeros(bsz * n_frames, dtype=torch.bool, device=dev).index_fill_(
            0, frame_of[valid], True)
        frames = torch.where(has_token.unsqueeze(-1), grid, self.empty_frame.expand_as(grid))
        out, _ = self.frame_gru(frames.view(bsz, n_frames, d))
        pooled = out[:, -1]
        # The latest frame's tokens by slot, with the scene as context.
        latest = valid & (frame_of % n_frames == n_frames - 1)
        sample = torch.div(lay.src[latest], n_frames * n_slots, rounding_mode="floor")
        where = sample * n_slots + lay.src[latest] % n_slots
        ctx = self.target_context(pooled).index_select(0, sample)
        slot_outputs = h.new_zeros(bsz * n_slots, d).index_copy_(
            0, where, h[latest] + ctx).view(bsz, n_slots, d)
        slot_valid = torch.zeros(bsz * n_slots, dtype=torch.bool, device=dev).index_fill_(
            0, where, True).view(bsz, n_slots)
        target_mask = latest_person_slots(mask, classes)
        return SceneEncoding(pooled, slot_outputs, slot_valid, target_mask, None)

    def _latest_frame(self, h_last: Tensor, lay: Layout, n_slots: int
                      ) -> tuple[Tensor, Tensor, Tensor]:
        """Pooled vector and per-slot outputs of one length group's latest-frame tokens.

        Args:
            h_last: (n_q, d) the group's latest-frame token outputs, in ``lay.q_sel`` order.
            lay: the group's layout.
            n_slots: M.

        Returns:
            ``pooled`` (B_g, d): eq. 4's max-pool over the valid latest-frame tokens (the float
            minimum where a sample has none; the caller puts the learned vector there),
            ``slot_outputs`` (B_g, M, d) (zeros where not valid), ``slot_valid`` (B_g, M) bool.
        """
        d = self.config.d_model
        q_valid = lay.valid.index_select(0, lay.q_sel)  # (n_q,)
        q_sample = lay.sample.index_select(0, lay.q_sel)
        neg = torch.finfo(h_last.dtype).min
        grid = place_rows(h_last.masked_fill(~q_valid.unsqueeze(-1), neg), lay.q_pos,
                          lay.batch * lay.n_query, lay.q_free, fill=neg)
        pooled = grid.view(lay.batch, lay.n_query, d).amax(dim=1)
        # The latest frame's outputs by slot (B_g, M, d); slots that are not valid stay zero.
        where = q_sample * n_slots + lay.slot.index_select(0, lay.q_sel)
        slot_outputs = h_last.new_zeros(lay.batch * n_slots, d).index_copy_(
            0, where, h_last * q_valid.unsqueeze(-1)).view(lay.batch, n_slots, d)
        slot_valid = q_valid.new_zeros(lay.batch * n_slots).index_copy_(0, where, q_valid).view(
            lay.batch, n_slots)
        return pooled, slot_outputs, slot_valid

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None
                        ) -> None:
        """Write config, weights and the action table to ``path`` atomically.

        Args:
            path: destination file (``.pt``).
            extra: optional picklable-by-torch data stored beside the model (optimizer state,
                epoch, metrics ...); read it back with :func:`load_checkpoint`.
        """
        state = {
            "format": "lobby-sim/tfvt",
            "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "n_expressions": self.n_expressions,
            "n_motions": self.n_motions,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "extra": dict(extra) if extra is not None else {},
        }
        save_torch(state, path)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, map_location: str | torch.device = "cpu"
                        ) -> TFVT:
        """Load a model written by :meth:`save_checkpoint` (in eval mode)."""
        return load_checkpoint(path, map_location)[0]


def _owned_tensor(x: Tensor | np.ndarray, dtype: torch.dtype) -> Tensor:
    """A tensor copy of ``x`` that the model owns.

    Copying also makes read-only numpy arrays (the shipped action library is memory-mapped / not
    writable) safe: ``torch.as_tensor`` would share their memory and warn.
    """
    if isinstance(x, Tensor):
        return x.detach().to(dtype=dtype, copy=True)
    return torch.from_numpy(np.array(x, copy=True)).to(dtype)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu"
                    ) -> tuple[TFVT, dict[str, Any]]:
    """Load a TFVT checkpoint.

    Args:
        path: file written by :meth:`TFVT.save_checkpoint`.
        map_location: device for the tensors.

    Returns:
        (model in eval mode, the ``extra`` dict stored with it).
    """
    state = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or state.get("format") != "lobby-sim/tfvt":
        raise ValueError(f"{path}: not a lobby-sim TFVT checkpoint")
    if state.get("version", 0) > CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {state['version']} is newer than this code")
    config = TFVTConfig.from_dict(state["config"])
    sd = state["state_dict"]
    model = TFVT(config, sd["text_emb"], sd["expression_ids"], sd["motion_ids"],
                 state["n_expressions"], state["n_motions"])
    model.load_state_dict(sd)
    model.to(map_location)
    model.eval()
    return model, dict(state.get("extra", {}))
