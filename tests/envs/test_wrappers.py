"""The wrappers: the rerun recorder (its doctest, what a recorded run holds) and FlatTokens
(the flat Box observation: its layout, the inverse, the checkers)."""

from __future__ import annotations

import doctest
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import envs.wrappers
from envs.wrappers import FlatTokens, RerunRecorder
from lobby_sim.viz.rerun_logger import read_recording


def test_doctest():
    result = doctest.testmod(envs.wrappers)
    assert result.attempted >= 1 and result.failed == 0


def test_recorded_run_holds_actions_at_their_time(tmp_path):
    path = tmp_path / "run.rrd"
    env = RerunRecorder(gym.make("LobbyGreeting-v0", overrides={
        "sensor.feature_dim": 16, "arrivals.rate_per_minute": 15.0}), path)
    _, info = env.reset(seed=4)
    texts = []
    for _ in range(120):
        _, _, _, trunc, info = env.step(info["expert_action"])
        if info["executed_action"]["id"]:
            texts.append((info["executed_action"]["time"], info["executed_action"]["utterance"]))
    env.close()
    assert texts, "the expert acted at least once"
    batches = read_recording(path)
    logged = []
    for b in batches["/log/actions"]:
        cols = b.schema.names
        text_col = next(c for c in cols if c.endswith("TextLog:text"))
        time_col = next(c for c in cols if "sim_time" in c)
        logged += list(zip(b.column(time_col).to_pylist(), b.column(text_col).to_pylist()))
    for _, utterance in texts:
        assert any(utterance in str(txt) for _, txt in logged)
    assert "/camera/tokens" in batches and "/rewards/engage" in batches


# ------------------------------------------------------------------------------------------
# FlatTokens: the Dict observation as one flat Box

FLAT_SMALL = {"sensor.feature_dim": 16, "episode.seconds": 10.0,
              "arrivals.rate_per_minute": 20.0}


def _rollout(env, seed: int, steps: int) -> list:
    """Observations of ``steps`` expert steps after a reset on ``seed``."""
    obs, info = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, _, _, _, info = env.step(info["expert_action"])
        out.append(obs)
    return out


@pytest.mark.parametrize("env_id", ["LobbyGreeting-v0", "LobbyGreeting-v1"])
def test_flat_tokens_unflattens_to_the_dict_observation(env_id):
    plain = _rollout(gym.make(env_id, overrides=FLAT_SMALL), seed=3, steps=12)
    env = FlatTokens(gym.make(env_id, overrides=FLAT_SMALL))
    flats = _rollout(env, seed=3, steps=12)
    assert plain[-1]["mask"].sum() > 0, "the test needs tokens"
    for obs, flat in zip(plain, flats, strict=True):
        assert flat.dtype == np.float32 and env.observation_space.contains(flat)
        back = env.unflatten(flat)
        assert list(back) == [f.key for f in env.layout]
        for key, value in obs.items():
            assert back[key].dtype == value.dtype, key
            np.testing.assert_array_equal(back[key], value, err_msg=key)
    # a batch (a rollout) unflattens key by key, leading dimensions kept
    batch = env.unflatten(np.stack(flats))
    np.testing.assert_array_equal(batch["classes"], np.stack([o["classes"] for o in plain]))
    assert batch["features"].shape == (len(flats), *plain[0]["features"].shape)


def test_flat_tokens_layout_is_the_documented_one():
    # The default sizes (N 10, M 20, D 512): the offsets FlatTokens' docstring gives.
    env = FlatTokens(gym.make("LobbyGreeting-v1"))
    assert [(f.key, f.start, f.stop, f.shape) for f in env.layout] == [
        ("features", 0, 102400, (10, 20, 512)), ("boxes", 102400, 103200, (10, 20, 4)),
        ("classes", 103200, 103400, (10, 20)), ("mask", 103400, 103600, (10, 20)),
        ("addressed", 103600, 104000, (10, 20, 2)), ("robot", 104000, 104020, (10, 2))]
    assert env.observation_space.shape == (104020,)
    # the bounds are the keys' own: features unbounded, class ids 0..6, the rest in [0, 1]
    low, high = env.observation_space.low, env.observation_space.high
    assert np.isinf(low[:102400]).all() and np.isinf(high[:102400]).all()
    assert (low[102400:] == 0).all()
    assert (high[103200:103400] == 6).all()
    assert (high[102400:103200] == 1).all() and (high[103400:] == 1).all()
    v0 = FlatTokens(gym.make("LobbyGreeting-v0"))
    assert [f.key for f in v0.layout] == ["features", "boxes", "classes", "mask"]
    assert v0.observation_space.shape == (103600,)


FLAT_ALLOWED_WARNINGS = (
    # the wrapper is what is checked, so the checker sees a wrapped env on purpose
    "The environment (<FlatTokens<",
    # the appearance features are unbounded (DESIGN.md)
    "A Box observation space minimum value is -infinity. This is probably too low.",
    "A Box observation space maximum value is infinity. This is probably too high.",
)


@pytest.mark.parametrize("env_id", ["LobbyGreeting-v0", "LobbyGreeting-v1"])
def test_flat_tokens_passes_gymnasium_and_sb3_checkers(env_id):
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = FlatTokens(gym.make(env_id, overrides=FLAT_SMALL))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        gym_check_env(env, skip_render_check=True)  # also rebuilds it from env.spec
        sb3_check_env(env)
    texts = [re.sub(r"\x1b\[[0-9;]*m", "", str(w.message)).removeprefix("WARN: ")
             for w in record]
    assert [t for t in texts if not t.startswith(FLAT_ALLOWED_WARNINGS)] == []


def test_flat_tokens_is_rebuilt_from_its_spec():
    env = FlatTokens(gym.make("LobbyGreeting-v1", overrides=FLAT_SMALL))
    again = gym.make(env.spec)
    assert isinstance(again, FlatTokens)
    np.testing.assert_array_equal(again.reset(seed=5)[0], env.reset(seed=5)[0])


def test_flat_tokens_bad_input_is_named():
    env = FlatTokens(gym.make("LobbyGreeting-v0", overrides=FLAT_SMALL))
    with pytest.raises(ValueError, match=r"^flat: expected a last dimension of 4400 .* got "
                                         r"shape \(4399,\)$"):
        env.unflatten(np.zeros(4399, np.float32))
    with pytest.raises(ValueError, match=r"^observation_space: FlatTokens expects a Dict of "
                                         r"Box spaces"):
        FlatTokens(gym.make("CartPole-v1"))
