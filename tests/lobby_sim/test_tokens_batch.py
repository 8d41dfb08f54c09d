"""The batched sensor (observe_many, look_many) equals the per-lobby one bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from snapshot_helpers import ROBOT, ahead, make_snapshot

from lobby_sim.camera import Camera
from lobby_sim.camera_batch import look_many, person_occlusion_many
from lobby_sim.config import load_scenario
from lobby_sim.tokens import TokenFrame, VisualTokenSensor
from lobby_sim.tokens_batch import observe_many
from lobby_sim.world import World


def world_snapshots(scenario: str, lobbies: int, seed: int, seconds: float,
                    **overrides) -> tuple[VisualTokenSensor, list]:
    """Snapshots of ``lobbies`` worlds after ``seconds`` of walking (with their objects),
    the robot's head turned differently in each, and the scenario's sensor."""
    cfg = load_scenario(scenario, overrides)
    rng = np.random.default_rng(seed)
    snaps = []
    for k in range(lobbies):
        world = World(cfg, np.random.default_rng(seed + k), warmup=seconds)
        snap = world.snapshot()
        yaw = snap.robot_head_yaw + rng.uniform(-0.8, 0.8)
        snaps.append(dataclasses.replace(snap, robot_head_yaw=yaw))
    return VisualTokenSensor(cfg), snaps


def assert_same_frames(sensor: VisualTokenSensor, snaps: list, seed: int) -> None:
    """observe_many equals observe per lobby, and leaves each generator in the same state."""
    one = [np.random.default_rng([seed, k]) for k in range(len(snaps))]
    many = [np.random.default_rng([seed, k]) for k in range(len(snaps))]
    expected = [sensor.observe(s, g) for s, g in zip(snaps, one)]
    got = observe_many(sensor, snaps, many)
    assert len(got) == len(snaps)
    for k, (a, b) in enumerate(zip(expected, got)):
        for f in dataclasses.fields(TokenFrame):
            x, y = getattr(a, f.name), getattr(b, f.name)
            assert x.dtype == y.dtype and x.shape == y.shape, (k, f.name)
            assert np.array_equal(x, y), (k, f.name)
    assert [g.random() for g in one] == [g.random() for g in many]


@pytest.mark.parametrize("scenario", ["a_lobby", "b_lobby"])
def test_batch_equals_single_on_world_snapshots(scenario):
    for seconds in (60.0, 150.0):
        sensor, snaps = world_snapshots(scenario, 6, seed=11, seconds=seconds)
        # People, their objects, and both kinds of occlusion somewhere in the batch.
        view = look_many(sensor.camera, snaps)
        assert view.in_view.sum() > 10 and (~view.is_person).any()
        assert (view.obstacle_visibility < 1).any() and (view.person_occlusion > 0).any()
        assert_same_frames(sensor, snaps, seed=3)


def test_batch_equals_single_when_tokens_overflow_and_clutter_is_frequent():
    # 3 token slots for crowds: top-M cuts in every lobby; clutter in most frames.
    sensor, snaps = world_snapshots("a_lobby", 5, seed=2, seconds=60.0,
                                    **{"sensor.max_tokens": 3,
                                       "sensor.false_positives_per_frame": 2.5})
    frames = observe_many(sensor, snaps, [np.random.default_rng(k) for k in range(5)])
    assert any(f.false_positive.any() for f in frames)
    assert all(f.num_valid <= 3 for f in frames)
    assert_same_frames(sensor, snaps, seed=4)


def test_batch_handles_empty_lobbies_and_lobbies_without_objects():
    cfg = load_scenario("a_lobby", {"sensor.false_positives_per_frame": 0.0})
    sensor = VisualTokenSensor(cfg)
    empty = make_snapshot(positions=np.zeros((0, 2)))
    people = make_snapshot(positions=[ahead(2.0), ahead(3.0, 0.3), ahead(5.0, -1.0)])
    far = make_snapshot(positions=[ahead(40.0)])  # out of range: nothing to detect
    snaps = [empty, people, far, empty, people]
    assert_same_frames(sensor, snaps, seed=5)
    frames = observe_many(sensor, snaps, [np.random.default_rng(k) for k in range(5)])
    assert frames[0].num_valid == 0 and frames[2].num_valid == 0
    assert frames[1].num_valid > 0
    assert observe_many(sensor, [], []) == []


def test_look_many_rows_equal_each_lobbys_view():
    sensor, snaps = world_snapshots("b_lobby", 4, seed=7, seconds=40.0)
    cam = sensor.camera
    batch = look_many(cam, snaps)
    for k, snap in enumerate(snaps):
        view = cam.look(snap)
        rows = slice(batch.start[k], batch.start[k + 1])
        assert batch.num_persons[k] == view.num_persons
        for name in ("boxes", "depth", "distance", "bearing", "in_view", "image_fraction",
                     "obstacle_visibility", "person_occlusion", "visibility"):
            assert np.array_equal(getattr(batch, name)[rows], getattr(view, name)), (k, name)
        owners = batch.owner_rows[rows]
        assert np.array_equal(np.where(owners >= 0, owners - batch.start[k], -1),
                              view.owner_rows)


def test_person_occlusion_stays_within_each_lobby():
    rng = np.random.default_rng(0)
    sizes = [4, 0, 7, 1, 5]
    lobby = np.repeat(np.arange(len(sizes)), sizes)
    n = lobby.size
    lo = rng.uniform(0.0, 0.6, (n, 2))
    boxes = np.concatenate([lo, lo + rng.uniform(0.05, 0.4, (n, 2))], axis=1)
    depth = rng.uniform(1.0, 8.0, n)
    occluders = rng.random(n) < 0.7
    targets = rng.random(n) < 0.8
    got = person_occlusion_many(boxes, depth, lobby, occluders, targets, len(sizes))
    for k in range(len(sizes)):
        rows = lobby == k
        want = Camera.person_occlusion(boxes[rows], depth[rows], occluders[rows], targets[rows])
        assert np.array_equal(got[rows], want)
    # The same boxes all in one lobby do hide each other across the former lobbies.
    together = person_occlusion_many(boxes, depth, np.zeros(n, np.int64), occluders, targets, 1)
    assert together.sum() > got.sum()


def test_one_generator_per_snapshot_is_required():
    sensor = VisualTokenSensor(load_scenario("a_lobby"))
    snap = make_snapshot(robot_position=np.asarray(ROBOT))
    with pytest.raises(ValueError, match="rngs: expected one generator per snapshot"):
        observe_many(sensor, [snap, snap], [np.random.default_rng(0)])
