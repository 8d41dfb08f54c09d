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
    rng: np.random.Generator
    robot_xy: np.ndarray
    robot_yaw: float

    def exit_point(self, ped: Pedestrian) -> np.ndarray:
        """A point just outside the pedestrian's exit portal [m]."""

    def poi_positions(self) -> list[np.ndarray]:
        """Positions of the points of interest [m]."""

    def random_waiting_spot(self) -> np.ndarray:
        """A free spot in the waiting area [m]."""

    def photo_spot(self) -> np.ndarray:
        """A spot in front of the robot at the scenario's photo distance [m]."""

    def service_spot(self) -> np.ndarray:
        """A spot about 1 m in front of the robot [m]."""

    def group_members(self, group_id: int) -> list[Pedestrian]:
        """The pedestrians of party ``group_id`` still present."""

    def clamp_inside(self, point: np.ndarray) -> np.ndarray:
        """``point`` moved inside the walls, clear of obstacles [m]."""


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

    def stand(self, ped: Pedestrian, face_yaw: float | None, phase: str) -> None:
        """Stop where the person is and face ``face_yaw`` [rad] (None: keep the direction)."""
        ped.goal = ped.position
        ped.desired_speed = 0.0
        ped.face_yaw = face_yaw
        ped.phase = phase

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
        rng = world.rng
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
        rng = world.rng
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
        self.spot = world.photo_spot()
        self.pose_seconds = float(world.rng.uniform(4.0, 8.0))
        self.go(ped, self.spot, ped.preferred_speed * 0.9)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        face = _yaw_to(ped.position, world.robot_xy)
        if ped.phase == "walk":
            if _reached(ped, self.spot, 0.45):
                self.stand(ped, face, "prepare")
                self.timer = 0.0
        elif ped.phase == "prepare":
            self.stand(ped, face, "prepare")
            ped.look_at = world.robot_xy
            if self.timer > 1.0:
                ped.phase, self.timer = "pose", 0.0
                ped.phone_raised = True
        elif ped.phase == "pose":
            self.stand(ped, face, "pose")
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
        rng = world.rng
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
        rng = world.rng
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
        self.spot = world.service_spot()
        self.patience = float(world.rng.uniform(8.0, 20.0))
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
        rng = world.rng
        self.spot = world.random_waiting_spot()
        self.stay = float(rng.uniform(30.0, 90.0))
        self.sits = rng.random() < 0.6
        self.on_phone = rng.random() < 0.6
        self.go(ped, self.spot, ped.preferred_speed)

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        if ped.phase == "walk":
            if _reached(ped, self.spot, 0.5):
                self.stand(ped, _yaw_to(ped.position, world.robot_xy) + float(
                    world.rng.uniform(-1.0, 1.0)), "wait")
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


class GroupPlan:
    """A party's shared plan: the leader's goal and whether the party pauses to chat."""

    def __init__(self, group_id: int, leader_id: int, rng: np.random.Generator):
        self.group_id = group_id
        self.leader_id = leader_id
        self.pause_at = float(rng.uniform(0.25, 0.6)) if rng.random() < 0.5 else -1.0
        self.pause_seconds = float(rng.uniform(4.0, 10.0))
        self.paused_until = -1.0
        self.engaged_until = -1.0


class GroupMember(Behaviour):
    """2-4 people walking abreast to an exit, turning heads to each other while talking.

    The leader walks to the party's exit; the others keep a slot beside the leader. Some
    parties stop for a chat on the way, which gives a receptionist time to greet them.
    """

    name = "group"

    def __init__(self, ped: Pedestrian, world: WorldView, plan: GroupPlan, slot: int):
        super().__init__(ped, world)
        self.plan_ = plan
        self.slot = slot
        self.talk_timer = float(world.rng.uniform(0.0, 4.0))
        self.start = ped.position.copy()
        self.resume_speed = ped.preferred_speed * 0.9
        ped.leaving = False

    def _mates(self, ped: Pedestrian, world: WorldView) -> list[Pedestrian]:
        return [m for m in world.group_members(self.plan_.group_id) if m.ped_id != ped.ped_id]

    def plan(self, ped: Pedestrian, world: WorldView, dt: float) -> None:  # noqa: D102
        plan = self.plan_
        mates = self._mates(ped, world)
        members = [ped, *mates]
        leader = next((m for m in members if m.ped_id == plan.leader_id), None)
        if leader is None:  # the leader already left: the next one leads
            plan.leader_id = min(m.ped_id for m in members)
            leader = next(m for m in members if m.ped_id == plan.leader_id)
        exit_pt = world.exit_point(leader)
        # Talking: heads turn to a mate now and then.
        self.talk_timer += dt
        talking = mates and (self.talk_timer % 5.0) < 2.5
        ped.talking = bool(talking)
        ped.look_at = mates[self.slot % len(mates)].position if talking else None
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
        if ped.ped_id == plan.leader_id:
            # Cohesion: the leader slows down for a mate who falls behind.
            lag = max((_dist(m.position, ped.position) for m in mates), default=0.0)
            slow = min(max(1.0 - (lag - 1.0) / 1.2, 0.25), 1.0)
            self.go(ped, exit_pt, self.resume_speed * slow, "walk")
            return
        # Keep a slot beside the leader, perpendicular to the walking direction.
        heading = exit_pt - leader.position
        heading = heading / max(float(np.linalg.norm(heading)), 1e-6)
        side = np.array((-heading[1], heading[0]))
        offset = (self.slot + 1) // 2 * 0.75 * (1 if self.slot % 2 else -1)
        target = leader.position + side * offset + heading * 0.2
        gap = _dist(target, ped.position)
        # Catch up when behind, ease off when ahead.
        speed = min(max(self.resume_speed * (0.8 + 0.5 * gap), 0.0), 1.9)
        ped.goal = target
        ped.desired_speed = speed
        ped.face_yaw = None
        ped.phase = "walk"
        if _dist(exit_pt, ped.position) < 1.2:
            self.leave(ped, world)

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
