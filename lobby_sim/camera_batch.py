"""The camera over many lobbies at once: :func:`look_many`, the batched :meth:`Camera.look`.

A vector env steps B lobbies; looking at them one by one pays numpy's per-call cost B times for
arrays of a few tens of rows. Here every lobby's persons and objects are concatenated into one
set of rows (lobby by lobby: its persons, then its objects, as in a :class:`CameraView`) and
projected, tested against obstacles and against nearer people in one pass.

The arithmetic per element is the same as :meth:`Camera.look`'s (the same functions, with the
camera pose given per row), so lobby b's rows equal ``camera.look(snaps[b])`` exactly;
``tests/lobby_sim/test_tokens_batch.py`` checks it bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lobby_sim.camera import (
    OCCLUDER_DEPTH_MARGIN,
    WAIST_HEIGHT_SHARE,
    Camera,
    RowMeasures,
    person_extent,
    ray_candidates,
)
from lobby_sim.snapshot import CLASS_PERSON, CLASS_PHONE, WorldSnapshot

_OCCLUSION_PAIRS = 8192
"""Target-occluder pairs per chunk of :func:`person_occlusion_many`."""


@dataclass(frozen=True)
class BatchView(RowMeasures):
    """What the camera sees in B snapshots, as R rows with :class:`RowMeasures`' measures.

    The rows are lobby 0's persons, its objects, lobby 1's persons, and so on: lobby b's rows
    are what ``camera.look(snaps[b])`` gives.

    Attributes:
        start: (B + 1,) first row of each lobby; lobby b is rows ``start[b]:start[b + 1]``.
        num_persons: (B,) persons per lobby (its first rows).
        lobby: (R,) the lobby of each row.
        is_person: (R,) bool.
        owner_rows: (R,) global row of the person (a person's own row; for an object its
            owner's, -1 where the owner is absent).
        classes: (R,) true class (persons ``CLASS_PERSON``, objects their ``obj_class``).
        ids: (R,) the ``ped_ids`` of the row's person (for objects the owner's; -1 if absent).
        person_index: (R,) of a person row, its index among every lobby's persons (their
            snapshot fields concatenated lobby by lobby); meaningless for object rows.
    """

    start: np.ndarray
    num_persons: np.ndarray
    lobby: np.ndarray
    is_person: np.ndarray
    owner_rows: np.ndarray
    classes: np.ndarray
    ids: np.ndarray
    person_index: np.ndarray


def look_many(camera: Camera, snaps: Sequence[WorldSnapshot]) -> BatchView:
    """:meth:`Camera.look` of every snapshot, in one set of rows.

    Args:
        camera: the camera (one scenario's; every lobby shares its obstacles and optics).
        snaps: B snapshots; each has its own camera pose (``robot_position``,
            ``robot_head_yaw``).

    Returns:
        The :class:`BatchView`.
    """
    b = len(snaps)
    p = np.array([s.num_pedestrians for s in snaps], np.int64)
    o = np.array([s.obj_class.shape[0] for s in snaps], np.int64)
    start = np.zeros(b + 1, np.int64)
    np.cumsum(p + o, out=start[1:])
    n = int(start[-1])
    lobby = np.repeat(np.arange(b), p + o)
    is_person = (np.arange(n) - start[lobby]) < p[lobby]
    is_object = ~is_person
    person_index = np.cumsum(is_person) - 1

    heights = _concat([s.heights for s in snaps], np.float64)
    top, pw = person_extent(heights, _concat([s.sitting for s in snaps], bool))
    pts = np.empty((n, 2))
    zb = np.zeros(n)
    zt = np.empty(n)
    w = np.empty(n)
    pts[is_person] = _concat([s.positions.reshape(-1, 2) for s in snaps], np.float64, (0, 2))
    zt[is_person] = top
    w[is_person] = pw
    ids = np.full(n, -1, np.int64)
    ids[is_person] = _concat([s.ped_ids for s in snaps], np.int64)
    owner_rows = np.arange(n)
    classes = np.full(n, CLASS_PERSON, np.int64)
    if o.any():
        # A dict per lobby beats sort + searchsorted for tens of people (numpy's per-call cost).
        owners: list[int] = []
        for k, s in enumerate(snaps):
            if o[k]:
                first = int(start[k])
                row_of = {pid: first + r for r, pid in enumerate(s.ped_ids.tolist())}
                owners.extend(row_of.get(pid, -1) for pid in s.obj_owner.tolist())
        obj_rows = np.array(owners, np.int64)
        owner_rows[is_object] = obj_rows
        size = _concat([s.obj_size.reshape(-1, 2) for s in snaps], np.float64, (0, 2))
        obj_z = _concat([s.obj_z for s in snaps], np.float64)
        half_h = 0.5 * size[:, 1]
        pts[is_object] = _concat([s.obj_positions.reshape(-1, 2) for s in snaps], np.float64,
                                   (0, 2))
        zb[is_object] = obj_z - half_h
        zt[is_object] = obj_z + half_h
        w[is_object] = size[:, 0]
        obj_class = _concat([s.obj_class for s in snaps], np.int64)
        classes[is_object] = obj_class
        ids[is_object] = np.where(obj_rows >= 0, ids[np.maximum(obj_rows, 0)], -1)

    # The camera pose per row; cos / sin through math, as Camera.look computes them.
    cam = np.array([s.robot_position for s in snaps], np.float64).reshape(b, 2)
    yaw = [float(s.robot_head_yaw) for s in snaps]
    cos = np.array([math.cos(y) for y in yaw])[lobby]
    sin = np.array([math.sin(y) for y in yaw])[lobby]
    pos = cam[lobby]
    boxes, depth, dist, bearing, in_view, frac = camera.geometry(pts, zb, zt, w, pos, cos, sin)

    if o.any():
        # Objects of absent owners and phones that are down (pocket, bag) are not seen.
        seen = obj_rows >= 0
        is_phone = obj_class == CLASS_PHONE
        if is_phone.any() and heights.size:
            # Absent owners (-1) read some person's fields; their objects are unseen anyway.
            owner = np.maximum(person_index[np.maximum(obj_rows, 0)], 0)
            raised = _concat([s.phone_raised for s in snaps], bool)
            waist = WAIST_HEIGHT_SHARE * heights[owner]
            up = raised[owner] & (obj_z > waist)
            seen &= ~is_phone | up
        in_view[is_object] &= seen

    obst = np.ones(n)
    if camera.obstacles and in_view.any():
        extents = [camera.obstacle_extent(cam[k]) for k in range(b)]
        centre, half, near = (np.stack([e[j] for e in extents])[lobby][:, None, :]
                              for j in range(3))
        rays = ray_candidates(bearing, dist, w, centre, half, near)
        for i in np.flatnonzero(rays.any(axis=1) & in_view):
            obst[i] = camera.ray_visibility(cam[lobby[i]], pts[i], dist[i], zb[i], zt[i], w[i],
                                            rays[i])
    occ = person_occlusion_many(boxes, depth, lobby, in_view & is_person, in_view, b)
    vis = np.where(in_view, frac * obst * (1.0 - occ), 0.0)
    return BatchView(
        start=start, num_persons=p, lobby=lobby, is_person=is_person, owner_rows=owner_rows,
        classes=classes, ids=ids, person_index=person_index, boxes=boxes, depth=depth,
        distance=dist, bearing=bearing,
        in_view=in_view, image_fraction=frac, obstacle_visibility=obst, person_occlusion=occ,
        visibility=vis,
    )


def person_occlusion_many(
    boxes: np.ndarray,
    depth: np.ndarray,
    lobby: np.ndarray,
    occluders: np.ndarray,
    targets: np.ndarray,
    num_lobbies: int,
) -> np.ndarray:
    """:meth:`Camera.person_occlusion` within each lobby, for rows of many lobbies.

    Each target row is tested against the occluders of its own lobby only, in row order, as a
    (targets, most occluders in a lobby) table; the padding entries multiply the product by
    exactly 1, so each lobby's result equals the single-lobby one.

    Args:
        boxes: (R, 4) normalised boxes (clipped to the image).
        depth: (R,) depth along the optical axis [m].
        lobby: (R,) lobby of each row, non-decreasing.
        occluders: (R,) bool: rows that can hide others (people in view).
        targets: (R,) bool: rows to compute; others get 0.
        num_lobbies: B.

    Returns:
        (R,) occluded share in [0, 1].
    """
    out = np.zeros(boxes.shape[0])
    occ = np.flatnonzero(occluders)
    tgt = np.flatnonzero(targets)
    if occ.size == 0 or tgt.size == 0:
        return out
    occ_lobby = lobby[occ]
    counts = np.bincount(occ_lobby, minlength=num_lobbies)
    first = np.cumsum(counts) - counts
    table = np.full((num_lobbies, int(counts.max())), -1, np.int64)
    table[occ_lobby, np.arange(occ.size) - first[occ_lobby]] = occ
    # The box corners as separate planes: (targets, occluders) gathers stay contiguous. In
    # chunks of about _OCCLUSION_PAIRS pairs, so that a crowded batch's tables stay in cache.
    x1, y1, x2, y2 = (np.ascontiguousarray(boxes[:, j]) for j in range(4))
    chunk = max(1, _OCCLUSION_PAIRS // table.shape[1])
    for c in range(0, tgt.size, chunk):
        t = tgt[c:c + chunk]
        idx = table[lobby[t]]
        real = idx >= 0
        # Padding points at the target itself: a finite box, cancelled by ``real`` below.
        idx = np.where(real, idx, t[:, None])
        ex = np.minimum(x2[t][:, None], x2[idx])
        ex -= np.maximum(x1[t][:, None], x1[idx])
        np.maximum(ex, 0.0, out=ex)
        ey = np.minimum(y2[t][:, None], y2[idx])
        ey -= np.maximum(y1[t][:, None], y1[idx])
        np.maximum(ey, 0.0, out=ey)
        inter = ex * ey
        area = np.maximum((x2[t] - x1[t]) * (y2[t] - y1[t]), 1e-12)
        nearer = (depth[idx] < (depth[t] - OCCLUDER_DEPTH_MARGIN)[:, None]) & real
        inter /= area[:, None]
        np.minimum(inter, 1.0, out=inter)
        inter *= nearer
        out[t] = 1.0 - np.multiply.reduce(1.0 - inter, axis=1)
    return out


def _concat(parts: list[np.ndarray], dtype: type | np.dtype,
            empty_shape: tuple[int, ...] = (0,)) -> np.ndarray:
    """``np.concatenate`` of per-lobby arrays as ``dtype``; an empty array when there are none."""
    if not parts:
        return np.zeros(empty_shape, dtype)
    return np.concatenate(parts).astype(dtype, copy=False)
