"""RL benchmark: PPO env-steps per second end to end (collection plus updates).

Suite ``tfvt``: the ``cpu`` TFVT preset, D 512, history 10, 2 envs, on the native vector env
(:mod:`policies.train.sb3_vec_env`, finetune's default) and on SB3's ``SubprocVecEnv``, for two
policy configurations in the same process: ``lobby-sim finetune``'s default (only the heads
learn, category sampling; the transformer's encoding of a rollout row is computed once per
update) and PPO on every weight with the softmax action. Then where the time goes (collection:
env stepping vs the policy's forward; update: PPO epochs), from timers around the two phases.

Suite ``stock`` (issue #16): stock SB3 PPO with ``MultiInputPolicy`` on ``LobbyGreeting-v1``
(D 512, SB3's defaults but ``n_steps``), side by side in one process: SB3's default extractor
(``CombinedExtractor``: every key flattened, 102,400 feature values into a 13.4M-weight MLP) and
:class:`policies.train.sb3_extractor.TokenFeaturesExtractor`, each on one lobby (SB3's
``DummyVecEnv`` of ``gym.make``, as stock SB3 runs an env) and on ``--stock-envs`` lobbies of
the native vector env; beside them the env alone (random actions). Env-steps/s of collection
(``collect_rollouts``, timed by callbacks) and of ``learn`` end to end (collection plus the
10-epoch update), and the ratios: the extractor alone at equal lobbies, and the shipped recipe
(token extractor, vector env) against today's stock use (default extractor, one lobby), issue
#16's bar of 5x. The suite's default run takes about 1.5 minutes on 2 cores.

Run: ``lobby-sim bench rl`` (both suites; ``--suite stock`` or ``--suite tfvt`` for one), or
``python benchmarks/bench_rl.py`` from a checkout.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from policies.cli.bench.common import baseline_ops_per_second

GOAL = 60.0
"""Issue #7's goal: PPO env-steps/s on 2 CPU cores."""


def run_config(vec, bc_path: Path, steps: int, n_steps: int, trainable: str,
               action_sampling: str) -> dict:
    """PPO with one policy configuration on ``vec``: wall time and where it went."""
    from stable_baselines3 import PPO

    from lobby_sim.actions import default_library
    from policies.model.action_groups import action_groups
    from policies.train.ppo_callbacks import PhaseThreads
    from policies.train.ppo_policy import (
        IndexedRolloutBuffer,
        TFVTActorCriticPolicy,
        attach_encoder,
    )

    # As `lobby-sim finetune`: category sampling needs the library's categories (the bench's
    # model is built on the shipped library).
    model = PPO(TFVTActorCriticPolicy, vec, n_steps=n_steps, batch_size=64, n_epochs=4,
                seed=0, device="cpu", rollout_buffer_class=IndexedRolloutBuffer,
                policy_kwargs={"bc_checkpoint": str(bc_path), "trainable": trainable,
                               "action_sampling": action_sampling,
                               "groups": action_groups(default_library())})
    attach_encoder(model)  # as `lobby-sim finetune`

    # Time the policy's forward alone, at the collection batch size (1 thread, as collection).
    torch.set_num_threads(1)
    obs = vec.reset()
    t = time.perf_counter()
    for _ in range(20):
        with torch.no_grad():
            model.policy.predict(obs)
    forward_ms = (time.perf_counter() - t) / 20 * 1e3
    phases = phase_timer()
    t0 = time.perf_counter()
    # As `lobby-sim finetune`: 1 torch thread while the env workers step, all during updates.
    model.learn(steps, callback=[PhaseThreads(), phases])
    wall = time.perf_counter() - t0
    phases.update += time.perf_counter() - phases._t
    return {"steps": model.num_timesteps, "wall": wall, "collect": phases.collect,
            "update": phases.update, "forward_ms": forward_ms,
            "steps_per_second": model.num_timesteps / wall}


STOCK_GOAL = 5.0
"""Issue #16's bar: collection with the token extractor vs stock ``MultiInputPolicy``."""


def phase_timer():
    """An SB3 callback timing PPO's two phases [s]: ``.collect`` and ``.update``.

    ``.collect`` sums the time inside ``collect_rollouts``, ``.update`` the time between
    rollouts (``learn``'s setup, the first reset, is in neither); add the time after ``learn``
    returns to ``.update`` yourself.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class Phases(BaseCallback):
        def __init__(self):
            super().__init__()
            self.collect = self.update = 0.0
            self._t = time.perf_counter()

        def _on_training_start(self):
            self._t = time.perf_counter()

        def _on_rollout_start(self):
            now = time.perf_counter()
            self.update += now - self._t
            self._t = now

        def _on_rollout_end(self):
            now = time.perf_counter()
            self.collect += now - self._t
            self._t = now

        def _on_step(self):
            return True

    return Phases()


def stock_row(vec, n_steps: int, rollouts: int, extractor: bool) -> dict:
    """Stock SB3 PPO ``MultiInputPolicy`` on ``vec``: weights, collection and learn rates.

    Args:
        vec: the SB3 vector env (LobbyGreeting lobbies).
        n_steps: PPO's rollout length.
        rollouts: rollouts (and updates) ``learn`` runs.
        extractor: use :class:`TokenFeaturesExtractor` (else SB3's default extractor).
    """
    from stable_baselines3 import PPO

    from policies.train.sb3_extractor import TokenFeaturesExtractor

    kwargs = {"features_extractor_class": TokenFeaturesExtractor} if extractor else None
    model = PPO("MultiInputPolicy", vec, n_steps=n_steps, seed=0, device="cpu",
                policy_kwargs=kwargs)
    phases = phase_timer()
    t0 = time.perf_counter()
    model.learn(n_steps * rollouts * vec.num_envs, callback=phases)
    wall = time.perf_counter() - t0
    phases.update += time.perf_counter() - phases._t
    steps = model.num_timesteps
    return {"params": sum(p.numel() for p in model.policy.parameters()), "steps": steps,
            "collect": phases.collect, "update": phases.update, "wall": wall,
            "collect_rate": steps / phases.collect, "learn_rate": steps / wall}


def env_alone_rate(env_id: str, overrides: dict, seconds: float) -> float:
    """Steps/s of the env alone under random actions (what a fresh policy does)."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)
    from policies.cli.bench.common import best_rate

    env = gym.make(env_id, overrides=overrides)
    env.reset(seed=0)
    env.action_space.seed(0)

    def work() -> int:
        for _ in range(10):
            if env.step(env.action_space.sample())[3]:
                env.reset()
        return 10

    rate = best_rate(work, seconds, repeats=2)
    env.close()
    return rate


STOCK_ROWS = (("default", 1), ("token", 1), ("default", "B"), ("token", "B"))
"""The stock suite's rows: (extractor, lobbies); "B" is ``--stock-envs``."""


def stock(args: argparse.Namespace) -> dict:
    """The stock-SB3 suite: print its table, return its rows.

    Four rows, each PPO on a rollout of ``--n-steps`` env-steps in all: SB3's default extractor
    and the token extractor, on one lobby (how stock SB3 runs a Gymnasium env: the issue's
    "today") and on ``--stock-envs`` lobbies of the native vector env
    (:func:`policies.train.sb3_vec_env.make_lobby_vec_env`, over one worker process per core).
    Ratios: the extractor alone (token ÷ default at equal lobbies) and the shipped recipe
    (token extractor on the vector env) ÷ today's stock (default extractor, one lobby), issue
    #16's bar.
    """
    from policies.train.finetune import make_vec, native_processes

    if args.stock_envs < 2 or args.n_steps % args.stock_envs:
        raise ValueError(f"--stock-envs: expected at least 2 lobbies that divide --n-steps "
                         f"({args.n_steps}), got {args.stock_envs}")
    overrides = {"sensor.feature_dim": args.feature_dim}
    old_threads = torch.get_num_threads()
    old_validate = torch.distributions.Distribution._validate_args
    torch.set_num_threads(args.threads)
    # SB3 builds 21 torch Categoricals per step for this action space (the id and 20 target
    # bits); their argument checks are a share of collection that no extractor removes.
    torch.distributions.Distribution.set_default_validate_args(not args.no_validate_args)
    vecs = {}
    try:
        base = baseline_ops_per_second()
        alone = env_alone_rate("LobbyGreeting-v1", overrides, 1.0)
        # One lobby: SB3's DummyVecEnv of gym.make, stock SB3's own way to run an env.
        vecs[1] = make_vec("a_lobby", 1, 0, overrides, self_memory=True, vec_env="subproc")
        vecs[args.stock_envs] = make_vec("a_lobby", args.stock_envs, 0, overrides,
                                         self_memory=True)
        rows: dict[tuple[str, int], dict] = {}
        # Interleaved rounds, the best of each row kept: a shared machine's load drifts
        # between rows; what is left is the rows' own difference.
        for _ in range(args.repeats):
            for name, envs in STOCK_ROWS:
                envs = args.stock_envs if envs == "B" else envs
                r = stock_row(vecs[envs], args.n_steps // envs, args.rollouts,
                              extractor=name == "token")
                if (name, envs) not in rows or r["learn_rate"] > rows[name, envs]["learn_rate"]:
                    rows[name, envs] = r
    finally:
        for vec in vecs.values():
            vec.close()
        torch.set_num_threads(old_threads)
        torch.distributions.Distribution.set_default_validate_args(old_validate)
    b = args.stock_envs
    print(f"stock SB3 PPO MultiInputPolicy on LobbyGreeting-v1: D {args.feature_dim}, history "
          f"10, a rollout of {args.n_steps} env-steps (n_steps x lobbies), {args.rollouts} "
          f"rollout(s) + update(s) of 10 epochs, best of {args.repeats} interleaved round(s), "
          f"torch threads {args.threads}, torch distribution argument checks "
          f"{'off' if args.no_validate_args else 'on (the default)'}; {b} lobbies: the native "
          f"vector env over {native_processes(b)} worker process(es); baseline "
          f"{base / 1e3:.0f} k small numpy ops/s (same process); the env alone (random "
          f"actions): {alone:.0f} steps/s\n")
    print("| features extractor | lobbies | weights | env-steps | collection [s] | collection "
          "env-steps/s | update [s] | learn env-steps/s (SB3's time/fps) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    labels = {"default": "SB3 default (CombinedExtractor)", "token": "TokenFeaturesExtractor"}
    for (name, envs), r in sorted(rows.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        print(f"| {labels[name]} | {envs} | {r['params'] / 1e6:.2f}M | {r['steps']} | "
              f"{r['collect']:.1f} | {r['collect_rate']:.1f} | {r['update']:.1f} | "
              f"{r['learn_rate']:.1f} |")

    def ratio(label: str, top: dict, bottom: dict, bar: bool = False) -> tuple[float, float]:
        c, lr = top["collect_rate"] / bottom["collect_rate"], top["learn_rate"] / bottom[
            "learn_rate"]
        verdict = f" (bar {STOCK_GOAL:.0f}x: {'met' if c >= STOCK_GOAL else 'missed'})"
        print(f"| {label} | | | | | {c:.1f}x{verdict if bar else ''} | | {lr:.1f}x |")
        return c, lr

    d1, t1, db, tb = rows["default", 1], rows["token", 1], rows["default", b], rows["token", b]
    alone_1 = ratio("extractor alone, 1 lobby: token / default", t1, d1)
    alone_b = ratio(f"extractor alone, {b} lobbies: token / default", tb, db)
    shipped = ratio(f"shipped recipe (token, {b} lobbies) / today's stock (default, 1 lobby)",
                    tb, d1, bar=True)
    return {"stock/default": d1, "stock/token": t1, "stock/default_vec": db,
            "stock/token_vec": tb, "env_alone": alone, "collect_ratio": alone_1[0],
            "learn_ratio": alone_1[1], "vec_collect_ratio": alone_b[0],
            "vec_learn_ratio": alone_b[1], "shipped_collect_ratio": shipped[0],
            "shipped_learn_ratio": shipped[1]}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--suite", choices=("all", "tfvt", "stock"), default="all",
                    help="tfvt: the TFVT policy's PPO; stock: stock SB3 PPO, default vs token "
                         "extractor (default: both)")
    ap.add_argument("--steps", type=int, default=1024, help="tfvt: env steps to time per row")
    ap.add_argument("--envs", type=int, default=2, help="tfvt: envs (lobbies)")
    ap.add_argument("--vec", nargs="+", choices=("native", "subproc"),
                    default=["native", "subproc"], help="tfvt: the vector envs to time")
    ap.add_argument("--n-steps", type=int, default=256,
                    help="tfvt: rollout length per env; stock: env-steps per rollout in all")
    ap.add_argument("--feature-dim", type=int, default=512)
    ap.add_argument("--rollouts", type=int, default=1,
                    help="stock: rollouts (each followed by an update) per row")
    ap.add_argument("--repeats", type=int, default=2,
                    help="stock: interleaved rounds of both rows, the best of each kept")
    ap.add_argument("--threads", type=int, default=1,
                    help="stock: torch threads for both rows (1: small ops on a shared "
                         "machine run faster without a second, spinning thread)")
    ap.add_argument("--stock-envs", type=int, default=16,
                    help="stock: lobbies of the native vector env in the vector rows (each "
                         "collects --n-steps / this steps per lobby; one policy forward and "
                         "one action distribution serve them all per step)")
    ap.add_argument("--no-validate-args", action="store_true",
                    help="stock: torch.distributions.Distribution.set_default_validate_args("
                         "False) for both rows (a user-side switch; SB3 leaves it on)")
    args = ap.parse_args(argv)
    out: dict = {}
    if args.suite in ("all", "tfvt"):
        out |= tfvt(args)
    if args.suite == "all":
        print()
    if args.suite in ("all", "stock"):
        out |= stock(args)
    return out


def tfvt(args: argparse.Namespace) -> dict:
    """The TFVT suite: print its tables, return its rows."""
    from policies.train.finetune import make_vec
    from policies.train.runs import build_model

    base = baseline_ops_per_second()
    tmp = Path(tempfile.mkdtemp())
    build_model("cpu", args.feature_dim, 10).save_checkpoint(tmp / "bc.pt")
    # `lobby-sim finetune`'s default first (heads only, category sampling), then PPO on every
    # TFVT weight with the plain softmax action, in the same process; each on the native
    # vector env (finetune's default) and on SB3's SubprocVecEnv.
    configs = (("heads", "category"), ("all", "softmax"))
    results = {}
    for kind in args.vec:
        vec = make_vec("a_lobby", args.envs, 0, {"sensor.feature_dim": args.feature_dim},
                       vec_env=kind)
        for c in configs:
            results[(*c, kind)] = run_config(vec, tmp / "bc.pt", args.steps, args.n_steps, *c)
        vec.close()
    print(f"baseline: {base / 1e3:.0f} k small numpy ops/s (same process); torch threads "
          f"1 while collecting, {torch.get_num_threads()} while updating\n")
    print("| trainable | action sampling | vector env | envs | D | history | env-steps "
          "| wall [s] | env-steps/s | goal |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for (trainable, sampling, kind), r in results.items():
        print(f"| {trainable} | {sampling} | {kind} | {args.envs} | {args.feature_dim} | 10 | "
              f"{r['steps']} | {r['wall']:.1f} | {r['steps_per_second']:.1f} | {GOAL:.0f} |")
    print("\nwhere the time goes:\n")
    print("| trainable | phase | seconds | share |")
    print("|---|---|---:|---:|")
    for (trainable, _, kind), r in results.items():
        fwd = r["forward_ms"] / 1e3 * r["steps"] / args.envs
        for name, sec in (("collection: policy forward (batch of envs)", fwd),
                          ("collection: env steps, IPC, buffer", max(r["collect"] - fwd, 0.0)),
                          ("PPO update (epochs x minibatches)", r["update"])):
            print(f"| {trainable}, {kind} | {name} | {sec:.1f} | {sec / r['wall']:.0%} |")
    return {f"{t}/{a}/{k}": r for (t, a, k), r in results.items()}


if __name__ == "__main__":
    main()
