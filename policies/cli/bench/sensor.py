"""Visual-token sensor speed: microseconds per frame at 10 / 30 / 100 pedestrians.

Snapshots are synthetic (random people in front of the robot, with the usual carried objects), so
this runs without the world. The baseline, measured in the same process, is one
``rng.standard_normal((20, 512), dtype=float32)`` draw: a 20-token frame's worth of Gaussian noise,
the least a frame could cost if it drew its noise naively. Ratios travel between machines better
than microseconds do (this one is shared and its timings wander).

The second table is the batched sensor (:func:`lobby_sim.tokens_batch.observe_many`, what the
vector env uses) on B lobbies per call against the same B lobbies observed one by one, the two
timed in turns: microseconds per lobby-frame and the speed-up.

Usage: ``lobby-sim bench sensor [--peds 10 30 100] [--batch 8 32 128] [--feature-dim 512]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from lobby_sim.config import ScenarioConfig, load_scenario
from lobby_sim.snapshot import (
    APPEARANCE_DIM,
    CLASS_BACKPACK,
    CLASS_HANDBAG,
    CLASS_PHONE,
    CLASS_SUITCASE,
    CLASS_TIE,
    WorldSnapshot,
)
from lobby_sim.tokens import VisualTokenSensor
from lobby_sim.tokens_batch import observe_many

# (class, share of people carrying it, forward offset, lateral offset, z share of height, w, h)
_CARRY = (
    (CLASS_BACKPACK, 0.30, -0.18, 0.0, 0.72, 0.34, 0.45),
    (CLASS_HANDBAG, 0.25, 0.0, 0.28, 0.52, 0.30, 0.25),
    (CLASS_SUITCASE, 0.10, -0.15, 0.38, None, 0.40, 0.62),
    (CLASS_TIE, 0.15, 0.12, 0.0, 0.72, 0.08, 0.36),
)


def synthetic_snapshot(cfg: ScenarioConfig, n: int, rng: np.random.Generator) -> WorldSnapshot:
    """``n`` random people in front of the robot (1-9 m, within about +-55 deg of the head).

    Args:
        cfg: the scenario (robot position and yaw).
        n: number of pedestrians.
        rng: the generator for the layout.

    Returns:
        A :class:`WorldSnapshot` with people and their carried objects (phones while raised).
    """
    rob = np.asarray(cfg.robot.position, np.float64)
    d = rng.uniform(1.0, 9.0, n)
    a = cfg.robot.yaw + rng.uniform(-0.95, 0.95, n)
    pos = rob + np.stack([d * np.cos(a), d * np.sin(a)], axis=1)
    to_robot = np.arctan2(rob[1] - pos[:, 1], rob[0] - pos[:, 0])
    head = to_robot + rng.uniform(-math.pi, math.pi, n)
    body = head + rng.uniform(-0.6, 0.6, n)
    heights = np.clip(rng.normal(1.72, 0.1, n), 1.1, 2.0)
    phone = rng.random(n) < 0.2
    owner, cls, opos, oz, osize = [], [], [], [], []
    for i in range(n):
        c, s = math.cos(body[i]), math.sin(body[i])
        for k, share, fwd, lat, zf, w, h in _CARRY:
            if rng.random() < share:
                owner.append(i + 1)
                cls.append(k)
                opos.append((pos[i, 0] + fwd * c - lat * s, pos[i, 1] + fwd * s + lat * c))
                oz.append(h / 2 if zf is None else zf * heights[i])
                osize.append((w, h))
        if phone[i]:
            owner.append(i + 1)
            cls.append(CLASS_PHONE)
            opos.append((pos[i, 0] + 0.3 * math.cos(head[i]), pos[i, 1] + 0.3 * math.sin(head[i])))
            oz.append(0.9 * heights[i])
            osize.append((0.08, 0.15))
    walking = rng.random(n) < 0.6
    vel = np.stack([np.cos(body), np.sin(body)], axis=1) * (1.3 * walking)[:, None]
    sv = lambda values: np.asarray(values, dtype="<U12")  # noqa: E731
    return WorldSnapshot(
        time=0.0, clock_hour=10.0, robot_position=rob, robot_yaw=cfg.robot.yaw,
        robot_head_yaw=cfg.robot.yaw, robot_busy=False, robot_action_id=0, robot_targets=(),
        ped_ids=np.arange(1, n + 1, dtype=np.int64), positions=pos, velocities=vel,
        body_yaw=body, head_yaw=head, intentions=sv(["passing"] * n),
        group_ids=np.full(n, -1, np.int64), heights=heights,
        genders=sv(np.where(rng.random(n) < 0.5, "female", "male")),
        age_groups=sv(rng.choice(["child", "adult", "senior"], n, p=[0.1, 0.75, 0.15])),
        hurried=np.zeros(n, bool), sociability=np.full(n, 0.5), phase=sv(["walk"] * n),
        phone_raised=phone, waving=rng.random(n) < 0.05, talking=rng.random(n) < 0.2,
        sitting=np.zeros(n, bool), engaged=np.zeros(n, bool), annoyed=np.zeros(n, bool),
        greeted_count=np.zeros(n, np.int64), entered_at=np.zeros(n),
        appearance=rng.standard_normal((n, APPEARANCE_DIM)),
        obj_owner=np.asarray(owner, np.int64).reshape(-1),
        obj_class=np.asarray(cls, np.int64).reshape(-1),
        obj_positions=np.asarray(opos, np.float64).reshape(-1, 2),
        obj_z=np.asarray(oz, np.float64).reshape(-1),
        obj_size=np.asarray(osize, np.float64).reshape(-1, 2),
    )


def _time_per_call(fn, min_seconds: float, repeats: int) -> float:
    """Best over ``repeats`` of the mean time of ``fn()`` over at least ``min_seconds`` [s]."""
    best = math.inf
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_seconds:
                break
        best = min(best, el / n)
    return best


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    """Measure the sensor and print a markdown table.

    Args:
        argv: command-line arguments (default ``sys.argv[1:]``).

    Returns:
        One dict per pedestrian count: ``pedestrians``, ``objects``, ``tokens``, ``us_per_frame``,
        ``baseline_us``, ``ratio``; then one per (pedestrian count, batch size): ``pedestrians``,
        ``lobbies``, ``one_by_one_us``, ``batched_us`` (per lobby-frame), ``speedup``.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="a_lobby", help="preset name or YAML path")
    ap.add_argument("--peds", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--batch", type=int, nargs="*", default=[8, 32, 128],
                    help="lobbies per batched call (none: skip the batched table)")
    ap.add_argument("--feature-dim", type=int, default=512)
    ap.add_argument("--snapshots", type=int, default=16, help="distinct layouts per size")
    ap.add_argument("--seconds", type=float, default=0.3, help="minimum time per measurement")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many measurements")
    args = ap.parse_args(argv)

    cfg = load_scenario(args.scenario, {"sensor.feature_dim": args.feature_dim})
    sensor = VisualTokenSensor(cfg)
    layout_rng = np.random.default_rng(0)
    noise_rng = np.random.default_rng(1)
    base_rng = np.random.default_rng(2)
    baseline = _time_per_call(
        lambda: base_rng.standard_normal((20, 512), dtype=np.float32), args.seconds, args.repeats)

    rows = []
    for n in args.peds:
        snaps = [synthetic_snapshot(cfg, n, layout_rng) for _ in range(args.snapshots)]
        tokens = [sensor.observe(s, noise_rng).num_valid for s in snaps]
        it = iter(range(1 << 62))
        t = _time_per_call(
            lambda snaps=snaps, it=it: sensor.observe(snaps[next(it) % len(snaps)], noise_rng),
            args.seconds, args.repeats)
        rows.append(dict(
            pedestrians=n, objects=float(np.mean([s.obj_class.size for s in snaps])),
            tokens=float(np.mean(tokens)), us_per_frame=t * 1e6, baseline_us=baseline * 1e6,
            ratio=t / baseline))

    batched = []
    for n in args.peds:
        for b in args.batch:
            snaps = [synthetic_snapshot(cfg, n, layout_rng) for _ in range(b)]
            rngs = [np.random.default_rng([3, k]) for k in range(b)]
            one, many = math.inf, math.inf
            for _ in range(args.repeats):  # in turns, so both see the same machine load
                one = min(one, _time_per_call(
                    lambda snaps=snaps, rngs=rngs: [sensor.observe(s, g)
                                                    for s, g in zip(snaps, rngs)],
                    args.seconds, 1))
                many = min(many, _time_per_call(
                    lambda snaps=snaps, rngs=rngs: observe_many(sensor, snaps, rngs),
                    args.seconds, 1))
            batched.append(dict(pedestrians=n, lobbies=b, one_by_one_us=one / b * 1e6,
                                batched_us=many / b * 1e6, speedup=one / many))

    print(f"Visual-token sensor, {cfg.name}, D = {args.feature_dim}, M = {cfg.sensor.max_tokens}; "
          f"baseline = one 20x512 float32 normal draw = {baseline * 1e6:.1f} us")
    print()
    print("| pedestrians | objects | tokens | us / frame | x baseline |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['pedestrians']} | {r['objects']:.1f} | {r['tokens']:.1f} | "
              f"{r['us_per_frame']:.1f} | {r['ratio']:.2f} |")
    if batched:
        print()
        print("Batched (observe_many, bit-identical) vs one lobby at a time, us per lobby-frame:")
        print()
        print("| pedestrians | lobbies B | one by one | batched | speed-up |")
        print("|---:|---:|---:|---:|---:|")
        for r in batched:
            print(f"| {r['pedestrians']} | {r['lobbies']} | {r['one_by_one_us']:.1f} | "
                  f"{r['batched_us']:.1f} | {r['speedup']:.2f} |")
    return rows + batched


if __name__ == "__main__":
    main()
