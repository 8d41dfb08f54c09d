"""One behaviour per intention: small state machines that set a pedestrian's goal, speed and pose.

A behaviour reads the world through the narrow :class:`WorldView` protocol (robot position, the
clock, exits, points of interest, the generator) and writes only its own pedestrian (and, for a
group, its party's shared plan). Each behaviour also says how its person reacts to the robot:
:meth:`Behaviour.on_response` receives "engage", "acknowledge", "ignore" or "annoyed".
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from lobby_sim.pedestrians import Pedestrian


class WorldView(Protocol):
    """What a behaviour may ask of the world."""

    time: float
    robot_xy: np.ndarray
    robot_yaw: float

    def exit_point(self, ped: Pedestrian) -> np.ndarray:
        """A point just outside the pedestrian's exit portal [m]."""

    def poi_positions(self) -> list[np.ndarray]:
        """Positions of the points of interest [m]."""

    def random_waiting_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A free spot in the waiting area [m], drawn from ``rng``."""

    def photo_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A spot in front of the robot at the scenario's photo distance [m], from ``rng``."""

    def service_spot(self, rng: np.random.Generator) -> np.ndarray:
        """A spot about 1 m in front of the robot [m], drawn from ``rng``."""

    def group_members(self, group_id: int) -> list[Pedestrian]:
        """The pedestrians of party ``group_id`` still present."""

    def clamp_inside(self, point: np.ndarray) -> np.ndarray:
        """``point`` moved inside the walls, clear of obstacles [m]."""

    def detour(self, start: np.ndarray, goal: np.ndarray, half_width: float = 0.0) -> np.ndarray:
        """A waypoint around the first obstacle between start and goal, or ``goal`` [m].

        ``half_width`` widens the walker (a party's outer members beside its centre) [m].
        """


ARRIVE_RADIUS = 0.35
"""A goal counts as reached within this distance [m]."""

HESITATION_MEAN = 4.0
"""Mean walking time of a lost visitor between two hesitations [s]."""


def _yaw_to(src: np.ndarray, dst: np.ndarray) -> float:
    d = dst - src
    return math.atan2(float(d[1]), float(d[0]))


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two points [m] (math.hypot: far cheaper than np.linalg.norm)."""
    return math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1]))


def _reached(ped: Pedestrian, point: np.ndarray, radius: float = ARRIVE_RADIUS) -> bool:
    return _dist(ped.position, point) < radius


class Behaviour:
    """Base behaviour: walking, leaving, and the common reactions to the robot.

    Subclasses implement :meth:`plan` (called every physics step) and may override
    :meth:`after_engagement` (what the person does once an interaction ends).
    """

    name = "base"

    def __init__(self, ped: Pedestrian, world: WorldView):
        self.timer = 0.0
        self.react_until = -1.0
        self.react_kind = ""
        self.resume_speed = ped.preferred_speed

    # -- helpers -------------------------------------------------------------------------
    def go(self, ped: Pedestrian, point: np.ndarray, speed: float, phase: str = "walk") -> None:
        """Walk toward ``point`` at ``speed`` [m/s]."""
        ped.goal = point
        ped.desired_speed = speed
        ped.phase = phase
        ped.face_yaw = None
        ped.slot = None
        ped.hold_spot = False

    def stand(self, ped: Pedestrian, face_yaw: float | None, phase: str,
              hold: bool = False) -> None:
        """Stop where the person is and face ``face_yaw`` [rad] (None: keep the direction).

        The spot is kept while the person goes on standing (a later call does not move it).
        ``hold``: the person stands there on purpose and steps back to it when nudged
        (``Pedestrian.hold_spot``); otherwise it yields to the social forces like anyone.
        """
        if ped.desired_speed > 0 or ped.goal is None:
            ped.goal = ped.position.copy()
        ped.hold_spot = hold
        ped.desired_speed = 0.0
        ped.face_yaw = face_yaw
        ped.phase = phase
        ped.slot = None

    def leave(self, ped: Pedestrian, world: WorldView) -> None:
        """Head for the exit at the person's own speed."""
        ped.leaving = True
        ped.phone_raised = ped.phone_raised and ped.phase == "call"
        ped.waving = False
        self.go(ped, world.exit_point(ped), self.resume_speed, "leave")

    # -- the step -----------------------------------------------------------------------
    def update(self, ped: Pedestrian, world: WorldView, dt: float) -> None:
        """Advance the behaviour by ``dt`` seconds."""
        self.timer += dt
        if self.react_until >= 0:
            if world.time < self.react_until:
                self._hold_reaction(ped, world)
                return
            self._end_reaction(ped, world)
        if ped.leaving:
            ped.goal = world.exit_point(ped)
            return
        self.plan(ped, world, dt)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:
        """Set goal, speed and pose for this step (subclasses)."""
        raise NotImplementedError

    # -- reactions to the robot ----------------------------------------------------------
    def on_response(self, ped: Pedestrian, world: WorldView, kind: str) -> None:
        """React to a robot action addressed to this person.

        Args:
            ped: the addressed person.
            world: the world view.
            kind: "engage" (stop and interact for a while), "acknowledge" (look, nod, go on),
                "ignore" (nothing) or "annoyed" (speed up and veer away from the robot).
        """
        rng = ped.rng
        ped.greeted_count += 1
        if kind == "engage":
            ped.engaged = True
            self.react_kind = kind
            self.react_until = world.time + float(rng.uniform(3.0, 6.0) + 3.0 * ped.sociability)
            ped.phone_raised = False if ped.phase != "pose" else ped.phone_raised
        elif kind == "acknowledge":
            self.react_kind = kind
            self.react_until = world.time + float(rng.uniform(1.0, 2.0))
        elif kind == "annoyed":
            ped.annoyed = True
            self.resume_speed = min(ped.preferred_speed * 1.3, 2.0)
            self.react_kind = kind
            self.react_until = world.time + 0.5
        # "ignore": nothing changes.

    def _hold_reaction(self, ped: Pedestrian, world: WorldView) -> None:
        if self.react_kind == "engage":
            self.stand(ped, _yaw_to(ped.position, world.robot_xy), "engaged")
            ped.look_at = world.robot_xy
            ped.talking = True
        elif self.react_kind == "acknowledge":
            ped.look_at = world.robot_xy
            ped.waving = True
        elif self.react_kind == "annoyed":
            ped.look_at = None

    def _end_reaction(self, ped: Pedestrian, world: WorldView) -> None:
        kind = self.react_kind
        self.react_until = -1.0
        self.react_kind = ""
        ped.look_at = None
        ped.waving = False
        ped.talking = False
        if kind == "engage":
            ped.engaged = False
            ped.extra["served"] = True
            self.after_engagement(ped, world)
        elif kind == "annoyed":
            # Veer away: walk out through a point pushed 2 m away from the robot.
            away = ped.position - world.robot_xy
            away = away / max(float(np.linalg.norm(away)), 1e-6)
            ped.extra["veer_point"] = ped.position + 2.0 * away
            self.leave(ped, world)

    def after_engagement(self, ped: Pedestrian, world: WorldView) -> None:
        """What happens once an interaction ends (default: go on leaving)."""
        self.leave(ped, world)


class Passing(Behaviour):
    """Crosses the lobby from one portal to another; may glance at the robot; some hurry."""

    name = "passing"

    def __init__(self, ped: Pedestrian, world: WorldView):
        super().__init__(ped, world)
        rng = ped.rng
        self.glances = (not ped.hurried) and rng.random() < 0.5
        self.glance_at = -1.0
        if ped.hurried and rng.random() < 0.3:
            ped.phone_raised, ped.talking = True, True  # a call on the way
            ped.phase = "call"
        self.leave(ped, world)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        pass  # passers only leave; glances are handled in update

    def update(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        super().update(ped, world, dt)
        if self.glances and self.react_until < 0:
            near = _dist(ped.position, world.robot_xy) < 5.0
            if near and self.glance_at < 0:
                self.glance_at = world.time
            if 0 <= self.glance_at and world.time - self.glance_at < 1.2:
                ped.look_at = world.robot_xy
            elif self.glance_at >= 0:
                ped.look_at = None


class PhotoTaking(Behaviour):
    """Walks to 1.5-4 m in front of the robot, faces it, raises the phone, then leaves."""

    name = "photo"

    def __init__(self, ped: Pedestrian, world: WorldView):
        super().__init__(ped, world)
        self.spot = world.photo_spot(ped.rng)
        self.pose_seconds = float(ped.rng.uniform(4.0, 8.0))
        self.go(ped, self.spot, ped.preferred_speed * 0.9)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        face = _yaw_to(ped.position, world.robot_xy)
        if ped.phase == "walk":
            if _reached(ped, self.spot, 0.45):
                self.stand(ped, face, "prepare", hold=True)
                self.timer = 0.0
        elif ped.phase == "prepare":
            # Framing the shot: the photographer keeps its spot when a passer-by brushes past.
            self.stand(ped, face, "prepare", hold=True)
            ped.look_at = world.robot_xy
            if self.timer > 1.0:
                ped.phase, self.timer = "pose", 0.0
                ped.phone_raised = True
        elif ped.phase == "pose":
            self.stand(ped, face, "pose", hold=True)
            ped.look_at = world.robot_xy
            ped.phone_raised = True
            if self.timer > self.pose_seconds:
                ped.phone_raised = False
                ped.look_at = None
                self.leave(ped, world)

    def after_engagement(self, ped: Pedestrian, world: WorldView) -> None:
        """An engaged photographer takes a few more shots, then goes."""
        ped.phone_raised = False
        self.leave(ped, world)


class Lost(Behaviour):
    """Slow, hesitant: wanders between points of interest, stops and scans with the head."""

    name = "lost"

    def __init__(self, ped: Pedestrian, world: WorldView):
        super().__init__(ped, world)
        rng = ped.rng
        pois = world.poi_positions()
        k = int(rng.integers(2, 5))
        order = rng.permutation(len(pois))[:k]
        self.route = []
        for i in order:
            # Zig-zag: an aimless detour point on the way to each place.
            self.route.append(pois[i] + rng.normal(0.0, 1.5, 2))
            self.route.append(pois[i] + rng.normal(0.0, 0.4, 2))
        self.route = [world.clamp_inside(p) for p in self.route]
        # Lost visitors first drift toward the middle of the lobby, where the robot is seen.
        middle = world.robot_xy + np.array(
            [math.cos(world.robot_yaw), math.sin(world.robot_yaw)]) * float(rng.uniform(1.8, 3.0))
        self.route.insert(0, world.clamp_inside(middle + rng.normal(0.0, 0.5, 2)))
        self.scan_seconds = 0.0
        self.speed = ped.preferred_speed * float(rng.uniform(0.45, 0.65))
        self.resume_speed = ped.preferred_speed
        self.next_hesitation = float(rng.exponential(HESITATION_MEAN))
        self._next_leg(ped, world)

    def _next_leg(self, ped: Pedestrian, world: WorldView) -> None:
        if not self.route:
            self.leave(ped, world)
            return
        self.go(ped, self.route.pop(0), self.speed, "walk")

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        rng = ped.rng
        if ped.phase == "walk":
            # Looks around while walking.
            ped.head_offset = 0.7 * math.sin(1.3 * self.timer)
            self.next_hesitation -= dt
            if self.next_hesitation <= 0:
                if ped.goal is not None:
                    self.route.insert(0, ped.goal)  # resume this leg after hesitating
                self.stand(ped, None, "hesitate")
                self.timer, self.scan_seconds = 0.0, float(rng.uniform(1.0, 2.5))
            elif ped.goal is not None and _reached(ped, ped.goal, 0.5):
                # Near the reception desk a lost visitor usually turns to it, looking for help.
                near_robot = _dist(ped.position, world.robot_xy) < 4.0
                face = _yaw_to(ped.position, world.robot_xy) if (
                    near_robot and rng.random() < 0.7) else None
                self.stand(ped, face, "scan")
                self.timer, self.scan_seconds = 0.0, float(rng.uniform(3.0, 6.0))
        elif ped.phase in ("scan", "hesitate"):
            ped.head_offset = 1.2 * math.sin(1.6 * self.timer)
            if self.timer > self.scan_seconds:
                ped.head_offset = 0.0
                if ped.phase == "hesitate":
                    self.next_hesitation = float(rng.exponential(HESITATION_MEAN))
                    # Hesitating often ends in a change of mind about where to go.
                    if rng.random() < 0.5:
                        turn = float(rng.uniform(-2.5, 2.5))
                        step = 1.5 * np.array((math.cos(ped.body_yaw + turn),
                                               math.sin(ped.body_yaw + turn)))
                        self.route.insert(0, world.clamp_inside(ped.position + step))
                    goal = self.route.pop(0) if self.route else None
                    if goal is None:
                        self.leave(ped, world)
                    else:
                        self.go(ped, goal, self.speed, "walk")
                else:
                    self._next_leg(ped, world)

    def after_engagement(self, ped: Pedestrian, world: WorldView) -> None:
        """Helped: walks straight to the goal it was pointed to, at a normal pace."""
        ped.extra["helped"] = True
        ped.head_offset = 0.0
        self.resume_speed = ped.preferred_speed
        self.leave(ped, world)


class Approaching(Behaviour):
    """Walks up to about 1 m from the robot and waits to be served; gives up after a while."""

    name = "approaching"

    def __init__(self, ped: Pedestrian, world: WorldView):
        super().__init__(ped, world)
        self.spot = world.service_spot(ped.rng)
        self.patience = float(ped.rng.uniform(8.0, 20.0))
        self.go(ped, self.spot, ped.preferred_speed * 0.9)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        face = _yaw_to(ped.position, world.robot_xy)
        if ped.phase == "walk":
            if _reached(ped, self.spot, 0.4):
                self.stand(ped, face, "wait_service")
                self.timer = 0.0
        elif ped.phase == "wait_service":
            self.stand(ped, face, "wait_service")
            ped.look_at = world.robot_xy
            # After a few seconds unserved, the visitor addresses the robot (waves, speaks):
            # what a wake-word robot needs to start.
            ped.waving = self.timer > 2.5
            ped.extra["addressing_robot"] = self.timer > 2.5
            if self.timer > self.patience:
                ped.extra["gave_up"] = True
                ped.extra["addressing_robot"] = False
                ped.look_at = None
                self.leave(ped, world)


class Waiting(Behaviour):
    """Goes to the waiting area, sits or stands, often on the phone, then leaves."""

    name = "waiting"

    def __init__(self, ped: Pedestrian, world: WorldView):
        super().__init__(ped, world)
        rng = ped.rng
        self.spot = world.random_waiting_spot(rng)
        self.stay = float(rng.uniform(30.0, 90.0))
        self.sits = rng.random() < 0.6
        self.on_phone = rng.random() < 0.6
        self.go(ped, self.spot, ped.preferred_speed)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        if ped.phase == "walk":
            if _reached(ped, self.spot, 0.5):
                self.stand(ped, _yaw_to(ped.position, world.robot_xy) + float(
                    ped.rng.uniform(-1.0, 1.0)), "wait")
                self.timer = 0.0
                ped.sitting = self.sits
        elif ped.phase == "wait":
            ped.desired_speed = 0.0
            if self.on_phone:
                # Calls come and go: on the phone two thirds of the time.
                calling = (self.timer % 20.0) < 13.0
                ped.phone_raised = calling
                ped.talking = calling
                ped.head_offset = -0.3 if calling else 0.0
            if self.timer > self.stay:
                ped.sitting = False
                ped.phone_raised = ped.talking = False
                self.leave(ped, world)


DYAD_SPACING = 0.75
"""Distance between the two members of a walking pair, side by side [m].

Pairs walk abreast, their line perpendicular to the walking direction (Moussaid et al. 2010),
about 0.75 m apart centre to centre (Zanlungo et al. 2014, 2015).
"""

TRIAD_SPACING = 0.7
"""Distance between neighbours of a walking triad [m] (Zanlungo et al. 2015: about 0.7 m)."""

TRIAD_MIDDLE_BEHIND = 0.25
"""How far the middle member of a triad walks behind the two on the flanks [m].

Triads walk in a V, the middle one slightly behind, which lets everyone see everyone else
(Moussaid et al. 2010; Zanlungo & Kanda 2013).
"""

ROW_GAP = 0.9
"""Distance between the sub-groups of a party of four or more, one behind the other [m].

Larger parties walk as stable pairs and triads (Zanlungo & Kanda 2013), each in its own
formation; at this gap a party of four spans about 1.2 m and one of six about 1.6 m, within
issue #2's 2 m.
"""

FILE_DISTANCE = 2.0
"""Within this distance of its exit point [m] (0.8 m beyond the doorway) a party breaks its
formation and its members file through the door one by one."""

REROUTE_DISTANCE = 0.5
"""A party re-plans its way around obstacles once its centre is this close to its waypoint [m]."""


PARTY_ROUTE_PERIOD = 1.0
"""How often a walking party re-plans its way around obstacles (as a lone walker does) [s]."""


def formation_slots(n: int) -> list[list[complex]]:
    """Slots of an ``n``-person walking formation, by rows front to back, each right to left.

    A slot is relative to the party's centre in the party's frame: real part ahead, imaginary
    part to the left [m]; the slots average to zero, so the centre is the members' centroid.
    One person walks alone; 2 abreast; 3 in a V; 4 and more as pairs and triads one behind
    the other (4 = 2 + 2, 5 = 3 + 2, 6 = 3 + 3).
    """
    if n <= 1:
        return [[0j]]
    half = DYAD_SPACING / 2
    pair = [complex(0.0, -half), complex(0.0, half)]
    side = math.sqrt(TRIAD_SPACING ** 2 - TRIAD_MIDDLE_BEHIND ** 2)
    front = TRIAD_MIDDLE_BEHIND / 3  # flanks ahead, middle behind, centroid at zero
    triad = [complex(front, -side), complex(front - TRIAD_MIDDLE_BEHIND, 0.0),
             complex(front, side)]
    if n <= 3:
        return [pair if n == 2 else triad]
    if n % 3 == 0:
        rows = [triad] * (n // 3)
    elif n % 2 == 0:
        rows = [pair] * (n // 2)
    else:
        rows = [triad] + [pair] * ((n - 3) // 2)
    placed = [[s - ROW_GAP * r for s in row] for r, row in enumerate(rows)]
    mean = sum(s for row in placed for s in row) / n
    return [[s - mean for s in row] for row in placed]


class GroupPlan:
    """A party's shared plan: its goal, its formation, and whether it pauses to chat.

    :meth:`arrange` runs once per behaviour tick for the whole party (whichever member plans
    first): it sets the party's waypoint and speed and gives each walking member its slot.
    """

    def __init__(self, group_id: int, leader_id: int, rng: np.random.Generator):
        self.group_id = group_id
        self.leader_id = leader_id
        self.pause_at = float(rng.uniform(0.25, 0.6)) if rng.random() < 0.5 else -1.0
        self.pause_seconds = float(rng.uniform(4.0, 10.0))
        self.paused_until = -1.0
        self.engaged_until = -1.0
        self.arranged_at = -math.inf
        self.waypoint: np.ndarray | None = None
        self.next_route_time = -math.inf
        self.speed = 0.0
        """The party's walking speed [m/s]."""
        self.slots: dict[int, complex] = {}
        """Formation slot of each walking member (ped_id -> slot, see :func:`formation_slots`)."""
        self.filing = False
        """Near the exit: the formation is broken and members walk out one by one."""

    def arrange(self, members: list[Pedestrian], exit_pt: np.ndarray, world: WorldView) -> None:
        """Plan the party's next stretch of walk toward ``exit_pt`` [m] (once per tick)."""
        if self.arranged_at == world.time:
            return
        self.arranged_at = world.time
        walkers = [m for m in members if not m.leaving]
        self.slots = {}
        if not walkers:
            return
        centre = sum(m.position for m in walkers) / len(walkers)
        self.filing = self.filing or _dist(centre, exit_pt) < FILE_DISTANCE
        if self.filing or len(walkers) == 1:
            return
        rows = formation_slots(len(walkers))
        half_width = max(abs(s.imag) for row in rows for s in row)
        if (self.waypoint is None or world.time >= self.next_route_time
                or _dist(centre, self.waypoint) < REROUTE_DISTANCE):
            # Route the whole formation around obstacles, wide enough for its outer members.
            self.waypoint = world.detour(centre, exit_pt, half_width)
            self.next_route_time = world.time + PARTY_ROUTE_PERIOD
        heading = self.waypoint - centre
        heading = heading / max(math.hypot(*heading), 1e-6)
        side = np.array((-heading[1], heading[0]))
        # Slots go to members by where they already are (front to back, then right to left),
        # so nobody crosses the formation to reach one.
        order = sorted(walkers, key=lambda m: -float((m.position - centre) @ heading))
        k, lag = 0, 0.0
        for row in rows:
            row_members = sorted(order[k:k + len(row)],
                                 key=lambda m: float((m.position - centre) @ side))
            k += len(row)
            for m, s in zip(row_members, row):
                self.slots[m.ped_id] = s
                lag = max(lag, _dist(m.position, centre + s.real * heading + s.imag * side))
        # Cohesion: the party slows down for a member far from its slot; the slowest member
        # sets the pace anyway.
        pace = min(m.behaviour.resume_speed for m in walkers)
        self.speed = pace * min(max(1.0 - (lag - 0.4) / 1.0, 0.3), 1.0)


class GroupMember(Behaviour):
    """2-6 people walking together to an exit, turning heads to each other while talking.

    The party walks in formation (pairs abreast, triads in a V, see :func:`formation_slots`)
    toward the leader's exit, and files through the door at the end. Some parties stop for a
    chat on the way, which gives a receptionist time to greet them.
    """

    name = "group"

    def __init__(self, ped: Pedestrian, world: WorldView, plan: GroupPlan, index: int):
        super().__init__(ped, world)
        self.plan_ = plan
        self.index = index
        """The member's place in the party's arrival order (which mate it talks to)."""
        self.talk_timer = float(ped.rng.uniform(0.0, 4.0))
        self.start = ped.position.copy()
        self.resume_speed = ped.preferred_speed * 0.9
        ped.leaving = False

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        plan = self.plan_
        members = world.group_members(plan.group_id)
        mates = [m for m in members if m.ped_id != ped.ped_id]
        leader = next((m for m in members if m.ped_id == plan.leader_id), None)
        if leader is None:  # the leader already left: the next one leads
            plan.leader_id = min(m.ped_id for m in members)
            leader = next(m for m in members if m.ped_id == plan.leader_id)
        exit_pt = world.exit_point(leader)
        # Talking: heads turn to a mate now and then.
        self.talk_timer += dt
        talking = mates and (self.talk_timer % 5.0) < 2.5
        ped.talking = bool(talking)
        ped.look_at = mates[self.index % len(mates)].position if talking else None
        if plan.engaged_until > world.time:
            self.stand(ped, _yaw_to(ped.position, world.robot_xy), "engaged")
            ped.look_at = world.robot_xy
            return
        if plan.paused_until > world.time:
            centre = sum(m.position for m in members) / len(members)
            self.stand(ped, _yaw_to(ped.position, centre), "chat")
            return
        total = _dist(exit_pt, self.start) + 1e-6
        progress = 1.0 - _dist(exit_pt, leader.position) / total
        if plan.pause_at > 0 and progress > plan.pause_at and plan.paused_until < 0:
            plan.paused_until = world.time + plan.pause_seconds
            return
        plan.arrange(members, exit_pt, world)
        slot = plan.slots.get(ped.ped_id)
        if slot is None:  # filing out, or the last one left
            self.leave(ped, world)
            return
        self.go(ped, plan.waypoint, plan.speed, "walk")
        ped.slot = slot

    def on_response(self, ped: Pedestrian, world: WorldView, kind: str) -> None:
        """Group members react together: an engaged member stops the whole party."""
        super().on_response(ped, world, kind)
        if kind == "engage":
            self.plan_.engaged_until = max(self.plan_.engaged_until, self.react_until)

    def after_engagement(self, ped: Pedestrian, world: WorldView) -> None:
        """The party walks on together."""
        ped.leaving = False


BEHAVIOURS: dict[str, type[Behaviour]] = {
    "passing": Passing,
    "photo": PhotoTaking,
    "lost": Lost,
    "approaching": Approaching,
    "waiting": Waiting,
}
"""Behaviour class of each single-person intention ("group" uses :class:`GroupMember`)."""
