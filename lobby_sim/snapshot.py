"""The frozen view of the world at one instant: plain numpy arrays, no pymunk objects.

Everything outside the world (sensor, expert, env, rendering) reads the world through a
:class:`WorldSnapshot`, so none of them can change it by accident.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Token class ids of the paper's six YOLOv4 classes (0 = padding).
CLASS_PAD = 0
CLASS_PERSON = 1
CLASS_BACKPACK = 2
CLASS_HANDBAG = 3
CLASS_SUITCASE = 4
CLASS_TIE = 5
CLASS_PHONE = 6
CLASS_NAMES: tuple[str, ...] = (
    "pad", "person", "backpack", "handbag", "suitcase", "tie", "cell_phone",
)
"""Class names by class id."""

APPEARANCE_DIM = 16
"""Size of the per-person identity latent (``WorldSnapshot.appearance``)."""


@dataclass(frozen=True)
class WorldSnapshot:
    """State of the lobby at ``time``; P pedestrians present, O carried objects.

    All angles are world-frame yaw [rad] (0 = +x, counter-clockwise); positions [m];
    velocities [m/s]; heights [m].

    Attributes:
        time: seconds since the episode start [s].
        clock_hour: lobby clock, hour of day [h] (fills "Good {time_of_day}").
        robot_position: (2,) robot base position.
        robot_yaw: direction the base faces.
        robot_head_yaw: direction the head (and camera) faces.
        robot_busy: whether the robot is executing an action.
        robot_action_id: id of the action being executed (0 when idle).
        robot_targets: ids of the people the current action addresses.
        ped_ids: (P,) int64 unique pedestrian ids (never reused within an episode).
        positions: (P, 2) float64.
        velocities: (P, 2) float64.
        body_yaw: (P,) float64.
        head_yaw: (P,) float64.
        intentions: (P,) str, the current intention (see ``config.INTENTIONS``).
        group_ids: (P,) int64, party id shared by group members, -1 = alone.
        heights: (P,) float64 standing height.
        genders: (P,) str, apparent gender presentation: "female" or "male".
        age_groups: (P,) str: "child", "adult" or "senior".
        hurried: (P,) bool, hidden trait (the expert must not read it; the response model does).
        sociability: (P,) float64 in [0, 1], hidden trait (the expert must not read it).
        phase: (P,) str, the behaviour's current phase ("walk", "pose", "scan", "wait", ...).
        phone_raised: (P,) bool, holding a phone up (photo or call).
        waving: (P,) bool.
        talking: (P,) bool, talking to someone (group members, phone calls).
        sitting: (P,) bool.
        engaged: (P,) bool, currently interacting with the robot.
        annoyed: (P,) bool, was annoyed by the robot.
        greeted_count: (P,) int64, how many robot actions addressed this person so far.
        entered_at: (P,) float64 time the person entered [s].
        appearance: (P, APPEARANCE_DIM) float64 identity latent (clothing colours, build),
            standard normal, drawn once per person from the world's generator.
        obj_owner: (O,) int64 pedestrian id carrying the object.
        obj_class: (O,) int64 token class id (2..6).
        obj_positions: (O, 2) float64 ground-plane centre.
        obj_z: (O,) float64 height of the object's centre above the floor.
        obj_size: (O, 2) float64 (width, height) of the object as seen from the front.
    """

    time: float
    clock_hour: float
    robot_position: np.ndarray
    robot_yaw: float
    robot_head_yaw: float
    robot_busy: bool
    robot_action_id: int
    robot_targets: tuple[int, ...]
    ped_ids: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    body_yaw: np.ndarray
    head_yaw: np.ndarray
    intentions: np.ndarray
    group_ids: np.ndarray
    heights: np.ndarray
    genders: np.ndarray
    age_groups: np.ndarray
    hurried: np.ndarray
    sociability: np.ndarray
    phase: np.ndarray
    phone_raised: np.ndarray
    waving: np.ndarray
    talking: np.ndarray
    sitting: np.ndarray
    engaged: np.ndarray
    annoyed: np.ndarray
    greeted_count: np.ndarray
    entered_at: np.ndarray
    appearance: np.ndarray
    obj_owner: np.ndarray
    obj_class: np.ndarray
    obj_positions: np.ndarray
    obj_z: np.ndarray
    obj_size: np.ndarray

    @property
    def num_pedestrians(self) -> int:
        """Number of pedestrians present (P)."""
        return int(self.ped_ids.shape[0])

    def index_of(self, ped_id: int) -> int:
        """Row of pedestrian ``ped_id`` in the per-pedestrian arrays; -1 if absent."""
        hits = np.flatnonzero(self.ped_ids == ped_id)
        return int(hits[0]) if hits.size else -1

    def distances_to_robot(self) -> np.ndarray:
        """(P,) distance of each pedestrian to the robot base [m]."""
        return np.linalg.norm(self.positions - self.robot_position[None, :], axis=1)

    def facing_robot(self) -> np.ndarray:
        """(P,) cosine between each person's head direction and the direction to the robot."""
        to_robot = self.robot_position[None, :] - self.positions
        norm = np.maximum(np.linalg.norm(to_robot, axis=1), 1e-9)
        head = np.stack([np.cos(self.head_yaw), np.sin(self.head_yaw)], axis=1)
        return np.einsum("ij,ij->i", head, to_robot) / norm

    @staticmethod
    def empty_arrays() -> dict[str, np.ndarray]:
        """Zero-length per-pedestrian and per-object arrays (an empty lobby)."""
        f = np.zeros(0, dtype=np.float64)
        b = np.zeros(0, dtype=bool)
        i = np.zeros(0, dtype=np.int64)
        s = np.zeros(0, dtype="<U12")
        return dict(
            ped_ids=i, positions=np.zeros((0, 2)), velocities=np.zeros((0, 2)), body_yaw=f,
            head_yaw=f, intentions=s, group_ids=i, heights=f, genders=s, age_groups=s,
            hurried=b, sociability=f, phase=s, phone_raised=b, waving=b, talking=b, sitting=b,
            engaged=b, annoyed=b, greeted_count=i, entered_at=f,
            appearance=np.zeros((0, APPEARANCE_DIM)), obj_owner=i, obj_class=i,
            obj_positions=np.zeros((0, 2)), obj_z=f, obj_size=np.zeros((0, 2)),
        )
