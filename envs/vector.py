"""A native Gymnasium vector env: B lobbies stepped in one process, observations written in place.

``gym.make_vec("LobbyGreeting-v1", num_envs=B, vectorization_mode="vector_entry_point")`` builds
:func:`make_vector_env`: a :class:`LobbyVectorEnv` (``processes=1``, the default) or, with
``processes=P > 1``, a :class:`envs.vector_processes.ProcessLobbyVectorEnv` that splits the B
lobbies over P worker processes and reads their observations from shared memory.

What it saves over ``SyncVectorEnv``: the sensor observes all lobbies in one batched call
(:func:`lobby_sim.tokens_batch.observe_many`, bit-identical to observing them one by one; the
lobbies of one scenario share one sensor), each lobby writes its frames straight into the batch
arrays (one copy of the ring buffer instead of the single env's copy plus the stack's), and
float16 features (``features_dtype="float16"``) halve what is copied and sent. The lobbies
are :class:`envs.lobby_env.LobbyGreetingEnv` cores, so a batch is the single env B times, bit
for bit: lobby i of ``reset(seed=s)`` equals ``LobbyGreetingEnv`` reset with ``seed=s + i``
(Gymnasium's convention for vector seeds), tested against ``SyncVectorEnv``.

Autoreset is Gymnasium 1.x's ``NEXT_STEP`` mode by default, as ``SyncVectorEnv``: the step after a
lobby's episode ends resets it (its action is ignored, reward 0, not terminated or truncated)
and returns the new episode's first observation and reset info. ``autoreset_mode=SAME_STEP``
resets it in the step that ends it (its last observation and info in ``info["final_obs"]`` and
``info["final_info"]``), the contract of SB3's ``VecEnv`` (:mod:`policies.train.sb3_vec_env`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs.lobby_env import LobbyGreetingEnv
from lobby_sim.actions import ActionLibrary, default_library
from lobby_sim.tokens_batch import observe_many
from lobby_sim.world import step_worlds


def vector_seeds(seed: int | Sequence[int | None] | None, num_envs: int) -> list[int | None]:
    """Per-lobby seeds of a vector reset: ``s + i`` for an int, the list itself for a list.

    Raises:
        ValueError: a list of the wrong length, or a seed that is neither int nor None.
    """
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"seed: expected an int or a list of {num_envs} seeds (one per lobby),"
                         f" got a list of {len(seeds)}")
    for s in seeds:
        if s is not None and not isinstance(s, (int, np.integer)):
            raise ValueError(f"seed: expected ints or None per lobby, got {s!r}")
    return seeds


def check_num_envs(num_envs: Any) -> int:
    """``num_envs`` as an int >= 1, or a one-line ``ValueError``."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs: expected a positive number of lobbies, got {num_envs!r}")
    return int(num_envs)


AUTORESET_MODES: tuple[AutoresetMode, ...] = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
"""The autoreset modes the lobby vector envs implement."""


def check_autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    """``mode`` as an ``AutoresetMode`` the lobby vector envs implement, or a ``ValueError``."""
    try:
        known = AutoresetMode(mode)
    except ValueError:
        known = None
    if known not in AUTORESET_MODES:
        raise ValueError("autoreset_mode: expected one of "
                         f"{[m.value for m in AUTORESET_MODES]}, got {mode!r}")
    return known


def check_processes(processes: Any) -> int:
    """``processes`` as an int >= 1, or a one-line ``ValueError``."""
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ValueError(f"processes: expected a positive number of processes, got {processes!r}")
    return processes


def checked_actions(space: Any, actions: Any) -> np.ndarray:
    """``actions`` as an array of the batch action space's shape (B, 1 + M), or a ValueError."""
    actions = np.asarray(actions)
    if actions.shape != space.shape:
        raise ValueError(f"actions: expected shape {space.shape} (one action row per lobby), "
                         f"got {actions.shape}")
    return actions


def merge_infos(env: VectorEnv, infos: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per-lobby infos as one vector info (Gymnasium's ``key`` / ``_key`` arrays).

    The result is what Gymnasium's ``VectorEnv._add_info`` makes lobby by lobby (same keys in
    the same order, same dtypes and values; tested). Where every lobby's info has the same
    keys and each key one kind of value (most steps), each key is batched at once: lobby by
    lobby, Gymnasium's per-key bookkeeping cost ~80 us per lobby-step (B 32, ~10% of a
    step). Anything else (with ``SAME_STEP``, an ending lobby's ``final_obs`` beside lobbies
    without it; values whose type differs between lobbies) goes Gymnasium's way.
    """
    merged = _merged_alike(infos, env.num_envs)
    if merged is None:
        merged = {}
        for i, info in enumerate(infos):
            merged = env._add_info(merged, info, i)
    return merged


def _merged_alike(infos: Sequence[dict[str, Any]], n: int) -> dict[str, Any] | None:
    """``_add_info``'s vector info of ``n`` infos with the same keys and kinds; else None."""
    if len(infos) != n or n == 0:
        return None
    keys = list(infos[0])
    if any(list(info) != keys for info in infos[1:]):
        return None
    merged: dict[str, Any] = {}
    for key in keys:
        values = [info[key] for info in infos]
        kind = type(values[0])
        if any(type(v) is not kind for v in values):
            return None
        # The kinds in _add_info's order of tests: final_obs, dict, scalar, array, object.
        if key == "final_obs":
            array: Any = _objects(values)
        elif issubclass(kind, dict):
            array = _merged_alike(values, n)
            if array is None:
                return None
        elif kind in (int, float, bool) or issubclass(kind, np.number):
            array = np.array(values, dtype=kind)
        elif issubclass(kind, np.ndarray):
            first = values[0]
            if kind is not np.ndarray or any(v.shape != first.shape or v.dtype != first.dtype
                                             for v in values):
                return None
            array = np.stack(values)
        else:
            array = _objects(values)
        merged[key], merged[f"_{key}"] = array, np.ones(n, dtype=np.bool_)
    return merged


def _objects(values: Sequence[Any]) -> np.ndarray:
    """A 1-D object array holding each value as it is (element by element, as _add_info)."""
    array = np.full(len(values), None, dtype=object)
    for i, v in enumerate(values):
        array[i] = v
    return array


class PerLobbyVectorEnv(VectorEnv):
    """Gymnasium's ``reset`` / ``step`` over a subclass's ``reset_per_lobby`` / ``step_per_lobby``.

    The subclass holds ``_obs`` (the batch observation buffers) and ``copy``; the infos of
    its per-lobby methods (a list of dicts, what SB3 wants) are merged into Gymnasium's
    vector info here.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}

    def _out(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._obs.items()} if self.copy else dict(self._obs)

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Reset every lobby; lobby i gets ``seed + i`` (or ``seed[i]`` for a list).

        Args:
            seed: an int, a list of B ints or Nones, or None (continue each lobby's stream).
            options: passed to every lobby's reset (``{"config": scenario}``).
        """
        seeds = vector_seeds(seed, self.num_envs)
        if seed is not None:
            self._np_random_seed = seeds[0]
        obs, infos = self.reset_per_lobby(seeds, options)
        return obs, merge_infos(self, infos)

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray,
                                                 np.ndarray, dict]:
        """Step every lobby with its row of ``actions`` ((B, 1 + M) integers).

        A lobby whose episode ended at the previous step is reset instead (``NEXT_STEP``).

        Raises:
            ValueError: ``actions`` not of shape (B, 1 + M), or a row that is no valid action.
        """
        obs, rewards, terminated, truncated, infos = self.step_per_lobby(actions)
        return obs, rewards, terminated, truncated, merge_infos(self, infos)


class LobbyVectorEnv(PerLobbyVectorEnv):
    """B lobbies (``LobbyGreetingEnv`` cores) in one process, stepped in one call.

    Args:
        num_envs: B, the number of lobbies.
        copy: return copies of the batch arrays (True, as ``SyncVectorEnv``); False returns the
            arrays themselves, which the next ``step`` overwrites (cheaper for a caller that
            copies into its own buffer anyway, like a rollout buffer).
        max_episode_steps: truncate each lobby after this many steps (as ``gym.make``'s
            ``TimeLimit``); None: the env's own episode length only.
        autoreset_mode: ``NEXT_STEP`` (default) or ``SAME_STEP`` (an ``AutoresetMode`` or its
            value); ``DISABLED`` is not offered.
        obs_buffers: preallocated ``(B, ...)`` arrays per observation key to write into (the
            multi-process env passes views of shared memory); None: allocate them.
        env_kwargs: :class:`LobbyGreetingEnv`'s arguments (``scenario``, ``history``,
            ``overrides``, ``actions``, ``warmup``, ``self_memory``, ``features_dtype``,
            ``render_mode``), the same for every lobby.
    """

    def __init__(self, num_envs: int = 8, *, copy: bool = True,
                 max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 obs_buffers: Mapping[str, np.ndarray] | None = None, **env_kwargs: Any):
        self.num_envs = check_num_envs(num_envs)
        self.autoreset_mode = check_autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        if max_episode_steps is not None and (not isinstance(max_episode_steps, int)
                                              or max_episode_steps < 1):
            raise ValueError("max_episode_steps: expected None or a positive number of steps,"
                             f" got {max_episode_steps!r}")
        # One action library for all lobbies: it is read-only, and loading it B times costs.
        actions = env_kwargs.pop("actions", None)
        if not isinstance(actions, ActionLibrary):
            actions = default_library() if actions is None else ActionLibrary.load(actions)
        self.envs = [LobbyGreetingEnv(actions=actions, **env_kwargs)
                     for _ in range(self.num_envs)]
        first = self.envs[0]
        # One sensor for all lobbies of a scenario (it keeps no per-episode state), so that
        # step() can observe them in one batched call; a lobby reset into another scenario
        # gets its own sensor and is observed in a call of its own.
        for env in self.envs[1:]:
            if env.cfg == first.cfg:
                env.sensor = first.sensor
        self.render_mode = first.render_mode
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.copy = bool(copy)
        self.max_episode_steps = max_episode_steps
        self._obs = self._buffers(obs_buffers)
        self._autoreset = np.zeros(self.num_envs, bool)
        self._steps = np.zeros(self.num_envs, np.int64)

    def _buffers(self, given: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        spaces = self.observation_space.spaces
        if given is None:
            return {k: np.zeros(s.shape, s.dtype) for k, s in spaces.items()}
        for k, s in spaces.items():
            a = given.get(k)
            if a is None or a.shape != s.shape or a.dtype != s.dtype:
                got = None if a is None else (a.shape, str(a.dtype))
                raise ValueError(f"obs_buffers[{k!r}]: expected an array of shape {s.shape} and"
                                 f" dtype {s.dtype}, got {got}")
        return {k: given[k] for k in spaces}

    @property
    def episode_steps(self) -> int:
        """Steps an episode of a lobby runs (the scenario's length, or ``max_episode_steps``)."""
        own = self.envs[0].episode_steps
        return own if self.max_episode_steps is None else min(own, self.max_episode_steps)

    def reset_per_lobby(self, seeds: Sequence[int | None], options: dict[str, Any] | None = None
                        ) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
        """:meth:`reset` with one seed per lobby, infos as a list of per-lobby dicts."""
        infos = self.reset_lobbies(seeds, options)
        return self._out(), infos

    def reset_lobbies(self, seeds: Sequence[int | None],
                      options: dict[str, Any] | None = None) -> list[dict[str, Any]]:
        """Reset lobby i with ``seeds[i]``, write the observations; the per-lobby infos."""
        infos = [self._reset_lobby(i, s, options) for i, s in enumerate(seeds)]
        self._autoreset[:] = False
        return infos

    def _reset_lobby(self, i: int, seed: int | None,
                     options: dict[str, Any] | None = None) -> dict[str, Any]:
        env = self.envs[i]
        env._start_episode(seed, options)
        env._write_obs(self._obs, i)
        self._steps[i] = 0
        return env._info(None)

    def step_per_lobby(self, actions: np.ndarray) -> tuple[
            dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """:meth:`step` with the infos as a list of per-lobby dicts (what SB3 wants)."""
        actions = checked_actions(self.action_space, actions)
        rewards, terminated, truncated, infos = self.step_lobbies(actions)
        return self._out(), rewards, terminated, truncated, infos

    def step_lobbies(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                         list[dict[str, Any]]]:
        """Step (or autoreset) each lobby and write its observation; per-lobby infos."""
        n = self.num_envs
        rewards = np.zeros(n, np.float64)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        infos: list[dict[str, Any]] = [{}] * n
        limit = self.max_episode_steps
        stepping = []
        for i, env in enumerate(self.envs):
            if self._autoreset[i]:
                infos[i] = self._reset_lobby(i, None)
            else:
                env._start_step(actions[i])
                stepping.append(i)
        self._simulate_lobbies(stepping)
        self._observe_lobbies(stepping)
        for i in stepping:
            env = self.envs[i]
            rewards[i], terminated[i], truncated[i] = env._outcome(actions[i])
            self._steps[i] += 1
            if limit is not None and self._steps[i] >= limit:
                truncated[i] = True
            env._write_obs(self._obs, i)
            info = env._info(None, actions[i])
            if self.autoreset_mode == AutoresetMode.SAME_STEP and (terminated[i] or truncated[i]):
                final = {"final_obs": {k: v[i].copy() for k, v in self._obs.items()},
                         "final_info": info}
                info = {**self._reset_lobby(i, None), **final}
            infos[i] = info
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._autoreset = terminated | truncated
        return rewards, terminated, truncated, infos

    def _simulate_lobbies(self, rows: Sequence[int]) -> None:
        """Step the worlds of lobbies ``rows`` through their substeps, all at once.

        Lobbies with the same physics step and substep count step together
        (:func:`lobby_sim.world.step_worlds`: the steering and the poses of all their
        pedestrians in one set of arrays), as each would in its own ``step``.
        """
        groups: dict[tuple[int, float], list[LobbyGreetingEnv]] = {}
        for i in rows:
            env = self.envs[i]
            groups.setdefault((env._substeps, env._dt), []).append(env)
        for (substeps, dt), envs in groups.items():
            worlds = [env.world for env in envs]
            for _ in range(substeps):
                step_worlds(worlds, dt)
            for env in envs:
                env._end_simulation()

    def _observe_lobbies(self, rows: Sequence[int]) -> None:
        """Observe lobbies ``rows`` after :meth:`LobbyGreetingEnv._simulate`.

        One batched sensor call per sensor; each lobby's noise comes from its own generator,
        as in its own step.
        """
        groups: dict[int, list[int]] = {}
        for i in rows:
            groups.setdefault(id(self.envs[i].sensor), []).append(i)
        for members in groups.values():
            envs = [self.envs[i] for i in members]
            snaps = [env.world.snapshot() for env in envs]
            frames = observe_many(envs[0].sensor, snaps, [env.frame_rng() for env in envs])
            for env, snap, frame in zip(envs, snaps, frames):
                env._take_frame(snap, frame)

    def render(self) -> tuple[np.ndarray | None, ...] | None:
        """Each lobby's top-down picture (``render_mode="rgb_array"``), else None."""
        if self.render_mode is None:
            return None
        return tuple(env.render() for env in self.envs)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute ``name`` of every lobby's env (as ``SyncVectorEnv.get_attr``)."""
        return tuple(getattr(env, name) for env in self.envs)

    def close_extras(self, **kwargs: Any) -> None:
        """Close every lobby's env."""
        for env in self.envs:
            env.close()


def make_vector_env(num_envs: int = 8, processes: int = 1, **kwargs: Any) -> VectorEnv:
    """The ids' ``vector_entry_point``: B lobbies in this process, or over ``processes`` workers.

    Args:
        num_envs: B, the number of lobbies (split as evenly as possible over the processes).
        processes: 1: a :class:`LobbyVectorEnv` here; P > 1: a
            :class:`envs.vector_processes.ProcessLobbyVectorEnv` of P worker processes.
        kwargs: :class:`LobbyVectorEnv`'s and :class:`LobbyGreetingEnv`'s arguments.
    """
    if check_processes(processes) == 1:
        return LobbyVectorEnv(num_envs, **kwargs)
    from envs.vector_processes import ProcessLobbyVectorEnv

    return ProcessLobbyVectorEnv(num_envs, processes=processes, **kwargs)
