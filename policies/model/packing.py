"""Packing a batch of token windows for the transformer: which tokens run, and the attention masks.

The TFVT model never runs padding tokens (DESIGN "Model": speed from not wasting work). This
module turns the ``(B, N, M)`` padding mask into a *layout*: the flat list of valid tokens the
per-token layers run on, each sample's tokens padded to the batch's largest count for attention,
and the frame-level block-causal masks combined with the padding mask.

Attention pads each sample to the largest active count *of its group*: with
:func:`build_grouped_layout` the samples of a batch are sorted by their token count and cut into
a few length groups, each attended with its own padded length. On behaviour-cloning batches
(1 to 78 valid tokens per 10-frame window, median 13) one padded length for all 64 samples made
attention do ~8x the work its valid pairs need; it was ~30% of a training step. The outputs do
not depend on the grouping (attention never mixes samples), only the work does.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor


class Layout(NamedTuple):
    """Which tokens enter the transformer and where they sit (built by :func:`build_layout`).

    The transformer's per-token layers (projections, FFN, LayerNorm) run on the n *active* tokens
    stored flat, (n, d), in (sample, frame, slot) order; only attention uses a padded (B, L)
    layout, L = the largest active count of a sample. Active tokens are the valid ones
    (``"pack"``), every token of the kept slots and frames (``"slots"``) or all tokens
    (``"none"``); active padding tokens are never attended to.

    Attributes:
        batch: B.
        length: L.
        n_query: S, the largest number of active latest-frame tokens of a sample.
        src: (n,) flat index into B·N·M of each active token.
        sample: (n,) its sample index.
        frame: (n,) its frame index in [0, N).
        slot: (n,) its slot index in [0, M).
        valid: (n,) bool, a real token (not padding).
        pad_pos: (n,) its position in the padded B·L attention layout.
        key_ok: (B, L) bool, the position holds a valid token (may be attended to).
        frame_pad: (B, L) frame index per padded position (0 where unused).
        q_sel: (n_q,) indices (into the n active tokens) of the latest frame's tokens.
        q_pos: (n_q,) their positions in the padded B·S query layout.
        q_self: (B, S) each query position's own key position in [0, L) (0 where unused).
        pad_free: unused positions of the padded B·L layout.
        q_free: unused positions of the padded B·S query layout.
    """

    batch: int
    length: int
    n_query: int
    src: Tensor
    sample: Tensor
    frame: Tensor
    slot: Tensor
    valid: Tensor
    pad_pos: Tensor
    key_ok: Tensor
    frame_pad: Tensor
    q_sel: Tensor
    q_pos: Tensor
    q_self: Tensor
    pad_free: Tensor
    q_free: Tensor


def trim_mode(trim: bool | str) -> str:
    """The layout mode for a ``trim`` argument: True = "pack", False = "none", or the name."""
    if trim is True:
        return "pack"
    if trim is False:
        return "none"
    if trim not in ("none", "slots", "pack"):
        raise ValueError(f"trim must be a bool or one of 'none', 'slots', 'pack', got {trim!r}")
    return trim


def build_layout(mask: Tensor, mode: str) -> Layout:
    """Token layout for a (B, N, M) bool mask (see :class:`Layout`)."""
    bsz, n_frames, n_slots = mask.shape
    dev = mask.device
    if mode == "pack":
        active = mask
    elif mode == "slots":
        slot_any = mask.any(dim=1).any(dim=0)  # (M,)
        frame_any = mask.any(dim=2).any(dim=0)  # (N,)
        frame_any[-1] = True  # the outputs are read from the latest frame: always keep it
        active = (frame_any[:, None] & slot_any[None, :]).expand(bsz, -1, -1)
    else:
        active = torch.ones_like(mask)
    if not bool(active[:, -1].any()):
        # Nothing active in any latest frame: keep slot 0 so that no tensor below is empty.
        active = active.clone()
        active[:, -1, 0] = True
    per = n_frames * n_slots
    act = active.reshape(bsz, per)
    src = torch.nonzero(act.reshape(-1)).flatten()
    sample = src // per
    rem = src % per
    frame, slot = rem // n_slots, rem % n_slots
    valid = mask.reshape(-1).index_select(0, src)
    counts = act.sum(dim=1)
    length = int(counts.max())
    rank = (act.cumsum(dim=1) - 1).reshape(-1).index_select(0, src)
    pad_pos = sample * length + rank
    key_ok = torch.zeros(bsz * length, dtype=torch.bool, device=dev) \
        .index_copy_(0, pad_pos, valid).view(bsz, length)
    frame_pad = torch.zeros(bsz * length, dtype=torch.long, device=dev) \
        .index_copy_(0, pad_pos, frame).view(bsz, length)
    n_last = active[:, -1].sum(dim=1)
    n_query = int(n_last.max())
    q_sel = torch.nonzero(frame == n_frames - 1).flatten()
    q_sample = sample.index_select(0, q_sel)
    # Latest-frame tokens are the last n_last of each sample's active run.
    q_rank = rank.index_select(0, q_sel) - (counts - n_last).index_select(0, q_sample)
    q_pos = q_sample * n_query + q_rank
    q_self = torch.zeros(bsz * n_query, dtype=torch.long, device=dev) \
        .index_copy_(0, q_pos, rank.index_select(0, q_sel)).view(bsz, n_query)
    return Layout(bsz, length, n_query, src, sample, frame, slot, valid, pad_pos, key_ok,
                   frame_pad, q_sel, q_pos, q_self, _free(pad_pos, bsz * length),
                   _free(q_pos, bsz * n_query))


class GroupedLayout(NamedTuple):
    """A batch's tokens in length groups (built by :func:`build_grouped_layout`).

    The n active tokens of all groups are stored flat, group after group; group g holds the
    samples ``samples[g]`` (original batch indices, sorted by token count) and its tokens are
    rows ``offsets[g] : offsets[g] + groups[g].src.numel()``. Within a group everything is as in
    :class:`Layout` for that sub-batch.

    Attributes:
        groups: one :class:`Layout` per group (of its sub-batch).
        samples: (B_g,) original sample indices of each group.
        offsets: first flat row of each group's tokens.
        q_offsets: first row of each group's latest-frame tokens in the concatenated query list.
        src: (n,) flat index into the *original* B·N·M of each active token.
        valid: (n,) bool, a real token.
        frame: (n,) frame index of each active token.
        order: (B,) for each original sample, its row in the groups' concatenated sample order;
            None when there is one group in the original order (nothing to undo).
    """

    groups: list[Layout]
    samples: list[Tensor]
    offsets: list[int]
    q_offsets: list[int]
    src: Tensor
    valid: Tensor
    frame: Tensor
    order: Tensor | None


def one_group(lay: Layout) -> GroupedLayout:
    """A plain layout as a grouped one: a single group, in the batch's order."""
    return GroupedLayout([lay], [torch.arange(lay.batch, device=lay.src.device)], [0], [0],
                         lay.src, lay.valid, lay.frame, None)


def length_groups(counts: Tensor, max_groups: int, min_size: int = 16) -> list[Tensor]:
    """Split samples into at most ``max_groups`` groups of similar token count.

    Args:
        counts: (B,) active tokens per sample.
        max_groups: upper bound on the groups (1 = the whole batch, in its order).
        min_size: fewest samples per group (a tiny group costs more in calls than it saves).

    Returns:
        Index tensors, one per group, of equal size (±1), the samples sorted by count.
    """
    bsz = int(counts.numel())
    n_groups = max(1, min(max_groups, bsz // max(min_size, 1)))
    if n_groups == 1:
        return [torch.arange(bsz, device=counts.device)]
    order = torch.sort(counts, stable=True).indices
    return list(torch.tensor_split(order, n_groups))


def build_grouped_layout(mask: Tensor, mode: str, max_groups: int = 1) -> GroupedLayout:
    """Token layout of a (B, N, M) mask in length groups (see :class:`GroupedLayout`).

    Only ``"pack"`` is grouped (in the other modes every sample has the same count).
    """
    bsz, n_frames, n_slots = mask.shape
    per = n_frames * n_slots
    if mode != "pack" or max_groups <= 1:
        return one_group(build_layout(mask, mode))
    groups = length_groups(mask.reshape(bsz, per).sum(dim=1), max_groups)
    lays, offsets, q_offsets, srcs = [], [], [], []
    n = n_q = 0
    for idx in groups:
        lay = build_layout(mask.index_select(0, idx), mode)
        lays.append(lay)
        offsets.append(n)
        q_offsets.append(n_q)
        srcs.append(idx.index_select(0, lay.src // per) * per + lay.src % per)
        n += lay.src.numel()
        n_q += lay.q_sel.numel()
    order = torch.empty(bsz, dtype=torch.long, device=mask.device)
    order[torch.cat(groups)] = torch.arange(bsz, device=mask.device)
    return GroupedLayout(lays, groups, offsets, q_offsets, torch.cat(srcs),
                         torch.cat([lay.valid for lay in lays]),
                         torch.cat([lay.frame for lay in lays]), order)


def _free(used: Tensor, n: int) -> Tensor:
    """Indices in [0, n) that are not in ``used``."""
    keep = torch.ones(n, dtype=torch.bool, device=used.device)
    keep[used] = False
    return torch.nonzero(keep).flatten()


def place_rows(rows: Tensor, pos: Tensor, n: int, free: Tensor, fill: float = 0.0) -> Tensor:
    """Put (k, C) ``rows`` at positions ``pos`` of a new (n, C) tensor; positions ``free`` = fill.

    In-place writes into a fresh buffer: the out-of-place ``index_copy`` would clone the whole
    buffer first, and only the unused rows need the fill.
    """
    out = rows.new_empty((n,) + rows.shape[1:])
    if free.numel():
        out.index_fill_(0, free, fill)
    return out.index_copy_(0, pos, rows)


class _TakeRows(torch.autograd.Function):
    """``x.index_select(0, idx)`` for indices without repeats, with a gather-free backward.

    The stock backward accumulates with ``index_add_`` (a scatter-add, serial on CPU), needed
    only when an index repeats; here every token has one position, so the gradient can be
    written with ``index_copy_``. On the cpu preset this was ~9% of a BC training step.
    """

    @staticmethod
    def forward(ctx, x: Tensor, idx: Tensor) -> Tensor:  # noqa: D102
        ctx.save_for_backward(idx)
        ctx.rows = x.shape[0]
        return x.index_select(0, idx)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: D102
        (idx,) = ctx.saved_tensors
        out = grad.new_zeros((ctx.rows,) + grad.shape[1:])
        return out.index_copy_(0, idx, grad), None


def take_rows(x: Tensor, idx: Tensor) -> Tensor:
    """Rows ``idx`` (distinct) of ``x``: :class:`_TakeRows` when a gradient is needed."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _TakeRows.apply(x, idx)
    return x.index_select(0, idx)


def attention_masks(lay: Layout) -> tuple[Tensor, Tensor]:
    """Attention masks in the padded layout.

    Returns:
        Additive float masks (0 = may attend, -inf = may not). ``full`` (B, 1, L, L): query i
        may attend key j when key j is valid and its frame <= query i's frame, or when i == j
        (no empty row, so padding queries give no NaN, not even in the backward pass).
        ``last`` (B, 1, S, L): the latest frame's queries, which may attend every valid key (all
        frames are <= the latest), or their own position.
    """
    f = lay.frame_pad
    causal = f[:, None, :] <= f[:, :, None]  # [b, i, j]: key j's frame <= query i's frame
    eye = torch.eye(lay.length, dtype=torch.bool, device=f.device)
    full = (causal & lay.key_ok[:, None, :]) | eye
    pos = torch.arange(lay.length, device=f.device)
    last = lay.key_ok[:, None, :] | (pos[None, None, :] == lay.q_self[:, :, None])
    # Additive float masks (0 / -inf): torch's CPU attention kernel converts a bool mask to this
    # form on every call, so building it once per forward saves that work in all 6 blocks.
    return _additive(full.unsqueeze(1)), _additive(last.unsqueeze(1))


def _additive(allowed: Tensor) -> Tensor:
    return torch.zeros(allowed.shape, dtype=torch.float32, device=allowed.device) \
        .masked_fill_(~allowed, float("-inf"))
