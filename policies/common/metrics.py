"""Offline metrics of paper Table I (numpy only).

Conventions:

* A sample is predicted positive when ``score >= threshold`` (inclusive, as scikit-learn's
  precision-recall curve and :mod:`policies.model.inference`).
* Undefined ratios follow scikit-learn's ``zero_division=0``: precision is 0 when nothing is
  predicted positive, recall is 0 when there is no positive label, F1 is 0 when both are 0.
* AP is the area under the step precision-recall curve, ``Σ_n (R_n - R_{n-1}) P_n`` over the
  distinct score thresholds in decreasing order, identical to scikit-learn's
  ``average_precision_score`` (no interpolation).
* AR: the paper gives no definition. Ours is the mean recall over the thresholds 0.05, 0.10, ...,
  0.95, which is what the public evaluation script (``calculate_avg_recall`` in
  scripts/train_attention_controller.py) computes: its "interpolated" recall, the max over higher
  thresholds, equals the recall itself because recall never increases with the threshold. That
  script's threshold-based AP is :func:`threshold_average_precision`, kept for comparison.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "precision_recall_f1",
    "max_f1_threshold",
    "average_precision",
    "average_recall",
    "threshold_average_precision",
    "event_scores",
    "combine_event_scores",
    "category_agreement",
    "DEFAULT_THRESHOLDS",
]

#: The thresholds of the public evaluation script (0.05 to 0.95 by 0.05).
DEFAULT_THRESHOLDS = np.linspace(0.05, 0.95, 19)


def _check(scores: Any, labels: Any) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"scores and labels differ in length: {s.size} vs {y.size}")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores contain NaN or inf")
    if y.dtype != bool:
        if not np.all((y == 0) | (y == 1)):
            raise ValueError("labels must be 0/1 or bool")
        y = y.astype(bool)
    return s, y


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else 0.0


def _f1(p: float, r: float) -> float:
    return 2.0 * p * r / (p + r) if p + r > 0 else 0.0


def precision_recall_f1(scores: Any, labels: Any, threshold: float) -> tuple[float, float, float]:
    """Precision, recall and F1 of ``scores >= threshold`` against binary labels.

    Args:
        scores: (n,) float scores (e.g. σ(ŷ)).
        labels: (n,) 0/1 or bool ground truth.
        threshold: decision threshold (inclusive).

    Returns:
        (precision, recall, f1).
    """
    s, y = _check(scores, labels)
    pred = s >= threshold
    tp = int(np.sum(pred & y))
    p = _ratio(tp, int(pred.sum()))
    r = _ratio(tp, int(y.sum()))
    return p, r, _f1(p, r)


def _curve(s: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, tp, fp) at each distinct score, in decreasing threshold order."""
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    # Last index of each run of equal scores: the cut just below that score value.
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True])
    tp = np.cumsum(y)[last]
    fp = last + 1 - tp
    return s[last], tp, fp


def max_f1_threshold(scores: Any, labels: Any) -> tuple[float, float, float, float]:
    """The threshold of maximum F1 (how Table I reports precision and recall).

    Args:
        scores: (n,) float scores.
        labels: (n,) 0/1 or bool ground truth.

    Returns:
        (threshold, precision, recall, f1): the threshold is one of the score values, and
        ``precision_recall_f1(scores, labels, threshold)`` reproduces the other three. Among equal
        F1s the highest threshold wins. With no positive label: (nan, 0, 0, 0).
    """
    s, y = _check(scores, labels)
    if s.size == 0:
        raise ValueError("no scores")
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan"), 0.0, 0.0, 0.0
    thr, tp, fp = _curve(s, y)
    p = tp / (tp + fp)  # tp + fp >= 1 at every cut
    r = tp / n_pos
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(p + r > 0, 2 * p * r / np.where(p + r > 0, p + r, 1.0), 0.0)
    i = int(np.argmax(f1))
    return float(thr[i]), float(p[i]), float(r[i]), float(f1[i])


def average_precision(scores: Any, labels: Any) -> float:
    """Area under the step precision-recall curve (scikit-learn's ``average_precision_score``).

    Args:
        scores: (n,) float scores.
        labels: (n,) 0/1 or bool ground truth.

    Returns:
        AP in [0, 1]; nan when there is no positive label (AP is undefined then).
    """
    s, y = _check(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan")
    _, tp, fp = _curve(s, y)
    precision = tp / (tp + fp)
    recall = tp / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def average_recall(scores: Any, labels: Any, thresholds: Sequence[float] | np.ndarray =
                   DEFAULT_THRESHOLDS) -> float:
    """Mean recall over a set of thresholds (our definition of Table I's AR; module docstring).

    Args:
        scores: (n,) float scores.
        labels: (n,) 0/1 or bool ground truth.
        thresholds: thresholds to average over (default 0.05, 0.10, ..., 0.95).

    Returns:
        AR in [0, 1]; nan when there is no positive label.
    """
    s, y = _check(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0:
        return float("nan")
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    pos = s[y]
    return float(np.mean((pos[None, :] >= t[:, None]).sum(axis=1) / n_pos))


def threshold_average_precision(scores: Any, labels: Any, thresholds: Sequence[float] |
                                np.ndarray = DEFAULT_THRESHOLDS) -> float:
    """AP as the public evaluation script computes it (for comparison with the paper's code).

    Precision at each threshold, with precision 1 where nothing is predicted (its ``eps``
    formula), interpolated as the max precision at any lower threshold (higher recall), averaged
    over the thresholds. Not the area under the PR curve: use :func:`average_precision` for that.

    Args:
        scores: (n,) float scores.
        labels: (n,) 0/1 or bool ground truth.
        thresholds: thresholds (default 0.05, 0.10, ..., 0.95).

    Returns:
        The mean interpolated precision.
    """
    s, y = _check(scores, labels)
    t = np.sort(np.asarray(thresholds, dtype=np.float64).reshape(-1))
    pred = s[None, :] >= t[:, None]
    tp = (pred & y[None, :]).sum(axis=1)
    n_pred = pred.sum(axis=1)
    prec = np.where(n_pred > 0, tp / np.maximum(n_pred, 1), 1.0)
    interp = np.maximum.accumulate(prec)  # t increasing: max over thresholds <= t
    return float(np.mean(interp))


def event_scores(step_times: Any, pred: Any, expert_trigger_times: Any, tolerance: float = 0.5,
                 refractory: float | Any = 0.0) -> dict[str, float]:
    """Event-level precision / recall / F1 of trigger decisions on one timeline (one episode).

    A predicted trigger is a true positive when it lies within ``±tolerance`` seconds of an
    expert trigger not matched yet. Matching is greedy in time order: each prediction, earliest
    first, takes the earliest unmatched expert trigger in its window (for intervals of equal width
    this maximises the number of matches). Each expert trigger is matched at most once, so a burst
    of predictions around one expert trigger gives one TP and the rest FPs.

    Args:
        step_times: (T,) seconds of each decision step.
        pred: (T,) bool, the policy initiated at that step.
        expert_trigger_times: (E,) seconds of the expert's triggers.
        tolerance: matching window half-width, seconds (inclusive).
        refractory: predictions less than this many seconds after the previous kept prediction
            are dropped first (0 keeps all), e.g. the robot's busy time after it initiates; a
            (T,) array gives each step's own (the duration of the action it would start), and a
            kept prediction then blocks the seconds of *its* step.

    Returns:
        dict with ``precision``, ``recall``, ``f1`` and the counts ``tp``, ``n_pred``,
        ``n_expert`` (combine episodes with :func:`combine_event_scores`), and why events
        were lost: ``blocked``, expert triggers missed although the policy fired within their
        window (the refractory dropped that firing, the robot busy with an earlier action, or
        it matched another expert trigger); ``early``, unmatched
        predictions with an expert trigger more than ``tolerance`` and at most
        :data:`EARLY_WITHIN` seconds after them (greetings too early).
    """
    t = np.asarray(step_times, dtype=np.float64).reshape(-1)
    p = np.asarray(pred).reshape(-1).astype(bool)
    if t.shape != p.shape:
        raise ValueError(f"step_times and pred differ in length: {t.size} vs {p.size}")
    busy = np.broadcast_to(np.asarray(refractory, dtype=np.float64), t.shape)
    order = np.argsort(t[p], kind="stable")
    pt, pb = t[p][order], busy[p][order]
    fired = pt
    if pt.size and np.any(pb > 0):
        kept, free_at = [], -np.inf
        for x, b in zip(pt, pb):
            if x >= free_at - 1e-9:  # the robot is free again (steps are sums of 0.25 s)
                kept.append(x)
                free_at = x + b
        pt = np.asarray(kept)
    et = np.sort(np.asarray(expert_trigger_times, dtype=np.float64).reshape(-1))
    tol = float(tolerance) + 1e-9  # step times are sums of 0.25 s: don't lose an exact 0.5 s
    tp, j, early = 0, 0, 0
    matched = np.zeros(et.size, bool)
    for x in pt:
        while j < et.size and et[j] < x - tol:
            j += 1  # too early for this and every later prediction
        if j < et.size and et[j] <= x + tol:
            tp += 1
            matched[j] = True
            j += 1
        else:
            ahead = et[et > x + tol] - x
            early += bool(ahead.size and ahead[0] <= EARLY_WITHIN + 1e-9)
    near_firing = np.array([np.any(np.abs(fired - x) <= tol) for x in et], bool)
    blocked = int(np.sum(~matched & near_firing)) if et.size else 0
    return _event_dict(tp, int(pt.size), int(et.size), blocked, early)


EARLY_WITHIN = 3.0
"""A false prediction up to this many seconds before an expert trigger counts as early [s]."""

EVENT_COUNTS = ("tp", "n_pred", "n_expert", "blocked", "early")
"""The counts :func:`event_scores` returns (what :func:`combine_event_scores` sums)."""


def _event_dict(tp: int, n_pred: int, n_expert: int, blocked: int = 0, early: int = 0
                ) -> dict[str, float]:
    p, r = _ratio(tp, n_pred), _ratio(tp, n_expert)
    return {"precision": p, "recall": r, "f1": _f1(p, r), "tp": tp, "n_pred": n_pred,
            "n_expert": n_expert, "blocked": blocked, "early": early}


def combine_event_scores(results: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Pool :func:`event_scores` of several episodes (sums the counts, then recomputes)."""
    total = dict.fromkeys(EVENT_COUNTS, 0)
    for r in results:
        for k in EVENT_COUNTS:
            total[k] += int(r.get(k, 0))  # results saved before "blocked" / "early" lack them
    return _event_dict(**total)


def category_agreement(pred_categories: Sequence[Any] | np.ndarray,
                       expert_categories: Sequence[Any] | np.ndarray) -> float:
    """Share of paired decisions whose action category equals the expert's.

    Args:
        pred_categories: (n,) category of the policy's action (str or int).
        expert_categories: (n,) category of the expert's action for the same events.

    Returns:
        Agreement in [0, 1]; nan when there is no pair.
    """
    a = np.asarray(pred_categories, dtype=object).reshape(-1)
    b = np.asarray(expert_categories, dtype=object).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"category lists differ in length: {a.size} vs {b.size}")
    if a.size == 0:
        return float("nan")
    return float(np.mean([x == z for x, z in zip(a, b, strict=True)]))
