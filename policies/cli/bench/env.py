"""Env benchmark: policy steps per second with random actions (D 512, history 10).

At 10/30/100 pedestrians, in one run: the single env in one process, ``gymnasium.make_vec``
with 2 async workers (Gymnasium's own, observations pickled through pipes), the native vector
env (:mod:`envs.vector`) with B lobbies in one process, the same B over 2 worker processes with
shared-memory observations (timed in turns with the 1-process env, for a ratio this noisy
machine does not blur), and PySocialForce (the optional ``bench`` extra) stepping the same
number of pedestrians for the same simulated time. Also dataset generation with expert labels.

Also the native env with its worlds stepped one by one against together (``step_worlds``).

Run: ``lobby-sim bench env`` (or ``python benchmarks/bench_env.py`` from a checkout).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the ids)
from policies.cli.bench.common import baseline_ops_per_second, best_rate

MAX_LOBBY_PEDESTRIANS = 3200
"""Batches are measured while B x pedestrians stays at most this (their resets take minutes)."""


def env_kwargs(n: int) -> dict:
    # Little's law as in _common.populated_world: present = rate x mean stay (~40 s).
    return {"overrides": {"arrivals.rate_per_minute": n / 40.0 * 60.0,
                          "arrivals.initial_parties": 0.0}, "warmup": 60.0}


def single(n: int, seconds: float) -> tuple[float, float]:
    env = gym.make("LobbyGreeting-v0", **env_kwargs(n))
    env.reset(seed=0)
    env.action_space.seed(0)
    present = []

    def work() -> int:
        for _ in range(10):
            _, _, _, trunc, _ = env.step(env.action_space.sample())
            if trunc:
                env.reset()
        present.append(len(env.unwrapped.world.peds))
        return 10

    rate = best_rate(work, seconds)
    return rate, float(np.mean(present))


def vectorised(n: int, seconds: float, workers: int = 2) -> float:
    """Steps/s of ``gymnasium.make_vec`` with ``workers`` async workers (shared memory on)."""
    vec = gym.make_vec("LobbyGreeting-v0", num_envs=workers, vectorization_mode="async",
                       vector_kwargs={"shared_memory": True}, **env_kwargs(n))
    rate = _vector_rate(vec, seconds)
    vec.close()
    return rate


def native(n: int, num_envs: int, processes: int = 1):
    """The native vector env as users make it: ``num_envs`` lobbies over ``processes``."""
    return gym.make_vec("LobbyGreeting-v0", num_envs=num_envs,
                        vectorization_mode="vector_entry_point", processes=processes,
                        copy=False, **env_kwargs(n))


def batched(n: int, num_envs: int, seconds: float) -> float:
    """Lobby-steps/s of the native vector env, ``num_envs`` lobbies in this process."""
    vec = native(n, num_envs)
    rate = _vector_rate(vec, seconds)
    vec.close()
    return rate


def _vector_rate(vec, seconds: float) -> float:
    vec.reset(seed=0)
    vec.action_space.seed(0)
    actions = [vec.action_space.sample() for _ in range(8)]

    def work() -> int:
        for a in actions:
            vec.step(a)  # autoreset handles truncation
        return len(actions) * vec.num_envs

    return best_rate(work, seconds)


def pysocialforce(n: int, sim_seconds: float, repeats: int = 3) -> tuple[float, float] | None:
    """PySocialForce steps/s and simulated s per wall s for ``n`` pedestrians (or None).

    The best of ``repeats`` runs from the same start, as ``best_rate`` times ours: a single
    run of 100 pedestrians read 60 steps/s once, against 82-89 in every other run.
    """
    try:
        import pysocialforce as psf
    except ImportError:
        return None
    logging.getLogger().setLevel(logging.WARNING)  # pysocialforce logs every step at DEBUG
    rng = np.random.default_rng(0)
    pos = rng.uniform((1, 1), (15, 11), (n, 2))
    goal = rng.uniform((1, 1), (15, 11), (n, 2))
    vel = rng.normal(0, 0.5, (n, 2))
    state = np.concatenate([pos, vel, goal], axis=1)
    obstacles = [[0, 16, 0, 0], [0, 16, 12, 12], [0, 0, 0, 12], [16, 16, 0, 12]]
    best = (0.0, 0.0)
    for _ in range(repeats):
        sim = psf.Simulator(state.copy(), obstacles=obstacles)
        dt = float(sim.peds.step_width)
        sim.step(3)  # numba compiles its kernels on the first steps: keep that out of the timing
        steps = max(1, int(sim_seconds / dt))
        t0 = time.perf_counter()
        sim.step(steps)
        wall = time.perf_counter() - t0
        best = max(best, (steps / wall, steps * dt / wall))
    return best


def worlds_together_rates(n: int, num_envs: int, rounds: int = 4, steps: int = 24
                          ) -> tuple[float, float]:
    """Lobby-steps/s of the native env stepping its worlds one by one, and together.

    Two envs in this process, the same seeds: one as the vector env steps (``step_worlds``:
    the steering and poses of all lobbies at once), one with each lobby's world stepped
    alone, as before; timed in turns, ``steps`` steps a turn, the best turn of each kept.
    """
    from envs.vector import LobbyVectorEnv

    class OneByOne(LobbyVectorEnv):
        def _simulate_lobbies(self, rows):
            for i in rows:
                env = self.envs[i]
                for _ in range(env._substeps):
                    env.world.step(env._dt)
                env._end_simulation()

    pair = [cls(num_envs, copy=False, **env_kwargs(n)) for cls in (OneByOne, LobbyVectorEnv)]
    best = [0.0, 0.0]
    for vec in pair:
        vec.reset(seed=0)
    actions = np.zeros(pair[0].action_space.shape, np.int64)
    for _ in range(rounds):
        for k, vec in enumerate(pair):
            t0 = time.perf_counter()
            for _ in range(steps):
                vec.step(actions)
            best[k] = max(best[k], steps * num_envs / (time.perf_counter() - t0))
    for vec in pair:
        vec.close()
    return best[0], best[1]


def process_scaling(n: int, num_envs: int, rounds: int = 5, steps: int = 16
                    ) -> tuple[float, float, float]:
    """The native env's B lobbies in 1 process against the same B over 2, timed in turns.

    Separate measurements minutes apart differ by up to a third on this shared machine
    (docs/benchmarks.md), which is as large as the effect measured; here both envs live side by
    side and take turns, ``steps`` random-action steps each turn, so that each round's ratio
    compares the same minutes.

    Returns:
        (median lobby-steps/s in 1 process, median over 2 processes, median of the rounds'
        ratios 2 / 1).
    """
    # The workers first: forked from a parent that does not yet hold the other env's lobbies.
    two = native(n, num_envs, processes=2)
    one = native(n, num_envs)
    rates: list[list[float]] = [[], []]
    try:
        for vec in (one, two):
            vec.reset(seed=0)
        vec_space = one.action_space
        vec_space.seed(0)
        actions = [vec_space.sample() for _ in range(steps)]
        for vec in (one, two):  # one warm-up turn each (first steps allocate)
            for a in actions[:4]:
                vec.step(a)
        for _ in range(rounds):
            for k, vec in enumerate((one, two)):
                t0 = time.perf_counter()
                for a in actions:
                    vec.step(a)
                rates[k].append(steps * num_envs / (time.perf_counter() - t0))
    finally:
        one.close()
        two.close()
    ratios = [b / a for a, b in zip(*rates)]
    return (float(np.median(rates[0])), float(np.median(rates[1])), float(np.median(ratios)))


GENERATION_SETUPS = (("1 process, one episode at a time", {"lobbies": 1}),
                     ("1 process, 8 lobbies per task", {"lobbies": 8}),
                     ("2 processes, 8 lobbies per task", {"lobbies": 8, "workers": 2}))
"""How ``generation_rates`` runs the same job: (label, ``generate`` keyword arguments)."""

GENERATION_EPISODES = 32
"""Episodes of the timed job: two tasks per process. With 8 (one task per process, as before
2026-12-22), the 2 processes spent most of the job starting and read slower than one."""


def generation_rates(episodes: int = GENERATION_EPISODES, rounds: int = 2) -> dict[str, float]:
    """Steps per second of ``generate`` (a_lobby, expert labels, D 512) per setup.

    The best of ``rounds``; the setups run in turns, so that each sees the same machine load.
    """
    from envs.dataset import generate

    best = {label: 0.0 for label, _ in GENERATION_SETUPS}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            for k, (label, kwargs) in enumerate(GENERATION_SETUPS):
                m = generate(Path(tmp) / f"d{r}_{k}", "a_lobby", episodes, 0, progress=False,
                             **kwargs)
                best[label] = max(best[label], m["generation"]["steps_per_second"])
    return best


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--counts", type=int, nargs="+", default=[10, 30, 100])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32, 128],
                    help="B of the native vector env (measured while B x pedestrians <= "
                         f"{MAX_LOBBY_PEDESTRIANS})")
    ap.add_argument("--seconds", type=float, default=1.5)
    ap.add_argument("--no-vec", action="store_true", help="skip the 2-worker async make_vec")
    args = ap.parse_args(argv)
    base = baseline_ops_per_second()
    rows = []
    for n in args.counts:
        rate, present = single(n, args.seconds)
        vec = None if args.no_vec else vectorised(n, args.seconds)
        sizes = [b for b in args.batches if b * n <= MAX_LOBBY_PEDESTRIANS] or [
            min(args.batches)]
        batch = {b: batched(n, b, args.seconds) for b in sizes}
        # The 2-process figure from the turns beside the 1-process env (its ratio is robust).
        scaling = process_scaling(n, sizes[-1]) if sizes[-1] >= 2 else None
        procs = scaling[1] if scaling else None
        peer = pysocialforce(n, sim_seconds=30.0)
        rows.append({"n": n, "present": present, "single": rate, "vec2": vec, "batch": batch,
                     "procs": procs, "procs_b": sizes[-1], "scaling": scaling, "psf": peer})
    together = {n: worlds_together_rates(n, 32) for n in args.counts}
    gen = generation_rates()
    print(f"baseline: {base / 1e3:.0f} k small numpy ops/s (same process)\n")
    print("Lobby-steps per second (one step of one lobby = 0.25 s simulated); 'x' = ratio to "
          "the single env in this run.\n")
    print("| pedestrians | present | single env | make_vec async 2 workers (x) "
          "| native B lobbies, 1 process (x) | native, 2 processes x B/2 (x) "
          "| PySocialForce steps/s | ours ÷ PSF |")
    print("|---:|---:|---:|---:|---|---:|---:|---:|")
    for r in rows:
        one = r["single"]
        vec = f"{r['vec2']:.0f} ({r['vec2'] / one:.2f})" if r["vec2"] else "-"
        bat = "; ".join(f"B {b}: {v:.0f} ({v / one:.2f})" for b, v in r["batch"].items())
        procs = f"B {r['procs_b']}: {r['procs']:.0f} ({r['procs'] / one:.2f})" \
            if r["procs"] else "-"
        best = max([one, *r["batch"].values(), r["procs"] or 0.0])
        psf = (f"{r['psf'][0]:.0f} | {best / r['psf'][0]:.2f}" if r["psf"]
               else "not installed | -")
        print(f"| {r['n']} | {r['present']:.1f} | {one:.0f} | {vec} | {bat} | {procs} | {psf} |")
    print("\nThe native env's B lobbies in 1 process and over 2 worker processes, side by side "
          "and timed in turns (5 rounds of 16 steps; medians; lobby-steps/s):\n")
    print("| pedestrians | B | 1 process | 2 processes | x (median of the rounds' ratios) |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        if r["scaling"]:
            a, b, x = r["scaling"]
            print(f"| {r['n']} | {r['procs_b']} | {a:.0f} | {b:.0f} | {x:.2f} |")
    print("\nThe native env at B 32 (1 process, NULL actions), its worlds stepped one by one and "
          "together (`step_worlds`), timed in turns (lobby-steps/s):\n")
    print("| pedestrians | worlds one by one | together | x |")
    print("|---:|---:|---:|---:|")
    for n, (alone, both) in together.items():
        print(f"| {n} | {alone:.0f} | {both:.0f} | {both / alone:.2f} |")
    print(f"\nDataset generation with expert labels (a_lobby, {GENERATION_EPISODES} episodes, "
          "best of 2 in turns):\n")
    print("| setup | steps/s | x one at a time |")
    print("|---|---:|---:|")
    first = next(iter(gen.values()))
    for label, rate in gen.items():
        print(f"| {label} | {rate:.0f} | {rate / first:.2f} |")
    print("goals (#17): native B 32 >= 5000 lobby-steps/s at 10 pedestrians on one core, "
          ">= 1.7x that over 2 processes; 100 pedestrians >= 5x PySocialForce")
    return rows
