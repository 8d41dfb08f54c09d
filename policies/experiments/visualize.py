"""``lobby-sim visualize``: a policy acting in the lobby, recorded to rerun.

Beside the recording ``FILE.rrd`` goes ``FILE.manifest.json``: what made it (command, scenario,
overrides, policy, threshold, seeds, versions), written after the recording is closed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

import envs  # noqa: F401
from envs.wrappers import RerunRecorder
from lobby_sim.atomic_write import save_json
from policies.common.provenance import provenance
from policies.eval.agents import BUILTIN, load_run_model, make_policy, run_threshold
from policies.train.pretrained import resolve_run


def visualize(scenario: str, policy: str, seconds: float, seed: int,
              out: str | os.PathLike[str], spawn: bool = False,
              overrides: dict[str, Any] | None = None, threshold: float | None = None,
              command: str = "") -> dict[str, Any]:
    """Run ``policy`` for ``seconds`` of simulated time and write the recording to ``out``.

    With a TFVT run as the policy, the trigger probability (beside its threshold) and each
    token's target probability are logged with every decision. Returns the recording's
    ``path``, its ``manifest`` path (:func:`manifest_path`), ``steps`` and ``greetings``.
    """
    if seconds <= 0:
        raise ValueError(f"--seconds: expected a positive duration, got {seconds}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = None
    overrides = dict(overrides or {})
    if policy not in BUILTIN:
        model = load_run_model(policy)
        threshold = run_threshold(policy, scenario) if threshold is None else threshold
        overrides["sensor.feature_dim"] = model.config.feature_dim
    # v1: equal to v0 in everything v0 has, plus the self-memory a v1 model reads.
    env = RerunRecorder(gym.make("LobbyGreeting-v1", scenario=scenario, overrides=overrides),
                        out, spawn=spawn)
    base = env.unwrapped
    act, reset_hook = make_policy(policy, base, seed, threshold)
    _, info = env.reset(seed=seed)
    reset_hook()
    steps = int(round(seconds * base.cfg.episode.policy_hz))
    greetings = 0
    seeds = [seed]
    for k in range(steps):
        if model is not None:
            from policies.model.inference import run_model

            o = run_model(model, base._obs())
            env.set_model_outputs({
                "trigger_prob": float(torch.sigmoid(o.trigger_logit[0])),
                "threshold": threshold,
                "target_prob": torch.sigmoid(o.target_logits[0]).numpy().tolist(),
            })
        _, _, term, trunc, info = env.step(act(base, info))
        greetings += bool(info["executed_action"]["id"])
        if term or trunc:
            seeds.append(seed + k + 1)
            _, info = env.reset(seed=seeds[-1])
            reset_hook()
    env.close()
    manifest = save_json(manifest_path(out), provenance(
        "recording", command, scenario=scenario, overrides=overrides, policy=policy,
        run=None if model is None else str(resolve_run(policy).resolve()), threshold=threshold,
        seconds=seconds, seed=seed, episode_seeds=seeds, steps=steps, greetings=greetings,
        recording=out.name))
    return {"path": str(out), "manifest": str(manifest), "steps": steps,
            "greetings": greetings}


def manifest_path(recording: str | os.PathLike[str]) -> Path:
    """``FILE.manifest.json`` beside the recording ``FILE.rrd``."""
    recording = Path(recording)
    stem = recording.stem if recording.suffix == ".rrd" else recording.name
    return recording.with_name(f"{stem}.manifest.json")
