"""Privileged per-token state: the ground truth of whom each token shows, and nothing more."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from lobby_sim.privileged import PRIVILEGED_DIM, privileged_features
from lobby_sim.snapshot import CLASS_PERSON


def frames(steps: int = 40):
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 16}).unwrapped
    env.reset(seed=4)
    for _ in range(steps):
        env.step(np.zeros(21, np.int64))
        yield env.last_snapshot, env.last_frame


def test_person_tokens_carry_their_own_state_and_objects_their_owners():
    persons = objects = 0
    for snap, frame in frames():
        f = privileged_features(snap, frame)
        assert f.shape == (frame.mask.size, PRIVILEGED_DIM) and f.dtype == np.float32
        for k in np.flatnonzero(frame.mask):
            pid = frame.person_ids[k] if frame.person_ids[k] >= 0 else frame.owner_ids[k]
            if pid < 0:
                assert not f[k].any(), "clutter carries nothing"
                continue
            row = snap.index_of(int(pid))
            rel = snap.positions[row] - snap.robot_position
            np.testing.assert_allclose(f[k, 0:2], rel / 5.0, rtol=1e-6)
            np.testing.assert_allclose(f[k, 2:4], snap.velocities[row], rtol=1e-6)
            np.testing.assert_allclose(f[k, 6], np.cos(snap.head_yaw[row]), atol=1e-6)
            assert f[k, 9] == snap.phone_raised[row] and f[k, 10] == snap.waving[row]
            is_person = frame.classes[k] == CLASS_PERSON and frame.person_ids[k] >= 0
            assert f[k, 14] == float(is_person)
            persons += is_person
            objects += not is_person
        assert not f[frame.mask == 0].any(), "padding stays zero"
    assert persons > 50 and objects > 0


def test_no_intention_phase_or_hurried_label_enters():
    for snap, frame in frames(10):
        hidden = dataclasses.replace(
            snap, intentions=np.full_like(snap.intentions, "passing"),
            phase=np.full_like(snap.phase, "walk"), hurried=~snap.hurried)
        assert np.array_equal(privileged_features(snap, frame),
                              privileged_features(hidden, frame))
