"""Low-resolution rendering of the robot camera's view, for the clip-level video baseline.

The R(2+1)D-style baseline sees pixels, not tokens: :func:`render_camera_image` paints what the
head camera sees, far to near (painter's algorithm), using the same pinhole geometry as the token
sensor (:class:`~lobby_sim.camera.Camera`):

* background: wall above the horizon, floor below; in backlit scenes a bright window band at the
  top, and people darker (silhouettes against the light);
* each person: legs and torso as filled upright rectangles coloured from their appearance latent,
  a head disc whose shading shows where they look (a skin-coloured face towards the camera, hair
  when turned away, half and half in profile), a raised arm when waving or holding up a phone, and
  the phone itself as a small bright patch at head height;
* carried objects as small patches in class colours; static obstacles as blocks (pillars grey);
* pixel noise that grows in bad light (only when a generator is passed: no hidden randomness).

numpy only.
"""

from __future__ import annotations

import math

import numpy as np

from lobby_sim.camera import NEAR_CLIP, Camera, person_extent
from lobby_sim.config import Obstacle
from lobby_sim.snapshot import (
    CLASS_BACKPACK,
    CLASS_HANDBAG,
    CLASS_PHONE,
    CLASS_SUITCASE,
    CLASS_TIE,
    WorldSnapshot,
)

HEAD_RADIUS = 0.11
"""Head radius [m]."""

OBJECT_COLOURS: dict[int, tuple[float, float, float]] = {
    CLASS_BACKPACK: (40.0, 60.0, 120.0),
    CLASS_HANDBAG: (140.0, 60.0, 40.0),
    CLASS_SUITCASE: (70.0, 70.0, 80.0),
    CLASS_TIE: (180.0, 20.0, 40.0),
    CLASS_PHONE: (235.0, 240.0, 255.0),
}
"""Paint colour per carried-object class (RGB, 0-255)."""

OBSTACLE_COLOURS: dict[str, tuple[float, float, float]] = {
    "pillar": (150.0, 150.0, 155.0),
    "desk": (120.0, 90.0, 60.0),
    "plant": (50.0, 110.0, 50.0),
    "sofa": (110.0, 40.0, 50.0),
    "board": (40.0, 50.0, 90.0),
    "wall": (170.0, 165.0, 160.0),
}
"""Paint colour per obstacle kind (RGB, 0-255); unknown kinds are grey."""

_PHONE_SIZE = (0.08, 0.14)  # (width, height) [m] of the painted phone


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def appearance_colours(appearance: np.ndarray) -> dict[str, np.ndarray]:
    """Torso, legs, skin and hair colours (each (P, 3), 0-255) from appearance latents.

    Args:
        appearance: (P, APPEARANCE_DIM) identity latents (standard normal).

    Returns:
        Dict with keys ``torso``, ``legs``, ``skin``, ``hair``.
    """
    a = np.asarray(appearance, np.float64)
    if a.ndim != 2 or a.shape[1] < 8:
        raise ValueError(f"appearance: expected (P, >= 8) latents, got shape {a.shape}")
    torso = 30.0 + 200.0 * _sigmoid(1.2 * a[:, 0:3])
    legs = 25.0 + 130.0 * _sigmoid(a[:, 3:6])
    t = _sigmoid(a[:, 6:7])
    skin = (1 - t) * np.array([240.0, 205.0, 175.0]) + t * np.array([110.0, 75.0, 50.0])
    t = _sigmoid(a[:, 7:8] - 1.0)
    hair = (1 - t) * np.array([25.0, 20.0, 15.0]) + t * np.array([200.0, 170.0, 110.0])
    return dict(torso=torso, legs=legs, skin=skin, hair=hair)


class _Canvas:
    """A float image with metre-to-pixel helpers for one depth."""

    def __init__(self, camera: Camera, width: int, height: int, pos: np.ndarray, yaw: float):
        self.img = np.zeros((height, width, 3), np.float32)
        self.w, self.h = width, height
        self.cam = camera
        self.pos = pos
        self.c, self.s = math.cos(yaw), math.sin(yaw)
        # Pixels of this image per metre at unit depth, horizontally and vertically.
        self.kx = camera.focal_px * width / camera.image_width
        self.ky = camera.focal_px * height / camera.image_height
        self.yy, self.xx = np.mgrid[0:height, 0:width]

    def to_cam(self, x: float, y: float) -> tuple[float, float]:
        """(depth, lateral) of a floor point [m]; lateral positive to the right."""
        dx, dy = x - self.pos[0], y - self.pos[1]
        return dx * self.c + dy * self.s, dx * self.s - dy * self.c

    def u(self, lateral: float, depth: float) -> float:
        """Image column [px] of a lateral offset at a depth."""
        return 0.5 * self.w + lateral * self.kx / depth

    def v(self, z: float, depth: float) -> float:
        """Image row [px] of a height at a depth."""
        return 0.5 * self.h - (z - self.cam.camera_height) * self.ky / depth

    def rect(self, u0: float, v0: float, u1: float, v1: float, colour: np.ndarray) -> None:
        """Fill pixels covered by [u0, u1) x [v0, v1), at least one pixel wide and high."""
        c0, c1 = int(math.floor(u0)), int(math.ceil(u1))
        r0, r1 = int(math.floor(v0)), int(math.ceil(v1))
        c1, r1 = max(c1, c0 + 1), max(r1, r0 + 1)
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, self.w), min(r1, self.h)
        if c0 < c1 and r0 < r1:
            self.img[r0:r1, c0:c1] = colour

    def disc(self, uc: float, vc: float, r: float, colour: np.ndarray,
             half: int = 0, colour2: np.ndarray | None = None) -> None:
        """Fill a disc; ``half`` = +1 / -1 paints the right / left half in ``colour2``."""
        r = max(r, 0.6)
        c0, c1 = max(int(uc - r), 0), min(int(math.ceil(uc + r)) + 1, self.w)
        r0, r1 = max(int(vc - r), 0), min(int(math.ceil(vc + r)) + 1, self.h)
        if c0 >= c1 or r0 >= r1:
            return
        xx = self.xx[r0:r1, c0:c1] + 0.5 - uc
        yy = self.yy[r0:r1, c0:c1] + 0.5 - vc
        inside = xx * xx + yy * yy <= r * r
        patch = self.img[r0:r1, c0:c1]
        patch[inside] = colour
        if half and colour2 is not None:
            patch[inside & (xx * half > 0)] = colour2
        elif colour2 is not None:
            # Hair cap over the upper part of a face.
            patch[inside & (yy < -0.45 * r)] = colour2


def _background(w: int, h: int, light: float, backlit: bool) -> np.ndarray:
    """(h, w, 3) float wall / floor background."""
    shade = 0.35 + 0.65 * light
    img = np.empty((h, w, 3), np.float32)
    horizon = h // 2
    img[:horizon] = np.array([205.0, 200.0, 190.0]) * shade
    t = np.linspace(0.0, 1.0, h - horizon)[:, None, None]
    floor = (1 - t) * np.array([155.0, 145.0, 130.0]) + t * np.array([115.0, 105.0, 95.0])
    img[horizon:] = floor * shade
    if backlit:
        # Bright windows behind the visitors: unaffected by the dim interior.
        band = max(1, int(round(0.42 * h)))
        img[:band] = np.array([250.0, 250.0, 245.0])
        img[band:horizon] = np.array([225.0, 225.0, 215.0]) * (0.5 + 0.5 * shade)
    return img


def render_camera_image(
    snap: WorldSnapshot,
    camera: Camera,
    size: tuple[int, int] = (64, 36),
    light: float | None = None,
    backlit: bool | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Paint the head camera's view of ``snap``.

    Args:
        snap: the world state (camera at ``robot_position``, looking along ``robot_head_yaw``).
        camera: the scenario's camera (geometry, obstacles).
        size: (width, height) of the image [px].
        light: scene brightness in (0, 1]; default the camera's scenario.
        backlit: bright windows behind visitors; default the camera's scenario.
        rng: generator for pixel noise; ``None`` renders without noise.

    Returns:
        (height, width, 3) uint8 RGB image.
    """
    w, h = int(size[0]), int(size[1])
    light = camera.light if light is None else float(light)
    backlit = camera.backlit if backlit is None else bool(backlit)
    pos = np.asarray(snap.robot_position, np.float64)
    cv = _Canvas(camera, w, h, pos, float(snap.robot_head_yaw))
    cv.img[:] = _background(w, h, light, backlit)
    shade = 0.35 + 0.65 * light
    people_shade = shade * (0.5 if backlit else 1.0)

    items: list[tuple[float, int, int]] = []  # (depth, kind, index): kind 0 person, 1 obj, 2 obst
    p = snap.num_pedestrians
    for i in range(p):
        d, _ = cv.to_cam(*snap.positions[i])
        if d > NEAR_CLIP:
            items.append((d, 0, i))
    for j in range(int(snap.obj_class.shape[0])):
        if snap.obj_class[j] == CLASS_PHONE:
            continue  # painted with its owner's raised arm
        d, _ = cv.to_cam(*snap.obj_positions[j])
        if d > NEAR_CLIP:
            items.append((d, 1, j))
    for k, o in enumerate(camera.all_obstacles):
        d, _ = cv.to_cam(*o.center)
        reach = o.size[0] if o.shape == "circle" else 0.5 * math.hypot(*o.size)
        if d + reach > NEAR_CLIP:
            items.append((d, 2, k))
    items.sort(key=lambda t: -t[0])

    cols = appearance_colours(snap.appearance)
    top, pw = person_extent(snap.heights, snap.sitting)
    rows_of = {int(pid): r for r, pid in enumerate(snap.ped_ids)}
    for depth, kind, i in items:
        if kind == 0:
            _paint_person(cv, snap, i, depth, top[i], pw[i], cols, people_shade)
        elif kind == 1:
            if int(snap.obj_owner[i]) not in rows_of:
                continue
            d, lat = cv.to_cam(*snap.obj_positions[i])
            ow, oh = snap.obj_size[i]
            z = snap.obj_z[i]
            colour = np.array(OBJECT_COLOURS.get(int(snap.obj_class[i]), (128.0, 128.0, 128.0)))
            cv.rect(cv.u(lat - ow / 2, d), cv.v(z + oh / 2, d), cv.u(lat + ow / 2, d),
                    cv.v(z - oh / 2, d), colour * people_shade)
        else:
            _paint_obstacle(cv, camera.all_obstacles[i], shade)

    img = cv.img
    if rng is not None:
        sigma = 2.0 + 18.0 * (1.0 - light) + (6.0 if backlit else 0.0)
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    return np.clip(img, 0.0, 255.0).astype(np.uint8)


def _paint_person(cv: _Canvas, snap: WorldSnapshot, i: int, depth: float, top: float,
                  width: float, cols: dict[str, np.ndarray], shade: float) -> None:
    """Legs, torso, head (facing shading), raised arm and phone of person row ``i``."""
    d, lat = cv.to_cam(*snap.positions[i])
    u = lambda off: cv.u(lat + off, d)  # noqa: E731
    v = lambda z: cv.v(z, d)  # noqa: E731
    hw = 0.5 * width
    hip = 0.47 * top
    shoulder = top - 2.0 * HEAD_RADIUS
    cv.rect(u(-0.7 * hw), v(hip), u(0.7 * hw), v(0.0), cols["legs"][i] * shade)
    cv.rect(u(-hw), v(shoulder), u(hw), v(hip), cols["torso"][i] * shade)

    # Where the head looks, relative to the direction towards the camera.
    to_cam = math.atan2(cv.pos[1] - snap.positions[i, 1], cv.pos[0] - snap.positions[i, 0])
    rel = snap.head_yaw[i] - to_cam
    c, s = math.cos(rel), math.sin(rel)
    skin, hair = cols["skin"][i] * shade, cols["hair"][i] * shade
    uc, vc = u(0.0), v(top - HEAD_RADIUS)
    r = HEAD_RADIUS * cv.ky / d
    if c > 0.3:
        cv.disc(uc, vc, r, skin, 0, hair)
    elif c < -0.3:
        cv.disc(uc, vc, r, hair)
    else:
        # Profile: the face is on the side the head turns to. Turning left (s > 0, counter-
        # clockwise) from facing the camera shows the face on the image's right.
        cv.disc(uc, vc, r, hair, 1 if s > 0 else -1, skin)

    raised = bool(snap.phone_raised[i]) or bool(snap.waving[i])
    if raised:
        arm = np.asarray(cols["torso"][i]) * shade
        cv.rect(u(hw - 0.04), v(top + 0.05), u(hw + 0.04), v(shoulder), arm)
    if snap.phone_raised[i]:
        pw_, ph_ = _PHONE_SIZE
        z = top - HEAD_RADIUS
        cv.rect(u(hw - pw_ / 2), v(z + ph_ / 2), u(hw + pw_ / 2), v(z - ph_ / 2),
                np.array(OBJECT_COLOURS[CLASS_PHONE]))


def _paint_obstacle(cv: _Canvas, o: Obstacle, shade: float) -> None:
    """An obstacle as a block from the floor to its height, spanning its footprint."""
    colour = np.array(OBSTACLE_COLOURS.get(o.kind, (140.0, 140.0, 140.0))) * shade
    cx, cy = o.center
    if o.shape == "circle":
        r = o.size[0]
        d, lat = cv.to_cam(cx, cy)
        d = d - r  # its front face
        if d <= NEAR_CLIP:
            return
        cv.rect(cv.u(lat - r, d + r), cv.v(o.height, d), cv.u(lat + r, d + r), cv.v(0.0, d),
                colour)
        return
    hw, hd = 0.5 * o.size[0], 0.5 * o.size[1]
    corners = [cv.to_cam(cx + sx * hw, cy + sy * hd) for sx in (-1, 1) for sy in (-1, 1)]
    if any(d <= NEAR_CLIP for d, _ in corners):
        return  # behind or around the camera: nothing sensible to paint at this resolution
    us = [cv.u(lat, d) for d, lat in corners]
    near = min(d for d, _ in corners)
    cv.rect(min(us), cv.v(o.height, near), max(us), cv.v(0.0, near), colour)
