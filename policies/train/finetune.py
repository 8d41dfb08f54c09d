"""RL fine-tuning of a behaviour-cloned TFVT with SB3 PPO (DAgger is ``policies.train.dagger``).

``finetune`` starts PPO from a ``train-bc`` run: the policy is
:class:`policies.train.ppo_policy.TFVTActorCriticPolicy` loaded with the run's ``best.pt``
unchanged, trained on the simulated responses (the env's reward) in the lobby vector env's
worker processes (or SB3's ``SubprocVecEnv``, or Ray actors: :func:`make_vec`),
optionally kept near the BC policy by a BC term (:class:`policies.train.ppo_callbacks.BCAnchor`).
The run directory holds SB3 checkpoints (``--resume`` continues from the latest),
``progress.csv`` (SB3's CSV logger, continued by a resumed run: :mod:`policies.train.progress_csv`;
with ``--kl-target``, ``kl_coef.json``, the adaptive coefficient a resumed run starts from; with
``tensorboard`` also TensorBoard event files in
``tensorboard/``: ``tensorboard --logdir RUN/tensorboard``), ``policy.zip`` (self-contained:
``PPO.load`` needs neither the BC run nor ``bc_init.pt``), the fine-tuned model as a plain
TFVT checkpoint (``tfvt_finetuned.pt``) and a ``manifest.json`` (with the threshold the
policy acts at and the action library, so the run is used without its BC run), written last
(until then an ``INCOMPLETE`` marker: :mod:`policies.train.run_dir`).

PPO collects whole rollouts of ``n_steps`` x ``n_envs`` steps, so the steps run are the asked
ones rounded up to a whole number of rollouts: :func:`planned_steps`; a run that rounds says so
on stderr before it starts, and its manifest records both (``steps_requested``, ``steps``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.callbacks import CallbackList

from lobby_sim.atomic_write import atomic_path, save_json
from policies.model.action_groups import action_groups
from policies.model.tfvt import TFVT
from policies.train.ppo_callbacks import RollingCheckpoint, TqdmCallback, checkpoints
from policies.train.pretrained import resolve_run
from policies.train.progress_csv import ContinuedCSV
from policies.train.run_dir import (
    check_complete,
    check_run_folder,
    claim_run_folder,
    release_run_folder,
)
from policies.train.run_manifest import RunError, library_record, read_manifest, run_library
from policies.train.validation import acting_threshold


def _latest_checkpoint(folder: Path) -> Path | None:
    zips = checkpoints(folder)
    return zips[-1] if zips else None


def planned_steps(steps: int, n_steps: int, n_envs: int, done: int = 0) -> int:
    """Environment steps PPO runs for a total of ``steps`` when ``done`` are already done.

    SB3 stops at the first whole rollout (``n_steps`` per env, ``n_envs`` envs) that reaches
    the total.
    """
    rollout = n_steps * n_envs
    left = max(steps - done, 0)
    return done + -(-left // rollout) * rollout


def _worker_env(**kwargs: Any):
    """The lobby env of a ``SubprocVecEnv`` worker, which leaves Ctrl-C to the main process.

    The terminal sends SIGINT to the workers too; ignored there, the main process alone stops
    (one line, exit 130) and its exit ends the daemonic workers, without a traceback from each.
    SIGTERM ends the worker (:func:`envs.executors.leave_stops_to_parent`).
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids in the worker)
    from envs.executors import leave_stops_to_parent

    leave_stops_to_parent()
    return gym.make(kwargs.pop("env_id"), render_mode="rgb_array", **kwargs)


VEC_ENVS: tuple[str, ...] = ("native", "subproc")
"""How :func:`make_vec` runs the lobbies: the native vector env over worker processes with
shared-memory observations (:mod:`policies.train.sb3_vec_env`), or one SB3 ``SubprocVecEnv``
process per env (observations pickled). Both give the same transitions on the same seed."""


def native_processes(n_envs: int) -> int:
    """Worker processes of the native vector env for ``n_envs`` lobbies: one per core, <= n."""
    return max(1, min(n_envs, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                      else os.cpu_count() or 1))


def make_vec(scenario: str, n_envs: int, seed: int, overrides: dict[str, Any],
             ray: str | None = None, envs_per_actor: int = 1, self_memory: bool = False,
             vec_env: str = "native"):
    """SB3 vector env of the lobby: ``vec_env`` "native" or "subproc"; Ray actors with ``ray``.

    "native" (:data:`VEC_ENVS`): the ``n_envs`` lobbies over one worker process per core
    (:func:`native_processes`), observations in shared memory; "subproc": SB3's
    ``SubprocVecEnv`` (one process per env when ``n_envs > 1``). With ``ray`` (a Ray address,
    ``"local"`` to start a local cluster) the envs run in
    :class:`policies.train.ray_vec_env.RayVecEnv` actors, ``envs_per_actor`` each.
    ``self_memory``: ``LobbyGreeting-v1`` (the robot's self-memory in the observation), for a
    model that reads it; else v0.
    """
    if vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env: expected one of {list(VEC_ENVS)}, got {vec_env!r}")
    version = "v1" if self_memory else "v0"
    if ray is None and vec_env == "native":
        from policies.train.sb3_vec_env import make_lobby_vec_env

        return make_lobby_vec_env(f"LobbyGreeting-{version}", n_envs, seed,
                                  processes=native_processes(n_envs), scenario=scenario,
                                  overrides=overrides, render_mode="rgb_array")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    kwargs = {"start_method": "fork"} if n_envs > 1 else None
    env_id: Any = _worker_env if n_envs > 1 else f"envs:LobbyGreeting-{version}"
    env_kwargs: dict[str, Any] = {"scenario": scenario, "overrides": overrides}
    if n_envs > 1:
        env_kwargs["env_id"] = f"LobbyGreeting-{version}"
    if ray is not None:
        from policies.train.ray_vec_env import RayVecEnv

        # Ray actors import the envs package themselves (the id's "envs:" prefix).
        cls, kwargs = RayVecEnv, {"address": ray, "envs_per_actor": envs_per_actor}
        env_id = f"envs:LobbyGreeting-{version}"
        env_kwargs.pop("env_id", None)
    # "envs:" makes the process import (and so register) the envs package.
    return make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=cls,
                        vec_env_kwargs=kwargs, env_kwargs=env_kwargs)


LAST_MODEL = "tfvt_last.pt"
"""With online validation: the last policy's TFVT (``tfvt_finetuned.pt`` is the best one's)."""

KL_STATE_FILE = "kl_coef.json"
"""The adaptive KL coefficient's history (``--kl-target``), read back on ``--resume``."""

TENSORBOARD_DIR = "tensorboard"
"""Folder of the run where ``tensorboard=True`` writes the event files."""


def _check_tensorboard() -> None:
    """Refuse ``--tensorboard`` in one line when the package is missing (SB3 would fail late)."""
    import importlib.util

    if importlib.util.find_spec("tensorboard") is None:
        raise RunError("--tensorboard: needs the tensorboard package "
                       "(pip install 'lobby-sim[tensorboard]')")


def finetune(bc_run: str | os.PathLike[str], scenario: str, steps: int, n_envs: int,
             out: str | os.PathLike[str], seed: int = 0, overrides: dict | None = None,
             bc_coef: float = 0.5, n_steps: int = 256, batch_size: int = 64, n_epochs: int = 4,
             lr: float = 1e-4, ent_coef: float = 0.0, clip_range: float = 0.1,
             checkpoint_every: int = 2048, keep_checkpoints: int = 2, resume: bool = False,
             progress: bool = True,
             command: str = "", trigger_temperature: float = 0.5,
             action_sampling: str = "category", trainable: str = "heads", gamma: float = 0.98,
             gae_lambda: float = 0.9, overwrite: bool = False, ray: str | None = None,
             envs_per_actor: int = 1, tensorboard: bool = False,
             vec_env: str = "native", val_every: int = 0, val_episodes: int = 32,
             kl_coef: float = 0.0, kl_target: float | None = None,
             kl_coef_min: float = 0.0, action_temperature: float = 1.0) -> dict[str, Any]:
    """PPO fine-tuning from a BC run; returns the manifest (see the module docstring).

    The policy acts at the BC run's operating point H (its max-F1 threshold on validation
    episodes of ``scenario``) and samples its trigger at temperature ``trigger_temperature``
    and its choice once triggered (and its targets) at ``action_temperature``
    (:mod:`policies.train.ppo_policy`); ``action_sampling`` and ``trainable`` are the policy's
    (:class:`policies.train.ppo_policy.TFVTActorCriticPolicy`); ``gamma`` and ``gae_lambda`` are
    PPO's
    (at 4 decisions/s, γ = 0.98 looks ~12 s ahead: a greeting's response and a visitor's
    leaving ungreeted both fall inside). ``out`` must be missing or empty unless ``resume`` or
    ``overwrite`` (clear it first). With ``ray`` (a Ray address, ``"local"`` for a local
    cluster) the ``n_envs`` envs step in Ray actors, ``envs_per_actor`` each
    (:mod:`policies.train.ray_vec_env`); the learner stays in this process. Without it,
    ``vec_env`` (:data:`VEC_ENVS`) says how they step: "native", the lobby vector env over one
    worker process per core (:mod:`policies.train.sb3_vec_env`), or SB3's ``SubprocVecEnv``.

    ``val_every`` > 0 scores the policy every that many env-steps on ``val_episodes`` validation
    episodes of its own seeds and keeps the best as ``best_val.zip``
    (:mod:`policies.train.online_validation`); ``tfvt_finetuned.pt`` is then that best policy's
    model and ``tfvt_last.pt`` the last one's. Every rollout logs its trigger rate and category
    mix (:class:`policies.train.ppo_callbacks.RolloutMix`).

    A checkpoint is saved every ``checkpoint_every`` env-steps; the newest
    ``keep_checkpoints`` stay (0: all; :class:`policies.train.ppo_callbacks.RollingCheckpoint`).

    ``kl_coef`` > 0 adds a KL penalty to the BC start after each rollout, beside (or, with
    ``bc_coef=0``, instead of) the BC term; ``kl_target`` (nats) adapts its coefficient,
    halving it no lower than ``kl_coef_min`` (:class:`policies.train.ppo_callbacks.KLAnchor`).
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger, make_output_format
    from stable_baselines3.common.utils import set_random_seed

    from policies.train.online_validation import (
        BEST_FILE,
        VALIDATION_SEED,
        OnlineValidation,
        late_drop,
    )
    from policies.train.ppo_callbacks import BCAnchor, KLAnchor, PhaseThreads, RolloutMix
    from policies.train.ppo_policy import (
        IndexedRolloutBuffer,
        TFVTActorCriticPolicy,
        attach_encoder,
    )

    if tensorboard:
        _check_tensorboard()
    bc_run, out = resolve_run(bc_run), Path(out)  # `pretrained`: the shipped model
    best = bc_run / "best.pt"
    if not best.is_file():
        raise RunError(f"--run {bc_run}: expected a train-bc run directory (no best.pt)")
    check_complete(bc_run)
    if steps < 1 or n_envs < 1:
        raise ValueError(f"--steps and --envs: expected positive numbers, got {steps}, {n_envs}")
    if keep_checkpoints < 0:
        raise ValueError(f"--keep-checkpoints: expected >= 0 (0: keep all), got "
                         f"{keep_checkpoints}")
    if val_every < 0 or val_episodes < 1:
        raise ValueError(f"--val-every and --val-episodes: expected >= 0 and >= 1, got "
                         f"{val_every}, {val_episodes}")
    bc_manifest = read_manifest(bc_run)
    if bc_manifest.get("kind") != "bc":
        raise RunError(f"{bc_run / 'manifest.json'}: kind {bc_manifest.get('kind')!r}, expected "
                       "'bc' (a train-bc or dagger run)")
    library = run_library(bc_run, bc_manifest)
    # The threshold the BC robot acts at in this lobby (chosen online on validation seeds,
    # else its max-F1 point); a run without validation data is an error here, not 0.5 (the
    # policy would act at a threshold nobody chose).
    threshold = acting_threshold(bc_run, scenario, manifest=bc_manifest)
    kl_anchor = KLAnchor(kl_coef, out / "bc_init.pt", kl_target,  # validates before the claim
                         state=out / KL_STATE_FILE, min_coef=kl_coef_min)
    check_run_folder(out, resume=resume, overwrite=overwrite)
    claim_run_folder(out, overwrite=overwrite, command=command)
    init = out / "bc_init.pt"
    if not init.is_file():
        shutil.copyfile(best, init)
    init_config = TFVT.from_checkpoint(init).config
    overrides = {**(overrides or {}), "sensor.feature_dim": init_config.feature_dim}
    set_random_seed(seed)
    vec = make_vec(scenario, n_envs, seed, overrides, ray, envs_per_actor,
                   self_memory=init_config.use_self_memory, vec_env=vec_env)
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
                                   "groups": action_groups(library),
                                   "trigger_temperature": trigger_temperature,
                                   "action_temperature": action_temperature,
                                   "action_sampling": action_sampling,
                                   "trainable": trainable})
    # SB3 saves the policy kwargs the model was made with: without the checkpoint's path, so
    # that policy.zip and the checkpoints load wherever the run (or bc_init.pt) has gone.
    model.policy_kwargs.update(model.policy.portable_kwargs())
    attach_encoder(model)  # a fixed transformer: the update reuses the rollout's encodings
    # SB3's CSV as before; TensorBoard's event files in their own folder (what --logdir takes).
    # A resumed run continues progress.csv (SB3's writer would start it afresh).
    formats = [ContinuedCSV(out / "progress.csv", model.num_timesteps if latest else 0)]
    if tensorboard:
        formats.append(make_output_format("tensorboard", str(out / TENSORBOARD_DIR)))
    model.set_logger(Logger(str(out), formats))
    validation = None
    if val_every:
        validation = OnlineValidation(out, val_every, val_episodes, {
            "scenario": scenario, "overrides": overrides,
            "self_memory": init_config.use_self_memory}, report=progress)
    callbacks = CallbackList([
        PhaseThreads(),  # first: the BC term's steps at rollout end get the update's threads
        RollingCheckpoint(checkpoint_every, ckpt_dir, keep_checkpoints),
        BCAnchor(bc_coef, library),
        kl_anchor,
        RolloutMix(library),
        *([validation] if validation is not None else []),
        TqdmCallback(steps, progress),
    ])
    t0 = time.perf_counter()
    done_before = model.num_timesteps
    planned = planned_steps(steps, model.n_steps, model.n_envs, done_before)
    if planned != steps:
        print(f"finetune: --steps {steps} rounds up to {planned} steps (PPO runs whole rollouts "
              f"of --n-steps {model.n_steps} x --envs {model.n_envs}"
              + (f", from {done_before} done" if done_before else "") + ")",
              file=sys.stderr, flush=True)
    try:
        model.learn(total_timesteps=max(steps - done_before, 0), callback=callbacks,
                    reset_num_timesteps=latest is None)
    except BaseException:
        # The workers (and a Ray cluster this run started) go, also on an error. A SIGTERM to
        # the process group has ended SubprocVecEnv's workers already, and its close() would
        # replace the stop being raised with a broken pipe.
        with contextlib.suppress(OSError, EOFError):
            vec.close()
        raise
    vec.close()
    wall = time.perf_counter() - t0
    with atomic_path(out / "policy.zip") as tmp:
        model.save(tmp)
    if validation is None:
        model.policy.tfvt.save_checkpoint(out / "tfvt_finetuned.pt")
    else:
        # Selected on validation: the run's model (what evaluate-online and visualize load) is
        # the best-scoring policy; the last one is kept beside it.
        model.policy.tfvt.save_checkpoint(out / LAST_MODEL)
        PPO.load(out / BEST_FILE, device="cpu").policy.tfvt.save_checkpoint(
            out / "tfvt_finetuned.pt")
    from lobby_sim import __version__

    manifest = {
        "kind": "ppo", "command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "bc_run": str(bc_run.resolve()), "scenario": scenario, "overrides": overrides,
        "action_library": library_record(library, out),
        "steps": int(model.num_timesteps), "steps_requested": steps, "envs": n_envs,
        "seed": seed,
        "rollouts": ({"ray": ray, "envs_per_actor": envs_per_actor} if ray is not None
                     else {"ray": None, "vec_env": vec_env}),
        "ppo": {"n_steps": n_steps, "batch_size": batch_size, "n_epochs": n_epochs, "lr": lr,
                "ent_coef": ent_coef, "clip_range": clip_range, "bc_coef": bc_coef,
                "kl_coef": kl_coef, "kl_target": kl_target, "kl_coef_min": kl_coef_min,
                "kl_coef_final": kl_anchor.coef,
                "trigger_temperature": trigger_temperature, "action_sampling": action_sampling,
                "action_temperature": action_temperature,
                "trainable": trainable, "gamma": gamma, "gae_lambda": gae_lambda},
        "trigger_threshold": threshold,
        "tensorboard": TENSORBOARD_DIR if tensorboard else None,
        "validation": None if validation is None else {
            "every": val_every, "episodes": val_episodes, "first_seed": VALIDATION_SEED,
            "best_reward": validation.best,
            "best_steps": validation.best_evaluation["steps"],
            "evaluations": len(validation.history),
            "late_drop": late_drop(validation.history),
            "selected": "tfvt_finetuned.pt is best_val.zip's model; tfvt_last.pt the last"},
        "wall_seconds": wall, "steps_per_second": (model.num_timesteps - done_before) / wall
        if wall > 0 else None, "lobby_sim_version": __version__,
        "torch_version": torch.__version__,
    }
    save_json(out / "manifest.json", manifest)
    release_run_folder(out)
    return manifest


