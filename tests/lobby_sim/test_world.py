"""The world without an env: walking speeds, behaviours, contacts, departures, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lobby_sim import World, load_scenario
from lobby_sim.intentions import Behaviour
from lobby_sim.pedestrians import Obstacles

DT = 0.05


def run(world: World, seconds: float, every: float = 0.25):
    snaps = []
    k = int(round(every / DT))
    for i in range(int(round(seconds / DT))):
        world.step(DT)
        if (i + 1) % k == 0:
            snaps.append(world.snapshot())
    return snaps


@pytest.fixture(scope="module")
def busy_lobby():
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 8.0})
    world = World(cfg, np.random.default_rng(7))
    snaps = run(world, 1200.0)
    return cfg, world, snaps


def test_passing_speed_is_free_walking_speed(busy_lobby):
    _, world, _ = busy_lobby
    recs = [r for r in world.records.values()
            if r.intention == "passing" and r.left_at is not None and r.time_walking > 4]
    assert len(recs) > 30
    speed = np.mean([r.mean_walking_speed for r in recs])
    assert 1.2 <= speed <= 1.45  # published free walking speed is about 1.34 m/s


def test_lost_visitors_are_slower_and_turn_more(busy_lobby):
    _, world, _ = busy_lobby
    done = [r for r in world.records.values() if r.left_at is not None and r.time_walking > 4]
    lost = [r for r in done if r.intention == "lost"]
    passing = [r for r in done if r.intention == "passing"]
    assert len(lost) >= 5

    def turns(rs):
        return np.mean([r.heading_changes / (r.time_walking / 60) for r in rs])

    assert np.mean([r.mean_walking_speed for r in lost]) < 0.8 * np.mean(
        [r.mean_walking_speed for r in passing])
    assert turns(lost) > 1.3 * turns(passing)


def test_photo_takers_pose_in_front_of_robot(busy_lobby):
    _, _, snaps = busy_lobby
    posing = 0
    still, facing = [], []
    for s in snaps:
        sel = s.phase == "pose"
        if not sel.any():
            continue
        posing += int(sel.sum())
        d = s.distances_to_robot()[sel]
        speed = np.linalg.norm(s.velocities[sel], axis=1)
        assert np.all((d > 1.0) & (d < 4.0))
        still.extend(speed < 0.2)  # standing, unless somebody squeezes past
        assert np.all(s.phone_raised[sel])
        facing.extend(s.facing_robot()[sel] > 0.8)
    assert posing > 20
    assert np.mean(still) > 0.9
    assert np.mean(facing) > 0.9


def test_group_members_walk_together(busy_lobby):
    _, _, snaps = busy_lobby
    checked = 0
    for s in snaps:
        for g in np.unique(s.group_ids[s.group_ids >= 0]):
            sel = (s.group_ids == g) & (s.phase == "walk")
            # Only mid-lobby: at doors people file through one by one.
            p = s.positions[sel]
            if len(p) < 2 or (p[:, 0] < 1.5).any() or (p[:, 0] > 14.5).any() or (
                    p[:, 1] > 10.5).any():
                continue
            spread = np.linalg.norm(p[:, None] - p[None], axis=-1).max()
            checked += 1
            assert spread < 2.0 * (len(p) - 1) + 0.5  # neighbours within 2 m
    assert checked > 20


def test_photographer_steps_back_to_its_spot_when_nudged():
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 0.0,
                                    "arrivals.initial_parties": 0.0})
    world = World(cfg, np.random.default_rng(4))
    (pid,) = world.spawn_party("photo", "main_door")
    ped = world.pedestrian(pid)
    for _ in range(int(30 / DT)):
        world.step(DT)
        if ped.phase == "pose":
            break
    run(world, 1.0)  # settled
    assert ped.phase == "pose"
    spot = world.snapshot().positions[0].copy()
    ped.body.velocity = (0.8, 0.0)  # a passer-by's shove
    run(world, 0.5)
    assert np.linalg.norm(world.snapshot().positions[0] - spot) > 0.1
    run(world, 2.5)
    assert ped.phase == "pose"
    assert np.linalg.norm(world.snapshot().positions[0] - spot) < 0.05


def test_no_overlap_with_walls_or_people(busy_lobby):
    cfg, _, snaps = busy_lobby
    obs = Obstacles(cfg.lobby, cfg.robot.position, cfg.robot.radius)
    r = cfg.pedestrians.radius
    for s in snaps:
        p = s.positions
        if len(p) > 1:
            d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 9
            assert d.min() > 2 * r - 0.08  # a few centimetres of contact slop
        for cx, cy, cr in obs.circles:
            assert (np.linalg.norm(p - (cx, cy), axis=1) > cr + r - 0.05).all()
        a, b = obs.segments[None, :, :2], obs.segments[None, :, 2:]
        ab = b - a
        t = np.clip(((p[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        dist = np.linalg.norm(p[:, None] - (a + t[..., None] * ab), axis=-1)
        assert dist.min(initial=9) > r - 0.05


def test_everyone_leaves_in_bounded_time(busy_lobby):
    cfg, world, _ = busy_lobby
    limit = cfg.pedestrians.max_stay + 60
    for rec in world.records.values():
        assert not rec.forced_out
        if rec.entered_at < world.time - limit:
            assert rec.left_at is not None and rec.left_at - rec.entered_at < limit
    assert len(world.space.bodies) == len(world.peds)


def test_single_pedestrian_reaches_its_exit():
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 0.0,
                                    "arrivals.initial_parties": 0.0})
    world = World(cfg, np.random.default_rng(0))
    assert world._spawn_party("passing", 0)  # main door (west)
    world._rebuild_arrays()
    ped = world.peds[0]
    for _ in range(int(40 / DT)):
        world.step(DT)
    rec = world.records[ped.ped_id]
    assert rec.left_at is not None
    dist = rec.distance_walked
    assert dist > 5.0 and rec.mean_walking_speed > 1.0


def test_robot_head_turns_at_bounded_rate():
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 0.0,
                                    "arrivals.initial_parties": 0.0})
    world = World(cfg, np.random.default_rng(0))
    world.robot.command_head(world.robot.yaw + 1.0)
    world.robot.busy_until = 10.0
    world.robot.action_id = 1
    yaws = []
    for _ in range(20):
        world.step(DT)
        yaws.append(world.snapshot().robot_head_yaw)
    steps = np.abs(np.diff(yaws))
    assert steps.max() <= cfg.robot.head_turn_rate * DT + 1e-9
    assert yaws[-1] == pytest.approx(world.robot.yaw + 1.0)
    world.robot.command_head(world.robot.yaw + 3.0)  # beyond the head's range: clamped
    assert world.robot.head_command == pytest.approx(world.robot.yaw + cfg.robot.head_yaw_limit)


def test_engaged_person_stops_and_annoyed_person_speeds_up():
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 0.0,
                                    "arrivals.initial_parties": 0.0})
    for kind in ("engage", "annoyed"):
        world = World(cfg, np.random.default_rng(3))
        world._spawn_party("lost", 0)
        world._rebuild_arrays()
        pid = world.peds[0].ped_id
        run(world, 6.0)
        before = world.peds[0].preferred_speed
        world.apply_response(pid, kind)
        snaps = run(world, 2.0)
        i = snaps[-1].index_of(pid)
        if kind == "engage":
            assert snaps[-1].engaged[i]
            assert np.linalg.norm(snaps[-1].velocities[i]) < 0.2
            assert snaps[-1].facing_robot()[i] > 0.9
        else:
            assert snaps[-1].annoyed[i]
            assert isinstance(world.peds[0].behaviour, Behaviour)
            assert world.peds[0].behaviour.resume_speed > before
            assert world.peds[0].leaving


def snapshot_bytes(snaps):
    out = []
    for s in snaps:
        out.append((s.time, s.ped_ids.tobytes(), s.positions.tobytes(), s.head_yaw.tobytes(),
                    s.obj_positions.tobytes(), tuple(s.phase)))
    return out


def test_same_seed_same_snapshots_bit_for_bit():
    cfg = load_scenario("b_lobby")
    a = snapshot_bytes(run(World(cfg, np.random.default_rng(11), warmup=5.0), 30.0))
    b = snapshot_bytes(run(World(cfg, np.random.default_rng(11), warmup=5.0), 30.0))
    c = snapshot_bytes(run(World(cfg, np.random.default_rng(12), warmup=5.0), 30.0))
    assert a == b
    assert a != c


def test_stepping_worlds_together_equals_stepping_each_alone(monkeypatch):
    from lobby_sim import world as world_module

    # A busy lobby of every intention (photographers hold their spot, groups walk in
    # formation), and worlds whose clocks differ (one starts 0.05 s later: it steers and
    # samples its heading in other steps than the rest).
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 12.0})
    make = [lambda s=s: World(cfg, np.random.default_rng(s), warmup=20.0) for s in range(10)]
    alone, together = [m() for m in make], [m() for m in make]
    alone[3].step(DT)
    together[3].step(DT)
    sizes, holds, forms = [], [], []
    steer = world_module.steer_worlds

    def spy(worlds, period, dt):
        sizes.append(len(worlds))
        holds.append(sum(w._any_hold for w in worlds))
        forms.append(sum(w._form_rows is not None for w in worlds))
        steer(worlds, period, dt)

    monkeypatch.setattr(world_module, "steer_worlds", spy)
    snaps_alone, snaps_together = [], []
    for i in range(int(round(90.0 / DT))):
        for w in alone:
            w.step(DT)
        world_module.step_worlds(together, DT)
        if i % 10 == 0:
            snaps_alone += [w.snapshot() for w in alone]
            snaps_together += [w.snapshot() for w in together]
    assert snapshot_bytes(snaps_together) == snapshot_bytes(snaps_alone)
    for a, b in zip(alone, together):
        np.testing.assert_array_equal(a._turns, b._turns)
        np.testing.assert_array_equal(a._walked, b._walked)
    # The batched paths ran: groups of several worlds, with holds and formations among them.
    together_calls = [(k, h, f) for k, h, f in zip(sizes, holds, forms) if k > 1]
    assert len(together_calls) > 100
    assert any(0 < h < k for k, h, _ in together_calls)
    assert any(0 < f < k for k, _, f in together_calls)


def test_warmup_fills_the_lobby_and_resets_the_clock():
    cfg = load_scenario("a_lobby")
    counts = []
    for seed in range(5):
        world = World(cfg, np.random.default_rng(seed), warmup=60.0)
        assert world.time == 0.0
        snap = world.snapshot()
        assert (snap.entered_at <= 0).all()
        counts.append(snap.num_pedestrians)
    assert sum(c > 0 for c in counts) >= 4


def test_the_head_aims_at_the_centroid_of_the_targets_present():
    import math

    from lobby_sim.world import wrap_angle

    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 20.0})
    world = World(cfg, np.random.default_rng(5), warmup=60.0)
    ids = [p.ped_id for p in world.peds]
    assert len(ids) >= 4
    rng = np.random.default_rng(0)
    for _ in range(200):
        targets = rng.choice(ids, int(rng.integers(1, len(ids) + 1)), replace=False).tolist()
        world.robot.targets = tuple(targets) + (10**6,)  # one who is not there: left out
        world._aim_head()
        c = np.mean([world._bodies[t].position for t in targets], axis=0) - world.robot.position
        yaw = math.atan2(float(c[1]), float(c[0]))
        rel = float(np.clip(wrap_angle(yaw - world.robot.yaw), -world.robot.limit,
                            world.robot.limit))
        assert world.robot.head_command == float(wrap_angle(world.robot.yaw + rel))
        for _ in range(3):
            world.step(DT)
            ids = [p.ped_id for p in world.peds] or ids


def test_bad_rng_is_refused():
    with pytest.raises(TypeError, match="Generator"):
        World(load_scenario("a_lobby"), rng=0)  # type: ignore[arg-type]


@pytest.mark.slow
def test_three_hours_without_error_or_growth():
    cfg = load_scenario("a_lobby")
    world = World(cfg, np.random.default_rng(1))
    for k in range(int(3 * 3600 / DT)):
        world.step(DT)
        if k % 2000 == 0:
            snap = world.snapshot()
            assert np.isfinite(snap.positions).all() and np.isfinite(snap.head_yaw).all()
            assert len(world.space.bodies) == len(world.peds) < 60
    assert not any(r.forced_out for r in world.records.values())
    assert math.isfinite(world.time)


def test_doorway_check_answers_as_the_per_pair_norm():
    """``_doorway_taken`` (all pairs at once) says what ``norm(p - s) < limit`` over the pairs
    says, also for pedestrians a rounding error away from the limit."""
    from lobby_sim.world import _doorway_taken

    rng = np.random.default_rng(0)
    limit = 0.9
    for trial in range(300):
        spots = [rng.uniform(0, 3, 2) for _ in range(int(rng.integers(1, 4)))]
        positions = rng.uniform(0, 3, (int(rng.integers(1, 30)), 2))
        if trial % 2:  # one pedestrian on the limit of a spot, give or take an ulp
            ang = rng.uniform(0, 2 * math.pi)
            on = spots[0] + limit * np.array((math.cos(ang), math.sin(ang)))
            positions[0] = on + rng.integers(-2, 3, 2) * np.spacing(on)
        loop = any(float(np.linalg.norm(p - s)) < limit for s in spots for p in positions)
        assert _doorway_taken(positions, spots, limit) == loop


def test_a_sync_leaves_every_pedestrian_as_the_arrays_say():
    """``_sync_to_peds`` skips the copy while no array changed: every substep, after it, the
    objects hold the arrays' values (a writer that forgot to say so would leave them stale)."""
    cfg = load_scenario("a_lobby", {"arrivals.rate_per_minute": 30.0})
    world = World(cfg, np.random.default_rng(3))
    checked = 0
    for _ in range(600):
        world.step(DT)
        world._sync_to_peds()
        for i, p in enumerate(world.peds[:len(world._pos)]):
            assert np.array_equal(p.pos, world._pos[i])
            assert (p.body_yaw, p.head_yaw) == (world._body_yaw[i], world._head_yaw[i])
            assert (p.distance_walked, p.time_walking) == (world._walked[i],
                                                           world._walk_time[i])
            assert p.heading_changes == world._turns[i]
            checked += 1
    assert checked > 3000
