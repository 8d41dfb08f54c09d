"""SB3's ``VecEnv`` over the native lobby vector envs (:mod:`envs.vector`), for PPO.

:class:`LobbySB3VecEnv` turns a :class:`envs.vector.LobbyVectorEnv` or
:class:`envs.vector_processes.ProcessLobbyVectorEnv` in ``SAME_STEP`` autoreset mode into SB3's
contract: ``step_wait`` returns the next episode's first observation for a lobby that just ended,
its last one in ``info["terminal_observation"]``, ``info["TimeLimit.truncated"]``, and the reset
info in ``reset_infos``. Seeds follow ``VecEnv.seed`` (lobby i gets ``seed + i``), so PPO on it
sees the transitions a ``DummyVecEnv`` of single envs would, bit for bit (tested), while the
lobbies step over worker processes that share their observations through memory instead of
pickling 400 KB per lobby-step as ``SubprocVecEnv`` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from envs.vector import make_vector_env

_FINAL = ("final_obs", "final_info")


class LobbySB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` of a lobby vector env (``SAME_STEP`` autoreset).

    Args:
        vec: a :class:`envs.vector.LobbyVectorEnv` or
            :class:`envs.vector_processes.ProcessLobbyVectorEnv` built with
            ``autoreset_mode=SAME_STEP`` and ``copy=True``.
    """

    def __init__(self, vec):
        if vec.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("vec: expected a lobby vector env with autoreset_mode=SAME_STEP"
                             f" (SB3 resets in the step that ends an episode), got"
                             f" {vec.autoreset_mode}")
        if not vec.copy:
            raise ValueError("vec: expected copy=True (SB3 keeps the last observation while the"
                             " next step runs)")
        self.vec = vec
        super().__init__(vec.num_envs, vec.single_observation_space, vec.single_action_space)
        self.render_mode = vec.render_mode
        self._actions: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        """Reset every lobby with the seeds (and options) given to ``seed`` / ``set_options``."""
        options = [o for o in self._options if o]
        if options and any(o != options[0] for o in options) or 0 < len(options) < self.num_envs:
            raise ValueError("options: expected the same reset options for every lobby")
        obs, infos = self.vec.reset_per_lobby(list(self._seeds),
                                              options[0] if options else None)
        self.reset_infos = infos
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Keep the actions for :meth:`step_wait` (the lobbies step there)."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every lobby; SB3's dones, infos and ``terminal_observation``."""
        obs, rewards, terminated, truncated, infos = self.vec.step_per_lobby(self._actions)
        dones = terminated | truncated
        out = []
        for i, info in enumerate(infos):
            if dones[i]:
                self.reset_infos[i] = {k: v for k, v in info.items() if k not in _FINAL}
                step_info = dict(info["final_info"])
                step_info["terminal_observation"] = info["final_obs"]
                info = step_info
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            out.append(info)
        return obs, rewards.astype(np.float32), dones, out

    def close(self) -> None:
        """Close the lobby vector env (and its worker processes)."""
        self.vec.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute ``attr_name`` of the lobbies' envs at ``indices``."""
        values = self.vec.get_attr(attr_name)
        return [values[i] for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Not offered: the lobbies may live in other processes."""
        raise NotImplementedError("set_attr: the lobby vector env does not set attributes of "
                                  "its lobbies (they may live in worker processes)")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        """Not offered: the lobbies may live in other processes."""
        raise NotImplementedError(f"env_method({method_name!r}): the lobby vector env does not "
                                  "call methods of its lobbies (they may live in worker "
                                  "processes)")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """False: the lobbies are bare envs (episode statistics come from ``VecMonitor``)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Each lobby's top-down picture (``render_mode="rgb_array"``)."""
        images = self.vec.render()
        return list(images) if images is not None else [None] * self.num_envs


def make_lobby_vec_env(env_id: str, n_envs: int, seed: int, processes: int = 1,
                       **env_kwargs: Any) -> VecEnv:
    """SB3 ``VecEnv`` of ``n_envs`` lobbies of ``env_id`` over ``processes``, with ``VecMonitor``.

    Args:
        env_id: a registered lobby id (its kwargs, such as ``self_memory``, are applied).
        n_envs: number of lobbies.
        seed: lobby i is seeded ``seed + i`` at the first reset (as SB3's ``make_vec_env``).
        processes: worker processes (1: this process).
        env_kwargs: :class:`envs.lobby_env.LobbyGreetingEnv`'s arguments.
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    kwargs = {**gym.spec(env_id).kwargs, **env_kwargs}
    vec = make_vector_env(n_envs, processes=processes, autoreset_mode=AutoresetMode.SAME_STEP,
                          **kwargs)
    sb3 = LobbySB3VecEnv(vec)
    sb3.seed(seed)
    # VecMonitor: the episode returns and lengths SB3 logs (make_vec_env's Monitor per env).
    return VecMonitor(sb3)
