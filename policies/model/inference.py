"""Decision modes of TFVT-HRI (paper §IV-B) and the scores the offline metrics use.

Modes (the model has a NULL action at index 0):

* ``trigger_only``: initiate iff ŷ >= H; the action is drawn from p̂ with NULL removed.
* ``actor_only``: ŷ is taken as 1; the actor's pick from p̂ (NULL included) is the trigger:
  initiate iff it is not NULL.
* ``trigger_actor``: initiate iff ŷ >= H *and* the actor's pick is not NULL (NULL vetoes); the
  action is that pick.

The actor's pick is top-k weighted sampling (the public code's ``_top_k_sampling``: keep the k
most probable actions, renormalise, sample), or the argmax with ``greedy=True``. Given the
actions' categories, the greedy pick is by category first: the category with the most
probability mass, then a salutation only if the model is sure of it, then the most probable
action. Behaviour cloning spreads the mass of one situation over the ~160 fitting actions of its
category (the expert samples among them), so the single most probable action is often from a
category with less mass in all. Targets (paper
§III-C): valid *person* slots of the latest frame with σ(ĥ_i) >= H_t; if none passes, the single
most likely person slot. A trigger is suppressed when the latest frame holds no valid person (there
is nobody to turn to). Thresholds are inclusive (``>=``), the same convention as
:mod:`policies.common.metrics`, so a threshold chosen there reproduces the same decisions here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from policies.model.action_groups import ActionGroups, category_mass, greedy_by_category
from policies.model.tfvt import TFVT, TFVTOutput

__all__ = ["MODES", "argmax_action", "decide", "run_model", "sample_top_k", "to_batch", "uniforms",
           "without_null"]

MODES = ("trigger_only", "actor_only", "trigger_actor")

_KEYS = ("features", "boxes", "classes", "mask")
_MEMORY_KEYS = ("addressed", "robot")  # LobbyGreeting-v1 (self-memory), passed on when present


def to_batch(obs: Mapping[str, Any], device: torch.device | str = "cpu"
             ) -> tuple[dict[str, Tensor], bool]:
    """Turn an observation (numpy or torch, batched or one sample) into a batched tensor dict.

    Args:
        obs: ``features``, ``boxes``, ``classes``, ``mask`` with shapes (B, N, M, ...) or, for one
            sample, (N, M, ...); ``addressed`` and ``robot`` (self-memory, v1) when present.
            Other keys are ignored.
        device: target device.

    Returns:
        (dict of tensors with a batch dimension, whether the input was batched).
    """
    missing = [k for k in _KEYS if k not in obs]
    if missing:
        raise KeyError(f"observation lacks {missing}")
    mask = obs["mask"]
    batched = np.ndim(mask) == 3
    if not batched and np.ndim(mask) != 2:
        raise ValueError(f"mask must be (N, M) or (B, N, M), got shape {np.shape(mask)}")
    out = {}
    for k in _KEYS + tuple(k for k in _MEMORY_KEYS if k in obs):
        v = obs[k]
        t = v if isinstance(v, Tensor) else torch.from_numpy(np.ascontiguousarray(v))
        if k in ("features", "boxes", *_MEMORY_KEYS) and t.dtype != torch.float32:
            t = t.to(torch.float32)
        out[k] = (t if batched else t.unsqueeze(0)).to(device)
    return out, batched


def run_model(model: TFVT, obs: Mapping[str, Any], trim: bool | str = True) -> TFVTOutput:
    """Forward pass in eval mode without gradients; the model's train/eval state is restored.

    Args:
        model: the TFVT model.
        obs: a batched or single observation (numpy or torch; see :func:`to_batch`).
        trim: passed to :meth:`TFVT.forward`.

    Returns:
        The model output (always batched).
    """
    batch, _ = to_batch(obs, next(model.parameters()).device)
    return _forward(model, batch, trim)


def _forward(model: TFVT, batch: dict[str, Tensor], trim: bool | str) -> TFVTOutput:
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return model(batch, trim=trim)
    finally:
        model.train(was_training)


def uniforms(n: int, generator: Any, device: torch.device | str = "cpu") -> Tensor:
    """Draw ``n`` uniforms in [0, 1) for :func:`sample_top_k`, one per row.

    Args:
        n: how many (the batch size: one draw per row, whatever ``top_k`` is).
        generator: a torch.Generator, numpy Generator, int seed or None (torch's global RNG).
        device: where the result goes.

    Returns:
        (n,) float32 tensor.
    """
    if isinstance(generator, np.random.Generator):
        return torch.from_numpy(generator.random(n)).to(device=device, dtype=torch.float32)
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        generator = torch.Generator().manual_seed(int(generator))
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, numpy Generator, int or None, got "
                        f"{type(generator).__name__}")
    return torch.rand(n, generator=generator).to(device)


def sample_top_k(logits: Tensor, top_k: int, u: Tensor) -> Tensor:
    """Top-k weighted sampling per row of (B, A) logits: the actor's pick.

    The public code's ``_top_k_sampling``: keep the k largest logits, renormalise their softmax,
    draw one by inverse CDF with the row's uniform ``u[b]``. This is the only implementation:
    :func:`decide` and :func:`policies.train.validation.score_steps` both call it, so the same
    uniforms give the same actions. -inf entries (excluded actions) never win.

    Args:
        logits: (B, A) action logits (NULL at index 0 takes part unless set to -inf).
        top_k: k; clipped to [1, A].
        u: (B,) uniforms in [0, 1) (:func:`uniforms`).

    Returns:
        (B,) int64 action ids.
    """
    k = max(1, min(int(top_k), logits.shape[-1]))
    vals, idx = logits.topk(k, dim=-1)
    probs = torch.softmax(vals, dim=-1)  # renormalised over the k best, as the public code
    cdf = probs.cumsum(dim=-1)
    # Inverse-CDF draw. The clamp guards against a cdf that ends a hair below u in float32: it
    # stops at the last entry with a finite logit, so an excluded (-inf) action never wins.
    last = (torch.isfinite(vals).sum(dim=-1) - 1).clamp_min(0)
    j = torch.minimum((cdf < u.to(cdf.device)[:, None]).sum(dim=-1), last)
    return idx.gather(1, j[:, None]).squeeze(1)


def without_null(logits: Tensor) -> Tensor:
    """A copy of (B, A) action logits with NULL (index 0) excluded (-inf)."""
    out = logits.clone()
    out[:, 0] = float("-inf")
    return out


def argmax_action(logits: Tensor, groups: ActionGroups | None = None) -> Tensor:
    """(B,) the most probable action other than NULL: the action a trigger takes.

    This is the one meaning of "argmax action" (``score_steps``' ``argmax_action``,
    ``decide(greedy=True, mode="trigger_only")``): NULL is never the answer. With ``groups``
    the pick is decoded by category first (:func:`greedy_by_category`).

    Args:
        logits: (B, A) action logits, NULL at index 0.
        groups: the actions' categories and salutations, or None for the plain argmax.
    """
    return _greedy(without_null(logits), groups)


def _greedy(logits: Tensor, groups: ActionGroups | None) -> Tensor:
    """The greedy pick over all finite entries (NULL included unless it is -inf)."""
    if groups is not None:
        return greedy_by_category(logits, groups)
    return logits.argmax(dim=-1)


def decide(model: TFVT, obs: Mapping[str, Any], mode: str = "trigger_actor",
           threshold: float = 0.5, target_threshold: float = 0.5, top_k: int = 5,
           generator: torch.Generator | np.random.Generator | int | None = None,
           greedy: bool = False, trim: bool | str = True,
           groups: ActionGroups | None = None,
           category_confidence: float = 0.0) -> np.ndarray:
    """Choose env actions for a batch of observations (vector envs) or one observation.

    Args:
        model: the TFVT model (run in eval mode under ``torch.no_grad``; its mode is restored).
        obs: batched (B, N, M, ...) or single (N, M, ...) observation, numpy or torch.
        mode: ``"trigger_only"``, ``"actor_only"`` or ``"trigger_actor"`` (module docstring).
        threshold: H, the trigger threshold on σ(ŷ) (inclusive).
        target_threshold: H_t, the target threshold on σ(ĥ_i) (inclusive).
        top_k: k of the top-k weighted sampling of the action.
        generator: randomness of the sampling: a torch.Generator, numpy Generator, int seed, or
            None (torch's global RNG). Unused with ``greedy``.
        greedy: take the most probable action instead of sampling.
        trim: passed to :meth:`TFVT.forward`.
        groups: the actions' categories and salutations (:func:`action_groups`); with
            ``greedy`` the pick is decoded by category first (:func:`greedy_by_category`).
        category_confidence: a trigger waits until the most probable category holds at least
            this share of the non-NULL action mass (0: never waits, the paper's rule): the
            robot holds off while it is unsure *how* to greet. Needs ``groups``.

    Returns:
        int64 array (B, 1 + M) for a batched input, (1 + M,) for a single one:
        ``[action id (0 = NULL, don't initiate), target bit per latest-frame slot]``; a row that
        does not initiate is all zeros.
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose from {MODES}")
    if not 0.0 <= category_confidence <= 1.0:
        raise ValueError(f"category_confidence: expected a share in [0, 1], got "
                         f"{category_confidence}")
    if category_confidence > 0 and groups is None:
        raise ValueError("category_confidence: needs groups (the actions' categories)")
    batch, batched = to_batch(obs, next(model.parameters()).device)
    out = _forward(model, batch, trim)
    logits = out.action_logits.float()
    u = None if greedy else uniforms(logits.shape[0], generator, logits.device)

    p_trigger = torch.sigmoid(out.trigger_logit.float())
    if mode == "trigger_only":
        action = (argmax_action(logits, groups) if greedy
                  else sample_top_k(without_null(logits), top_k, u))
        fire = p_trigger >= threshold
    else:
        action = _greedy(logits, groups) if greedy else sample_top_k(logits, top_k, u)
        fire = action != 0
        if mode == "trigger_actor":
            fire = fire & (p_trigger >= threshold)

    if category_confidence > 0:
        share = category_mass(without_null(logits), groups).max(dim=1).values
        fire = fire & (share >= category_confidence)

    persons = out.target_mask
    fire = fire & persons.any(dim=1)
    h = torch.sigmoid(out.target_logits.float())
    targets = persons & (h >= target_threshold)
    # Nobody passes H_t: greet the single most likely person.
    best = h.masked_fill(~persons, -1.0).argmax(dim=1)
    fallback = torch.zeros_like(targets).scatter_(1, best[:, None], True) & persons
    targets = torch.where(targets.any(dim=1, keepdim=True), targets, fallback)

    targets = targets & fire[:, None]
    action = torch.where(fire, action, torch.zeros_like(action))
    result = torch.cat([action[:, None], targets.long()], dim=1).cpu().numpy().astype(np.int64)
    return result if batched else result[0]
