"""Gymnasium environments of lobby-sim. ``import envs`` registers the ids.

Ids: ``LobbyGreeting-v0`` (kwargs ``scenario``, ``history``, ``render_mode``, ``overrides``,
``actions``) and one id per scenario preset: ``LobbyGreeting-ALobby-v0``,
``LobbyGreeting-BLobby-v0``. The v1 ids ``LobbyGreeting-v1``, ``LobbyGreeting-ALobby-v1`` and
``LobbyGreeting-BLobby-v1`` are the same with ``self_memory=True``: the observation also holds
the robot's own interaction state (``addressed``, ``robot``; see :class:`LobbyGreetingEnv`).
Their entry point is :func:`envs.lobby_env.make_env`, which returns a :class:`LobbyGreetingEnv`.

Vector envs: ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`` is
:class:`envs.vector.LobbyVectorEnv`, B lobbies in one process (``processes=P``: over P worker
processes with shared-memory observations, :mod:`envs.vector_processes`); "sync" and "async"
work as for any id.

Episode length: ``gym.make(id).spec.max_episode_steps`` is the env's own length in steps,
:func:`episode_steps` of its scenario (every preset: 60 s at 4 Hz = 240, also
:data:`DEFAULT_EPISODE_STEPS`). The env truncates itself; the ids register no ``TimeLimit``,
because ``gym.make`` would apply a registered one to every scenario and cut one with longer
episodes (``overrides={"episode.seconds": 120}``) at 240 steps. ``gym.make(id,
max_episode_steps=n)`` still adds one, as for any id.
"""

from __future__ import annotations

import warnings

from gymnasium.envs.registration import register, registry

from envs.lobby_env import LobbyGreetingEnv, episode_steps
from envs.vector import LobbyVectorEnv
from lobby_sim.config import load_scenario

PRESET_IDS: dict[str, str] = {
    "LobbyGreeting-ALobby-v0": "a_lobby",
    "LobbyGreeting-BLobby-v0": "b_lobby",
    "LobbyGreeting-ALobby-v1": "a_lobby",
    "LobbyGreeting-BLobby-v1": "b_lobby",
}
"""Registered id of each scenario preset (v0 and v1, see :data:`SELF_MEMORY_IDS`)."""

SELF_MEMORY_IDS: frozenset[str] = frozenset({
    "LobbyGreeting-v1", "LobbyGreeting-ALobby-v1", "LobbyGreeting-BLobby-v1"})
"""The ids registered with ``self_memory=True``."""

ENV_IDS: tuple[str, ...] = ("LobbyGreeting-v0", "LobbyGreeting-ALobby-v0",
                            "LobbyGreeting-BLobby-v0", "LobbyGreeting-v1",
                            "LobbyGreeting-ALobby-v1", "LobbyGreeting-BLobby-v1")
"""Every id this package registers."""


DEFAULT_EPISODE_STEPS: int = episode_steps(load_scenario("a_lobby"))
"""Steps of an episode of the ids' registered scenarios (a_lobby and b_lobby: 240)."""


def _register() -> None:
    generic = {"LobbyGreeting-v0": "a_lobby", "LobbyGreeting-v1": "a_lobby"}
    for env_id, scenario in {**generic, **PRESET_IDS}.items():
        if env_id in registry:
            continue
        kwargs: dict = {"scenario": scenario}
        if env_id in SELF_MEMORY_IDS:
            kwargs["self_memory"] = True
        register(id=env_id, entry_point="envs.lobby_env:make_env",
                 vector_entry_point="envs.vector:make_vector_env", kwargs=kwargs)


_register()

# v0 stays the paper's observation on purpose (v1 adds the robot's self-memory); gymnasium's
# "is out of date, consider upgrading" notice on every gym.make of a v0 id is not true here.
warnings.filterwarnings("ignore", message=r".*LobbyGreeting-(ALobby-|BLobby-)?v0 is out of date")

__all__ = ["DEFAULT_EPISODE_STEPS", "ENV_IDS", "PRESET_IDS", "SELF_MEMORY_IDS",
           "LobbyGreetingEnv", "LobbyVectorEnv", "episode_steps"]
