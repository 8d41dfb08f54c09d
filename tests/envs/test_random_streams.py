"""Per-person random streams (common random numbers): what one robot does leaves the rest alone."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence

from envs.lobby_env import LobbyGreetingEnv
from envs.vector import LobbyVectorEnv
from lobby_sim.config import ConfigError, load_scenario

BUSY = {"sensor.feature_dim": 16, "episode.seconds": 40.0, "arrivals.rate_per_minute": 12.0}


def arrivals_with_and_without_a_greeting(streams: str, seed: int = 3):
    """Who arrives (id, intention, party, hurried, when, where), silent vs greeting once.

    The greeting robot greets every person in view at the first step that shows one; the
    other never acts. Returns the two runs' arrival lists and the greeted person's responses.
    """
    runs = []
    for greet in (False, True):
        env = LobbyGreetingEnv(overrides={**BUSY, "episode.random_streams": streams},
                               warmup=20.0)
        obs, _ = env.reset(seed=seed)
        done, greeted, responses = False, not greet, []
        while not done:
            a = np.zeros(env.action_space.shape, np.int64)
            person = (obs["mask"][-1] == 1) & (obs["classes"][-1] == 1)
            if not greeted and person.any():
                a[0], a[1:] = 1, person  # the first action of the library, to everyone in view
                greeted = True
            obs, _, term, trunc, info = env.step(a)
            responses += info["responses"]
            done = term or trunc
        runs.append(([(r.ped_id, r.intention, r.group_id, r.hurried, r.entered_at, r.entry_portal)
                      for r in env.world.records.values()], responses))
    return runs


def test_per_person_streams_keep_the_arrivals_whatever_the_robot_does():
    (silent, none), (greeting, responses) = arrivals_with_and_without_a_greeting("per_person")
    assert not none and responses  # the greeting was answered, so it drew responses
    assert len(silent) >= 10
    assert silent == greeting


def test_shared_streams_let_one_greeting_redraw_the_arrivals():
    # The contrast that makes the test above mean something: with one stream, the greeted
    # person's reaction draws from it and every later arrival is drawn differently.
    (silent, _), (greeting, responses) = arrivals_with_and_without_a_greeting("shared")
    assert responses
    assert silent != greeting


def test_a_frames_sensor_noise_is_keyed_by_its_index_with_per_person_streams():
    env = LobbyGreetingEnv(overrides={**BUSY, "episode.random_streams": "per_person"})
    env.reset(seed=1)
    first = env.frame_rng().random(4)
    env.frame_rng().random(100)  # drawing from it does not move the next frame's stream
    assert np.array_equal(env.frame_rng().random(4), first)
    env.step(np.zeros(env.action_space.shape, np.int64))
    assert not np.array_equal(env.frame_rng().random(4), first)
    shared = LobbyGreetingEnv(overrides=BUSY)
    shared.reset(seed=1)
    assert shared.frame_rng() is shared.frame_rng()  # the one sensor stream, drawn in order


def test_per_person_episodes_are_seeded_and_the_vector_env_equals_the_single_one():
    kw = {"overrides": {**BUSY, "episode.seconds": 3.0, "episode.random_streams": "per_person"},
          "warmup": 10.0}
    vec = LobbyVectorEnv(2, **kw)
    obs, _ = vec.reset(seed=7)
    single = LobbyGreetingEnv(**kw)
    o, _ = single.reset(seed=8)
    assert data_equivalence({k: v[1] for k, v in obs.items()}, o, exact=True)
    a = np.zeros((2, 21), np.int64)
    a[:, 0], a[:, 1:4] = 5, 1
    for _ in range(11):
        obs, rew, _, _, _ = vec.step(a)
        o, r, _, _, _ = single.step(a[1])
        assert rew[1] == r and np.array_equal(obs["features"][1], o["features"])
    again = LobbyGreetingEnv(**kw)
    o2, _ = again.reset(seed=8)
    assert data_equivalence(single.reset(seed=8)[0], o2, exact=True)


def test_an_unknown_stream_layout_is_refused_by_name():
    with pytest.raises(ConfigError, match=r"^episode\.random_streams: expected shared or "
                                          r"per_person, got 'mine'$"):
        load_scenario("a_lobby", {"episode.random_streams": "mine"})
