"""Pinhole camera on the robot head: projection, field of view, range and occlusion.

The camera sits at ``RobotConfig.camera_height`` above the robot base and looks horizontally along
the head yaw (``WorldSnapshot.robot_head_yaw``); it has no pitch or roll, so the horizon is the
image's middle row. Everything it sees is an *upright billboard*: a person is a box from the floor
to its height about 0.5 m wide, a carried object a box at its own height and size, each facing the
camera at its ground position.

Image coordinates are normalised: x from the left edge (0) to the right edge (1), y from the top
(0) to the bottom (1). The focal length is ``f = (W / 2) / tan(hfov / 2)`` [px]; pixels are square.

Occlusion has two sources:

* static obstacles with ``blocks_sight``: a static ``pymunk.Space`` of the lobby obstacles is built
  once; rays from the camera to sample points across an object (left / centre / right) are cast
  with ``Space.segment_query`` (all hits, not just the first: a low desk in front of a pillar must
  not hide that the pillar is there). A numpy pre-test on bearings skips the rays that cannot
  meet an obstacle, which is nearly all of them. An obstacle lower than the line of sight hides
  only the part of the object below the sight line over its top (a 1.1 m desk hides a person's
  legs), a tall one hides everything behind it;
* nearer people: the image-space overlap of nearer person boxes (a person's own body hides a
  backpack when they face the camera, because the backpack is behind them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pymunk

from lobby_sim.config import Obstacle, ScenarioConfig
from lobby_sim.snapshot import CLASS_PHONE, WorldSnapshot

PERSON_WIDTH = 0.5
"""Width of an adult's upright box [m] (shoulders and arms); scaled with height for children."""

SITTING_HEIGHT_SHARE = 0.72
"""Top of a seated person's box as a share of their standing height."""

WAIST_HEIGHT_SHARE = 0.5
"""Waist height as a share of standing height: a phone below it is in a pocket, unseen."""

NEAR_CLIP = 0.1
"""Nearest depth the camera can image [m]; anything closer is treated as behind it."""

MIN_IMAGE_FRACTION = 0.3
"""An object whose box is less than this share inside the image is not in view."""

OCCLUDER_DEPTH_MARGIN = 0.08
"""A person hides an object only when nearer by more than this [m]; avoids side-by-side
people hiding each other through depth noise of a few centimetres."""

SAMPLE_OFFSETS = np.array([-0.4, 0.0, 0.4])
"""Where the occlusion rays hit an object, as shares of its width across the line of sight."""

_SIGHT_CATEGORY = 0b1


class Projection(NamedTuple):
    """Result of :meth:`Camera.project`.

    Attributes:
        boxes: (n, 4) normalised (x1, y1, x2, y2), clipped to the image.
        depth: (n,) distance along the optical axis [m] (negative behind the camera).
        in_view: (n,) bool: in front, within range and at least ``MIN_IMAGE_FRACTION`` in the image.
    """

    boxes: np.ndarray
    depth: np.ndarray
    in_view: np.ndarray


@dataclass(frozen=True)
class RowMeasures:
    """What the camera measures of upright objects, one row per person or carried object.

    Attributes:
        boxes: (R, 4) normalised (x1, y1, x2, y2) clipped to the image (where in view).
        depth: (R,) distance along the optical axis [m].
        distance: (R,) ground-plane distance from the camera [m].
        bearing: (R,) world-frame direction from the camera to the object [rad].
        in_view: (R,) bool: in front, within range, mostly inside the image.
        image_fraction: (R,) share of the unclipped box inside the image, in [0, 1].
        obstacle_visibility: (R,) share not hidden by static obstacles, in [0, 1].
        person_occlusion: (R,) share of the box hidden by nearer people, in [0, 1].
        visibility: (R,) overall visible share: image fraction x obstacle visibility x
            (1 - person occlusion); 0 where not in view (and for phones that are not raised).
    """

    boxes: np.ndarray
    depth: np.ndarray
    distance: np.ndarray
    bearing: np.ndarray
    in_view: np.ndarray
    image_fraction: np.ndarray
    obstacle_visibility: np.ndarray
    person_occlusion: np.ndarray
    visibility: np.ndarray


@dataclass(frozen=True)
class CameraView(RowMeasures):
    """What the camera sees in one snapshot: persons first (P rows), then carried objects (O rows).

    The R = P + O rows' measures are :class:`RowMeasures`'.

    Attributes:
        num_persons: P; rows ``[:P]`` are ``snap`` pedestrians in order, rows ``[P:]`` objects.
        position: (2,) camera position on the floor plan [m].
        yaw: camera direction [rad].
        owner_rows: (P + O,) row of the person in ``snap`` arrays (a person's own row; -1 for an
            object whose owner is absent).
    """

    num_persons: int
    position: np.ndarray
    yaw: float
    owner_rows: np.ndarray


def person_extent(heights: np.ndarray, sitting: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Top [m] and width [m] of person boxes (the bottom is the floor).

    Args:
        heights: (P,) standing heights [m].
        sitting: (P,) bool.

    Returns:
        (top, width), each (P,).
    """
    top = np.where(sitting, SITTING_HEIGHT_SHARE * heights, heights)
    width = PERSON_WIDTH * np.clip(heights / 1.75, 0.6, 1.1)
    return top, width


class Camera:
    """The robot's head camera for one scenario.

    Args:
        cfg: the scenario; uses ``sensor`` (image size, FOV, range, light), ``robot.camera_height``
            and ``robot.position`` / ``robot.yaw`` (the default pose), and ``lobby.obstacles``.

    Attributes:
        image_width: image width [px].
        image_height: image height [px].
        hfov: horizontal field of view [rad].
        focal_px: focal length [px].
        max_range: detection range [m].
        camera_height: camera height above the floor [m].
        light: scene brightness of the scenario in (0, 1] (for renderers).
        backlit: whether the scenario is backlit (for renderers).
        all_obstacles: every lobby obstacle (for renderers).
        obstacles: the sight-blocking ones, in the occlusion space.
        space: the static ``pymunk.Space`` of the sight-blocking obstacles' footprints.
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        s = cfg.sensor
        self.image_width = int(s.image_width)
        self.image_height = int(s.image_height)
        self.hfov = math.radians(s.hfov_deg)
        self.focal_px = (self.image_width / 2.0) / math.tan(self.hfov / 2.0)
        self.max_range = float(s.max_range)
        self.camera_height = float(cfg.robot.camera_height)
        self.default_position = np.asarray(cfg.robot.position, dtype=np.float64)
        self.default_yaw = float(cfg.robot.yaw)
        self.light = float(s.light)
        self.backlit = bool(s.backlit)
        # Normalised focal lengths: image x per unit of (lateral / depth), y per (height / depth).
        self._fx = self.focal_px / self.image_width
        self._fy = self.focal_px / self.image_height

        self.all_obstacles: tuple[Obstacle, ...] = tuple(cfg.lobby.obstacles)
        self.obstacles: tuple[Obstacle, ...] = tuple(o for o in self.all_obstacles
                                                      if o.blocks_sight)
        self._heights = np.array([o.height for o in self.obstacles], dtype=np.float64)
        self.space = pymunk.Space()
        self._filter = pymunk.ShapeFilter(categories=_SIGHT_CATEGORY, mask=_SIGHT_CATEGORY)
        self._shape_index: dict[pymunk.Shape, int] = {}
        for k, o in enumerate(self.obstacles):
            shape = _obstacle_shape(self.space.static_body, o)
            shape.filter = self._filter
            self.space.add(shape)
            self._shape_index[shape] = k
        # Angular extents of the obstacles seen from a camera position, cached per position
        # (the robot base does not move, so this is computed once per episode in practice).
        self._extent_key: tuple[float, float] | None = None
        self._extent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # ----------------------------------------------------------------------------------------
    # Projection

    def project(
        self,
        points_xy: np.ndarray,
        z_bottom: np.ndarray | float,
        z_top: np.ndarray | float,
        width: np.ndarray | float,
        *,
        position: np.ndarray | None = None,
        yaw: float | None = None,
        clip: bool = True,
    ) -> Projection:
        """Project upright objects into the image.

        Args:
            points_xy: (n, 2) ground positions [m].
            z_bottom: (n,) or scalar bottom heights [m].
            z_top: (n,) or scalar top heights [m].
            width: (n,) or scalar widths [m].
            position: (2,) camera position [m]; default the robot base of the config.
            yaw: camera yaw [rad]; default the robot base yaw of the config.
            clip: clip the boxes to the image; ``False`` gives the raw boxes (which may extend
                past the edges, and are meaningless where ``depth <= NEAR_CLIP``).

        Returns:
            A :class:`Projection` (boxes, depth, in_view).
        """
        pos = self.default_position if position is None else np.asarray(position, np.float64)
        yaw = self.default_yaw if yaw is None else float(yaw)
        g = self.geometry(np.asarray(points_xy, np.float64).reshape(-1, 2), z_bottom, z_top,
                           width, pos, math.cos(yaw), math.sin(yaw), clip=clip)
        return Projection(g[0], g[1], g[4])

    def geometry(
        self,
        pts: np.ndarray,
        z_bottom: np.ndarray | float,
        z_top: np.ndarray | float,
        width: np.ndarray | float,
        pos: np.ndarray,
        c: np.ndarray | float,
        s: np.ndarray | float,
        clip: bool = True,
    ) -> tuple[np.ndarray, ...]:
        """Boxes, depth, distance, bearing, in_view and image fraction of upright objects.

        The camera pose is ``pos`` ((2,), or (n, 2) per row) looking along the yaw whose cosine
        and sine are ``c`` and ``s`` (scalars, or (n,) per row: the batched sensor projects many
        lobbies' objects in one call, with the same arithmetic per element).
        """
        rel = pts - pos
        depth = rel[:, 0] * c + rel[:, 1] * s
        # Right-hand lateral axis (forward rotated by -90 deg): image x grows to the right.
        lateral = rel[:, 0] * s - rel[:, 1] * c
        dist = np.hypot(rel[:, 0], rel[:, 1])
        front = depth > NEAR_CLIP
        inv = self._fx / np.where(front, depth, 1.0)
        half = 0.5 * np.asarray(width, np.float64) * inv
        xc = 0.5 + lateral * inv
        invy = inv * (self._fy / self._fx)
        raw = np.empty((pts.shape[0], 4))
        raw[:, 0] = xc - half
        raw[:, 2] = xc + half
        raw[:, 1] = 0.5 - (np.asarray(z_top, np.float64) - self.camera_height) * invy
        raw[:, 3] = 0.5 - (np.asarray(z_bottom, np.float64) - self.camera_height) * invy
        boxes = np.minimum(np.maximum(raw, 0.0), 1.0)
        area_raw = (raw[:, 2] - raw[:, 0]) * (raw[:, 3] - raw[:, 1])
        area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        frac = np.where(front & (area_raw > 0), area / np.maximum(area_raw, 1e-12), 0.0)
        in_view = front & (dist <= self.max_range) & (frac >= MIN_IMAGE_FRACTION)
        bearing = np.arctan2(rel[:, 1], rel[:, 0])
        return boxes if clip else raw, depth, dist, bearing, in_view, frac

    # ----------------------------------------------------------------------------------------
    # Occlusion

    def obstacle_visibility(
        self,
        points_xy: np.ndarray,
        z_bottom: np.ndarray | float,
        z_top: np.ndarray | float,
        width: np.ndarray | float,
        *,
        position: np.ndarray | None = None,
        candidates: np.ndarray | None = None,
    ) -> np.ndarray:
        """Share of each upright object not hidden by sight-blocking static obstacles.

        Rays go from the camera to ``len(SAMPLE_OFFSETS)`` points across the object; along each,
        the object part below the sight line over every obstacle the ray crosses is hidden. The
        result is the mean visible vertical share over the rays.

        Args:
            points_xy: (n, 2) ground positions [m].
            z_bottom: (n,) or scalar bottom heights [m].
            z_top: (n,) or scalar top heights [m].
            width: (n,) or scalar widths [m].
            position: (2,) camera position [m]; default the robot base of the config.
            candidates: (n,) bool, only these are tested (the rest get 1.0); default all.

        Returns:
            (n,) visibility in [0, 1].
        """
        pts = np.asarray(points_xy, np.float64).reshape(-1, 2)
        n = pts.shape[0]
        pos = self.default_position if position is None else np.asarray(position, np.float64)
        zb = np.broadcast_to(np.asarray(z_bottom, np.float64), (n,))
        zt = np.broadcast_to(np.asarray(z_top, np.float64), (n,))
        w = np.broadcast_to(np.asarray(width, np.float64), (n,))
        vis = np.ones(n)
        if not self.obstacles or n == 0:
            return vis
        rel = pts - pos
        dist = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.arctan2(rel[:, 1], rel[:, 0])
        rays = ray_candidates(bearing, dist, w, *self.obstacle_extent(pos))
        rows = rays.any(axis=1)
        if candidates is not None:
            rows &= candidates
        for i in np.flatnonzero(rows):
            vis[i] = self.ray_visibility(pos, pts[i], dist[i], zb[i], zt[i], w[i], rays[i])
        return vis

    def obstacle_extent(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each sight-blocking obstacle as seen from ``pos`` (cached for the last position).

        Returns:
            (centre, half, near), each (K,): the bearing of its centre [rad], its angular
            half-width [rad] and its nearest distance [m].
        """
        key = (float(pos[0]), float(pos[1]))
        if self._extent_key == key and self._extent is not None:
            return self._extent
        centre, half, near = [], [], []
        for o in self.obstacles:
            ox, oy = o.center[0] - key[0], o.center[1] - key[1]
            th = math.atan2(oy, ox)
            if o.shape == "circle":
                r = o.size[0]
                d = math.hypot(ox, oy)
                a = math.asin(min(1.0, r / d)) if d > r else math.pi
                centre.append(th)
                half.append(a)
                near.append(max(0.0, d - r))
            else:
                hw, hd = 0.5 * o.size[0], 0.5 * o.size[1]
                corners = [(ox + sx * hw, oy + sy * hd) for sx in (-1, 1) for sy in (-1, 1)]
                inside = abs(ox) <= hw and abs(oy) <= hd
                a = max(abs((math.atan2(cy, cx) - th + math.pi) % (2 * math.pi) - math.pi)
                        for cx, cy in corners)
                dx = max(abs(ox) - hw, 0.0)
                dy = max(abs(oy) - hd, 0.0)
                centre.append(th)
                half.append(math.pi if inside else a)
                near.append(math.hypot(dx, dy))
        self._extent_key = key
        self._extent = (np.array(centre), np.array(half), np.array(near))
        return self._extent

    def ray_visibility(
        self, pos: np.ndarray, pt: np.ndarray, dist: float, zb: float, zt: float, w: float,
        rays: np.ndarray,
    ) -> float:
        """Mean visible vertical share of one object over rays to points across it.

        ``rays`` flags the rays to cast (the pre-test's); the others count as unobstructed.
        """
        if dist < 1e-6 or zt <= zb:
            return 1.0
        ux, uy = (pt[0] - pos[0]) / dist, (pt[1] - pos[1]) / dist
        cam = (float(pos[0]), float(pos[1]))
        hc = self.camera_height
        total = float(len(SAMPLE_OFFSETS) - np.count_nonzero(rays))
        for off in SAMPLE_OFFSETS[rays] * w:
            tx, ty = float(pt[0] - uy * off), float(pt[1] + ux * off)
            d_s = math.hypot(tx - cam[0], ty - cam[1])
            hits = self.space.segment_query(cam, (tx, ty), 0.0, self._filter)
            z_line = -math.inf
            for hit in hits:
                k = self._shape_index.get(hit.shape)
                if k is None:
                    continue
                h_o = self._heights[k]
                if h_o >= hc:
                    # Rising sight line: the obstacle's near top edge is what the ray must clear.
                    d_b = hit.alpha * d_s
                else:
                    # Falling sight line: the far top edge is what the ray must clear, found by
                    # casting the same ray backwards against this one shape.
                    back = hit.shape.segment_query((tx, ty), cam, 0.0)
                    d_b = (1.0 - back.alpha) * d_s if back.shape is not None else hit.alpha * d_s
                d_b = max(d_b, 1e-3)
                z_line = max(z_line, hc + (h_o - hc) * d_s / d_b)
            total += min(1.0, max(0.0, (zt - max(zb, z_line)) / (zt - zb)))
        return total / len(SAMPLE_OFFSETS)

    @staticmethod
    def person_occlusion(
        boxes: np.ndarray,
        depth: np.ndarray,
        occluders: np.ndarray,
        targets: np.ndarray | None = None,
    ) -> np.ndarray:
        """Share of each box hidden by nearer person boxes (image-space overlap).

        Overlaps with several nearer people are combined as if independent,
        ``1 - prod(1 - overlap_j / area)``, which never exceeds 1 and is exact for one occluder.

        Args:
            boxes: (n, 4) normalised boxes (clipped to the image).
            depth: (n,) depth along the optical axis [m].
            occluders: (n,) bool: rows that can hide others (people in view).
            targets: (n,) bool: rows to compute (default all); others get 0.

        Returns:
            (n,) occluded share in [0, 1].
        """
        n = boxes.shape[0]
        out = np.zeros(n)
        occ = np.flatnonzero(occluders)
        tgt = np.arange(n) if targets is None else np.flatnonzero(targets)
        if occ.size == 0 or tgt.size == 0:
            return out
        a, b = boxes[tgt], boxes[occ]
        ext = np.minimum(a[:, None, 2:], b[None, :, 2:])
        ext -= np.maximum(a[:, None, :2], b[None, :, :2])
        np.maximum(ext, 0.0, out=ext)
        inter = ext[:, :, 0] * ext[:, :, 1]
        size = a[:, 2:] - a[:, :2]
        area = np.maximum(size[:, 0] * size[:, 1], 1e-12)
        nearer = depth[occ] < (depth[tgt] - OCCLUDER_DEPTH_MARGIN)[:, None]
        inter /= area[:, None]
        np.minimum(inter, 1.0, out=inter)
        inter *= nearer
        out[tgt] = 1.0 - np.multiply.reduce(1.0 - inter, axis=1)
        return out

    # ----------------------------------------------------------------------------------------
    # Whole snapshot

    def look(self, snap: WorldSnapshot) -> CameraView:
        """Project every person and carried object of ``snap`` and work out what is visible.

        The camera pose is ``snap.robot_position`` at ``snap.robot_head_yaw``. A cell phone counts
        as visible only while its owner's ``phone_raised`` is set and it is above the waist.

        Args:
            snap: the world state.

        Returns:
            A :class:`CameraView` with persons first, then objects.
        """
        pos = np.asarray(snap.robot_position, np.float64)
        yaw = float(snap.robot_head_yaw)
        p = snap.num_pedestrians
        o = int(snap.obj_class.shape[0])
        top, pw = person_extent(snap.heights, snap.sitting)
        owner_rows = np.arange(p + o)
        obj_rows = owner_rows[p:]
        if o:
            # A dict beats sort + searchsorted for tens of people (numpy's per-call cost).
            row_of = {pid: r for r, pid in enumerate(snap.ped_ids.tolist())}
            obj_rows[:] = [row_of.get(pid, -1) for pid in snap.obj_owner.tolist()]
            half_h = 0.5 * snap.obj_size[:, 1]
            pts = np.concatenate([snap.positions, snap.obj_positions]).reshape(-1, 2)
            zb = np.concatenate([np.zeros(p), snap.obj_z - half_h])
            zt = np.concatenate([top, snap.obj_z + half_h])
            w = np.concatenate([pw, snap.obj_size[:, 0]])
        else:
            pts = np.asarray(snap.positions, np.float64).reshape(-1, 2)
            zb, zt, w = np.zeros(p), top, pw
        boxes, depth, dist, bearing, in_view, frac = self.geometry(
            pts, zb, zt, w, pos, math.cos(yaw), math.sin(yaw))

        if o:
            # Objects of absent owners and phones that are down (pocket, bag) are not seen.
            seen = obj_rows >= 0
            is_phone = snap.obj_class == CLASS_PHONE
            if p and is_phone.any():
                rows = np.maximum(obj_rows, 0)
                waist = WAIST_HEIGHT_SHARE * snap.heights[rows]
                up = snap.phone_raised[rows] & (snap.obj_z > waist)
                seen &= ~is_phone | up
            in_view[p:] &= seen

        obst = np.ones(p + o)
        if self.obstacles and in_view.any():
            rays = ray_candidates(bearing, dist, w, *self.obstacle_extent(pos))
            rows = rays.any(axis=1) & in_view
            for i in np.flatnonzero(rows):
                obst[i] = self.ray_visibility(pos, pts[i], dist[i], zb[i], zt[i], w[i], rays[i])
        occluders = in_view.copy()
        occluders[p:] = False
        occ = self.person_occlusion(boxes, depth, occluders, in_view)
        vis = np.where(in_view, frac * obst * (1.0 - occ), 0.0)
        return CameraView(
            num_persons=p, position=pos, yaw=yaw, boxes=boxes, depth=depth, distance=dist,
            bearing=bearing, in_view=in_view, image_fraction=frac, obstacle_visibility=obst,
            person_occlusion=occ, visibility=vis, owner_rows=owner_rows,
        )


def ray_candidates(
    bearing: np.ndarray, dist: np.ndarray, width: np.ndarray,
    centre: np.ndarray, half: np.ndarray, near: np.ndarray,
) -> np.ndarray:
    """(n, len(SAMPLE_OFFSETS)) bool: occlusion rays that may cross a nearer obstacle.

    A cheap numpy pre-test on bearings, so that the (Python-level) ray casts run only where an
    obstacle can be in the way; most rays in most frames need none.

    Args:
        bearing: (n,) world-frame direction from the camera to each object [rad].
        dist: (n,) ground distance from the camera [m].
        width: (n,) object widths [m].
        centre: obstacle bearings of :meth:`Camera.obstacle_extent`, (K,) for one camera
            position, or (n, 1, K) per object (the batched sensor's lobbies).
        half: their angular half-widths, shaped as ``centre``.
        near: their nearest distances, shaped as ``centre``.
    """
    d = np.maximum(dist, 1e-6)[:, None]
    # Bearing of each sample point (offset across the line of sight, counter-clockwise).
    ang = bearing[:, None] + np.arctan2(SAMPLE_OFFSETS[None, :] * width[:, None], d)
    diff = np.abs((ang[:, :, None] - centre + math.pi) % (2 * math.pi) - math.pi)
    hit = (diff <= half + 1e-3) & (d[:, :, None] > near)
    return hit.any(axis=2)


def _obstacle_shape(body: pymunk.Body, o: Obstacle) -> pymunk.Shape:
    """A static pymunk shape for an obstacle's footprint."""
    cx, cy = o.center
    if o.shape == "circle":
        return pymunk.Circle(body, o.size[0], (cx, cy))
    hw, hd = 0.5 * o.size[0], 0.5 * o.size[1]
    return pymunk.Poly(body, [(cx - hw, cy - hd), (cx + hw, cy - hd), (cx + hw, cy + hd),
                              (cx - hw, cy + hd)])
