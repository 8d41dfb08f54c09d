"""The lobby world: a pymunk space with walls, obstacles, the robot and walking pedestrians.

``World(cfg, rng)`` builds a fresh ``pymunk.Space`` (never a rewound one: pymunk caches contact
impulses, so only a fresh space replays bit for bit). ``step(dt)`` advances arrivals, behaviours,
social-force steering, physics, poses and departures; ``snapshot()`` returns frozen arrays.
The world knows nothing of rewards, observation spaces or time limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pymunk
import pymunk.batch

from lobby_sim.config import INTENTIONS, ScenarioConfig
from lobby_sim.intentions import BEHAVIOURS, GroupMember, GroupPlan
from lobby_sim.pedestrians import (
    ANISOTROPY,
    HOLD_GAIN,
    HOLD_SPEED_MAX,
    MATE_REPULSION,
    PED_CATEGORY,
    PED_COLLISION_TYPE,
    Obstacles,
    Pedestrian,
    carried_objects,
    formation_velocity,
    sample_attributes,
    turn_toward,
    wall_force_field,
    wrap_angle,
)
from lobby_sim.snapshot import WorldSnapshot

STATIC_CATEGORY = 0b01
"""pymunk shape-filter category of walls and obstacles (what blocks sight)."""

ROUTE_PERIOD = 1.0
"""How often a pedestrian re-plans its way around obstacles [s]."""

ROUTE_MARGIN = 0.15
"""Clearance a route keeps from obstacles beyond the body radius [m]."""

FORCED_EXIT_GRACE = 90.0
"""A visitor still inside this long after ``max_stay`` is removed (and counted) [s]."""

PED_MASS = 70.0
"""Body mass of a pedestrian [kg] (only matters for contacts)."""

BEHAVIOUR_PERIOD = 0.25
"""Behaviours (the pedestrians' decisions) run at 4 Hz, the policy's rate [s]."""

STEER_PERIOD = 0.1
"""Social forces and poses are updated at 10 Hz; pymunk integrates and resolves contacts at
the physics rate in between (crowd simulators commonly steer at 4-10 Hz) [s]."""

HEADING_CHANGE = math.radians(30.0)
"""A change of walking direction larger than this between 1 Hz samples counts as a turn [rad]."""

_POS_VEL = pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.VELOCITY


ANISOTROPY_W0 = ANISOTROPY + (1 - ANISOTROPY) * 0.5
ANISOTROPY_W1 = (1 - ANISOTROPY) * 0.5


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _turn_toward(cur: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Vectorised :func:`turn_toward`: turn by at most ``max_step`` [rad] the short way."""
    return _wrap(cur + np.minimum(np.maximum(_wrap(target - cur), -max_step), max_step))


class PartyStreams(NamedTuple):
    """A party's own random streams (``episode.random_streams = "per_person"``).

    Attributes:
        door: its tries at the doorway (size and places; a party that waits tries again).
        members: its members once it enters (exit, attributes, plan, each one's own streams).
    """

    door: np.random.Generator
    members: np.random.Generator


@dataclass
class VisitRecord:
    """What happened to one visitor, kept for summaries and tests (times [s], lengths [m])."""

    ped_id: int
    intention: str
    group_id: int
    hurried: bool
    entered_at: float
    entry_portal: str
    left_at: float | None = None
    exit_portal: str | None = None
    distance_walked: float = 0.0
    time_walking: float = 0.0
    heading_changes: int = 0
    forced_out: bool = False
    engaged: bool = False
    annoyed: bool = False
    greeted_count: int = 0
    served: bool = False

    @property
    def mean_walking_speed(self) -> float:
        """Mean speed while walking [m/s] (nan if it never walked)."""
        return self.distance_walked / self.time_walking if self.time_walking > 0 else math.nan


class Robot:
    """The robot: a fixed base and a head that turns at a bounded rate within its limits."""

    def __init__(self, cfg: ScenarioConfig):
        rc = cfg.robot
        self.position = np.array(rc.position, dtype=np.float64)
        self.yaw = float(rc.yaw)
        self.head_yaw = float(rc.yaw)
        self.head_command = float(rc.yaw)
        self.limit = rc.head_yaw_limit
        self.rate = rc.head_turn_rate
        self.busy_until = -1.0
        self.action_id = 0
        self.targets: tuple[int, ...] = ()

    def command_head(self, yaw: float) -> None:
        """Ask the head to turn to world yaw ``yaw`` [rad], clamped to the head's range."""
        rel = float(np.clip(wrap_angle(yaw - self.yaw), -self.limit, self.limit))
        self.head_command = float(wrap_angle(self.yaw + rel))

    def busy(self, now: float) -> bool:
        """Whether an action is still being executed at time ``now`` [s]."""
        return now < self.busy_until

    def update(self, dt: float, now: float) -> None:
        """Turn the head toward its command; forget the action once it is done."""
        if not self.busy(now) and self.action_id:
            self.action_id, self.targets = 0, ()
            self.head_command = self.yaw
        self.head_yaw = turn_toward(self.head_yaw, self.head_command, self.rate * dt)


class World:
    """A lobby with a robot and pedestrians, advanced by :meth:`step`.

    Args:
        cfg: the scenario.
        rng: the only source of randomness (arrivals, attributes, behaviours). With
            ``cfg.episode.random_streams == "per_person"`` it draws the arrivals and a seed per
            party, from which the party's and each member's own streams come.
        warmup: seconds simulated before time 0, so the lobby is not empty at the start [s].
    """

    def __init__(self, cfg: ScenarioConfig, rng: np.random.Generator, warmup: float = 0.0):
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng: expected a numpy.random.Generator (seed it via reset(seed=...))")
        self.cfg = cfg
        self.rng = rng
        self._per_person = cfg.episode.random_streams == "per_person"
        self.time = 0.0
        self.start_hour = float(rng.uniform(*cfg.episode.start_hour))
        self.robot = Robot(cfg)
        self.robot_xy = self.robot.position
        self.robot_yaw = self.robot.yaw
        self.space = pymunk.Space()
        self.space.iterations = 10
        # pymunk's default slop (0.1) is tuned for pixels; in metres that allows 10 cm overlaps.
        self.space.collision_slop = 0.01
        self._build_static()
        self.obstacles = Obstacles(cfg.lobby, cfg.robot.position, cfg.robot.radius)
        self._walls = wall_force_field(cfg.lobby, cfg.robot.position, cfg.robot.radius,
                                       cfg.pedestrians)
        self._since_tick = 0.0
        self._since_steer = 0.0
        lob = cfg.lobby
        self._room_centre = np.array((lob.width / 2, lob.depth / 2))
        self._room_half = np.array((lob.width / 2 + 0.2, lob.depth / 2 + 0.2))
        self.peds: list[Pedestrian] = []
        self._rebuild_arrays()
        self._bodies: dict[int, Pedestrian] = {}
        self._plans: dict[int, GroupPlan] = {}
        self.records: dict[int, VisitRecord] = {}
        self.events: list[tuple[str, int]] = []
        """(kind, ped_id) since the last :meth:`drain_events`: "arrived", "left"."""
        self._next_id = 1
        self._next_group = 1
        self._forced_attributes: dict[str, Any] = {}
        self._portal_frames: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {}
        self._portal_arrival_p = self._normalised([p.arrival_weight for p in cfg.lobby.portals])
        self._mix_names = [k for k in INTENTIONS if cfg.arrivals.intention_mix.get(k, 0) > 0]
        self._mix_p = self._normalised([cfg.arrivals.intention_mix[k] for k in self._mix_names])
        self._next_arrival = self._draw_interarrival()
        # Parties waiting for a free spawn spot: (intention, portal index, their streams).
        self._pending: list[tuple[str, int, PartyStreams | None]] = []
        for _ in range(int(rng.poisson(cfg.arrivals.initial_parties))):
            self._pending.append(self._draw_party())
        if warmup > 0:
            dt = 1.0 / cfg.episode.sim_hz
            for _ in range(int(round(warmup / dt))):
                self.step(dt)
            self._shift_clock(-self.time)
            self.events.clear()

    # ---------------------------------------------------------------------------------
    # construction

    @staticmethod
    def _normalised(w: list[float]) -> np.ndarray:
        a = np.asarray(w, dtype=np.float64)
        return a / a.sum()

    def _build_static(self) -> None:
        lob = self.cfg.lobby
        body = self.space.static_body
        obstacles = Obstacles(lob, self.cfg.robot.position, self.cfg.robot.radius)
        shapes: list[pymunk.Shape] = []
        for a, b in obstacles.wall_segments:
            shapes.append(pymunk.Segment(body, a, b, 0.05))
        for o in lob.obstacles:
            if o.shape == "circle":
                shapes.append(pymunk.Circle(body, o.size[0], tuple(o.center)))
            else:
                hw, hd = o.size[0] / 2, o.size[1] / 2
                cx, cy = o.center
                shapes.append(pymunk.Poly(body, [(cx - hw, cy - hd), (cx + hw, cy - hd),
                                                  (cx + hw, cy + hd), (cx - hw, cy + hd)]))
        shapes.append(pymunk.Circle(body, self.cfg.robot.radius, tuple(self.cfg.robot.position)))
        for s in shapes:
            s.friction = 0.0
            s.elasticity = 0.0
            s.filter = pymunk.ShapeFilter(categories=STATIC_CATEGORY)
        self.space.add(*shapes)

    def _shift_clock(self, delta: float) -> None:
        """Move the time origin (after warm-up, time 0 is the episode start)."""
        self.time += delta
        self.start_hour += -delta / 3600.0
        self._next_arrival += delta
        self._entered = self._entered + delta
        for p in self.peds:
            p.entered_at += delta
            p.next_route_time += delta
            b = p.behaviour
            if getattr(b, "react_until", -1.0) >= 0:
                b.react_until += delta
        for plan in self._plans.values():
            for name in ("paused_until", "engaged_until", "next_route_time"):
                if getattr(plan, name) >= 0:
                    setattr(plan, name, getattr(plan, name) + delta)
        for r in self.records.values():
            r.entered_at += delta
            if r.left_at is not None:
                r.left_at += delta
        self.robot.busy_until += delta

    # ---------------------------------------------------------------------------------
    # queries (the WorldView the behaviours use, and what the env/expert read)

    @property
    def clock_hour(self) -> float:
        """Lobby clock, hour of day [h]."""
        return (self.start_hour + self.time / 3600.0) % 24.0

    def exit_point(self, ped: Pedestrian) -> np.ndarray:
        """A point just outside ``ped``'s exit portal (or a veer-away point first) [m]."""
        veer = ped.extra.get("veer_point")
        if veer is not None:
            if math.hypot(*(ped.position - veer)) > 0.6:
                return veer
            del ped.extra["veer_point"]
        portal = self._portal(ped.exit_portal)
        return self._portal_point(portal, -0.8)

    def poi_positions(self) -> list[np.ndarray]:
        """Positions of the points of interest [m]."""
        return [np.array(p.position, float) for p in self.cfg.lobby.points_of_interest]

    def random_waiting_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A random spot in the waiting area [m], drawn from ``rng`` (the asking person's)."""
        x1, y1, x2, y2 = self.cfg.lobby.waiting_area
        return np.array((rng.uniform(x1 + 0.3, x2 - 0.3), rng.uniform(y1 + 0.3, y2 - 0.3)))

    def _spot_in_front(self, dist: float, spread: float, rng: np.random.Generator
                       ) -> np.ndarray:
        ang = self.robot.yaw + float(rng.uniform(-spread, spread))
        p = self.robot.position + dist * np.array((math.cos(ang), math.sin(ang)))
        lob = self.cfg.lobby
        return np.clip(p, 0.6, (lob.width - 0.6, lob.depth - 0.6))

    def photo_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A spot in front of the robot at the scenario's photo distance [m], from ``rng``."""
        lo, hi = self.cfg.lobby.photo_spot_distance
        # Keep clear of the range ends: people stop up to half a metre short of their spot.
        return self._spot_in_front(float(rng.uniform(lo + 0.5, hi - 0.6)), 0.5, rng)

    def service_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A spot about 1 m in front of the robot [m], drawn from ``rng``."""
        return self._spot_in_front(float(rng.uniform(0.9, 1.15)), 0.35, rng)

    def clamp_inside(self, point: np.ndarray) -> np.ndarray:
        """``point`` moved at least 0.6 m inside the walls and out of obstacles [m]."""
        lob = self.cfg.lobby
        p = np.array((min(max(float(point[0]), 0.6), lob.width - 0.6),
                      min(max(float(point[1]), 0.6), lob.depth - 0.6)))
        for cx, cy, r in self.obstacles.circles:
            d = p - (cx, cy)
            dist = math.hypot(*d)
            if dist < r + 0.5:
                p = np.array((cx, cy)) + d / max(dist, 1e-6) * (r + 0.5)
        for x1, y1, x2, y2 in self.obstacles.boxes:
            if x1 - 0.5 < p[0] < x2 + 0.5 and y1 - 0.5 < p[1] < y2 + 0.5:
                p[1] = y2 + 0.5 if p[1] > (y1 + y2) / 2 else y1 - 0.5
        return p

    def detour(self, start: np.ndarray, goal: np.ndarray, half_width: float = 0.0) -> np.ndarray:
        """A waypoint around the first obstacle between start and goal, or ``goal`` [m].

        ``half_width`` widens the walker (a party's outer members beside its centre) [m].
        """
        return self.obstacles.detour(start, goal, self.cfg.pedestrians.radius + ROUTE_MARGIN
                                     + half_width)

    def group_members(self, group_id: int) -> list[Pedestrian]:
        """Pedestrians of party ``group_id`` still present."""
        return [p for p in self.peds if p.group_id == group_id]

    def pedestrian(self, ped_id: int) -> Pedestrian | None:
        """The pedestrian with id ``ped_id`` if present."""
        return self._bodies.get(ped_id)

    def pedestrians_near(self, point: np.ndarray, radius: float) -> list[int]:
        """Ids of pedestrians within ``radius`` [m] of ``point``."""
        pt = np.asarray(point, float)
        return [p.ped_id for p in self.peds if float(np.linalg.norm(p.position - pt)) <= radius]

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight line a->b is free of walls and obstacles."""
        flt = pymunk.ShapeFilter(mask=STATIC_CATEGORY)
        return self.space.segment_query_first(tuple(a), tuple(b), 0.0, flt) is None

    def drain_events(self) -> list[tuple[str, int]]:
        """Return and clear the arrival/departure events since the last call."""
        ev, self.events = self.events, []
        return ev

    # ---------------------------------------------------------------------------------
    # robot

    def start_robot_action(self, action_id: int, target_ids: list[int], duration: float) -> None:
        """Start executing an action addressed to ``target_ids`` for ``duration`` seconds.

        The head turns to the centroid of the targets that are present (paper §III-C).
        """
        self.robot.action_id = int(action_id)
        self.robot.targets = tuple(int(t) for t in target_ids)
        self.robot.busy_until = self.time + float(duration)
        self._aim_head()

    def _aim_head(self) -> None:
        pts = [self._bodies[t].position for t in self.robot.targets if t in self._bodies]
        if pts:
            # The centroid as np.mean(pts, axis=0) computes it (a sum in order, then one
            # division), bit for bit, without its array conversion: this runs every physics
            # step while the robot acts.
            sx, sy = pts[0]
            for p in pts[1:]:
                sx += p[0]
                sy += p[1]
            k = len(pts)
            rx, ry = self.robot.position
            self.robot.command_head(math.atan2(float(sy / k - ry), float(sx / k - rx)))

    def apply_response(self, ped_id: int, kind: str) -> None:
        """Make pedestrian ``ped_id`` react to the robot ("engage", "acknowledge", ...)."""
        ped = self._bodies.get(ped_id)
        if ped is None:
            return
        ped.behaviour.on_response(ped, self, kind)
        rec = self.records[ped_id]
        rec.greeted_count = ped.greeted_count
        rec.engaged |= kind == "engage"
        rec.annoyed |= kind == "annoyed"

    # ---------------------------------------------------------------------------------
    # arrivals

    def _draw_interarrival(self) -> float:
        rate = self.cfg.arrivals.rate_per_minute / 60.0
        return self.time + (float(self.rng.exponential(1.0 / rate)) if rate > 0 else math.inf)

    def _draw_intention(self) -> str:
        return self._mix_names[int(self.rng.choice(len(self._mix_names), p=self._mix_p))]

    def _draw_portal(self) -> int:
        return int(self.rng.choice(len(self.cfg.lobby.portals), p=self._portal_arrival_p))

    def _draw_party(self) -> tuple[str, int, PartyStreams | None]:
        """A new party's (intention, portal index, streams), drawn from the arrival stream."""
        intention, portal = self._draw_intention(), self._draw_portal()
        return intention, portal, self._party_streams()

    def _party_streams(self) -> PartyStreams | None:
        """A new party's own streams with per-person streams (a seed from ``rng``), else None."""
        if not self._per_person:
            return None
        door, members = np.random.default_rng(int(self.rng.integers(2**63))).spawn(2)
        return PartyStreams(door, members)

    def _portal(self, name: str):
        return next(p for p in self.cfg.lobby.portals if p.name == name)

    def _portal_frame(self, portal) -> tuple[tuple[float, float], tuple[float, float]]:
        """(inward normal, tangent) of a portal's wall, as float pairs (cached per portal)."""
        frame = self._portal_frames.get(portal.name)
        if frame is None:
            lob = self.cfg.lobby
            x, y = portal.center
            if abs(x) < 1e-6:
                n = (1.0, 0.0)
            elif abs(x - lob.width) < 1e-6:
                n = (-1.0, 0.0)
            elif abs(y) < 1e-6:
                n = (0.0, 1.0)
            else:
                n = (0.0, -1.0)
            frame = self._portal_frames[portal.name] = (n, (-n[1], n[0]))
        return frame

    def _portal_point(self, portal, inward: float, lateral: float = 0.0) -> np.ndarray:
        """The point ``inward`` [m] into the lobby and ``lateral`` [m] along a portal's wall."""
        # In Python floats: the same IEEE operations as on (2,) arrays, in the same order,
        # without numpy's per-call cost (a waiting party asks every substep).
        (nx, ny), (tx, ty) = self._portal_frame(portal)
        cx, cy = portal.center
        return np.array((float(cx) + inward * nx + lateral * tx,
                         float(cy) + inward * ny + lateral * ty))

    def _choose_exit(self, entry: str, intention: str, rng: np.random.Generator) -> str:
        portals = self.cfg.lobby.portals
        w = np.array([p.exit_weight for p in portals], float)
        if intention == "passing" and len(portals) > 1:
            w = np.where([p.name == entry for p in portals], 0.0, w)
            if w.sum() <= 0:
                w = np.array([p.exit_weight for p in portals], float)
        return portals[int(rng.choice(len(portals), p=w / w.sum()))].name

    def spawn_party(self, intention: str, portal: str, **attributes: Any) -> list[int]:
        """Add a party now at the portal named ``portal`` (scripted scenarios and tests).

        Args:
            intention: one of ``config.INTENTIONS``.
            portal: a portal name of the lobby.
            **attributes: fixed attributes for every member (e.g. ``hurried=True``,
                ``gender="female"``, ``carries=(4,)``), overriding the drawn ones.

        Returns:
            The ids of the new pedestrians ([] if the doorway was occupied).
        """
        if intention not in INTENTIONS:
            raise ValueError(f"intention: expected one of {INTENTIONS}, got {intention!r}")
        names = [p.name for p in self.cfg.lobby.portals]
        if portal not in names:
            raise ValueError(f"portal: expected one of {names}, got {portal!r}")
        self._sync_to_peds()
        first = self._next_id
        self._forced_attributes = attributes
        try:
            ok = self._spawn_party(intention, names.index(portal), self._party_streams())
        finally:
            self._forced_attributes = {}
        self._rebuild_arrays()
        return list(range(first, self._next_id)) if ok else []

    def _spawn_party(self, intention: str, portal_index: int,
                     streams: PartyStreams | None = None) -> bool:
        """Add a party at a portal; False (try later) if the doorway is occupied.

        Called right after :meth:`_sync_to_peds` (the objects and the arrays agree). Each try
        draws the party's size and places from ``streams.door`` (else the world's stream); its
        members, once it enters, from ``streams.members``.
        """
        cfg = self.cfg
        rng = self.rng if streams is None else streams.door
        members_rng = self.rng if streams is None else streams.members
        portal = cfg.lobby.portals[portal_index]
        size = int(rng.integers(cfg.arrivals.group_size[0], cfg.arrivals.group_size[1] + 1)) \
            if intention == "group" else 1
        half = max(portal.width / 2 - 0.35, 0.0)
        if size == 1:
            spots = [self._portal_point(portal, 0.45, float(rng.uniform(-half, half)))]
        else:
            # Side by side as far as the doorway allows, then in rows behind (0.6 m apart).
            per_row = max(1, min(size, int(2 * half / 0.6) + 1))
            spots = []
            for k in range(size):
                row, col = divmod(k, per_row)
                n_row = min(per_row, size - row * per_row)
                lat = 0.0 if n_row == 1 else -half + 2 * half * col / (n_row - 1)
                spots.append(self._portal_point(portal, 0.45 + 0.6 * row, lat))
        # Both callers sync the objects first, so the arrays hold the positions, unless this
        # call follows another's new arrivals (not in the arrays until they are rebuilt).
        aligned = self._pos.shape[0] == len(self.peds)
        positions = self._pos if aligned else np.array([p.pos for p in self.peds])
        if self.peds and _doorway_taken(positions, spots, 2 * cfg.pedestrians.radius + 0.1):
            return False
        group_id = -1
        if intention == "group":
            group_id = self._next_group
            self._next_group += 1
        exit_name = self._choose_exit(portal.name, intention, members_rng)
        n, _ = self._portal_frame(portal)
        members = []
        for k, s in enumerate(spots):
            members.append(self._add_pedestrian(
                intention, s, math.atan2(n[1], n[0]), group_id, portal.name, exit_name,
                child_ok=size > 1 and k > 0, rng=members_rng))
        if intention == "group":
            plan = GroupPlan(group_id, members[0].ped_id, members_rng)
            self._plans[group_id] = plan
            for k, m in enumerate(members):
                m.behaviour = GroupMember(m, self, plan, k)
        return True

    def _add_pedestrian(self, intention: str, pos: np.ndarray, yaw: float, group_id: int,
                        entry: str, exit_name: str, child_ok: bool,
                        rng: np.random.Generator) -> Pedestrian:
        cfg = self.cfg.pedestrians
        attrs = sample_attributes(rng, intention, child_allowed=child_ok)
        hurried = intention == "passing" and rng.random() < self.cfg.arrivals.hurried_fraction
        forced = dict(self._forced_attributes)
        hurried = bool(forced.pop("hurried", hurried))
        attrs.update(forced)
        speed = float(np.clip(rng.normal(*cfg.preferred_speed), 0.8, cfg.max_speed / 1.3))
        if hurried:
            speed *= cfg.hurried_speed_factor
        if attrs["age_group"] == "senior":
            speed *= 0.85
        body = pymunk.Body(PED_MASS, math.inf)
        body.position = (float(pos[0]), float(pos[1]))
        shape = pymunk.Circle(body, cfg.radius)
        shape.friction = 0.0
        shape.elasticity = 0.0
        shape.collision_type = PED_COLLISION_TYPE
        shape.filter = pymunk.ShapeFilter(categories=PED_CATEGORY)
        self.space.add(body, shape)
        ped = Pedestrian(
            ped_id=self._next_id, body=body, intention=intention, group_id=group_id,
            hurried=hurried, sociability=float(rng.beta(2.0, 2.0)), preferred_speed=speed,
            entered_at=self.time, entry_portal=entry, exit_portal=exit_name,
            body_yaw=yaw, head_yaw=yaw, **attrs,
        )
        ped.pos = np.array(pos, dtype=np.float64)
        if self._per_person:
            ped.rng, ped.response_rng = rng.spawn(2)
        else:
            ped.rng = self.rng
        self._next_id += 1
        self.peds.append(ped)
        self._bodies[ped.ped_id] = ped
        if intention != "group":
            ped.behaviour = BEHAVIOURS[intention](ped, self)
        self.records[ped.ped_id] = VisitRecord(ped.ped_id, intention, group_id, hurried,
                                               self.time, entry)
        self.events.append(("arrived", ped.ped_id))
        return ped

    # ---------------------------------------------------------------------------------
    # the step

    def step(self, dt: float) -> None:
        """Advance the world by ``dt`` seconds (the env uses 1 / sim_hz).

        :func:`step_worlds` steps several worlds in the same phases, with the steering and
        the pose update computed over all of them at once.
        """
        if self._begin_step(dt):
            self._steer(max(STEER_PERIOD, dt), dt)
        if self._physics_step(dt):
            self._update_poses()
            self._end_steer_period()
        self._robot_step(dt)

    def _begin_step(self, dt: float) -> bool:
        """Arrivals and (when due) behaviours; whether the pedestrians steer in this step."""
        if not dt > 0:
            raise ValueError(f"dt: expected a positive time step [s], got {dt!r}")
        self._arrivals()
        self._since_tick += dt
        if self._since_tick >= BEHAVIOUR_PERIOD - 1e-9 or self._dirty:
            self._behaviour_tick(self._since_tick)
            self._since_tick = 0.0
        return self._since_steer == 0.0 and bool(self.peds)

    def _physics_step(self, dt: float) -> bool:
        """Step the physics; whether a steering period ended (the bodies are then read back)."""
        self.space.step(dt)
        self.time += dt
        self._since_steer += dt
        if self._since_steer >= STEER_PERIOD - 1e-9:
            self._read_bodies()
            return True
        return False

    def _end_steer_period(self) -> None:
        """After the poses of a steering period: departures, and the next period begins."""
        self._since_steer = 0.0
        self._departures()

    def _robot_step(self, dt: float) -> None:
        if self.robot.busy(self.time):
            self._aim_head()
        self.robot.update(dt, self.time)

    def _arrivals(self) -> None:
        while self.time >= self._next_arrival:
            self._pending.append(self._draw_party())
            self._next_arrival = self._draw_interarrival()
        if self._pending:
            self._sync_to_peds()
            before = len(self.peds)
            self._pending = [pp for pp in self._pending if not self._spawn_party(*pp)]
            if len(self.peds) != before:
                self._rebuild_arrays()

    # -- per-pedestrian arrays ----------------------------------------------------------
    # Kinematics live in numpy arrays aligned with ``self.peds``; the Pedestrian objects are
    # refreshed from them only when behaviours run (every BEHAVIOUR_PERIOD) or on a snapshot.

    def _rebuild_arrays(self) -> None:
        peds = self.peds
        n = len(peds)
        self._pos = np.array([p.pos for p in peds], dtype=np.float64).reshape(n, 2)
        self._vel = np.array([tuple(p.body.velocity) for p in peds], np.float64).reshape(n, 2)
        self._body_yaw = np.array([p.body_yaw for p in peds], np.float64)
        self._head_yaw = np.array([p.head_yaw for p in peds], np.float64)
        self._walked = np.array([p.distance_walked for p in peds], np.float64)
        self._walk_time = np.array([p.time_walking for p in peds], np.float64)
        self._turns = np.array([p.heading_changes for p in peds], np.int64)
        self._last_heading = np.array(
            [np.nan if p.last_heading is None else p.last_heading for p in peds], np.float64)
        self._entered = np.array([p.entered_at for p in peds], np.float64)
        # Companions repel each other less than strangers (MATE_REPULSION); None: no parties.
        gid = np.array([p.group_id for p in peds], np.int64)
        mates = (gid[:, None] == gid[None, :]) & (gid[:, None] >= 0)
        self._repulsion_scale = np.where(mates, MATE_REPULSION, 1.0) if mates.any() else None
        # The order in which pymunk iterates bodies (swap-delete on removal) -> our order.
        buf = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, buf)
        native = np.frombuffer(buf.int_buf(), dtype=np.int64)
        ours = {p.body.id: i for i, p in enumerate(peds)}
        # Static bodies are listed too: keep the rows that are pedestrians.
        self._native_rows = np.array([i for i, b in enumerate(native) if int(b) in ours], np.intp)
        self._native_to_ours = np.array([ours[int(native[i])] for i in self._native_rows],
                                        np.intp)
        self._native_count = len(native)
        self._dirty = True
        self._objects_current = False

    def _sync_to_peds(self) -> None:
        """Copy the array state onto the Pedestrian objects (before behaviours read them).

        Nothing to do when no array has been replaced since the last copy (arrays are only ever
        replaced, never written in place, and nothing but this writes those object fields). A
        party waiting at a doorway asks for a copy every substep, while the arrays change once a
        steering period (every other substep at 20 Hz), and a behaviour tick often follows an
        arrival's copy within the same substep.
        """
        if self._objects_current:
            return
        self._objects_current = True
        # tolist() gives the Python floats and ints that float() and int() of each element give.
        # Each position a row of one fresh copy of the array: the values of a copy of its own,
        # at one copy per call instead of one per pedestrian.
        rows = zip(self.peds, list(self._pos.copy()), self._body_yaw.tolist(),
                   self._head_yaw.tolist(), self._walked.tolist(), self._walk_time.tolist(),
                   self._turns.tolist(), self._last_heading.tolist())
        for p, pos, body, head, walked, walking, turns, lh in rows:
            p.pos = pos
            p.body_yaw, p.head_yaw = body, head
            p.distance_walked, p.time_walking, p.heading_changes = walked, walking, turns
            p.last_heading = None if math.isnan(lh) else lh

    def _behaviour_tick(self, dt: float) -> None:
        """Run the behaviours and re-plan routes; gather their requests into arrays."""
        self._dirty = False
        peds = self.peds
        n = len(peds)
        self._sync_to_peds()
        for p in peds:
            p.behaviour.update(p, self, dt)
        radius = self.cfg.pedestrians.radius
        self._target = np.zeros((n, 2))
        self._speed = np.zeros(n)
        self._final = np.zeros(n, bool)
        self._hold = np.zeros(n, bool)
        self._face = np.full(n, np.nan)
        self._look = np.full((n, 2), np.nan)
        self._head_off = np.zeros(n)
        form_rows, form_keys, form_slot = [], [], []
        for i, p in enumerate(peds):
            if p.slot is not None and p.goal is not None:
                # Walking in a party's formation: the party has routed its centre already.
                form_rows.append(i)
                form_keys.append(p.group_id)
                form_slot.append(p.slot)
                p.waypoint = None
                self._target[i] = p.goal
                self._speed[i] = p.desired_speed
            elif p.goal is not None and p.desired_speed > 0:
                if self.time >= p.next_route_time or p.waypoint is None:
                    p.waypoint = self.obstacles.detour(p.pos, p.goal, radius + ROUTE_MARGIN)
                    p.next_route_time = self.time + ROUTE_PERIOD
                self._target[i] = p.waypoint
                self._speed[i] = p.desired_speed
                self._final[i] = p.waypoint is p.goal
            elif p.hold_spot and p.goal is not None:
                self._target[i] = p.goal  # the spot it stands at on purpose (HOLD_GAIN)
                self._hold[i] = True
            else:
                self._target[i] = p.pos
            if p.face_yaw is not None:
                self._face[i] = p.face_yaw
            if p.look_at is not None:
                self._look[i] = p.look_at
            self._head_off[i] = p.head_offset
        self._form_rows = None
        if form_rows:
            parties = {g: k for k, g in enumerate(dict.fromkeys(form_keys))}
            self._form_rows = np.array(form_rows, np.intp)
            self._form_party = np.array([parties[g] for g in form_keys], np.intp)
            self._form_size = np.bincount(self._form_party).astype(np.float64)
            self._form_slot = np.array(form_slot, np.complex128)
        cfg = self.cfg.pedestrians
        self._cap = np.minimum(cfg.max_speed, 1.3 * self._speed + 0.3)
        self._any_hold = bool(self._hold.any())
        self._has_face = ~np.isnan(self._face)
        self._has_look = ~np.isnan(self._look[:, 0])
        self._any_look = bool(self._has_look.any())
        self._target_z = self._target[:, 0] + 1j * self._target[:, 1]

    def _read_bodies(self) -> None:
        if self.peds:
            self._pos, self._vel = self._body_state()
            self._objects_current = False

    def _body_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) positions and velocities read from pymunk, in ``self.peds`` order."""
        buf = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, _POS_VEL, buf)
        data = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 4)
        state = np.empty((len(self.peds), 4))
        state[self._native_to_ours] = data[self._native_rows]
        return state[:, :2], state[:, 2:]

    def _steer(self, period: float, dt: float) -> None:
        """Social-force steering for everyone at once, handed to pymunk as forces."""
        steer_worlds([self], period, dt)

    def _apply_forces(self, force: np.ndarray) -> None:
        """Give pymunk the steering ``force`` (P,) complex [N] of ``self.peds``, for one step."""
        rows = np.zeros((self._native_count, 2))
        mine = force[self._native_to_ours]
        rows[self._native_rows, 0] = mine.real
        rows[self._native_rows, 1] = mine.imag
        buf = pymunk.batch.Buffer()
        buf.set_float_buf(rows.tobytes())
        pymunk.batch.set_space_bodies(self.space, pymunk.batch.BodyFields.FORCE, buf)

    _diag_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def _diag(cls, n: int) -> tuple[np.ndarray, np.ndarray]:
        idx = cls._diag_cache.get(n)
        if idx is None:
            idx = cls._diag_cache[n] = np.diag_indices(n)
        return idx

    def _update_poses(self) -> None:
        """Body and head yaw, walked distance and turns after the steering period just ended."""
        update_poses_worlds([self])

    def _departures(self) -> None:
        n = len(self.peds)
        if n == 0:
            return
        lob = self.cfg.lobby
        max_stay = self.cfg.pedestrians.max_stay
        # Cheap common case first: everyone inside and nobody overdue.
        outside = np.abs(self._pos - self._room_centre).max(0) > self._room_half
        if not outside.any() and self.time - self._entered.min() <= max_stay:
            return
        x, y = self._pos[:, 0], self._pos[:, 1]
        outside = (x < -0.2) | (y < -0.2) | (x > lob.width + 0.2) | (y > lob.depth + 0.2)
        stay = self.time - self._entered
        forced = stay > max_stay + FORCED_EXIT_GRACE
        overdue = stay > max_stay
        self._sync_to_peds()
        keep = []
        for i, p in enumerate(self.peds):
            if not outside[i] and not forced[i]:
                if overdue[i] and not p.leaving:
                    p.behaviour.leave(p, self)
                    self._dirty = True
                keep.append(p)
                continue
            rec = self.records[p.ped_id]
            rec.left_at = self.time
            rec.exit_portal = p.exit_portal
            rec.distance_walked = p.distance_walked
            rec.time_walking = p.time_walking
            rec.heading_changes = p.heading_changes
            rec.forced_out = bool(forced[i])
            rec.served = bool(p.extra.get("served", False))
            self.space.remove(p.body, *p.body.shapes)
            del self._bodies[p.ped_id]
            self.events.append(("left", p.ped_id))
        if len(keep) != len(self.peds):
            self.peds = keep
            self._rebuild_arrays()
            live_groups = {p.group_id for p in keep}
            for g in [g for g in self._plans if g not in live_groups]:
                del self._plans[g]

    # ---------------------------------------------------------------------------------
    # snapshot

    def snapshot(self) -> WorldSnapshot:
        """A frozen copy of the current state (arrays; no pymunk objects)."""
        peds = self.peds
        n = len(peds)
        if n == 0:
            arrays = WorldSnapshot.empty_arrays()
        else:
            # Read pymunk afresh (between two steering updates the arrays are up to one physics
            # step old) without storing it: observing must not change the future.
            pos, vel = self._body_state()
            owner, cls, opos, oz, osize = carried_objects(peds, pos, self._body_yaw,
                                                          self._head_yaw)
            arrays = dict(
                ped_ids=np.array([p.ped_id for p in peds], np.int64),
                positions=pos,
                velocities=vel,
                body_yaw=self._body_yaw.copy(),
                head_yaw=self._head_yaw.copy(),
                intentions=np.array([p.intention for p in peds], dtype="<U12"),
                group_ids=np.array([p.group_id for p in peds], np.int64),
                heights=np.array([p.height for p in peds]),
                genders=np.array([p.gender for p in peds], dtype="<U12"),
                age_groups=np.array([p.age_group for p in peds], dtype="<U12"),
                hurried=np.array([p.hurried for p in peds], bool),
                sociability=np.array([p.sociability for p in peds]),
                phase=np.array([p.phase for p in peds], dtype="<U12"),
                phone_raised=np.array([p.phone_raised for p in peds], bool),
                waving=np.array([p.waving for p in peds], bool),
                talking=np.array([p.talking for p in peds], bool),
                sitting=np.array([p.sitting for p in peds], bool),
                engaged=np.array([p.engaged for p in peds], bool),
                annoyed=np.array([p.annoyed for p in peds], bool),
                greeted_count=np.array([p.greeted_count for p in peds], np.int64),
                entered_at=np.array([p.entered_at for p in peds]),
                appearance=np.array([p.appearance for p in peds]),
                obj_owner=owner, obj_class=cls, obj_positions=opos, obj_z=oz, obj_size=osize,
            )
        for a in arrays.values():
            a.setflags(write=False)
        rp = self.robot.position.copy()
        rp.setflags(write=False)
        return WorldSnapshot(
            time=self.time,
            clock_hour=self.clock_hour,
            robot_position=rp,
            robot_yaw=self.robot.yaw,
            robot_head_yaw=self.robot.head_yaw,
            robot_busy=self.robot.busy(self.time),
            robot_action_id=self.robot.action_id,
            robot_targets=self.robot.targets,
            **arrays,
        )


# -----------------------------------------------------------------------------------------
# several worlds at once


def _doorway_taken(positions: np.ndarray, spots: Sequence[np.ndarray], limit: float) -> bool:
    """Whether a pedestrian at ``positions`` (P, 2) [m] stands closer than ``limit`` [m] to a spot.

    The same answer as ``float(np.linalg.norm(p - s)) < limit`` over every pair, which is what
    it replaces: with 100 pedestrians and a party waiting at a busy doorway (retried every
    substep), that loop was half of a lobby-step. All pairs at once, the sum of squares can
    round differently from ``norm``'s dot product in the last bit, so the few pairs within
    1e-9 m of the limit are decided by ``norm`` itself: the outcome, and so every episode, is
    bit for bit the loop's.
    """
    d = positions[None, :, :] - np.asarray(spots, np.float64)[:, None, :]  # (S, P, 2)
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    if bool((dist < limit - 1e-9).any()):
        return True
    near = np.argwhere(np.abs(dist - limit) <= 1e-9)
    return any(float(np.linalg.norm(d[k, i])) < limit for k, i in near)


def step_worlds(worlds: Sequence[World], dt: float) -> None:
    """Advance every world by ``dt`` seconds: ``for w in worlds: w.step(dt)``, bit for bit.

    The phases of :meth:`World.step` run world after world, except the two that are array
    work over the pedestrians: the steering (:func:`steer_worlds`, one call per group of
    worlds with the same number of pedestrians and the same pedestrian config) and the pose
    update (:func:`update_poses_worlds`, one call). The worlds are independent (each has its
    own space and generator), so the order in which their phases interleave changes nothing.
    """
    steering = [w for w in worlds if w._begin_step(dt)]
    groups: dict[tuple, list[World]] = {}
    for w in steering:
        groups.setdefault((len(w.peds), w.cfg.pedestrians, id(w._walls)), []).append(w)
    for group in groups.values():
        steer_worlds(group, max(STEER_PERIOD, dt), dt)
    posing = [w for w in worlds if w._physics_step(dt)]
    update_poses_worlds(posing)
    for w in posing:
        w._end_steer_period()
    for w in worlds:
        w._robot_step(dt)


def steer_worlds(worlds: Sequence[World], period: float, dt: float) -> None:
    """Social-force steering of ``worlds``, computed over all of them in one set of arrays.

    The worlds must have the same number of pedestrians n >= 1, the same pedestrian config and
    the same wall-force field (:func:`step_worlds` groups them so). Each gets, bit for bit, the
    forces it would get alone: every operation is elementwise or a sum over one world's n
    pedestrians (numpy's pairwise summation depends on the length summed, which is why the
    worlds are grouped by n rather than padded to one size). One world alone (what
    :meth:`World.step` calls) works on its own (n,) arrays, without stacking them.

    Positions and velocities are complex numbers (x + iy): half the numpy calls of (n, 2)
    arrays, and numpy call overhead is what costs at 10-30 pedestrians.

    Args:
        worlds: K worlds of n pedestrians each.
        period: the steering period the velocity change is spread over [s].
        dt: the physics step the force acts for [s].
    """
    first = worlds[0]
    one = len(worlds) == 1

    def stacked(name: str) -> np.ndarray:  # (K, n, ...), or the world's own (n, ...) array
        # np.array of the list: the same array as np.stack, at a quarter of its call cost.
        return getattr(first, name) if one else np.array([getattr(w, name) for w in worlds])

    def part(a: np.ndarray, k: int) -> np.ndarray:  # world k's rows of a stacked array (a view)
        return a if one else a[k]

    cfg = first.cfg.pedestrians
    n = len(first.peds)
    pos, vel = stacked("_pos"), stacked("_vel")
    z = pos[..., 0] + 1j * pos[..., 1]
    v = vel[..., 0] + 1j * vel[..., 1]
    d = stacked("_target_z") - z
    dist = np.abs(d)
    speed = stacked("_speed")
    # Slow down on the last half metre so people stop at their spot.
    speed = np.where(stacked("_final"), speed * np.minimum(1.0, dist * 2.0), speed)
    want = d * (speed / np.maximum(dist, 1e-6))
    holding = [k for k, w in enumerate(worlds) if w._any_hold]
    if holding:  # photographers step back to their spot (speed 0 above)
        sel = slice(None) if len(holding) == len(worlds) else holding
        want[sel] += np.where(stacked("_hold")[sel], np.minimum(HOLD_GAIN, HOLD_SPEED_MAX / (
            np.maximum(dist[sel], 1e-9))), 0.0) * d[sel]
    for k, w in enumerate(worlds):
        form = w._form_rows
        if form is not None:  # party members: the group term instead (Moussaid et al. 2010)
            part(want, k)[form] = formation_velocity(
                part(z, k)[form], w._form_party, w._form_size, w._form_slot,
                w._target_z[form], w._speed[form])
    acc = (want - v) * (1.0 / cfg.relaxation_time)
    if n > 1:
        diff = z[..., :, None] - z[..., None, :]  # from j to i
        r = np.abs(diff)
        r[(Ellipsis, *World._diag(n))] = np.inf
        nij = diff / r
        # exp() of far pairs underflows to ~0: no explicit cutoff needed.
        mag = cfg.social_strength * np.exp((2 * cfg.radius - r) * (1.0 / cfg.social_range))
        for k, w in enumerate(worlds):
            if w._repulsion_scale is not None:
                mine = part(mag, k)
                mine *= w._repulsion_scale
        e = v / np.maximum(np.abs(v), 1e-6)
        cos_phi = -(e.conj()[..., :, None] * nij).real  # > 0: j is in front of i
        acc += ((mag * (ANISOTROPY_W0 + ANISOTROPY_W1 * cos_phi)) * nij).sum(-1)
    wall = first._walls(pos.reshape(-1, 2)).reshape(pos.shape)
    new = v + (acc + (wall[..., 0] + 1j * wall[..., 1])) * period
    new *= np.minimum(1.0, stacked("_cap") / np.maximum(np.abs(new), 1e-9))
    # The change of velocity over the steering period goes in as a force over one physics
    # step, not as a velocity: pymunk moves bodies with their velocity *before* it solves
    # contacts, so an overwritten velocity would throw the contact impulses away and let
    # people walk through each other.
    force = (new - v) * (PED_MASS / dt)
    for k, w in enumerate(worlds):
        w._apply_forces(part(force, k))


_POSE_INPUTS = ("_vel", "_pos", "_face", "_has_face", "_look", "_has_look", "_head_off")
_POSE_STATE = ("_body_yaw", "_head_yaw", "_walked", "_walk_time", "_turns", "_last_heading")


def update_poses_worlds(worlds: Sequence[World]) -> None:
    """Every world's poses after its steering period (``World._since_steer``), in one pass.

    Body and head yaw turn at the config's rates, walked distance and time grow, and headings
    are sampled at 1 Hz (turn counts). The pedestrians of all worlds are concatenated: every
    operation is elementwise, so each world gets bit for bit what it would alone. Worlds
    without pedestrians are skipped.
    """
    worlds = [w for w in worlds if w.peds]
    if not worlds:
        return
    counts = [len(w.peds) for w in worlds]
    one = len(worlds) == 1

    def rows(values: list) -> Any:  # one value per world -> one per pedestrian
        return values[0] if one else np.repeat(np.array(values), counts)

    def joined(name: str) -> np.ndarray:
        return getattr(worlds[0], name) if one else np.concatenate(
            [getattr(w, name) for w in worlds])

    vel, pos, face, has_face, look, has_look, head_off = (joined(a) for a in _POSE_INPUTS)
    body_yaw, head_yaw, walked, walk_time, turns, last_heading = (joined(a) for a in _POSE_STATE)
    dt = rows([w._since_steer for w in worlds])
    body_rate = rows([w.cfg.pedestrians.body_turn_rate for w in worlds])
    head_rate = rows([w.cfg.pedestrians.head_turn_rate for w in worlds])
    speed = np.sqrt((vel * vel).sum(1))
    moving = speed > 0.25
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    standing = np.where(has_face, face, body_yaw)
    body_yaw = _turn_toward(body_yaw, np.where(moving, heading, standing), body_rate * dt)
    head_target = body_yaw + head_off
    if any(w._any_look for w in worlds):
        to_look = look - pos
        head_target = np.where(has_look, np.arctan2(to_look[:, 1], to_look[:, 0]), head_target)
    rel = np.minimum(np.maximum(_wrap(head_target - body_yaw), -1.4), 1.4)
    head_yaw = _turn_toward(head_yaw, body_yaw + rel, head_rate * dt)
    step = moving * dt
    walked = walked + speed * step
    walk_time = walk_time + step
    # Sample the heading at 1 Hz: in the worlds whose clock passed a whole second.
    sampled = [int(w.time + 1e-9) != int(w.time - w._since_steer + 1e-9) for w in worlds]
    if any(sampled):
        sample = rows(sampled)
        turned = moving & (np.abs(_wrap(heading - last_heading)) > HEADING_CHANGE)
        turns = turns + (turned & sample)
        last_heading = np.where(moving & sample, heading, last_heading)
    state = (body_yaw, head_yaw, walked, walk_time, turns, last_heading)
    start = 0
    for w, n in zip(worlds, counts):
        for name, values in zip(_POSE_STATE, state):
            setattr(w, name, values if one else values[start:start + n])
        w._objects_current = False
        start += n
