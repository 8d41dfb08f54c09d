"""The robot's own interaction state: whom it addressed, recognised again by appearance.

A real robot knows what it did and can tell a person it greeted from one it did not by how they
look. :class:`SelfMemory` keeps one entry per addressed person: the appearance feature of the
target token when the action started (the sensor's noisy float32 feature, unit-normalised) and
the time. Every frame each valid *person* token is matched against the entries by cosine
similarity, greedily one-to-one (best pairs first); a pair at or above
``SelfMemoryConfig.match_threshold`` re-identifies the person, and the entry's feature is
refreshed by an exponential moving average (weight ``ema`` on the new feature) so that it follows
pose changes. An entry no token matched for ``forget_after`` seconds is dropped. It uses no
ground-truth ids and draws no random numbers.

Outputs per frame:

* per token slot ``(M, 2)``: ``[match score, recency]``: the cosine similarity of the matched
  entry (in [threshold, 1]) and ``exp(-(now - addressed_time) / tau)``; both 0 where nothing
  matched, in padding and on tokens that are not persons;
* for the robot ``(2,)``: ``[busy, exp(-(now - t_start) / tau)]``: 1 while an action is being
  executed, and the recency of the last action start (0 if it never started one).

Calibration of the defaults (``SelfMemoryConfig``: threshold 0.6, ema 0.3, tau 10 s, forget
after 30 s), at the presets' D = 512 with the scripted expert acting, 60 s episodes. Pairwise
cosine similarity of person tokens' raw features, the same person 1, 5 and 10 s apart against two
different people (16 episodes, seeds 0-15), and the memory's rates in ``LobbyGreeting-v1``
(40 episodes, seeds 0-39), counted on the person tokens of real people: true-match rate = share
of the tokens of people the robot addressed in the last 30 s that carry a positive recency;
false-match rate = share of the tokens of people it has not addressed (yet) that do.

=======  ===============  ========================  ======================  ==================
lobby    same (median)    different (median / p99)  true-match rate         false-match rate
=======  ===============  ========================  ======================  ==================
a_lobby  0.75             0.20 / 0.51               0.997 (4212 / 4223)     0.010 (71 / 7150)
b_lobby  0.40             0.16 / 0.44               0.729 (3202 / 4393)     0.004 (35 / 9694)
=======  ===============  ========================  ======================  ==================

In the bright A-lobby the robot almost always knows whom it greeted and now and then takes
someone it never greeted for a person it did; in the backlit B-lobby the
features of one person vary so much that about a quarter of the tokens of greeted people go
unrecognised, while the moving average still tracks most (raw pairs 1-10 s apart clear 0.6 only
15% of the time there). Lower thresholds trade one error for the other (0.55: A 1.000 / 0.045,
B 0.884 / 0.016; 0.65: A 0.996 / 0.004, B 0.421 / 0.000; 16-episode replays). Other feature
sizes D change the similarities: recalibrate ``match_threshold`` with them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lobby_sim.config import SelfMemoryConfig
from lobby_sim.snapshot import CLASS_PERSON


@dataclass
class MemoryEntry:
    """One addressed person as the robot remembers them.

    Attributes:
        feature: (D,) float32 unit-norm appearance feature.
        addressed_time: when the robot last started an action addressing them [s].
        last_seen: when a token last matched (or the addressing time) [s].
    """

    feature: np.ndarray
    addressed_time: float
    last_seen: float


def _unit(features: np.ndarray) -> np.ndarray:
    """Rows of ``features`` scaled to unit norm, (k, D) float32 (zero rows stay zero)."""
    f = np.asarray(features, np.float32).reshape(len(features), -1)
    norm = np.sqrt(np.einsum("ij,ij->i", f, f))
    return f / np.maximum(norm, 1e-6)[:, None]


def greedy_match(similarity: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """One-to-one (row, column) pairs at or above ``threshold``, best similarity first.

    Ties are broken by the lower row, then the lower column, so equal inputs give equal pairs.

    Args:
        similarity: (rows, columns) cosine similarities.
        threshold: least similarity of a pair.
    """
    if similarity.size == 0:
        return []
    rows, cols = similarity.shape
    order = np.argsort(-similarity, axis=None, kind="stable")
    used_r, used_c = np.zeros(rows, bool), np.zeros(cols, bool)
    pairs = []
    for flat in order.tolist():
        r, c = divmod(flat, cols)
        if similarity[r, c] < threshold:
            break
        if used_r[r] or used_c[c]:
            continue
        used_r[r] = used_c[c] = True
        pairs.append((r, c))
        if len(pairs) == min(rows, cols):
            break
    return pairs


class SelfMemory:
    """The robot's memory of whom it addressed (see the module docstring).

    Args:
        cfg: the memory's parameters (a scenario's ``self_memory`` section).
        max_tokens: token slots per frame M.
    """

    def __init__(self, cfg: SelfMemoryConfig, max_tokens: int) -> None:
        if not isinstance(max_tokens, int) or max_tokens < 1:
            raise ValueError(f"max_tokens: expected a positive integer, got {max_tokens!r}")
        self.cfg = cfg
        self.max_tokens = max_tokens
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.entries: list[MemoryEntry] = []
        self.last_start: float | None = None

    def _recency(self, now: float, then: float) -> float:
        return math.exp(-max(now - then, 0.0) / self.cfg.tau)

    def start_action(self, target_features: np.ndarray, now: float) -> None:
        """Note that the robot started an action at ``now`` addressing these tokens.

        A target that matches an entry (the same greedy rule as :meth:`observe`) renews it; the
        others become new entries. An action without targets only renews the robot's recency.

        Args:
            target_features: (k, D) features of the target tokens (k may be 0).
            now: the action's start time [s].
        """
        self.last_start = float(now)
        if len(target_features) == 0:
            return
        feats = _unit(target_features)
        matched = dict(self._match(feats))
        a = self.cfg.ema
        for i, f in enumerate(feats):
            j = matched.get(i)
            if j is None:
                self.entries.append(MemoryEntry(f.copy(), float(now), float(now)))
                continue
            e = self.entries[j]
            e.feature = _unit(((1.0 - a) * e.feature + a * f)[None])[0]
            e.addressed_time = e.last_seen = float(now)

    def _match(self, feats: np.ndarray) -> list[tuple[int, int]]:
        """Greedy pairs (row of ``feats``, entry index) above the threshold."""
        if not self.entries or len(feats) == 0:
            return []
        bank = np.stack([e.feature for e in self.entries])
        return greedy_match(feats @ bank.T, self.cfg.match_threshold)

    def observe(self, features: np.ndarray, classes: np.ndarray, mask: np.ndarray, now: float,
                busy: bool) -> tuple[np.ndarray, np.ndarray]:
        """Match one frame against the memory, refresh matched entries, forget stale ones.

        Args:
            features: (M, D) token features.
            classes: (M,) class ids (only :data:`~lobby_sim.snapshot.CLASS_PERSON` tokens match).
            mask: (M,) 1 = valid token.
            now: the frame's time [s].
            busy: whether the robot is executing an action.

        Returns:
            ``(addressed, robot)``: (M, 2) float32 ``[match score, recency]`` per slot and
            (2,) float32 ``[busy, recency of the last action start]``.
        """
        m = self.max_tokens
        if len(features) != m or len(classes) != m or len(mask) != m:
            raise ValueError(f"features/classes/mask: expected {m} token slots, got "
                             f"{len(features)}/{len(classes)}/{len(mask)}")
        out = np.zeros((m, 2), np.float32)
        slots = np.flatnonzero((np.asarray(mask) != 0) & (np.asarray(classes) == CLASS_PERSON))
        feats = _unit(np.asarray(features)[slots]) if slots.size else np.zeros((0, 1), np.float32)
        sim = (feats @ np.stack([e.feature for e in self.entries]).T
               if self.entries and slots.size else np.zeros((slots.size, 0), np.float32))
        a = self.cfg.ema
        for r, j in greedy_match(sim, self.cfg.match_threshold):
            e = self.entries[j]
            out[slots[r]] = (min(float(sim[r, j]), 1.0), self._recency(now, e.addressed_time))
            e.feature = _unit(((1.0 - a) * e.feature + a * feats[r])[None])[0]
            e.last_seen = float(now)
        self.entries = [e for e in self.entries if now - e.last_seen <= self.cfg.forget_after]
        start = 0.0 if self.last_start is None else self._recency(now, self.last_start)
        return out, np.array([1.0 if busy else 0.0, start], np.float32)
