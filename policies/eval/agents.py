"""The policies the online study and recordings run: expert, reactive, random, silent, a run."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import numpy as np

import envs  # noqa: F401
from lobby_sim.reactive import ReactivePolicy
from policies.train.pretrained import resolve_run

Policy = Callable[[Any, dict], np.ndarray]
"""(env, info) -> env action."""


BUILTIN = ("expert", "reactive", "random", "silent")
"""Policies without a model; a run directory or ``pretrained`` (:data:`PRETRAINED`) has one."""


INFERENCE_THREADS = 1
"""torch threads for batch-1 decisions: at this size a second thread buys nothing, and when
the other core is busy OpenMP's waiting makes a decision 20x slower (17 ms vs 400 ms seen)."""


def make_policy(name: str, env, seed: int, threshold: float | None = None, device: str = "cpu",
                category_confidence: float = 0.0) -> tuple[Policy, Callable[[], None]]:
    """A policy by name (expert, reactive, random, silent, pretrained) or run directory; its hook.

    ``silent`` never starts an action: what a policy collapsed to never greeting earns.

    ``pretrained`` is the TFVT shipped with the package (:mod:`policies.train.pretrained`).
    A TFVT policy greets greedily by category at ``threshold`` (None: the run's own operating
    point); with ``category_confidence`` > 0 it holds a trigger until one category holds that
    share of the action mass (:func:`policies.model.inference.decide`).

    The hook starts an episode: ``reset_hook(episode_seed)`` also reseeds the policy's own
    randomness from that episode's seed, so an episode's actions depend on its seed only (not
    on the episodes run before it in this process: the online study may run each episode as
    its own task). ``reset_hook()`` keeps the stream running.
    """
    lib, m = env.library, env.cfg.sensor.max_tokens
    if name == "expert":
        return (lambda e, info: info["expert_action"]), (lambda episode_seed=None: None)
    if name == "silent":
        null = np.zeros(1 + m, np.int64)
        return (lambda e, info: null), (lambda episode_seed=None: None)
    if name == "random":
        state = {"rng": np.random.default_rng([seed, 3])}

        def random_policy(e, info):
            rng = state["rng"]
            a = np.zeros(1 + m, np.int64)
            if rng.random() < 0.05:
                a[0] = rng.integers(1, len(lib))
                a[1:] = rng.random(m) < 0.2
            return a

        def random_reset(episode_seed=None):
            if episode_seed is not None:
                state["rng"] = np.random.default_rng([episode_seed, 3])

        return random_policy, random_reset
    if name == "reactive":
        pol = ReactivePolicy.for_episode(lib, seed, m)

        def reactive_reset(episode_seed=None):
            if episode_seed is not None:
                pol.rng = ReactivePolicy.episode_rng(episode_seed)
            pol.reset()

        return (lambda e, info: pol.act(e.last_snapshot, e.last_frame.person_ids,
                                        e.last_frame.classes)), reactive_reset
    run = resolve_run(name)
    model = load_run_model(run, device)
    import torch

    from policies.model.action_groups import action_groups
    from policies.model.inference import decide
    from policies.train.run_manifest import RunError, run_library

    # The categories are those of the library the run was trained with, and the env must act
    # with that same library: the model's action ids index it.
    run_lib = run_library(run)
    if lib.sha256 != run_lib.sha256:
        raise RunError(f"{name}: the env's action library ({lib.version}, sha256 "
                       f"{lib.sha256[:12]}...) is not the run's ({run_lib.version}, sha256 "
                       f"{run_lib.sha256[:12]}...)")
    if threshold is None:
        threshold = run_threshold(run, env.cfg.name)

    torch.set_num_threads(INFERENCE_THREADS)
    groups = action_groups(run_lib)

    def tfvt_policy(e, info):
        obs = e._obs()
        return decide(model, obs, mode="trigger_only", threshold=threshold,
                      target_threshold=0.5, greedy=True, groups=groups,
                      category_confidence=category_confidence)

    return tfvt_policy, (lambda episode_seed=None: None)


def run_threshold(run: str | os.PathLike[str], scenario: str | None = None) -> float:
    """A run's own operating point in ``scenario``.

    A fine-tuning run acts at the threshold its PPO policy was trained at (its manifest's
    ``trigger_threshold``); a BC (or DAgger) run at its acting threshold in that lobby
    (:func:`policies.train.validation.acting_threshold`): the one chosen online on validation
    seeds (``lobby-sim choose-threshold``) where it has one, else the max-F1 threshold on its
    validation episodes of that lobby, cached beside the checkpoint.

    Raises:
        RunError: when the run has no manifest, or (BC) its validation data cannot be found:
            there is no default threshold.
    """
    from policies.train.run_dir import check_complete
    from policies.train.run_manifest import RunError, read_manifest
    from policies.train.validation import acting_threshold

    run = check_complete(resolve_run(run), option="--policy")  # an unfinished run says so
    manifest = read_manifest(run)
    if manifest.get("kind") == "ppo":
        if manifest.get("trigger_threshold") is None:
            raise RunError(f"{run / 'manifest.json'}: no 'trigger_threshold' (expected the "
                           "threshold the fine-tuned policy was trained at)")
        return float(manifest["trigger_threshold"])
    return acting_threshold(run, scenario, manifest=manifest)


def _check_acts_on_tokens(run) -> None:
    """Refuse a run trained on privileged state: the env's observation holds no such thing."""
    manifest = run / "manifest.json"
    if manifest.is_file() and json.loads(manifest.read_text()).get("features") == "privileged":
        from policies.train.run_manifest import RunError

        raise RunError(f"--policy {run}: trained on privileged ground-truth state (a Table I "
                       "ceiling, not a policy); it cannot act on the camera's tokens")


def load_run_model(run: str | os.PathLike[str], device: str = "cpu"):
    """The TFVT model of a behaviour-cloning or fine-tuning run directory.

    Raises:
        RunError: ``run`` is no run directory, or one whose training has not finished.
    """
    from policies.model.tfvt import TFVT
    from policies.train.run_dir import check_complete
    from policies.train.run_manifest import RunError

    run = resolve_run(run)
    for name in ("tfvt_finetuned.pt", "best.pt"):
        if (run / name).is_file():
            check_complete(run, option="--policy")
            _check_acts_on_tokens(run)
            return TFVT.from_checkpoint(run / name, map_location=device).eval()
    check_complete(run, option="--policy")
    raise RunError(f"--policy {run}: expected a run directory with best.pt (train-bc) or "
                   "tfvt_finetuned.pt (finetune), or one of " + ", ".join(BUILTIN))
