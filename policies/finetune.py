"""RL fine-tuning of a behaviour-cloned TFVT with SB3 PPO, and DAgger as a second route.

``finetune`` starts PPO from a ``train-bc`` run: the policy is
:class:`policies.rl.TFVTActorCriticPolicy` loaded with the run's ``best.pt`` unchanged, trained
on the simulated responses (the env's reward) in ``SubprocVecEnv`` workers, optionally kept
near the BC policy by a BC term (:class:`policies.rl.BCAnchor`). The run directory holds SB3
checkpoints (``--resume`` continues from the latest), ``progress.csv`` (SB3's CSV logger),
``policy.zip``, the fine-tuned model as a plain TFVT checkpoint (``tfvt_finetuned.pt``) and a
``manifest.json``.

``dagger`` rolls the learner out, relabels its visits with the expert (the env's
``info["expert_action"]``), aggregates them with the data so far and retrains.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback

from policies.offline import _write_json, operating_threshold, train_run
from policies.tfvt import TFVT


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over environment steps."""

    def __init__(self, total: int, enabled: bool = True):
        super().__init__()
        self.total, self.enabled = total, enabled

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, desc="finetune", unit="step",
                        disable=not self.enabled, initial=self.model.num_timesteps)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _latest_checkpoint(folder: Path) -> Path | None:
    zips = sorted(folder.glob("ppo_*_steps.zip"), key=lambda p: int(p.stem.split("_")[-2]))
    return zips[-1] if zips else None


def make_vec(scenario: str, n_envs: int, seed: int, overrides: dict[str, Any]):
    """SB3 vector env of the lobby (subprocesses when ``n_envs > 1``)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    kwargs = {"start_method": "fork"} if n_envs > 1 else None
    # "envs:" makes worker processes import (and so register) the envs package.
    return make_vec_env("envs:LobbyGreeting-v0", n_envs=n_envs, seed=seed, vec_env_cls=cls,
                        vec_env_kwargs=kwargs,
                        env_kwargs={"scenario": scenario, "overrides": overrides})


def finetune(bc_run: str | os.PathLike[str], scenario: str, steps: int, n_envs: int,
             out: str | os.PathLike[str], seed: int = 0, overrides: dict | None = None,
             bc_coef: float = 0.5, n_steps: int = 256, batch_size: int = 64, n_epochs: int = 4,
             lr: float = 1e-4, ent_coef: float = 0.0, clip_range: float = 0.1,
             checkpoint_every: int = 2048, resume: bool = False, progress: bool = True,
             command: str = "", trigger_temperature: float = 0.5,
             action_sampling: str = "category", trainable: str = "heads", gamma: float = 0.98,
             gae_lambda: float = 0.9) -> dict[str, Any]:
    """PPO fine-tuning from a BC run; returns the manifest (see the module docstring).

    The policy acts at the BC run's operating point H (its max-F1 threshold on validation
    episodes of ``scenario``) and samples its trigger at temperature ``trigger_temperature``
    (:mod:`policies.rl`); ``action_sampling`` and ``trainable`` are the policy's
    (:class:`policies.rl.TFVTActorCriticPolicy`); ``gamma`` and ``gae_lambda`` are PPO's
    (at 4 decisions/s, γ = 0.98 looks ~12 s ahead: a greeting's response and a visitor's
    leaving ungreeted both fall inside).
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.utils import set_random_seed

    from policies.rl import BCAnchor, IndexedRolloutBuffer, PhaseThreads, TFVTActorCriticPolicy

    bc_run, out = Path(bc_run), Path(out)
    best = bc_run / "best.pt"
    if not best.is_file():
        raise FileNotFoundError(f"{best}: expected a train-bc run directory (--run)")
    if steps < 1 or n_envs < 1:
        raise ValueError(f"--steps and --envs: expected positive numbers, got {steps}, {n_envs}")
    out.mkdir(parents=True, exist_ok=True)
    init = out / "bc_init.pt"
    if not init.is_file():
        shutil.copyfile(best, init)
    dim = TFVT.from_checkpoint(init).config.feature_dim
    threshold = (operating_threshold(bc_run, scenario) if (bc_run / "manifest.json").is_file()
                 else None)
    threshold = 0.5 if threshold is None else float(threshold)
    overrides = {**(overrides or {}), "sensor.feature_dim": dim}
    set_random_seed(seed)
    vec = make_vec(scenario, n_envs, seed, overrides)
    ckpt_dir = out / "checkpoints"
    latest = _latest_checkpoint(ckpt_dir) if resume else None
    if latest is not None:
        model = PPO.load(latest, env=vec, device="cpu",
                         custom_objects={"rollout_buffer_class": IndexedRolloutBuffer})
    else:
        model = PPO(TFVTActorCriticPolicy, vec, n_steps=n_steps, batch_size=batch_size,
                    n_epochs=n_epochs, learning_rate=lr, ent_coef=ent_coef,
                    clip_range=clip_range, gamma=gamma, gae_lambda=gae_lambda, seed=seed,
                    device="cpu", verbose=0, rollout_buffer_class=IndexedRolloutBuffer,
                    policy_kwargs={"bc_checkpoint": str(init), "trigger_threshold": threshold,
                                   "trigger_temperature": trigger_temperature,
                                   "action_sampling": action_sampling,
                                   "trainable": trainable})
    model.set_logger(configure(str(out), ["csv"]))
    callbacks = CallbackList([
        PhaseThreads(),  # first: the BC term's steps at rollout end get the update's threads
        CheckpointCallback(max(checkpoint_every // n_envs, 1), str(ckpt_dir), name_prefix="ppo"),
        BCAnchor(bc_coef),
        TqdmCallback(steps, progress),
    ])
    t0 = time.perf_counter()
    done_before = model.num_timesteps
    model.learn(total_timesteps=max(steps - done_before, 0), callback=callbacks,
                reset_num_timesteps=latest is None)
    wall = time.perf_counter() - t0
    vec.close()
    tmp = out / "policy.tmp.zip"
    model.save(tmp)
    os.replace(tmp, out / "policy.zip")
    model.policy.tfvt.save_checkpoint(out / "tfvt_finetuned.pt")
    from lobby_sim import __version__

    manifest = {
        "kind": "ppo", "command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "bc_run": str(bc_run.resolve()), "scenario": scenario, "overrides": overrides,
        "steps": int(model.num_timesteps), "envs": n_envs, "seed": seed,
        "ppo": {"n_steps": n_steps, "batch_size": batch_size, "n_epochs": n_epochs, "lr": lr,
                "ent_coef": ent_coef, "clip_range": clip_range, "bc_coef": bc_coef,
                "trigger_temperature": trigger_temperature, "action_sampling": action_sampling,
                "trainable": trainable, "gamma": gamma, "gae_lambda": gae_lambda},
        "trigger_threshold": threshold,
        "wall_seconds": wall, "steps_per_second": (model.num_timesteps - done_before) / wall
        if wall > 0 else None, "lobby_sim_version": __version__,
        "torch_version": torch.__version__,
    }
    _write_json(out / "manifest.json", manifest)
    return manifest


def dagger(data: list[str], out: str | os.PathLike[str], rounds: int, scenario: str,
           episodes_per_round: int = 10, seed: int = 10_000, epochs: int = 5,
           progress: bool = True, command: str = "", **train_kwargs: Any) -> dict[str, Any]:
    """DAgger: train BC, then repeat: roll out, relabel with the expert, aggregate, retrain.

    ``rounds`` rounds; each round's data lands in ``OUT/dagger_<r>`` (a normal dataset).
    """
    import gymnasium as gym

    import envs  # noqa: F401
    from envs.dataset import EpisodeDataset, generate
    from policies.inference import action_groups, decide

    out = Path(out)
    manifest = train_run(data, out, epochs=epochs, progress=progress, command=command,
                         **train_kwargs)
    all_data = list(data)
    dim = EpisodeDataset(data[0], verify=False).feature_dim
    for r in range(rounds):
        model = TFVT.from_checkpoint(out / "best.pt").eval()
        threshold = operating_threshold(out, scenario, model)
        threshold = 0.5 if threshold is None else float(threshold)
        groups = action_groups(model.text_emb.shape[0])

        def learner(obs, info, model=model, h=threshold, groups=groups):
            return decide(model, obs, mode="trigger_only", threshold=h, greedy=True,
                          groups=groups)

        learner.name = f"dagger_round_{r}"
        env = gym.make("LobbyGreeting-v0", scenario=scenario,
                       overrides={"sensor.feature_dim": dim}).unwrapped
        rdir = out / f"dagger_{r}"
        if rdir.exists():
            shutil.rmtree(rdir)
        generate(rdir, scenario, episodes_per_round, seed + r * episodes_per_round,
                 policy=learner, overrides={"sensor.feature_dim": dim}, progress=progress,
                 command=command)
        del env
        all_data.append(str(rdir))
        manifest = train_run(all_data, out, epochs=epochs, progress=progress, command=command,
                             **train_kwargs)
    manifest["dagger"] = {"rounds": rounds, "episodes_per_round": episodes_per_round,
                          "data": all_data}
    _write_json(out / "manifest.json", manifest)
    return manifest


def paired_sign_test(a: np.ndarray, b: np.ndarray, n: int = 20000, seed: int = 0) -> float:
    """Two-sided p-value that paired samples ``a`` and ``b`` have the same mean (sign flips)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    if d.size == 0 or np.allclose(d, 0):
        return 1.0
    rng = np.random.default_rng(seed)
    flips = rng.choice((-1.0, 1.0), size=(n, d.size))
    stat = np.abs((flips * d).mean(1))
    return float((np.sum(stat >= abs(d.mean()) - 1e-12) + 1) / (n + 1))


def load_manifest(run: str | os.PathLike[str]) -> dict[str, Any]:
    """A run directory's manifest."""
    path = Path(run) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a lobby-sim run directory")
    return json.loads(path.read_text())
