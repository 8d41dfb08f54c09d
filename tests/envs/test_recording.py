"""Recording B episodes as lobbies in lockstep gives each episode's arrays exactly."""

from __future__ import annotations

import numpy as np
import pytest

from envs.lobby_env import LobbyGreetingEnv
from envs.recording import record_episode, record_episodes
from envs.vector import LobbyVectorEnv

SMALL = {"sensor.feature_dim": 24, "episode.seconds": 12.0}


def assert_same_arrays(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k]), k


def reactive_policy(obs, info):
    """A callable policy: greet with action 1 whoever sits in the first slot, now and then."""
    act = np.zeros(1 + obs["mask"].shape[1], np.int64)
    if obs["mask"][-1, 0] and info["time"] % 5.0 < 0.25:
        act[0], act[1] = 1, 1
    return act


@pytest.mark.parametrize("policy,self_memory,features", [
    ("expert", False, "tokens"),
    ("random", True, "tokens"),
    (reactive_policy, False, "privileged"),
])
def test_lockstep_lobbies_record_each_episode_exactly(policy, self_memory, features):
    seeds = [5, 6, 9]
    vec = LobbyVectorEnv(len(seeds), scenario="b_lobby", overrides=SMALL,
                         self_memory=self_memory)
    many = record_episodes(vec, seeds, policy, features=features)
    env = LobbyGreetingEnv(scenario="b_lobby", overrides=SMALL, self_memory=self_memory)
    for seed, got in zip(seeds, many):
        assert_same_arrays(record_episode(env, seed, policy, features=features), got)
    assert ("addressed" in many[0]) == self_memory
    # The episodes differ (a lobby did not record another's) and the policy acted.
    assert not np.array_equal(many[0]["time"], many[1]["time"]) or not np.array_equal(
        many[0]["features"], many[1]["features"])
    assert any((m["acted"][:, 0] > 0).any() for m in many)


def test_lockstep_recording_with_video_and_bad_arguments():
    vec = LobbyVectorEnv(2, scenario="a_lobby", overrides=SMALL)
    got = record_episodes(vec, [3, 4], "expert", video=True)
    env = LobbyGreetingEnv(scenario="a_lobby", overrides=SMALL)
    assert_same_arrays(record_episode(env, 4, "expert", video=True), got[1])
    assert got[0]["video"].shape[0] == got[0]["expert"].shape[0]
    with pytest.raises(ValueError, match=r"seeds: expected one per lobby \(2\), got 3"):
        record_episodes(vec, [1, 2, 3])
    with pytest.raises(ValueError, match="policy: expected 'expert', 'random' or a callable"):
        record_episodes(vec, [1, 2], "greedy")
