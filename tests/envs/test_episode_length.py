"""What the ids tell tools: ``env.spec.max_episode_steps`` is the length the env really runs
(for every scenario, with no second, earlier truncation), and the render modes it claims."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import DEFAULT_EPISODE_STEPS, ENV_IDS
from lobby_sim.config import load_scenario


def steps_until_truncated(env, seed: int = 0, limit: int = 2000) -> int:
    """Steps of one episode (NULL actions) until ``truncated``; fails if it terminates."""
    env.reset(seed=seed)
    null = np.zeros(env.action_space.shape, np.int64)
    for t in range(1, limit + 1):
        _, _, terminated, truncated, _ = env.step(null)
        assert not terminated
        if truncated:
            return t
    raise AssertionError(f"not truncated within {limit} steps")


def wrappers(env) -> list[str]:
    names = []
    while isinstance(env, gym.Wrapper):
        names.append(type(env).__name__)
        env = env.env
    return names


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spec_max_episode_steps_is_what_the_default_scenario_runs(env_id):
    env = gym.make(env_id)  # the registered scenario, unchanged
    assert env.spec.max_episode_steps == DEFAULT_EPISODE_STEPS == 240  # 60 s at 4 Hz
    assert steps_until_truncated(env) == env.spec.max_episode_steps
    assert "TimeLimit" not in wrappers(env)  # the env's own truncation, no second one


@pytest.mark.parametrize("overrides, steps", [
    ({"episode.seconds": 70.0}, 280),  # longer than the presets: no cut at 240
    ({"episode.seconds": 10.1}, 41),  # a partial last step still runs
    ({"episode.seconds": 7.1, "episode.policy_hz": 5}, 36),
])
def test_spec_follows_a_scenario_of_another_length(overrides, steps):
    env = gym.make("LobbyGreeting-v1", overrides={"sensor.feature_dim": 8, **overrides})
    assert env.spec.max_episode_steps == env.unwrapped.episode_steps == steps
    assert steps_until_truncated(env) == steps
    # gym.make(env.spec) adds a TimeLimit from the spec: it agrees with the env
    again = gym.make(env.spec)
    assert "TimeLimit" in wrappers(again) and again.spec.max_episode_steps == steps
    assert steps_until_truncated(again) == steps


def test_spec_follows_a_scenario_switched_at_reset():
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 8})
    shorter = load_scenario("b_lobby", {"episode.seconds": 20.0})
    env.unwrapped.reset(seed=0, options={"config": shorter})
    assert env.unwrapped.spec.max_episode_steps == 80
    assert envs.episode_steps(env.unwrapped.cfg) == 80


def test_an_explicit_max_episode_steps_still_wins():
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 8},
                   max_episode_steps=7)
    assert env.spec.max_episode_steps == 7
    assert steps_until_truncated(env) == 7


def test_render_modes_are_the_ones_that_render():
    assert envs.LobbyGreetingEnv.metadata["render_modes"] == ["rgb_array"]
    for mode in ("rgb_array", "rgb_array_list"):  # the second through gym.make's wrapper
        env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 8},
                       render_mode=mode)
        env.reset(seed=0)
        frame = env.render()
        frame = frame[-1] if mode == "rgb_array_list" else frame
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8


@pytest.mark.parametrize("mode", ["human", "ansi"])
def test_other_render_modes_are_refused_in_one_line(mode):
    with pytest.raises(ValueError) as err:
        gym.make("LobbyGreeting-v1", render_mode=mode)
    text = str(err.value)
    assert text.startswith("render_mode: expected None or 'rgb_array' ('rgb_array_list' via")
    assert text.endswith(f"got {mode!r}") and "\n" not in text
    assert "RerunRecorder(env, path, spawn=True)" in text  # where a live view is
