from __future__ import annotations

import math

import numpy as np
import pytest

from policies.common.metrics import (
    DEFAULT_THRESHOLDS,
    average_precision,
    average_recall,
    category_agreement,
    combine_event_scores,
    event_scores,
    max_f1_threshold,
    precision_recall_f1,
    threshold_average_precision,
)

SCORES = np.array([0.9, 0.8, 0.7, 0.6, 0.4, 0.3, 0.2, 0.1])
LABELS = np.array([1, 0, 1, 1, 0, 1, 0, 0])


def test_precision_recall_f1_known_values():
    # >= 0.65: predicted {0.9, 0.8, 0.7}: TP 2, FP 1; 4 positives.
    p, r, f1 = precision_recall_f1(SCORES, LABELS, 0.65)
    assert (p, r) == pytest.approx((2 / 3, 2 / 4))
    assert f1 == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert precision_recall_f1(SCORES, LABELS, 0.7) == precision_recall_f1(SCORES, LABELS, 0.65)
    assert precision_recall_f1(SCORES, LABELS, 0.95) == (0.0, 0.0, 0.0)  # nothing predicted
    assert precision_recall_f1(SCORES, np.zeros(8), 0.5) == (0.0, 0.0, 0.0)  # no positives
    assert precision_recall_f1(SCORES, LABELS.astype(bool), 0.0) == pytest.approx(
        (0.5, 1.0, 2 / 3))
    with pytest.raises(ValueError):
        precision_recall_f1(SCORES, LABELS[:3], 0.5)
    with pytest.raises(ValueError):
        precision_recall_f1(SCORES, LABELS * 2, 0.5)


def test_max_f1_threshold():
    # Cuts (TP, FP): .9 (1,0) f1 .4; .8 (1,1) .333; .7 (2,1) .571; .6 (3,1) .75; .4 (3,2) .667;
    # .3 (4,2) .8; .2 (4,3) .727; .1 (4,4) .667  -> best at 0.3.
    t, p, r, f1 = max_f1_threshold(SCORES, LABELS)
    assert t == 0.3
    assert (p, r, f1) == pytest.approx((4 / 6, 1.0, 0.8))
    assert (p, r, f1) == pytest.approx(precision_recall_f1(SCORES, LABELS, t))
    # Ties in F1: the highest threshold wins.
    t2, *_ = max_f1_threshold([0.9, 0.5], [1, 1])
    assert t2 == 0.5
    t3, p3, r3, f3 = max_f1_threshold([0.9, 0.5], [1, 0])
    assert (t3, f3) == (0.9, 1.0)
    nan_t, *rest = max_f1_threshold(SCORES, np.zeros(8))
    assert math.isnan(nan_t) and rest == [0.0, 0.0, 0.0]


def test_average_precision_hand_value():
    # Step PR curve over the cuts above: sum (R_n - R_{n-1}) P_n
    ap = 0.25 * 1 + 0 * 0.5 + 0.25 * (2 / 3) + 0.25 * (3 / 4) + 0 + 0.25 * (4 / 6) + 0 + 0
    assert average_precision(SCORES, LABELS) == pytest.approx(ap)
    assert average_precision([0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0]) == pytest.approx(5 / 6)
    assert average_precision([0.5, 0.5], [1, 0]) == pytest.approx(0.5)  # tied scores: one cut
    assert average_precision([0.1, 0.9], [0, 1]) == pytest.approx(1.0)
    assert math.isnan(average_precision([0.1, 0.2], [0, 0]))


def test_average_recall():
    # Positive scores 0.9, 0.7, 0.6, 0.3; thresholds 0.05..0.95.
    expected = np.mean([np.mean(np.array([0.9, 0.7, 0.6, 0.3]) >= t) for t in DEFAULT_THRESHOLDS])
    assert average_recall(SCORES, LABELS) == pytest.approx(expected)
    # 0.05..0.30 (6 thresholds) recall 1; 0.35..0.60 (6) 0.75; 0.65,0.70 (2) 0.5; 0.75..0.90 (4)
    # 0.25; 0.95 0.
    assert expected == pytest.approx((6 * 1 + 6 * 0.75 + 2 * 0.5 + 4 * 0.25 + 0) / 19)
    assert average_recall([0.2, 0.8], [1, 1], thresholds=[0.5]) == pytest.approx(0.5)
    assert math.isnan(average_recall([0.2], [0]))


def test_threshold_average_precision_of_public_script():
    # thresholds 0.5 and 0.85: P(0.5) = 3/4 (0.9, 0.8, 0.7, 0.6 predicted), P(0.85) = 1.
    # Interpolated as the max over lower thresholds: 0.75 and 1 -> mean 0.875.
    assert threshold_average_precision(SCORES, LABELS, [0.85, 0.5]) == pytest.approx(0.875)
    # Nothing predicted counts as precision 1 (the script's eps formula).
    assert threshold_average_precision([0.1, 0.2], [1, 0], [0.9]) == pytest.approx(1.0)


def test_event_scores_with_tolerance():
    t = np.arange(0, 10.0, 0.25)
    pred = np.zeros(t.size, bool)
    # experts at 2.0, 5.0, 8.0; predictions at 2.5 (TP, exactly 0.5 s late), 4.25 (0.75 s early:
    # FP), 5.25 (TP), 5.5 (second match of 5.0: FP), 9.0 (FP)
    for x in (2.5, 4.25, 5.25, 5.5, 9.0):
        pred[np.argmin(abs(t - x))] = True
    r = event_scores(t, pred, [8.0, 2.0, 5.0], tolerance=0.5)
    assert (r["tp"], r["n_pred"], r["n_expert"]) == (2, 5, 3)
    assert r["precision"] == pytest.approx(2 / 5) and r["recall"] == pytest.approx(2 / 3)
    assert r["f1"] == pytest.approx(2 * 0.4 * (2 / 3) / (0.4 + 2 / 3))
    # Greedy in time order: 1.6 takes expert 1.5 (earliest in window), 1.9 then takes 2.0.
    g = event_scores([1.6, 1.9], [1, 1], [1.5, 2.0], tolerance=0.5)
    assert g["tp"] == 2
    # A refractory period merges the burst at 5.25/5.5.
    r2 = event_scores(t, pred, [2.0, 5.0, 8.0], tolerance=0.5, refractory=1.0)
    assert (r2["tp"], r2["n_pred"]) == (2, 4)
    empty = event_scores(t, np.zeros(t.size, bool), [])
    assert (empty["precision"], empty["recall"], empty["f1"]) == (0.0, 0.0, 0.0)
    both = combine_event_scores([r, g])
    assert (both["tp"], both["n_pred"], both["n_expert"]) == (4, 7, 5)
    assert both["precision"] == pytest.approx(4 / 7)


def test_category_agreement():
    assert category_agreement(["greet", "photo_pose", "greet"], ["greet", "greet", "greet"]) == \
        pytest.approx(2 / 3)
    assert category_agreement(np.array([1, 2]), np.array([1, 2])) == 1.0
    assert math.isnan(category_agreement([], []))
    with pytest.raises(ValueError):
        category_agreement(["a"], ["a", "b"])


def test_event_scores_with_each_steps_busy_time():
    # Fires at every step from 1.0 to 3.0 s; the action started at 1.0 s lasts 1.5 s, so the
    # robot acts again at 2.5 s, whose action lasts 0.25 s, then at 2.75 s and 3.0 s.
    t = np.arange(0, 4.01, 0.25)
    fired = (t >= 1.0) & (t <= 3.0)
    busy = np.where(t == 1.0, 1.5, 0.25)
    r = event_scores(t, fired, [1.0, 2.5], tolerance=0.0, refractory=busy)
    assert (r["n_pred"], r["tp"]) == (4, 2)
    assert r["precision"] == 0.5 and r["recall"] == 1.0
    # A scalar busy time is the same for every step.
    assert event_scores(t, fired, [1.0], 0.0, refractory=1.5)["n_pred"] == 2


def test_event_scores_say_why_events_were_lost():
    t = np.arange(0, 12.01, 0.25)
    pred = np.zeros(t.size, bool)
    # Expert greetings at 3.0, 4.5 and 10.0 s. The policy fires at 2.0 s (1 s early), again at
    # 3.0 s and 4.5 s (each on time), and at 6.0 s (nobody near: false, not early).
    for x in (2.0, 3.0, 4.5, 6.0):
        pred[np.argmin(abs(t - x))] = True
    raw = event_scores(t, pred, [3.0, 4.5, 10.0], tolerance=0.5)
    assert (raw["tp"], raw["blocked"], raw["early"]) == (2, 0, 1)
    # Busy 2 s after each start: the 2.0 s action blocks the 3.0 s one; the 4.5 s one is free
    # and blocks the 6.0 s one.
    busy = event_scores(t, pred, [3.0, 4.5, 10.0], tolerance=0.5, refractory=2.0)
    assert (busy["n_pred"], busy["tp"], busy["blocked"], busy["early"]) == (2, 1, 1, 1)
    both = combine_event_scores([raw, busy, {"tp": 1, "n_pred": 1, "n_expert": 1}])
    assert (both["blocked"], both["early"], both["tp"]) == (1, 2, 4)  # old results: no counts
