"""Selection without peeking: score PPO's policy on validation episodes as it trains, keep the best.

:class:`OnlineValidation` is an SB3 callback. Every ``every`` env-steps (at the start of a
rollout, so it scores the policy the last update made) and once more at the end, it runs the
policy's deterministic action (the BC run's operating point and greedy decoding, as
``evaluate-online`` scores a run) on ``episodes`` whole episodes of the training scenario, all
stepped at once in a :class:`envs.vector.LobbyVectorEnv` with one batched forward per step. The
validation episodes have their own seeds (:data:`VALIDATION_SEED` on), apart from training
(from ``--seed``) and from every test range of this project, so choosing a checkpoint on them
never touches test seeds.

Each evaluation logs ``val/reward`` (mean episode reward), ``val/success`` (engaged receptive
visitors / receptive visitors who reached the social zone), ``val/annoyance`` (annoyed responses
/ responses) and ``val/trigger_rate`` (started actions per step) to SB3's logger (the run's CSV,
and TensorBoard with ``--tensorboard``), appends them to ``validation.json``, and saves the
policy as ``best_val.zip`` whenever the mean reward is the best so far.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from envs.vector import LobbyVectorEnv
from lobby_sim.atomic_write import atomic_path, save_json
from lobby_sim.responses import is_receptive

VALIDATION_SEED = 600_000
"""First seed of the validation episodes (training, test and study ranges lie elsewhere)."""

BEST_FILE = "best_val.zip"
"""The policy of the best validation reward, in the run folder."""

HISTORY_FILE = "validation.json"
"""Every validation's scores, in the run folder."""


def score_episodes(vec: LobbyVectorEnv, act, seed: int) -> dict[str, float]:
    """Run one whole episode in each lobby of ``vec`` with ``act(obs) -> actions``; its scores.

    Args:
        vec: the lobbies (in-process), reset here with ``seed`` (lobby i: ``seed + i``).
        act: the batched policy, ``(B, ...)`` observations to ``(B, 1 + M)`` actions.
        seed: the first episode's seed.

    Returns:
        ``reward`` (mean episode reward), ``success``, ``annoyance`` and ``trigger_rate``
        (NaN where nothing was there to count).
    """
    obs, _ = vec.reset(seed=seed)
    steps = vec.episode_steps
    reward = np.zeros(vec.num_envs)
    responses = annoyed = started = 0
    for _ in range(steps):
        obs, r, _, _, info = vec.step(act(obs))
        reward += r
        for per_lobby in info["responses"]:
            responses += len(per_lobby)
            annoyed += sum(kind == "annoyed" for _, kind in per_lobby)
        started += int(np.count_nonzero(info["executed_action"]["id"]))
    receptive = [v for env in vec.envs for v in env.visitors.values()
                 if is_receptive(v["intention"]) and v["zone_time"] is not None]
    engaged = sum(v["engaged"] for v in receptive)

    def ratio(a: int, b: int) -> float:
        return a / b if b else math.nan

    return {"reward": float(reward.mean()), "success": ratio(engaged, len(receptive)),
            "annoyance": ratio(annoyed, responses),
            "trigger_rate": started / (steps * vec.num_envs)}


class OnlineValidation(BaseCallback):
    """Score the policy on validation episodes every ``every`` env-steps; keep the best.

    Args:
        out: the run folder (``best_val.zip``, ``validation.json``).
        every: env-steps between evaluations (checked at rollout starts).
        episodes: validation episodes (lobbies stepped together).
        env_kwargs: :class:`envs.lobby_env.LobbyGreetingEnv`'s arguments of the training env
            (scenario, overrides, self_memory).
        seed: the first validation seed.
    """

    def __init__(self, out: str | Path, every: int, episodes: int, env_kwargs: dict[str, Any],
                 seed: int = VALIDATION_SEED):
        super().__init__()
        if every < 1 or episodes < 1:
            raise ValueError(f"--val-every and --val-episodes: expected positive numbers, got "
                             f"{every}, {episodes}")
        self.out, self.every, self.episodes, self.seed = Path(out), every, episodes, seed
        self.env_kwargs = dict(env_kwargs)
        self.history: list[dict[str, float]] = []
        self.best: float = -math.inf
        self._next = 0
        self._vec: LobbyVectorEnv | None = None

    def _on_training_start(self) -> None:
        path = self.out / HISTORY_FILE
        if path.is_file():  # a resumed run keeps its earlier validations and best
            self.history = json.loads(path.read_text())
            self.best = max((h["reward"] for h in self.history), default=-math.inf)
        self._next = self.num_timesteps if not self.history else (
            self.history[-1]["steps"] + self.every)

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self._next:
            self.evaluate()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if not self.history or self.history[-1]["steps"] != self.num_timesteps:
            self.evaluate()
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    def evaluate(self) -> dict[str, float]:
        """Score the current policy now; log, record and keep it if it is the best."""
        if self._vec is None:
            self._vec = LobbyVectorEnv(self.episodes, copy=False, **self.env_kwargs)
        policy = self.model.policy
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            scores = score_episodes(
                self._vec, lambda obs: self.model.predict(obs, deterministic=True)[0],
                self.seed)
        finally:
            policy.set_training_mode(was_training)
        scores["steps"] = int(self.num_timesteps)
        self.history.append(scores)
        for k in ("reward", "success", "annoyance", "trigger_rate"):
            self.logger.record(f"val/{k}", scores[k])
        if scores["reward"] > self.best:
            self.best = scores["reward"]
            with atomic_path(self.out / BEST_FILE) as tmp:
                self.model.save(tmp)
        save_json(self.out / HISTORY_FILE, self.history, indent=1)
        self._next = self.num_timesteps + self.every
        return scores
