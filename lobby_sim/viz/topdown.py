"""Top-down raster of the lobby in pure numpy: the env's ``rgb_array`` frame and the README picture.

:func:`render_topdown` paints one :class:`~lobby_sim.snapshot.WorldSnapshot` as seen from above:
floor, outer walls with their portal gaps, obstacles, the waiting area, points of interest, the
robot with its head direction and field-of-view cone, pedestrians coloured by intention with head
ticks, carried objects, optional trails, rings around addressed people, and a legend naming
the colours (drawn with the small bitmap font of :mod:`lobby_sim.viz.bitmap_font`).

Everything is drawn with a few mask helpers (filled discs, polygons, thick segments) that only
touch the pixels in each shape's bounding box, so a frame costs a few milliseconds. The function
is pure: the same config and snapshot give the same image, byte for byte.

The palettes (:data:`INTENTION_COLOURS`, :data:`CLASS_COLOURS`) are shared with the rerun logger,
so a person has the same colour in both.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from lobby_sim.atomic_write import atomic_path
from lobby_sim.config import ScenarioConfig
from lobby_sim.pedestrians import Obstacles
from lobby_sim.snapshot import WorldSnapshot
from lobby_sim.viz.bitmap_font import GLYPH_H, X_HEIGHT_CENTRE, text_mask, text_width

Colour = tuple[int, int, int]

INTENTION_COLOURS: dict[str, Colour] = {
    "passing": (140, 140, 140),
    "photo": (245, 140, 30),
    "lost": (215, 40, 40),
    "group": (45, 95, 215),
    "approaching": (35, 165, 70),
    "waiting": (135, 65, 180),
}
"""Pedestrian colour per intention (RGB 0-255)."""

UNKNOWN_INTENTION_COLOUR: Colour = (60, 60, 60)
"""Colour of an intention missing from :data:`INTENTION_COLOURS`."""

CLASS_COLOURS: dict[int, Colour] = {
    0: (128, 128, 128),  # padding (never drawn)
    1: (30, 200, 90),  # person
    2: (40, 90, 200),  # backpack
    3: (190, 80, 50),  # handbag
    4: (110, 110, 130),  # suitcase
    5: (200, 30, 60),  # tie
    6: (30, 190, 220),  # cell phone
}
"""Colour per token / carried-object class id (RGB 0-255)."""

OBSTACLE_COLOURS: dict[str, Colour] = {
    "desk": (150, 110, 70),
    "pillar": (125, 125, 130),
    "plant": (70, 140, 70),
    "sofa": (150, 70, 80),
    "board": (60, 70, 120),
    "wall": (110, 105, 100),
}
"""Fill colour per obstacle kind (RGB 0-255); unknown kinds are grey."""

_BACKGROUND = (246, 246, 246)
_FLOOR = (232, 226, 212)
_WALL = (45, 45, 50)
_WAITING_FILL = (218, 206, 234)
_WAITING_EDGE = (150, 120, 185)
_POI = (0, 120, 125)
_ROBOT = (40, 50, 70)
_FOV = (255, 210, 60)
_TARGET_RING = (230, 20, 120)
_OUTLINE = (25, 25, 25)

_LEGEND_FILL = (252, 252, 250)
_LEGEND_EDGE = (175, 175, 175)
_TEXT = (25, 25, 25)

_MARGIN_PX = 8  # blank border around the lobby, so the walls are not cut at the image edge
_FOV_ALPHA = 0.22
_TRAIL_ALPHA = 0.55
_OBJECT_SIDE = 0.18  # drawn side of a carried object's square [m]
_HEAD_TICK = 1.7  # head tick length in body radii


# --------------------------------------------------------------------------------------------
# Raster helpers: every shape is a boolean mask over the pixel centres of its bounding box.


def _fit_scale(area_w: int, area_h: int, lobby_w: float, lobby_d: float) -> float:
    """Pixels per metre that fit the lobby into an area of (area_w, area_h) px with margins."""
    return min(max(area_w - 2 * _MARGIN_PX, 1) / lobby_w, max(area_h - 2 * _MARGIN_PX, 1) / lobby_d)


class _Raster:
    """A float RGB image with a metre-to-pixel transform (x right, y up) for one lobby.

    Args:
        width: image width [px].
        height: image height [px].
        lobby_w: lobby extent along x [m].
        lobby_d: lobby extent along y [m].
        area: (width, height) [px] of the image's top-left part the lobby is fitted into
            (default the whole image; the legend takes the rest).
    """

    def __init__(self, width: int, height: int, lobby_w: float, lobby_d: float,
                 area: tuple[int, int] | None = None) -> None:
        self.w, self.h = int(width), int(height)
        self.img = np.empty((self.h, self.w, 3), np.float32)
        self.img[:] = _BACKGROUND
        area_w, area_h = (self.w, self.h) if area is None else (int(area[0]), int(area[1]))
        self.scale = _fit_scale(area_w, area_h, lobby_w, lobby_d)  # [px / m]
        # Centred, so a lobby whose aspect differs from its area gets equal side borders.
        self.ox = 0.5 * (area_w - lobby_w * self.scale)
        self.oy = 0.5 * (area_h - lobby_d * self.scale)
        self.depth = lobby_d

    def px(self, xy: np.ndarray) -> np.ndarray:
        """World points (..., 2) [m] -> pixel coordinates (..., 2) (column, row), floats."""
        xy = np.asarray(xy, np.float64)
        u = self.ox + xy[..., 0] * self.scale
        v = self.oy + (self.depth - xy[..., 1]) * self.scale
        return np.stack([u, v], axis=-1)

    def _window(self, u0: float, v0: float, u1: float, v1: float):
        """Pixel-centre grids of the clipped box [u0, u1] x [v0, v1], or None if empty."""
        c0, c1 = max(int(math.floor(u0)), 0), min(int(math.ceil(u1)) + 1, self.w)
        r0, r1 = max(int(math.floor(v0)), 0), min(int(math.ceil(v1)) + 1, self.h)
        if c0 >= c1 or r0 >= r1:
            return None
        uu = np.arange(c0, c1, dtype=np.float64)[None, :] + 0.5
        vv = np.arange(r0, r1, dtype=np.float64)[:, None] + 0.5
        return (slice(r0, r1), slice(c0, c1)), uu, vv

    def _paint(self, sl, mask: np.ndarray, colour: Colour, alpha: float) -> None:
        if not mask.any():
            return
        patch = self.img[sl]
        c = np.asarray(colour, np.float32)
        if alpha >= 1.0:
            patch[mask] = c
        else:
            patch[mask] = (1.0 - alpha) * patch[mask] + alpha * c

    def disc(self, center: np.ndarray, radius_px: float, colour: Colour,
             alpha: float = 1.0) -> None:
        """Fill a disc given its centre in pixels; at least one pixel is painted."""
        u, v = float(center[0]), float(center[1])
        r = max(float(radius_px), 0.75)
        win = self._window(u - r, v - r, u + r, v + r)
        if win is None:
            return
        sl, uu, vv = win
        self._paint(sl, (uu - u) ** 2 + (vv - v) ** 2 <= r * r, colour, alpha)

    def ring(self, center: np.ndarray, radius_px: float, thickness_px: float,
             colour: Colour) -> None:
        """Paint an annulus of the given mean radius and thickness (pixels)."""
        u, v = float(center[0]), float(center[1])
        r_out = float(radius_px) + 0.5 * thickness_px
        r_in = max(float(radius_px) - 0.5 * thickness_px, 0.0)
        win = self._window(u - r_out, v - r_out, u + r_out, v + r_out)
        if win is None:
            return
        sl, uu, vv = win
        d2 = (uu - u) ** 2 + (vv - v) ** 2
        self._paint(sl, (d2 <= r_out * r_out) & (d2 >= r_in * r_in), colour, 1.0)

    def rect(self, p0: np.ndarray, p1: np.ndarray, colour: Colour, alpha: float = 1.0) -> None:
        """Fill the axis-aligned pixel box spanned by two corners (any order).

        Pixels whose centres lie inside are painted, and at least one pixel, so tiny objects
        stay visible.
        """
        u0, u1 = sorted((float(p0[0]), float(p1[0])))
        v0, v1 = sorted((float(p0[1]), float(p1[1])))
        c0, c1 = int(math.floor(u0 + 0.5)), int(math.floor(u1 + 0.5))
        r0, r1 = int(math.floor(v0 + 0.5)), int(math.floor(v1 + 0.5))
        c1, r1 = max(c1, c0 + 1), max(r1, r0 + 1)
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, self.w), min(r1, self.h)
        if c0 >= c1 or r0 >= r1:
            return
        patch = self.img[r0:r1, c0:c1]
        c = np.asarray(colour, np.float32)
        if alpha >= 1.0:
            patch[:] = c
        else:
            patch *= 1.0 - alpha
            patch += alpha * c

    def polygon(self, pts_px: np.ndarray, colour: Colour, alpha: float = 1.0,
                clip: tuple[float, float, float, float] | None = None) -> None:
        """Fill a simple polygon (even-odd rule on pixel centres), optionally clipped to a box.

        Args:
            pts_px: (N, 2) vertices in pixels.
            colour: fill colour.
            alpha: opacity in (0, 1].
            clip: (u0, v0, u1, v1) pixel box the fill is limited to.
        """
        pts = np.asarray(pts_px, np.float64)
        u0, v0 = pts.min(axis=0)
        u1, v1 = pts.max(axis=0)
        if clip is not None:
            u0, v0 = max(u0, clip[0]), max(v0, clip[1])
            u1, v1 = min(u1, clip[2]), min(v1, clip[3])
        win = self._window(u0, v0, u1, v1)
        if win is None:
            return
        sl, uu, vv = win
        # Scanline even-odd rule: a pixel is inside when an odd number of edges cross its row
        # to its left.
        a = pts
        b = np.roll(pts, -1, axis=0)
        ay, by = a[None, :, 1], b[None, :, 1]
        v = vv[:, :1]  # (R, 1) row centres
        straddles = (ay > v) != (by > v)  # (R, E)
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = a[None, :, 0] + (v - ay) * (b[None, :, 0] - a[None, :, 0]) / (by - ay)
        xs = np.sort(np.where(straddles, xs, np.inf), axis=1)
        u = uu[0]
        inside = np.empty((vv.shape[0], uu.shape[1]), bool)
        for r in range(xs.shape[0]):
            inside[r] = np.searchsorted(xs[r], u, side="right") % 2 == 1
        if clip is not None:
            inside &= (uu >= clip[0]) & (uu <= clip[2]) & (vv >= clip[1]) & (vv <= clip[3])
        self._paint(sl, inside, colour, alpha)

    def _segment_mask(self, p: np.ndarray, q: np.ndarray, hw: float):
        """(slices, mask) of pixels within ``hw`` of segment p-q (pixels), or None."""
        win = self._window(min(p[0], q[0]) - hw, min(p[1], q[1]) - hw,
                           max(p[0], q[0]) + hw, max(p[1], q[1]) + hw)
        if win is None:
            return None
        sl, uu, vv = win
        d = q - p
        dd = float(d @ d)
        if dd < 1e-12:
            t = 0.0
        else:
            t = np.clip(((uu - p[0]) * d[0] + (vv - p[1]) * d[1]) / dd, 0.0, 1.0)
        du = uu - (p[0] + t * d[0])
        dv = vv - (p[1] + t * d[1])
        return sl, du * du + dv * dv <= hw * hw

    def line(self, p_px: np.ndarray, q_px: np.ndarray, width_px: float, colour: Colour,
             alpha: float = 1.0) -> None:
        """Paint a thick segment with round caps (pixels within width/2 of the segment)."""
        p = np.asarray(p_px, np.float64)
        q = np.asarray(q_px, np.float64)
        hit = self._segment_mask(p, q, max(0.5 * float(width_px), 0.5))
        if hit is not None:
            self._paint(hit[0], hit[1], colour, alpha)

    def polyline(self, pts_px: np.ndarray, width_px: float, colour: Colour,
                 alpha: float = 1.0) -> None:
        """Paint consecutive thick segments through ``pts_px`` (N, 2)."""
        pts = np.asarray(pts_px, np.float64)
        if len(pts) < 2:
            return
        hw = max(0.5 * float(width_px), 0.5)
        # Sample the path every half pixel and stamp a small integer disc at each sample: one
        # vectorised pass for any number of segments (trails have hundreds), and the line is
        # painted once, so overlapping joints of a translucent line are not darker.
        seg = pts[1:] - pts[:-1]
        n = np.maximum(np.ceil(np.hypot(seg[:, 0], seg[:, 1]) / 0.5).astype(np.int64), 1)
        idx = np.repeat(np.arange(len(seg)), n)
        t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
        samples = np.concatenate([pts[idx] + t[:, None] * seg[idx], pts[-1:]], axis=0)
        k = int(math.ceil(hw))
        dr, dc = np.mgrid[-k:k + 1, -k:k + 1]
        keep = dr * dr + dc * dc <= max(hw * hw, 0.25)
        dr, dc = dr[keep], dc[keep]
        cols = (np.floor(samples[:, 0])[:, None] + dc[None, :]).astype(np.int64).ravel()
        rows = (np.floor(samples[:, 1])[:, None] + dr[None, :]).astype(np.int64).ravel()
        ok = (cols >= 0) & (cols < self.w) & (rows >= 0) & (rows < self.h)
        if not ok.any():
            return
        rows, cols = rows[ok], cols[ok]
        r0, c0 = int(rows.min()), int(cols.min())
        mask = np.zeros((int(rows.max()) - r0 + 1, int(cols.max()) - c0 + 1), bool)
        mask[rows - r0, cols - c0] = True
        self._paint((slice(r0, r0 + mask.shape[0]), slice(c0, c0 + mask.shape[1])), mask,
                    colour, alpha)

    def to_uint8(self) -> np.ndarray:
        return np.clip(np.rint(self.img), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Legend: a box beside or below the lobby naming what each colour means.

_LEGEND_MAX_SHARE = 1.0 / 3.0  # the legend never takes more of the image's width or height


def legend_items() -> list[tuple[str, str, Colour]]:
    """What the legend names, in order: ``(label, icon, colour)``.

    One entry per intention of :data:`INTENTION_COLOURS` (icon ``"person"``: an outlined disc
    as the people are drawn), then the robot, its field of view and the ring round the people
    it addresses.
    """
    items = [(name, "person", colour) for name, colour in INTENTION_COLOURS.items()]
    return items + [("robot", "robot", _ROBOT), ("field of view", "fov", _FOV),
                    ("addressed", "ring", _TARGET_RING)]


@dataclass(frozen=True)
class _LegendLayout:
    """Where the legend goes in an image (all in pixels).

    Attributes:
        area: (width, height) of the image's top-left part left to the lobby.
        box: (col0, row0, col1, row1) of the legend box, ends exclusive.
        places: (col, row) of the top-left corner of each item's icon, as :func:`legend_items`.
        font: integer font scale.
    """

    area: tuple[int, int]
    box: tuple[int, int, int, int]
    places: tuple[tuple[int, int], ...]
    font: int


def _legend_layout(width: int, height: int, lobby_w: float,
                   lobby_d: float) -> _LegendLayout | None:
    """Place the legend: a strip below the lobby or a column right of it.

    Whichever leaves the lobby drawn larger (the strip on a tie); None when neither fits in a
    third of the image.

    Args:
        width: image width [px].
        height: image height [px].
        lobby_w: lobby extent along x [m].
        lobby_d: lobby extent along y [m].
    """
    fs = max(1, min(width // 640, height // 480))  # text stays legible on big pictures
    icon, gap, sep, pad = GLYPH_H * fs, 3 * fs, 10 * fs, 4 * fs
    row_h = icon + 3 * fs
    labels = [label for label, _, _ in legend_items()]
    widths = [icon + gap + text_width(label, fs) for label in labels]

    def flow(max_w: int) -> list[list[int]]:
        rows: list[list[int]] = [[]]
        used = 0
        for i, w_i in enumerate(widths):
            if rows[-1] and used + sep + w_i > max_w:
                rows.append([])
                used = 0
            used += (sep if rows[-1] else 0) + w_i
            rows[-1].append(i)
        return rows

    def box_size(rows: list[list[int]]) -> tuple[int, int]:
        bw = max(sum(widths[i] for i in r) + sep * (len(r) - 1) for r in rows) + 2 * pad
        return bw, 2 * pad + (len(rows) - 1) * row_h + icon

    options = []
    strip_rows = flow(width - 2 * _MARGIN_PX - 2 * pad)
    bw, bh = box_size(strip_rows)
    if bw <= width - 2 * _MARGIN_PX and bh + _MARGIN_PX <= _LEGEND_MAX_SHARE * height:
        area = (width, height - bh - _MARGIN_PX)  # the lobby's own bottom margin is above
        options.append((area, (width - bw) // 2, area[1], strip_rows))
    column_rows = [[i] for i in range(len(widths))]
    bw, bh = box_size(column_rows)
    if bw + _MARGIN_PX <= _LEGEND_MAX_SHARE * width and bh <= height - 2 * _MARGIN_PX:
        area = (width - bw - _MARGIN_PX, height)
        options.append((area, area[0], (height - bh) // 2, column_rows))
    if not options:
        return None
    # max keeps the first of equals: the strip.
    area, c0, r0, rows = max(options, key=lambda o: _fit_scale(*o[0], lobby_w, lobby_d))
    bw, bh = box_size(rows)
    places: dict[int, tuple[int, int]] = {}
    for k, row in enumerate(rows):
        u = c0 + pad
        for i in row:
            places[i] = (u, r0 + pad + k * row_h)
            u += widths[i] + sep
    return _LegendLayout(area=area, box=(c0, r0, c0 + bw, r0 + bh),
                         places=tuple(places[i] for i in range(len(widths))), font=fs)


def _draw_legend(ras: _Raster, lay: _LegendLayout) -> None:
    """Paint the legend box, each item's icon and its label."""
    c0, r0, c1, r1 = lay.box
    ras.img[r0:r1, c0:c1] = _LEGEND_FILL
    edge = np.asarray(_LEGEND_EDGE, np.float32)
    ras.img[r0, c0:c1] = ras.img[r1 - 1, c0:c1] = edge
    ras.img[r0:r1, c0] = ras.img[r0:r1, c1 - 1] = edge
    fs = lay.font
    icon = GLYPH_H * fs
    for (label, kind, colour), (u, v) in zip(legend_items(), lay.places, strict=True):
        centre = np.array([u + 0.5 * icon, v + X_HEIGHT_CENTRE * fs])
        r = 0.5 * icon
        if kind in ("person", "robot"):
            ras.disc(centre, r, _OUTLINE)  # the 1 px outline the people and the robot have
            ras.disc(centre, r - fs, colour)
        elif kind == "fov":
            # The cone is a translucent tint over the floor: show that mix, not the pure yellow.
            ras.rect((u, v), (u + icon, v + icon), _FLOOR)
            ras.rect((u, v), (u + icon, v + icon), colour, _FOV_ALPHA)
        else:
            ras.ring(centre, r - fs, 2.0 * fs, colour)
        mask = text_mask(label, fs)
        tu = u + icon + 3 * fs
        ras._paint((slice(v, v + mask.shape[0]), slice(tu, tu + mask.shape[1])), mask, _TEXT,
                   1.0)


# --------------------------------------------------------------------------------------------
# Public


def intention_colour(intention: str) -> Colour:
    """The palette colour of an intention (a dark grey for unknown names)."""
    return INTENTION_COLOURS.get(str(intention), UNKNOWN_INTENTION_COLOUR)


def fov_polygon(position: np.ndarray, head_yaw: float, hfov: float, max_range: float,
                n_arc: int = 24) -> np.ndarray:
    """(n_arc + 2, 2) world points of the camera's field-of-view cone: apex, then the arc.

    Args:
        position: (2,) camera position [m].
        head_yaw: direction the camera faces [rad].
        hfov: horizontal field of view [rad].
        max_range: cone length [m].
        n_arc: number of points on the arc.
    """
    ang = head_yaw + np.linspace(-0.5 * hfov, 0.5 * hfov, n_arc)
    arc = np.asarray(position, np.float64)[None, :] + max_range * np.stack(
        [np.cos(ang), np.sin(ang)], axis=1)
    apex = np.asarray(position, np.float64)[None, :]
    return np.concatenate([apex, arc, apex], axis=0)


def render_topdown(
    cfg: ScenarioConfig,
    snap: WorldSnapshot,
    size: tuple[int, int] = (480, 360),
    trails: Mapping[int, np.ndarray] | None = None,
    targets: Iterable[int] = (),
    legend: bool = True,
) -> np.ndarray:
    """Paint the lobby from above, x to the right and y up (the lobby's far wall on top).

    Args:
        cfg: the scenario (lobby geometry, robot radius, pedestrian radius, camera FOV/range).
        snap: the world state to draw.
        size: (width, height) of the image [px]; the lobby is fitted inside, aspect kept.
        trails: optional ``{ped_id: (T, 2) positions [m]}`` drawn as faint polylines in the
            person's intention colour (oldest first).
        targets: pedestrian ids to ring (e.g. a policy's chosen targets); the people the robot's
            current action addresses (``snap.robot_targets``) are ringed as well.
        legend: add a box naming each intention's colour, the robot, its field of view and the
            target ring (:func:`legend_items`): below the lobby or right of it, whichever
            leaves the lobby larger (the lobby shrinks to make room; the image keeps ``size``).
            It is left out when it would take more than a third of the image.

    Returns:
        (height, width, 3) uint8 RGB image.
    """
    width, height = int(size[0]), int(size[1])
    if width < 8 or height < 8:
        raise ValueError(f"size: expected at least (8, 8) pixels, got {tuple(size)!r}")
    lob = cfg.lobby
    layout = _legend_layout(width, height, lob.width, lob.depth) if legend else None
    ras = _Raster(width, height, lob.width, lob.depth,
                  area=None if layout is None else layout.area)
    s = ras.scale
    px = ras.px

    # Floor.
    corner_a, corner_b = px((0.0, lob.depth)), px((lob.width, 0.0))
    ras.rect(corner_a, corner_b, _FLOOR)
    floor_clip = (float(corner_a[0]), float(corner_a[1]), float(corner_b[0]), float(corner_b[1]))

    # Waiting area: a tinted rectangle with an outline.
    x1, y1, x2, y2 = lob.waiting_area
    ras.rect(px((x1, y1)), px((x2, y2)), _WAITING_FILL)
    box = px(np.array([(x1, y1), (x2, y1), (x2, y2), (x1, y2), (x1, y1)], float))
    ras.polyline(box, max(1.0, 0.03 * s), _WAITING_EDGE)

    # Field of view under everything that stands on the floor, clipped to the room.
    hfov = math.radians(cfg.sensor.hfov_deg)
    cone = fov_polygon(snap.robot_position, float(snap.robot_head_yaw), hfov,
                       cfg.sensor.max_range)
    ras.polygon(px(cone), _FOV, _FOV_ALPHA, clip=floor_clip)

    # Obstacles.
    for o in lob.obstacles:
        colour = OBSTACLE_COLOURS.get(o.kind, (140, 140, 140))
        if o.shape == "circle":
            ras.disc(px(o.center), o.size[0] * s, colour)
        else:
            hw, hd = 0.5 * o.size[0], 0.5 * o.size[1]
            cx, cy = o.center
            ras.rect(px((cx - hw, cy - hd)), px((cx + hw, cy + hd)), colour)

    # Walls with the portal gaps (the same pieces the pedestrians' wall forces use).
    wall_px = max(2.0, 0.12 * s)
    for a, b in Obstacles(lob, cfg.robot.position, cfg.robot.radius).wall_segments:
        ras.line(px(a), px(b), wall_px, _WALL)

    # Points of interest: small diamonds.
    r_poi = max(3.0, 0.18 * s)
    for poi in lob.points_of_interest:
        c = px(poi.position)
        diamond = c[None, :] + np.array([(0, -r_poi), (r_poi, 0), (0, r_poi), (-r_poi, 0)])
        ras.polygon(diamond, _POI)

    # Trails, under the people.
    rows = {int(pid): i for i, pid in enumerate(snap.ped_ids)}
    if trails:
        for pid in sorted(trails):
            pts = np.asarray(trails[pid], np.float64).reshape(-1, 2)
            i = rows.get(int(pid), -1)
            colour = intention_colour(snap.intentions[i]) if i >= 0 else (120, 120, 120)
            ras.polyline(px(pts), max(1.0, 0.05 * s), colour, _TRAIL_ALPHA)

    # Robot: body disc and a head-direction line.
    rob = px(snap.robot_position)
    r_rob = cfg.robot.radius * s
    ras.disc(rob, r_rob + 1.0, _OUTLINE)
    ras.disc(rob, r_rob, _ROBOT)
    hy = float(snap.robot_head_yaw)
    tip = px(np.asarray(snap.robot_position) + 1.8 * cfg.robot.radius
             * np.array([math.cos(hy), math.sin(hy)]))
    ras.line(rob, tip, max(2.0, 0.08 * s), _FOV)

    # Pedestrians: outlined discs in intention colours, head ticks.
    r_ped = cfg.pedestrians.radius * s
    tick_w = max(1.5, 0.06 * s)
    for i in range(snap.num_pedestrians):
        c = px(snap.positions[i])
        ras.disc(c, r_ped + 1.0, _OUTLINE)
        ras.disc(c, r_ped, intention_colour(snap.intentions[i]))
        yaw = float(snap.head_yaw[i])
        head_tip = snap.positions[i] + _HEAD_TICK * cfg.pedestrians.radius * np.array(
            [math.cos(yaw), math.sin(yaw)])
        ras.line(c, px(head_tip), tick_w, _OUTLINE)

    # Carried objects: small squares in class colours (only those whose carrier is present).
    half = 0.5 * _OBJECT_SIDE
    for j in range(int(np.asarray(snap.obj_class).shape[0])):
        if int(snap.obj_owner[j]) not in rows:
            continue
        ox, oy = snap.obj_positions[j]
        colour = CLASS_COLOURS.get(int(snap.obj_class[j]), (90, 90, 90))
        ras.rect(px((ox - half - 0.02, oy - half - 0.02)), px((ox + half + 0.02, oy + half + 0.02)),
                 _OUTLINE)
        ras.rect(px((ox - half, oy - half)), px((ox + half, oy + half)), colour)

    # Targets: rings around addressed people.
    ringed = sorted({int(t) for t in targets} | {int(t) for t in snap.robot_targets})
    for pid in ringed:
        i = rows.get(pid, -1)
        if i >= 0:
            ras.ring(px(snap.positions[i]), r_ped + max(3.0, 0.15 * s), max(2.0, 0.06 * s),
                     _TARGET_RING)

    # Last, so someone stepping out through a portal next to it never covers it.
    if layout is not None:
        _draw_legend(ras, layout)
    return ras.to_uint8()


def save_png(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as a PNG file (via matplotlib).

    Args:
        path: destination file; its folder must exist.
        image: the image, e.g. from :func:`render_topdown`.
    """
    import matplotlib.image as mpimg  # imported here: rendering frames needs numpy only

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
        raise ValueError(f"image: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
    with atomic_path(path) as tmp:
        mpimg.imsave(os.fspath(tmp), img, format="png")
