"""Hand-built world snapshots shared by the camera and token tests (no world needed)."""

from __future__ import annotations

import math

import numpy as np

from lobby_sim.config import load_scenario
from lobby_sim.snapshot import APPEARANCE_DIM, WorldSnapshot

ROBOT = tuple(load_scenario("a_lobby").robot.position)  # the head looks along +y by default
PILLAR_W = (4.0, 7.5)  # a_lobby's west pillar (radius 0.4 m)


def ahead(d: float, lateral: float = 0.0) -> tuple[float, float]:
    """A floor point ``d`` m in front of the robot and ``lateral`` m to its right."""
    return (ROBOT[0] + lateral, ROBOT[1] + d)


def make_snapshot(**overrides) -> WorldSnapshot:
    """A hand-built snapshot: people at ``positions`` (default one 3 m ahead), facing the robot.

    Any WorldSnapshot field can be overridden; per-person defaults follow ``len(positions)``.
    """
    pos = np.asarray(overrides.pop("positions", [ahead(3.0)]), np.float64).reshape(-1, 2)
    p = pos.shape[0]
    rob = np.asarray(overrides.pop("robot_position", ROBOT), np.float64)
    to_robot = np.arctan2(rob[1] - pos[:, 1], rob[0] - pos[:, 0])
    s = lambda v: np.array([v] * p, dtype="<U12")  # noqa: E731
    f = dict(
        time=0.0, clock_hour=10.0, robot_position=rob, robot_yaw=math.pi / 2,
        robot_head_yaw=math.pi / 2, robot_busy=False, robot_action_id=0, robot_targets=(),
        ped_ids=np.arange(1, p + 1, dtype=np.int64), positions=pos, velocities=np.zeros((p, 2)),
        body_yaw=to_robot.copy(), head_yaw=to_robot.copy(), intentions=s("passing"),
        group_ids=np.full(p, -1, np.int64), heights=np.full(p, 1.75), genders=s("male"),
        age_groups=s("adult"), hurried=np.zeros(p, bool), sociability=np.full(p, 0.5),
        phase=s("walk"), phone_raised=np.zeros(p, bool), waving=np.zeros(p, bool),
        talking=np.zeros(p, bool), sitting=np.zeros(p, bool), engaged=np.zeros(p, bool),
        annoyed=np.zeros(p, bool), greeted_count=np.zeros(p, np.int64), entered_at=np.zeros(p),
        appearance=np.random.default_rng(1234).standard_normal((p, APPEARANCE_DIM)),
        obj_owner=np.zeros(0, np.int64), obj_class=np.zeros(0, np.int64),
        obj_positions=np.zeros((0, 2)), obj_z=np.zeros(0), obj_size=np.zeros((0, 2)),
    )
    for k, v in overrides.items():
        if k not in f:
            raise KeyError(f"not a WorldSnapshot field: {k}")
        f[k] = v if isinstance(v, (int, float, tuple)) else np.asarray(v)
    return WorldSnapshot(**f)
