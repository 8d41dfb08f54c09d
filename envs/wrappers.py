"""Wrappers of the lobby env: a rerun recorder, and the observation as one flat Box."""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.type_aliases import ActionArray, ObsDict, StepReturn

FLAT_KEY_ORDER = ("features", "boxes", "classes", "mask", "addressed", "robot")
"""The order :class:`FlatTokens` lays the keys out in (those the env has; any others after
them, sorted by name)."""


class FlatField(NamedTuple):
    """Where one observation key lies in :class:`FlatTokens`' vector: ``flat[start:stop]``."""

    key: str
    start: int
    stop: int
    shape: tuple[int, ...]
    dtype: np.dtype


class FlatTokens(gym.ObservationWrapper[np.ndarray, ActionArray, ObsDict],
                 gym.utils.RecordConstructorArgs):
    """The Dict observation as one flat ``float32`` Box, for tools that take only a Box.

    Layout: the keys in :data:`FLAT_KEY_ORDER` that the env has, each flattened in C order
    (frame-major, then token, then channel) and concatenated. At the defaults (N 10 frames,
    M 20 tokens, D 512): ``features`` (N, M, D) [0, 102400), ``boxes`` (N, M, 4) [102400,
    103200), ``classes`` (N, M) [103200, 103400), ``mask`` (N, M) [103400, 103600); v1 then has
    ``addressed`` (N, M, 2) [103600, 104000) and ``robot`` (N, 2) [104000, 104020).
    :attr:`layout` gives each key's slice, shape and dtype; :meth:`unflatten` inverts the
    wrapper (also on a batch). ``classes`` and ``mask`` become floats here (small integers, so
    exactly); the Box's bounds are the keys' bounds. Actions, rewards and infos pass unchanged.
    The wrapper is recorded in ``env.spec``: ``gym.make(env.spec)`` rebuilds it.

    The vector is large (104,020 floats, 400 KB at the defaults) and its token order carries no
    meaning: a stock MLP on it spends most weights on padding. For SB3, prefer the Dict
    observation with :class:`policies.train.sb3_extractor.TokenFeaturesExtractor`.

    Example:
        >>> import gymnasium as gym, envs
        >>> env = FlatTokens(gym.make("LobbyGreeting-v1", overrides={"sensor.feature_dim": 8}))
        >>> env.observation_space.shape, [f.key for f in env.layout]
        ((3220,), ['features', 'boxes', 'classes', 'mask', 'addressed', 'robot'])
        >>> flat, info = env.reset(seed=0)
        >>> obs = env.unflatten(flat)
        >>> obs["classes"].shape, obs["classes"].dtype, env.unflatten(flat[None])["mask"].shape
        ((10, 20), dtype('int64'), (1, 10, 20))

    Args:
        env: an env with a ``Dict`` observation space of ``Box`` spaces (a ``LobbyGreeting``
            env, possibly wrapped).

    Raises:
        ValueError: the observation space is not a Dict of Boxes (one line, naming it).
    """

    def __init__(self, env: gym.Env):
        # Recorded in env.spec, so gym.make(env.spec) (and Gymnasium's checker) rebuild it.
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or not all(
                isinstance(s, spaces.Box) for s in space.spaces.values()):
            raise ValueError("observation_space: FlatTokens expects a Dict of Box spaces (a "
                             f"LobbyGreeting env), got {space}")
        keys = [k for k in FLAT_KEY_ORDER if k in space.spaces]
        keys += sorted(set(space.spaces) - set(keys))
        layout, start = [], 0
        for key in keys:
            box = space[key]
            layout.append(FlatField(key, start, start + int(np.prod(box.shape)), box.shape,
                                    box.dtype))
            start = layout[-1].stop
        self.layout: tuple[FlatField, ...] = tuple(layout)
        """Each key's slice of the flat vector, its shape and dtype, in layout order."""
        low = np.concatenate([space[f.key].low.reshape(-1).astype(np.float32) for f in layout])
        high = np.concatenate([space[f.key].high.reshape(-1).astype(np.float32)
                               for f in layout])
        self.observation_space = spaces.Box(low, high, (start,), np.float32)

    def observation(self, observation: ObsDict) -> np.ndarray:
        """The flat ``(size,)`` float32 vector of a Dict observation (layout in the class)."""
        return np.concatenate([np.asarray(observation[f.key], np.float32).reshape(-1)
                               for f in self.layout])

    def unflatten(self, flat: np.ndarray) -> ObsDict:
        """The Dict observation(s) of flat vector(s): ``(..., size)`` -> ``{key: (..., *shape)}``.

        Each key gets its space's dtype back (``classes`` int64, ``mask`` int8, the rest
        float32); leading dimensions (a batch, a rollout) are kept.

        Raises:
            ValueError: the last dimension is not the layout's size.
        """
        flat = np.asarray(flat)
        size = self.observation_space.shape[0]
        if flat.ndim < 1 or flat.shape[-1] != size:
            raise ValueError(f"flat: expected a last dimension of {size} (the layout's size), "
                             f"got shape {flat.shape}")
        lead = flat.shape[:-1]
        out = {}
        for f in self.layout:
            part = flat[..., f.start:f.stop].reshape(*lead, *f.shape)
            if np.issubdtype(f.dtype, np.integer):
                part = np.rint(part)
            out[f.key] = part.astype(f.dtype)
        return out


class RerunRecorder(gym.Wrapper[ObsDict, ActionArray, ObsDict, ActionArray]):
    """Records an env run to a rerun recording (``.rrd``), step by step.

    Each step logs, at the decision time t: the lobby from above, the camera tokens, the model
    outputs the policy reported for that decision (:meth:`set_model_outputs`), the action that
    was started, the responses it drew and the reward terms. Recording is a wrapper, never part
    of ``step()`` (STYLE.md §5); rerun is imported only by ``lobby_sim.viz.rerun_logger``.

    Example:
        >>> import gymnasium as gym, envs, tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "run.rrd")
        >>> env = RerunRecorder(gym.make("LobbyGreeting-v0",
        ...                              overrides={"sensor.feature_dim": 16}), path)
        >>> obs, info = env.reset(seed=0)
        >>> obs, r, term, trunc, info = env.step(info["expert_action"])
        >>> env.close()
        >>> os.path.getsize(path) > 0
        True

    Args:
        env: a ``LobbyGreeting`` env (possibly wrapped).
        path: the ``.rrd`` file to write (None: keep in memory, see ``logger.memory``).
        spawn: also stream to a spawned rerun viewer.
    """

    def __init__(self, env: gym.Env, path: str | os.PathLike[str] | None, spawn: bool = False):
        super().__init__(env)
        from lobby_sim.viz.rerun_logger import RerunLogger

        self.logger = RerunLogger(env.unwrapped.cfg, path=path, spawn=spawn)
        self._model: dict[str, Any] | None = None

    def set_model_outputs(self, outputs: dict[str, Any] | None) -> None:
        """Set the model outputs logged with the coming decision.

        Keys: ``trigger_prob``, ``threshold``, ``target_prob`` (M,).
        """
        self._model = outputs

    def step(self, action: ActionArray) -> StepReturn:  # noqa: D102
        base = self.env.unwrapped
        snap, frame = base.last_snapshot, base.last_frame
        obs, reward, term, trunc, info = self.env.step(action)
        executed = info["executed_action"]
        self.logger.log_step(snap, frame, model=self._model,
                             action=executed if executed["id"] else None,
                             responses=info["responses"], rewards=info["rewards"],
                             library=base.library)
        self._model = None
        return obs, reward, term, trunc, info

    def close(self) -> None:  # noqa: D102
        base = self.env.unwrapped
        if base.last_snapshot is not None:
            self.logger.log_step(base.last_snapshot, base.last_frame)
        self.logger.close()
        super().close()
