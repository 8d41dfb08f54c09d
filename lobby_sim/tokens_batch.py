"""The visual-token sensor over many lobbies at once: :func:`observe_many`.

``observe_many(sensor, snaps, rngs)[b]`` equals ``sensor.observe(snaps[b], rngs[b])`` bit for bit
and leaves each generator in the same state: every lobby draws from its own generator in
:meth:`VisualTokenSensor.observe`'s order (clutter count, detection uniforms, box jitter, feature
noise), and the work between the draws runs through the same stages
(``_detectable`` ... ``_backbone``) on all lobbies' rows at once. Only the backbone's matrix
products stay per lobby (BLAS picks its kernel by the row count, and another kernel rounds
differently). ``tests/lobby_sim/test_tokens_batch.py`` checks the equality.

Why: a vector env of B lobbies observing them one by one pays numpy's per-call cost B times on
arrays of a few tens of rows; ``lobby-sim bench sensor`` measures both paths.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from lobby_sim.camera_batch import BatchView, look_many
from lobby_sim.snapshot import CLASS_PERSON, CLASS_TIE, WorldSnapshot
from lobby_sim.tokens import LATENT_DIM, PersonFields, TokenFrame, VisualTokenSensor


def _people(snaps: Sequence[WorldSnapshot]) -> PersonFields:
    """Every lobby's persons' fields, concatenated lobby by lobby."""
    return PersonFields(**{f.name: np.concatenate([getattr(s, f.name) for s in snaps])
                           for f in dataclasses.fields(PersonFields)})


def observe_many(sensor: VisualTokenSensor, snaps: Sequence[WorldSnapshot],
                 rngs: Sequence[np.random.Generator]) -> list[TokenFrame]:
    """:meth:`VisualTokenSensor.observe` of each (snapshot, generator) pair, in one pass.

    Args:
        sensor: the sensor of the scenario every lobby runs.
        snaps: B world states.
        rngs: B generators, each lobby's own sensor noise stream.

    Returns:
        B :class:`TokenFrame`; their arrays are views of one batch allocation per field.

    Raises:
        ValueError: ``rngs`` is not as long as ``snaps``.
    """
    b = len(snaps)
    if len(rngs) != b:
        raise ValueError(f"rngs: expected one generator per snapshot ({b}), got {len(rngs)}")
    if b == 0:
        return []
    view = look_many(sensor.camera, snaps)
    vis = view.visibility
    cand = np.flatnonzero(sensor._detectable(vis, view.owner_rows, ~view.is_person))
    n_c = np.bincount(view.lobby[cand], minlength=b)

    # Each lobby's first two draws: its clutter count, then uniforms for its candidates and its
    # clutter (in that order, in one array, as observe() draws them).
    k_fp = np.array([int(rng.poisson(sensor._fp_rate)) for rng in rngs], np.int64)
    u = np.concatenate([rng.random((int(n_c[k] + k_fp[k]), 5)) for k, rng in enumerate(rngs)])
    u_lobby, u_local = _lobby_rows(n_c + k_fp)
    u_cand = u_local < n_c[u_lobby]
    uc, uf = u[u_cand], u[~u_cand]

    hit = sensor._detected(view.boxes[cand], vis[cand], uc[:, 0])
    det = cand[hit]
    n_d = np.bincount(view.lobby[det], minlength=b)
    r = n_d + k_fp
    # The detections, lobby by lobby: its detections, then its clutter (observe()'s order).
    d_lobby, d_local = _lobby_rows(r)
    d_true = d_local < n_d[d_lobby]
    classes = np.full(d_lobby.size, CLASS_PERSON, np.int64)
    boxes = np.empty((d_lobby.size, 4))
    boxes[d_true] = view.boxes[det]
    det_obj = ~view.is_person[det]
    if det_obj.any():
        labels = classes[d_true]
        labels[det_obj] = sensor._labelled(view.classes[det[det_obj]], uc[hit][det_obj])
        classes[d_true] = labels
    if uf.shape[0]:
        classes[~d_true], boxes[~d_true] = sensor._clutter(uf)
    # A lobby with nothing detected returns before its jitter draw in observe(): so here.
    normal = [rng.standard_normal((int(r[k]), 2, 2)) for k, rng in enumerate(rngs) if r[k]]
    lo, hi = sensor._jittered(boxes, np.concatenate(normal) if normal else np.zeros((0, 2, 2)))

    # Top-M per lobby: persons first, then larger boxes (lexsort is stable, as observe()'s).
    ext = hi - lo
    order = np.lexsort((-(ext[:, 0] * ext[:, 1]), classes != CLASS_PERSON, d_lobby))
    # Sorted by lobby, position i of ``order`` is rank d_local[i] within its lobby.
    order = order[d_local < sensor.max_tokens]
    s_lobby = d_lobby[order]
    m = np.bincount(s_lobby, minlength=b)
    slot = _lobby_rows(m)[1]
    true = d_true[order]
    det_row = np.full(d_lobby.size, -1, np.int64)
    det_row[d_true] = det
    rows = det_row[order[true]]  # view rows of the real detections kept, in slot order
    cls = classes[order]

    zt = _latents(sensor, snaps, view, rows)
    sigma = sensor._sigma(true, view.distance[rows], vis[rows])
    q = np.empty((order.size, sensor.noise_dim), np.float32)
    first = np.cumsum(m) - m
    kept = [k for k in range(b) if m[k]]  # a lobby with nothing kept draws no feature noise
    segments = tuple((int(first[k]), int(first[k] + m[k])) for k in kept)
    for k, (a, e) in zip(kept, segments):
        rngs[k].random(out=q[a:e], dtype=np.float32)
    f = sensor._backbone(zt, true, cls, sigma, q, segments)
    return _frames(sensor, b, s_lobby, slot, true, f, lo[order], hi[order], cls,
                   view.ids[rows], view.is_person[rows], view.distance[rows])


def _lobby_rows(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For rows grouped lobby by lobby, ``counts[k]`` rows each: (lobby, index within it)."""
    lobby = np.repeat(np.arange(counts.size), counts)
    first = np.cumsum(counts) - counts
    return lobby, np.arange(lobby.size) - first[lobby]


def _latents(sensor: VisualTokenSensor, snaps: Sequence[WorldSnapshot], view: BatchView,
             rows: np.ndarray) -> np.ndarray:
    """(t, LATENT_DIM) float32 latents of the kept real detections (view ``rows``)."""
    zt = np.empty((rows.size, LATENT_DIM), np.float32)
    if rows.size == 0:
        return zt
    person_rows = np.flatnonzero(view.is_person)
    people = _people(snaps)
    person_index = view.person_index
    person = view.is_person[rows]
    if person.any():
        tie_owners = view.owner_rows[~view.is_person & (view.classes == CLASS_TIE)]
        has_tie = np.zeros(view.lobby.size, bool)
        has_tie[tie_owners[tie_owners >= 0]] = True
        z = sensor.person_latents(people, view.bearing[person_rows], has_tie[person_rows])
        zt[person] = z[person_index[rows[person]]]
    if not person.all():
        orow = rows[~person]
        owner = person_index[view.owner_rows[orow]]
        zt[~person] = sensor._object_latents(view.classes[orow], people.appearance[owner])
    return zt


def _frames(sensor: VisualTokenSensor, b: int, lobby: np.ndarray, slot: np.ndarray,
            true: np.ndarray, features: np.ndarray, lo: np.ndarray, hi: np.ndarray,
            classes: np.ndarray, ids: np.ndarray, person: np.ndarray,
            distance: np.ndarray) -> list[TokenFrame]:
    """B frames from the kept slots, as views of one (B, M, ...) array per field.

    ``lobby`` and ``slot`` say where each kept slot goes; ``ids``, ``person`` and ``distance``
    are given for the true slots only.
    """
    mt, d = sensor.max_tokens, sensor.feature_dim
    feats = np.zeros((b, mt, d), np.float32)
    boxes = np.zeros((b, mt, 4), np.float32)
    cls = np.zeros((b, mt), np.int64)
    mask = np.zeros((b, mt), np.int8)
    person_ids = np.full((b, mt), -1, np.int64)
    owner_ids = np.full((b, mt), -1, np.int64)
    false_positive = np.zeros((b, mt), bool)
    distances = np.zeros((b, mt), np.float32)
    feats[lobby, slot] = features
    boxes[lobby, slot, :2] = lo
    boxes[lobby, slot, 2:] = hi
    cls[lobby, slot] = classes
    mask[lobby, slot] = 1
    false_positive[lobby, slot] = ~true
    tl, ts = lobby[true], slot[true]
    owner_ids[tl, ts] = ids
    person_ids[tl, ts] = np.where(person, ids, -1)
    distances[tl, ts] = distance
    return [TokenFrame(features=feats[k], boxes=boxes[k], classes=cls[k], mask=mask[k],
                       person_ids=person_ids[k], owner_ids=owner_ids[k],
                       false_positive=false_positive[k], distances=distances[k])
            for k in range(b)]
