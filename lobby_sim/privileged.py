"""Privileged per-token state: what perfect perception would hand the model (a ceiling).

Issue #20's ceiling row trains the same model on this instead of the camera's appearance
features: for each token slot of a frame, the ground-truth state of the person it shows (or, for
a carried object, of its owner), read from the world snapshot without noise. It holds positions,
velocities, body and head yaw, the phone / waving / talking / sitting flags and a noise-free
identity code (perfect re-identification); it holds **no** intention, phase or hurried label:
those are what the model must infer. A false-positive (clutter) token is all zeros.

Layout of a row (:data:`PRIVILEGED_DIM` values, float32):

====  ===========================================================================
0-1   position relative to the robot base, x and y [m] / 5
2-3   velocity x and y [m/s]
4-5   cos, sin of the body yaw (world frame)
6-7   cos, sin of the head yaw
8     cosine between the head direction and the direction to the robot
9-12  phone raised, waving, talking, sitting (0 or 1)
13    distance to the robot base [m] / 5
14    1 for a person token, 0 for a carried object (the owner's state), 0 for clutter
15-18 identity: the first 4 values of the person's appearance code (noise-free)
====  ===========================================================================
"""

from __future__ import annotations

import numpy as np

from lobby_sim.snapshot import CLASS_PERSON, WorldSnapshot
from lobby_sim.tokens import TokenFrame

PRIVILEGED_DIM = 19
"""Values per token of the privileged state (the layout in the module docstring)."""

_SCALE_M = 5.0
"""Metres per unit of the position and distance values (the social zone is a few metres)."""


def privileged_features(snap: WorldSnapshot, frame: TokenFrame) -> np.ndarray:
    """(M, PRIVILEGED_DIM) float32 ground-truth state per token slot of ``frame``.

    Args:
        snap: the world state the frame was taken from.
        frame: the sensor's frame (its ``person_ids`` and ``owner_ids`` name who each slot
            shows; -1 for clutter and padding, which stay zero).
    """
    m = frame.mask.size
    out = np.zeros((m, PRIVILEGED_DIM), np.float32)
    owner = np.where(frame.person_ids >= 0, frame.person_ids, frame.owner_ids)
    slots = np.flatnonzero((frame.mask == 1) & (owner >= 0))
    if slots.size == 0:
        return out
    index = {int(pid): i for i, pid in enumerate(snap.ped_ids.tolist())}
    keep = [k for k in slots.tolist() if int(owner[k]) in index]
    if not keep:
        return out
    k = np.asarray(keep, np.intp)
    rows = np.asarray([index[int(owner[s])] for s in keep], np.intp)
    rel = snap.positions[rows] - snap.robot_position[None, :]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    body, head = snap.body_yaw[rows], snap.head_yaw[rows]
    to_robot = np.arctan2(-rel[:, 1], -rel[:, 0])
    out[k, 0:2] = rel / _SCALE_M
    out[k, 2:4] = snap.velocities[rows]
    out[k, 4], out[k, 5] = np.cos(body), np.sin(body)
    out[k, 6], out[k, 7] = np.cos(head), np.sin(head)
    out[k, 8] = np.cos(head - to_robot)
    out[k, 9] = snap.phone_raised[rows]
    out[k, 10] = snap.waving[rows]
    out[k, 11] = snap.talking[rows]
    out[k, 12] = snap.sitting[rows]
    out[k, 13] = dist / _SCALE_M
    out[k, 14] = (frame.classes[k] == CLASS_PERSON) & (frame.person_ids[k] >= 0)
    out[k, 15:19] = snap.appearance[rows, :4]
    return out
