"""Episodes into shard arrays: one env at a time, or several lobbies of a vector env in lockstep.

:func:`record_episode` runs one episode on a :class:`~envs.lobby_env.LobbyGreetingEnv`;
:func:`record_episodes` runs one episode per seed as the lobbies of a
:class:`~envs.vector.LobbyVectorEnv`, so that the sensor observes them all in one batched call.
Both record through :class:`EpisodeRecorder`, and a lobby of the vector env steps exactly as the
single env does (``tests/envs/test_vector.py``), so the two give identical arrays for a seed
(``tests/envs/test_recording.py``). The layout of the arrays is :mod:`envs.dataset`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from lobby_sim.config import INTENTIONS
from lobby_sim.privileged import PRIVILEGED_DIM, privileged_features

FEATURE_KINDS: tuple[str, ...] = ("tokens", "privileged")
"""What a dataset's ``features`` hold: the camera's appearance features (``tokens``, D values
per token) or the ground-truth state of whom each token shows (``privileged``,
:data:`lobby_sim.privileged.PRIVILEGED_DIM` values; the ceiling of issue #20)."""

VIDEO_SIZE = (64, 36)
"""(width, height) of the stored camera rendering [px]."""

POLICIES = ("expert", "random")
"""The generating policies by name (a callable ``(obs, info) -> action`` is the third kind)."""

_INTENT_INDEX = {name: i for i, name in enumerate(INTENTIONS)}


def stored_feature_dim(cfg, features: str) -> int:
    """Values per token in ``features.npy``: the sensor's D, or the privileged state's."""
    return cfg.sensor.feature_dim if features == "tokens" else PRIVILEGED_DIM


def _check_recording(policy: str | Callable, features: str) -> None:
    """One-line ``ValueError`` for an unknown policy name or feature kind."""
    if not callable(policy) and policy not in POLICIES:
        raise ValueError(f"policy: expected 'expert', 'random' or a callable, got {policy!r}")
    if features not in FEATURE_KINDS:
        raise ValueError(f"features: expected one of {list(FEATURE_KINDS)}, got {features!r}")


class EpisodeRecorder:
    """The shard arrays of one episode, a step at a time.

    Per step: :meth:`frame` with the env after its reset or step (it records the current frame
    and returns the generating policy's action), then :meth:`reward` with that step's reward.

    Args:
        env: the (unwrapped) ``LobbyGreetingEnv`` the episode runs in (config, library, sensor).
        seed: the episode seed (the random policy's generator and the video noise derive from
            it).
        policy: "expert", "random" or a callable ``(obs, info) -> action``.
        video: also render the camera view at :data:`VIDEO_SIZE` every step.
        features: "tokens" or "privileged" (:data:`FEATURE_KINDS`).
        memory: the env has self-memory (v1): record ``addressed`` and ``robot``.
    """

    def __init__(self, env, seed: int, policy: str | Callable, video: bool, features: str,
                 memory: bool):
        _check_recording(policy, features)
        self.policy = policy
        self.features = features
        self.memory = memory
        self.video = video
        self.feature_dim = stored_feature_dim(env.cfg, features)
        self._actions = len(env.library)
        self._action_rng = np.random.default_rng([seed, 7])
        self._cols: dict[str, list] = {k: [] for k in (
            "features", "boxes", "classes", "slots", "person_ids", "owner_ids", "false_pos",
            "intentions", "expert", "acted", "busy", "time", "reward", "addressed", "robot",
            "video")}
        self._offsets = [0]
        if video:
            from lobby_sim.viz.camera_image import render_camera_image

            self._render = render_camera_image
            self._video_rng = np.random.default_rng([seed, 11])

    def frame(self, env, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> np.ndarray:
        """Record the env's current frame; the ``(1 + M,)`` action the policy takes now."""
        c = self._cols
        frame, snap = env.last_frame, env.last_snapshot
        if self.video:
            c["video"].append(self._render(snap, env.sensor.camera, VIDEO_SIZE,
                                           rng=self._video_rng))
        valid = np.flatnonzero(frame.mask)
        feats = (frame.features if self.features == "tokens"
                 else privileged_features(snap, frame))
        c["features"].append(feats[valid].astype(np.float16))
        c["boxes"].append(frame.boxes[valid])
        c["classes"].append(frame.classes[valid].astype(np.int8))
        c["slots"].append(valid.astype(np.int8))
        c["person_ids"].append(frame.person_ids[valid].astype(np.int32))
        c["owner_ids"].append(frame.owner_ids[valid].astype(np.int32))
        c["false_pos"].append(frame.false_positive[valid])
        c["intentions"].append(np.array(
            [_INTENT_INDEX.get(info["intentions"][k], -1) for k in valid], np.int8))
        self._offsets.append(self._offsets[-1] + len(valid))
        if self.memory:  # the latest frame of the observation is the current one
            c["addressed"].append(obs["addressed"][-1][valid].astype(np.float16))
            c["robot"].append(obs["robot"][-1].astype(np.float16))
        expert = info["expert_action"]
        m = frame.mask.shape[0]
        if callable(self.policy):
            act = np.asarray(self.policy(obs, info), np.int64)
        elif self.policy == "expert":
            act = expert
        else:
            act = np.zeros(1 + m, np.int64)
            if self._action_rng.random() < 0.05:  # act now and then, at random
                act[0] = self._action_rng.integers(1, self._actions)
                act[1:] = self._action_rng.random(m) < 0.2
        c["expert"].append(expert.astype(np.int16))
        c["acted"].append(act.astype(np.int16))
        c["busy"].append(bool(snap.robot_busy))
        c["time"].append(np.float32(snap.time))
        return act

    def reward(self, reward: float) -> None:
        """The reward of the step the last :meth:`frame`'s action led to (0 after the last)."""
        self._cols["reward"].append(np.float32(reward))

    def arrays(self) -> dict[str, np.ndarray]:
        """The shard arrays of the episode recorded so far."""
        c = self._cols
        out = {
            "frame_offsets": np.asarray(self._offsets, np.int64),
            "features": np.concatenate(c["features"]).reshape(-1, self.feature_dim),
            "boxes": np.concatenate(c["boxes"]).reshape(-1, 4).astype(np.float32),
            "expert": np.stack(c["expert"]),
            "acted": np.stack(c["acted"]),
            "busy": np.asarray(c["busy"], bool),
            "reward": np.asarray(c["reward"], np.float32),
            "time": np.asarray(c["time"], np.float32),
        }
        for k in ("classes", "slots", "person_ids", "owner_ids", "false_pos", "intentions"):
            out[k] = np.concatenate(c[k])
        if self.video:
            out["video"] = np.stack(c["video"])
        if self.memory:
            out["addressed"] = np.concatenate(c["addressed"]).reshape(-1, 2)
            out["robot"] = np.stack(c["robot"])
        return out


def record_episode(env, seed: int, policy: str | Callable = "expert", video: bool = False,
                   features: str = "tokens") -> dict[str, np.ndarray]:
    """Run one episode and return the shard arrays (see :mod:`envs.dataset`).

    Args:
        env: an (unwrapped) ``LobbyGreetingEnv``.
        seed: the episode seed (``reset(seed=seed)``).
        policy: "expert" (the expert acts), "random" (random actions now and then), or a
            callable ``(obs, info) -> action`` (e.g. a learner, for DAgger); labels are always
            the expert's.
        video: also render the camera view at :data:`VIDEO_SIZE` every step.
        features: "tokens" (the camera's features) or "privileged" (each token's ground-truth
            state instead, :func:`lobby_sim.privileged.privileged_features`); the episode is
            the same either way (the state is read, no random number drawn).
    """
    rec = EpisodeRecorder(env, seed, policy, video, features, memory=env.self_memory)
    obs, info = env.reset(seed=seed)
    trunc = False
    while True:
        act = rec.frame(env, obs, info)
        if trunc:
            rec.reward(0.0)
            return rec.arrays()
        obs, reward, _, trunc, info = env.step(act)
        rec.reward(reward)


def record_episodes(vec, seeds: Sequence[int], policy: str | Callable = "expert",
                    video: bool = False, features: str = "tokens") -> list[dict[str, np.ndarray]]:
    """:func:`record_episode` of each seed, as the lobbies of a vector env in lockstep.

    Args:
        vec: a :class:`~envs.vector.LobbyVectorEnv` of ``len(seeds)`` lobbies (autoreset
            ``NEXT_STEP``, no ``max_episode_steps``); its lobbies are reset here.
        seeds: one episode seed per lobby.
        policy: as :func:`record_episode`; a callable is called once per lobby and step.
        video: as :func:`record_episode`.
        features: as :func:`record_episode`.

    Returns:
        The shard arrays of each seed, in ``seeds``' order: identical to
        ``record_episode(env, seed, ...)`` for each.
    """
    if len(seeds) != vec.num_envs:
        raise ValueError(f"seeds: expected one per lobby ({vec.num_envs}), got {len(seeds)}")
    recs = [EpisodeRecorder(env, s, policy, video, features, env.self_memory)
            for env, s in zip(vec.envs, seeds)]
    infos = vec.reset_lobbies(list(seeds))
    obs = vec._obs  # written in place by every reset and step
    n = len(seeds)
    live = np.ones(n, bool)
    trunc = np.zeros(n, bool)
    actions = np.zeros(vec.action_space.shape, np.int64)
    while live.any():
        for i in np.flatnonzero(live):
            # The buffers change with the next step: a callable policy may keep what it gets.
            row = {k: v[i].copy() if callable(policy) else v[i] for k, v in obs.items()}
            actions[i] = recs[i].frame(vec.envs[i], row, infos[i])
            if trunc[i]:
                recs[i].reward(0.0)
                live[i] = False
        if not live.any():
            break
        # Every lobby's episode has the same length, so none of them is stepped past its end
        # (one that were would be reset by NEXT_STEP autoreset and its steps ignored).
        rewards, _, trunc, infos = vec.step_lobbies(actions)
        for i in np.flatnonzero(live):
            recs[i].reward(rewards[i])
    return [r.arrays() for r in recs]
