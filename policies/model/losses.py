"""Behaviour-cloning loss of TFVT-HRI (paper eq. 8, with the public code's weighting).

``L = w_y · BCE(ŷ, y) + CE(p̂, a) + y · BCE(ĥ_i, h_i)`` averaged over the batch, where

* the trigger BCE is weighted ×5 (``trigger_loss_coef=5.0`` in the public AttentionController);
* the action cross-entropy runs over all K+1 actions **on every sample, negatives included, whose
  label is NULL (index 0)**. Eq. 8 writes this term masked by y, but the public code does not mask
  it: its data pipeline labels negatives with ``WAE_id = 0`` (the null action) and its ``act_loss``
  is the plain NLL over every clip. We follow the code, because the Actor-Only inference mode
  (paper §IV-B, Table I) triggers exactly when the actor does not pick NULL, which only works if
  NULL was learned on negatives. ``mask_action_with_trigger=True`` gives eq. 8 literally;
* the action labels may be replaced by the expert's soft choice among equivalent actions
  (``action_choices``): the label says which category and salutation the expert chose, the
  exact wording was a weighted draw among ~30-160 equivalent actions, and a one-hot target asks
  the model to predict that draw. With a few hundred positives per run the soft targets took
  the A-lobby test category agreement from 0.30 to 0.40 at equal epochs (docs/user_study.md);
* *lead-in* samples (``labels["lead_in"] = 1``; :class:`envs.dataset.WindowSamples`'s
  ``lead_in``), steps shortly before an expert trigger, train only *how* to greet: their action
  term is the cross-entropy of the action distribution **given that the robot greets** (the
  softmax over the K non-NULL actions) against the coming trigger's label. They add no trigger
  or target term and do not count as samples, so every other term is what it was without them.
  The greedy online policy picks its category from exactly that conditional distribution
  (:mod:`policies.model.inference`), and a visitor's intention shows for a while before the
  expert greets, so the category gets several labelled views per greeting instead of one
  (tried for the shipped model at 1 s: better offline, worse online, so it is off by default;
  docs/pretrained_notes.md);
* the target BCE is masked by y (only positives say whom to greet) and taken over the valid
  *person* slots of the latest frame, averaged over those (sample, slot) pairs. (The public code
  averages its object loss over all tokens incl. padding and does not mask it by y; eq. 8 and the
  inference rule, which only ever targets persons, are followed here.)
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.model.tfvt import TFVTOutput, latest_person_slots

__all__ = ["label_counts", "loss_counts", "tfvt_loss"]


def loss_counts(output: TFVTOutput, labels: Mapping[str, Tensor]) -> Tensor:
    """(3,) float counts the loss terms divide by: samples, positives, labelled person slots.

    Summed over the parts of a batch, they are the ``totals`` of :func:`tfvt_loss`.
    """
    y = labels["trigger"].to(output.trigger_logit.device, torch.float32).reshape(-1)
    return _counts(y, output.target_mask, _lead_in(labels, y))


def label_counts(batch: Mapping[str, Tensor]) -> Tensor:
    """:func:`loss_counts` from the batch alone, before the model has run.

    The labelled person slots are the model's ``target_mask`` (:func:`latest_person_slots`).
    Data-parallel training sums these over its processes while the forward runs, instead of
    waiting for each other between the forward and the backward.
    """
    y = batch["trigger"].to(torch.float32).reshape(-1)
    mask = batch["mask"] if batch["mask"].dtype == torch.bool else batch["mask"] != 0
    return _counts(y, latest_person_slots(mask, batch["classes"]), _lead_in(batch, y))


def _lead_in(labels: Mapping[str, Tensor], y: Tensor) -> Tensor:
    """(B,) float: 1 on lead-in samples, 0 elsewhere (all 0 when the key is absent)."""
    lead = labels.get("lead_in")
    if lead is None:
        return torch.zeros_like(y)
    return lead.to(y.device, torch.float32).reshape(-1)


def _counts(y: Tensor, persons: Tensor, lead: Tensor) -> Tensor:
    """(3,) samples (lead-ins excluded), positives and labelled person slots.

    Args:
        y: (B,) float trigger labels.
        persons: (B, M) bool person slots of the latest frame.
        lead: (B,) float, 1 on lead-in samples.
    """
    pairs = (persons.to(torch.float32) * y[:, None]).sum()
    return torch.stack([(1.0 - lead).sum().detach().cpu(), y.sum().detach().cpu(),
                        pairs.detach().cpu()])


def tfvt_loss(output: TFVTOutput, labels: Mapping[str, Tensor], trigger_weight: float = 5.0,
              action_weight: float = 1.0, target_weight: float = 1.0,
              mask_action_with_trigger: bool = False, action_choices: Tensor | None = None,
              totals: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """TFVT-HRI training loss.

    Args:
        output: the model's output for a batch of B samples.
        labels: ``trigger (B,)`` float {0, 1}; ``action (B,)`` int64 in [0, K] (0 = NULL, used on
            negatives); ``targets (B, M)`` float {0, 1} over the latest frame's slots;
            optional ``lead_in (B,)`` float {0, 1} (see the module docstring).
        trigger_weight: weight of the trigger BCE (5.0 as the public code).
        action_weight: weight of the action cross-entropy.
        target_weight: weight of the target BCE.
        mask_action_with_trigger: mask the action CE with y as eq. 8 is written (default False:
            the public code trains NULL on negatives; see the module docstring).
        action_choices: optional (K+1, K+1) rows of soft targets per label
            (:func:`lobby_sim.expert.equivalent_action_distribution`): the action term is then
            the cross-entropy against row ``a`` instead of the one-hot label ``a``.
        totals: optional (3,) counts of the *whole* batch when this is one part of it (data-
            parallel training, :mod:`policies.train.data_parallel`): samples (lead-ins not
            counted), positives, and labelled (sample, person slot) pairs. Each term is then
            this part's sum divided by the whole batch's count, so the parts' losses (and
            gradients) add up to the whole batch's. None: this batch's own counts (the plain
            means).

    Returns:
        ``(total, parts)``: the scalar loss to minimise and a dict of detached scalars
        ``trigger``, ``action``, ``target`` (each unweighted) and ``total``.
    """
    y = labels["trigger"].to(output.trigger_logit.device, torch.float32).reshape(-1)
    action = labels["action"].to(output.action_logits.device, torch.long).reshape(-1)
    targets = labels["targets"].to(output.target_logits.device, torch.float32)
    lead = _lead_in(labels, y)
    decision = 1.0 - lead
    # Only positives' valid person slots carry a target label (lead-ins have y = 0).
    w = output.target_mask.to(torch.float32) * y[:, None]
    if totals is None:
        totals = loss_counts(output, labels)
    n_samples, n_pos, n_pairs = (float(t) for t in totals)
    bce_trigger = F.binary_cross_entropy_with_logits(output.trigger_logit, y, reduction="none")
    trigger = (bce_trigger * decision).sum() / max(n_samples, 1.0)
    logits = output.action_logits
    if action_choices is None:
        ce = F.cross_entropy(logits, action, reduction="none")  # (B,)
    else:
        soft = action_choices.to(logits.device).index_select(0, action)
        ce = _soft_ce(logits, soft)
    if mask_action_with_trigger:
        act = (ce * y * decision).sum() / max(n_pos, 1.0)
    else:
        act = (ce * decision).sum() / max(n_samples, 1.0)
    if bool((lead > 0).any()):
        # Given a greeting: the softmax over the non-NULL actions (a lead-in's label is one).
        if action_choices is None:
            greet = F.cross_entropy(logits[:, 1:], (action - 1).clamp(min=0), reduction="none")
        else:  # a greeting's soft row puts nothing on NULL
            greet = _soft_ce(logits[:, 1:], soft[:, 1:])
        act = act + (greet * lead).sum() / max(n_samples if not mask_action_with_trigger
                                                 else n_pos, 1.0)
    bce = F.binary_cross_entropy_with_logits(output.target_logits, targets, reduction="none")
    # `where`, not a product: padding logits are -1e4, whose BCE against a stray 1 is 1e4.
    tgt = torch.where(w > 0, bce, torch.zeros_like(bce)).sum() / max(n_pairs, 1.0)
    total = trigger_weight * trigger + action_weight * act + target_weight * tgt
    parts = {"total": total.detach(), "trigger": trigger.detach(), "action": act.detach(),
             "target": tgt.detach()}
    return total, parts


def _soft_ce(logits: Tensor, soft: Tensor) -> Tensor:
    """(B,) cross-entropy of ``logits`` (B, A) against soft targets ``soft`` (B, A)."""
    logp = F.log_softmax(logits, dim=-1)
    # where, not a product: excluded actions may have logp = -inf against a soft 0.
    return -torch.where(soft > 0, soft * logp, torch.zeros_like(logp)).sum(1)
