"""Pedestrians: attributes, carried objects, and the social-force steering on pymunk bodies.

Steering is the social-force model (Helbing & Molnar 1995) with the anisotropy of Helbing et al.
2000: each pedestrian relaxes toward a desired velocity and is pushed away from people, walls and
obstacles. The forces are computed for everyone at once in numpy; the result is handed to pymunk
as a velocity, and pymunk resolves the contacts so nobody passes through a wall or a person.

Members of a walking party do not each head for the goal: as in the group model of Moussaid et al.
2010, a group term holds every member near its place in the party's formation (see
:func:`formation_velocity`), and mates repel each other less than strangers do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymunk

from lobby_sim.config import LobbyConfig, PedestrianConfig
from lobby_sim.snapshot import (
    APPEARANCE_DIM,
    CLASS_BACKPACK,
    CLASS_HANDBAG,
    CLASS_PHONE,
    CLASS_SUITCASE,
    CLASS_TIE,
)

ANISOTROPY = 0.35
"""Weight of people behind relative to those in front (lambda of Helbing et al. 2000) [-]."""

SOCIAL_CUTOFF = 3.0
"""People further apart than this exert no social force on each other [m]."""

WALL_CUTOFF = 1.0
"""Walls further than this exert no force [m]."""

HEAD_BODY_LIMIT = math.radians(80.0)
"""Largest angle between head and body [rad]."""

SLOT_GAIN = 1.2
"""Desired-velocity correction per metre between a party member and its formation slot [1/s].

With the relaxation time of 0.5 s the slot acts as a spring of damping ratio about 0.65: a
member displaced by a passer-by is back in its slot within a few seconds, overshooting little.
"""

SLOT_CORRECTION_MAX = 0.8
"""Largest speed a member adds to the party's velocity to regain its slot [m/s]."""

MATE_REPULSION = 0.1
"""Scale of the social repulsion between members of one party [-].

Strangers keep out of each other's personal space; companions walk about 0.75 m apart
(Zanlungo et al. 2014, 2015). Against the slot pull (``SLOT_GAIN``) the full repulsion would
hold a pair about 0.98 m apart; at this scale about 0.79 m. pymunk contacts still keep their
bodies from overlapping.
"""

HOLD_GAIN = 2.0
"""Desired-velocity pull per metre back to the spot a person holds (``hold_spot``) [1/s].

A standing pedestrian of the social-force model (desired velocity zero) drifts like a puck
under the repulsion of whoever stands or walks close by; someone framing a photo yields a
little and steps back instead.
"""

HOLD_SPEED_MAX = 0.4
"""Largest speed of that step back [m/s] (a shuffle, not a walk)."""

PED_COLLISION_TYPE = 1
"""pymunk collision type of pedestrian shapes."""

PED_CATEGORY = 0b10
"""pymunk shape-filter category of pedestrians (static geometry uses 0b01)."""


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (or an array of them) to [-pi, pi) [rad]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def turn_toward(current: float, target: float, max_step: float) -> float:
    """Turn ``current`` toward ``target`` by at most ``max_step`` [rad], the short way round."""
    d = wrap_angle(target - current)
    if abs(d) <= max_step:
        return wrap_angle(target)
    return wrap_angle(current + math.copysign(max_step, d))


@dataclass
class Pedestrian:
    """One person in the lobby: the pymunk body plus what the behaviours and sensors read.

    Positions in metres, speeds in m/s, angles in radians (world frame).
    """

    ped_id: int
    body: pymunk.Body
    intention: str
    group_id: int
    height: float
    gender: str
    age_group: str
    has_tie: bool
    carries: tuple[int, ...]
    hurried: bool
    sociability: float
    preferred_speed: float
    appearance: np.ndarray
    entered_at: float
    entry_portal: str
    exit_portal: str
    body_yaw: float = 0.0
    head_yaw: float = 0.0
    # What the behaviour asks for.
    goal: np.ndarray | None = None
    desired_speed: float = 0.0
    face_yaw: float | None = None
    """Body direction to hold when standing (None: keep the current one)."""
    head_offset: float = 0.0
    """Head angle relative to the body, set by the behaviour (scanning, glancing) [rad]."""
    look_at: np.ndarray | None = None
    """A point the head turns to (robot, group mate); overrides head_offset."""
    hold_spot: bool = False
    """Standing on purpose at ``goal`` (posing for a photo): steps back to it when nudged."""
    slot: complex | None = None
    """Place in the party's walking formation relative to its centre, in the party's frame:
    real part ahead, imaginary part to the left [m]. None: steers alone toward ``goal``. While
    set, ``goal`` is the party's waypoint and ``desired_speed`` the party's speed."""
    phase: str = "walk"
    phone_raised: bool = False
    waving: bool = False
    talking: bool = False
    sitting: bool = False
    engaged: bool = False
    annoyed: bool = False
    greeted_count: int = 0
    leaving: bool = False
    behaviour: object = None
    waypoint: np.ndarray | None = None
    next_route_time: float = 0.0
    distance_walked: float = 0.0
    time_walking: float = 0.0
    heading_changes: int = 0
    last_heading: float | None = None
    extra: dict = field(default_factory=dict)
    pos: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Position [m], refreshed by the world before behaviours run (cheaper than pymunk reads)."""
    rng: np.random.Generator | None = None
    """Where the behaviour's choices are drawn: the world's stream, or with
    ``episode.random_streams = "per_person"`` this person's own."""
    response_rng: np.random.Generator | None = None
    """With ``"per_person"`` streams, this person's own stream of responses to the robot (None:
    responses come from the env's one response stream)."""

    @property
    def position(self) -> np.ndarray:
        """(2,) position [m] as of the last behaviour tick or snapshot."""
        return self.pos


# Carried objects: (class id, forward offset [m], lateral offset [m], z as share of height,
# width [m], height [m]). Offsets are in the body frame (forward = body_yaw).
CARRY_GEOMETRY: dict[int, tuple[float, float, float, float, float]] = {
    CLASS_BACKPACK: (-0.18, 0.0, 0.72, 0.34, 0.45),
    CLASS_HANDBAG: (0.0, 0.28, 0.52, 0.30, 0.25),
    CLASS_SUITCASE: (-0.15, 0.38, 0.0, 0.40, 0.62),
    CLASS_TIE: (0.12, 0.0, 0.72, 0.08, 0.36),
}


def carried_objects(
    peds: list[Pedestrian], positions: np.ndarray, body_yaw: np.ndarray, head_yaw: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Poses of everything the pedestrians carry (see ``WorldSnapshot.obj_*``).

    Args:
        peds: the pedestrians (for what they carry and whether a phone is raised).
        positions: (P, 2) their positions [m], aligned with ``peds``.
        body_yaw: (P,) body directions [rad].
        head_yaw: (P,) head directions [rad].

    A phone is an object only while raised (held up for a photo or at the ear for a call).
    """
    owner, cls, pos, z, size = [], [], [], [], []
    # Python floats (tolist): the same IEEE arithmetic as numpy's scalars, at a fraction of
    # their cost per operation.
    rows = zip(peds, np.asarray(positions).tolist(), np.asarray(body_yaw).tolist(),
               np.asarray(head_yaw).tolist())
    for p, (px, py), byaw, hyaw in rows:
        c, s = math.cos(byaw), math.sin(byaw)
        items = list(p.carries)
        if p.has_tie:
            items.append(CLASS_TIE)
        for k in items:
            fwd, lat, zf, w, h = CARRY_GEOMETRY[k]
            owner.append(p.ped_id)
            cls.append(k)
            pos.append((px + fwd * c - lat * s, py + fwd * s + lat * c))
            # The suitcase stands on the floor: its centre is at half its height.
            z.append(h / 2 if k == CLASS_SUITCASE else zf * p.height)
            size.append((w, h))
        if p.phone_raised:
            hc, hs = math.cos(hyaw), math.sin(hyaw)
            owner.append(p.ped_id)
            cls.append(CLASS_PHONE)
            pos.append((px + 0.3 * hc, py + 0.3 * hs))
            z.append(0.9 * p.height)
            size.append((0.08, 0.15))
    if not owner:
        return (
            np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0),
            np.zeros((0, 2)),
        )
    return (
        np.asarray(owner, np.int64), np.asarray(cls, np.int64), np.asarray(pos, np.float64),
        np.asarray(z, np.float64), np.asarray(size, np.float64),
    )


def sample_attributes(
    rng: np.random.Generator, intention: str, child_allowed: bool
) -> dict[str, object]:
    """Draw a person's visible attributes and carried objects.

    Children only appear with a group (``child_allowed``); suitcases are likelier among
    passers and lost visitors (travellers).
    """
    u = rng.random()
    age = "child" if (child_allowed and u < 0.25) else ("senior" if u > 0.9 else "adult")
    gender = "female" if rng.random() < 0.5 else "male"
    if age == "child":
        height = float(rng.uniform(1.05, 1.45))
    else:
        mean = 1.76 if gender == "male" else 1.63
        height = float(np.clip(rng.normal(mean - (0.03 if age == "senior" else 0.0), 0.065),
                               1.45, 2.0))
    has_tie = age == "adult" and gender == "male" and rng.random() < 0.25
    carries: list[int] = []
    if age != "child" and rng.random() < 0.25:
        carries.append(CLASS_BACKPACK)
    if age != "child" and rng.random() < (0.45 if gender == "female" else 0.05):
        carries.append(CLASS_HANDBAG)
    p_suitcase = 0.22 if intention in ("passing", "lost") else 0.05
    if age != "child" and rng.random() < p_suitcase:
        carries.append(CLASS_SUITCASE)
    return dict(
        height=height,
        gender=gender,
        age_group=age,
        has_tie=has_tie,
        carries=tuple(carries),
        appearance=rng.standard_normal(APPEARANCE_DIM),
    )


class Obstacles:
    """Static geometry as numpy arrays, for forces and routing around obstacles."""

    def __init__(self, lobby: LobbyConfig, robot_xy: tuple[float, float], robot_r: float):
        segs = []
        w, d = lobby.width, lobby.depth
        corners = [((0, 0), (w, 0)), ((w, 0), (w, d)), ((w, d), (0, d)), ((0, d), (0, 0))]
        for a, b in corners:
            segs.extend(_wall_pieces(np.array(a, float), np.array(b, float), lobby))
        self.circles = []  # (cx, cy, r)
        self.boxes = []  # (x1, y1, x2, y2)
        for o in lobby.obstacles:
            if o.shape == "circle":
                self.circles.append((o.center[0], o.center[1], o.size[0]))
            else:
                hw, hd = o.size[0] / 2, o.size[1] / 2
                self.boxes.append((o.center[0] - hw, o.center[1] - hd,
                                   o.center[0] + hw, o.center[1] + hd))
        self.circles.append((robot_xy[0], robot_xy[1], robot_r))
        for x1, y1, x2, y2 in self.boxes:
            pts = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
            segs.extend((pts[i], pts[(i + 1) % 4]) for i in range(4))
        self.segments = np.array([[*a, *b] for a, b in segs], dtype=np.float64)  # (S, 4)
        self.circle_arr = np.array(self.circles, dtype=np.float64).reshape(-1, 3)
        self.wall_segments = segs[: len(segs) - 4 * len(self.boxes)]

    def repulsion(
        self, pos: np.ndarray, radius: float, strength: float, rng_: float
    ) -> np.ndarray:
        """(P, 2) exponential repulsion from walls, box edges and circular obstacles [m/s^2]."""
        force = np.zeros_like(pos)
        if len(self.segments):
            a = self.segments[None, :, :2]
            ab = self.segments[None, :, 2:] - a
            ap = pos[:, None, :] - a
            t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
            diff = ap - t[..., None] * ab  # from closest point to pedestrian
            dist = np.linalg.norm(diff, axis=-1)
            near = dist < WALL_CUTOFF
            mag = np.where(near, strength * np.exp((radius - dist) / rng_), 0.0)
            force += (mag[..., None] * diff / np.maximum(dist, 1e-6)[..., None]).sum(1)
        if len(self.circle_arr):
            diff = pos[:, None, :] - self.circle_arr[None, :, :2]
            cdist = np.linalg.norm(diff, axis=-1)
            gap = cdist - self.circle_arr[None, :, 2]
            near = gap < WALL_CUTOFF
            mag = np.where(near, strength * np.exp((radius - gap) / rng_), 0.0)
            force += (mag[..., None] * diff / np.maximum(cdist, 1e-6)[..., None]).sum(1)
        return force

    def blocking(self, p: np.ndarray, q: np.ndarray, margin: float) -> tuple[str, int] | None:
        """The first obstacle the straight walk p->q would hit (inflated by ``margin``)."""
        d = q - p
        dd = float(d[0] * d[0] + d[1] * d[1])
        if dd < 1e-9:
            return None
        best, best_t = None, np.inf
        c = self.circle_arr
        if len(c):
            cp = c[:, :2] - p
            t = np.minimum(np.maximum(cp @ d / dd, 0.0), 1.0)
            closest = p + t[:, None] * d - c[:, :2]
            r2 = (c[:, 2] + margin) ** 2
            hit = (closest * closest).sum(1) < r2
            # A start or goal right next to the obstacle: walk straight, repulsion handles it.
            qc = q - c[:, :2]
            hit &= ((qc * qc).sum(1) >= r2) & ((cp * cp).sum(1) >= r2)
            if hit.any():
                i = int(np.flatnonzero(hit)[np.argmin(t[hit])])
                best, best_t = ("circle", i), float(t[i])
        for i, (x1, y1, x2, y2) in enumerate(self.boxes):
            t = _segment_box_entry(p, q, (x1 - margin, y1 - margin, x2 + margin, y2 + margin))
            if t is not None and t < best_t:
                best, best_t = ("box", i), t
        return best

    def detour(self, p: np.ndarray, q: np.ndarray, margin: float) -> np.ndarray:
        """A waypoint that walks around the first obstacle between p and q (or q itself)."""
        hit = self.blocking(p, q, margin)
        if hit is None:
            return q
        kind, i = hit
        if kind == "circle":
            cx, cy, r = self.circles[i]
            c = np.array((cx, cy))
            d = (q - p) / max(np.linalg.norm(q - p), 1e-9)
            n = np.array((-d[1], d[0]))
            cands = [c + n * (r + margin + 0.25), c - n * (r + margin + 0.25)]
        else:
            x1, y1, x2, y2 = self.boxes[i]
            m = margin + 0.25
            cands = [np.array(v) for v in
                     ((x1 - m, y1 - m), (x2 + m, y1 - m), (x2 + m, y2 + m), (x1 - m, y2 + m))]
        best, best_cost = q, math.inf
        for w in cands:
            if math.hypot(*(w - p)) < 0.4:
                continue  # already at this corner: the next one is needed
            cost = math.hypot(*(w - p)) + math.hypot(*(q - w))
            if self.blocking(w, q, margin) == hit:
                cost += 5.0  # the same obstacle would still be in the way from there
            if cost < best_cost:
                best, best_cost = w, cost
        return best


def _segment_box_entry(p, q, box) -> float | None:
    """Parameter t in [0, 1] where segment p->q enters the axis-aligned box, or None."""
    x1, y1, x2, y2 = box
    t0, t1 = 0.0, 1.0
    d = q - p
    for k, (lo, hi) in enumerate(((x1, x2), (y1, y2))):
        if abs(d[k]) < 1e-12:
            if not lo <= p[k] <= hi:
                return None
            continue
        ta, tb = (lo - p[k]) / d[k], (hi - p[k]) / d[k]
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return None
    if t0 <= 0.0:  # starts inside the inflated box: let the repulsion push it out
        return None
    return t0


def _wall_pieces(a: np.ndarray, b: np.ndarray, lobby: LobbyConfig) -> list:
    """Split the wall a->b at the portals that lie on it."""
    length = float(np.linalg.norm(b - a))
    u = (b - a) / length
    gaps = []
    for p in lobby.portals:
        c = np.array(p.center, float)
        t = float((c - a) @ u)
        off = np.linalg.norm(a + t * u - c)
        if off < 1e-6 and -1e-6 <= t <= length + 1e-6:
            gaps.append((t - p.width / 2, t + p.width / 2))
    gaps.sort()
    pieces, start = [], 0.0
    for g0, g1 in gaps:
        if g0 > start:
            pieces.append((tuple(a + start * u), tuple(a + g0 * u)))
        start = max(start, g1)
    if start < length:
        pieces.append((tuple(a + start * u), tuple(b)))
    return pieces


def social_forces(pos: np.ndarray, vel: np.ndarray, cfg: PedestrianConfig) -> np.ndarray:
    """(P, 2) person-person repulsion with anisotropy [m/s^2].

    Args:
        pos: (P, 2) positions [m].
        vel: (P, 2) velocities [m/s].
        cfg: pedestrian parameters (strength A, range B, radius).
    """
    n = pos.shape[0]
    if n < 2:
        return np.zeros_like(pos)
    diff = pos[:, None, :] - pos[None, :, :]  # from j to i
    dist = np.sqrt((diff * diff).sum(-1))
    dist[np.diag_indices(n)] = np.inf
    nij = diff / dist[..., None]
    mag = cfg.social_strength * np.exp((2 * cfg.radius - np.minimum(dist, SOCIAL_CUTOFF * 4))
                                       / cfg.social_range)
    mag[dist > SOCIAL_CUTOFF] = 0.0
    speed = np.sqrt((vel * vel).sum(1))
    e = vel / np.maximum(speed, 1e-6)[:, None]
    cos_phi = -(e[:, None, :] * nij).sum(-1)  # > 0: j is in front of i
    w = ANISOTROPY + (1 - ANISOTROPY) * 0.5 * (1 + cos_phi)
    return ((mag * w)[..., None] * nij).sum(1)


def formation_velocity(pos: np.ndarray, party: np.ndarray, size: np.ndarray,
                       slot: np.ndarray, goal: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Desired velocities of party members walking in formation [m/s], complex (x + iy).

    The explicit-slot form of the group term of Moussaid et al. 2010: the party's frame is its
    members' centre of mass, heading for the party's waypoint; each member wants the party's
    velocity plus a pull toward its slot in that frame (``SLOT_GAIN``, at most
    ``SLOT_CORRECTION_MAX``). The social and wall forces then act on top, as for anyone.

    Args:
        pos: (F,) complex positions of the members in formation [m].
        party: (F,) int index of each member's party, 0 .. G-1.
        size: (G,) members in formation per party.
        slot: (F,) complex slots in the party frame (real ahead, imaginary left) [m].
        goal: (F,) complex waypoint of the member's party [m].
        speed: (F,) the party's walking speed [m/s].
    """
    g = len(size)
    centre = (np.bincount(party, pos.real, g) + 1j * np.bincount(party, pos.imag, g)) / size
    c = centre[party]
    heading = goal - c
    heading /= np.maximum(np.abs(heading), 1e-6)
    pull = SLOT_GAIN * (c + heading * slot - pos)
    pull *= np.minimum(1.0, SLOT_CORRECTION_MAX / np.maximum(np.abs(pull), 1e-9))
    return speed * heading + pull


FIELD_RESOLUTION = 0.05
"""Grid spacing of the precomputed wall-force field [m]."""


class WallForceField:
    """Wall and obstacle repulsion precomputed on a grid, looked up per step.

    The exact force (:meth:`Obstacles.repulsion`) costs a (P x S) computation every physics step;
    the field costs two index operations. At 5 cm spacing the lookup error is far below the
    contact resolution pymunk enforces anyway.
    """

    def __init__(self, obstacles: Obstacles, width: float, depth: float, radius: float,
                 strength: float, range_: float, resolution: float = FIELD_RESOLUTION):
        self.res = resolution
        pad = 0.5  # people in a doorway stand a little outside the rectangle
        self.origin = np.array((-pad, -pad))
        nx = int(math.ceil((width + 2 * pad) / resolution)) + 1
        ny = int(math.ceil((depth + 2 * pad) / resolution)) + 1
        xs = self.origin[0] + np.arange(nx) * resolution
        ys = self.origin[1] + np.arange(ny) * resolution
        gx, gy = np.meshgrid(xs, ys)
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        field = np.empty_like(pts)
        for s in range(0, len(pts), 8192):
            field[s:s + 8192] = obstacles.repulsion(pts[s:s + 8192], radius, strength, range_)
        self.field = field.reshape(ny, nx, 2)
        self.shape = (ny, nx)
        self._max_index = np.array((nx - 1, ny - 1))

    def __call__(self, pos: np.ndarray) -> np.ndarray:
        """(P, 2) repulsion at positions ``pos`` (P, 2) [m/s^2] (nearest grid point)."""
        idx = ((pos - self.origin) * (1.0 / self.res) + 0.5).astype(np.intp)
        idx = np.minimum(np.maximum(idx, 0), self._max_index)
        return self.field[idx[:, 1], idx[:, 0]]


_FIELD_CACHE: dict[tuple, WallForceField] = {}


def wall_force_field(lobby: LobbyConfig, robot_xy: tuple[float, float], robot_r: float,
                     ped: PedestrianConfig) -> WallForceField:
    """The (cached) wall-force field of a lobby; the key is the frozen geometry and parameters."""
    key = (lobby, tuple(robot_xy), robot_r, ped.radius, ped.wall_strength, ped.wall_range)
    field_ = _FIELD_CACHE.get(key)
    if field_ is None:
        if len(_FIELD_CACHE) > 16:
            _FIELD_CACHE.clear()
        field_ = WallForceField(Obstacles(lobby, robot_xy, robot_r), lobby.width, lobby.depth,
                                ped.radius, ped.wall_strength, ped.wall_range)
        _FIELD_CACHE[key] = field_
    return field_
