"""The token features extractor for stock SB3 policies: what it ignores, what it reads, and that
stock PPO and A2C train with it on both observation versions."""

from __future__ import annotations

import doctest

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.utils import obs_as_tensor

import envs  # noqa: F401  (registers the ids)
import policies.train.sb3_extractor
from policies.train.sb3_extractor import FRAME_MODES, TokenFeaturesExtractor

SMALL = {"sensor.feature_dim": 16, "arrivals.rate_per_minute": 20.0}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def observations(env_id: str, steps: int = 30, seed: int = 0):
    """A batch of 2 observations from a lived-in lobby (the expert acting), and the space."""
    env = gym.make(env_id, overrides=SMALL)
    obs, info = env.reset(seed=seed)
    batch = []
    for t in range(steps):
        obs, _, _, _, info = env.step(info["expert_action"])
        if t >= steps - 2:
            batch.append(obs)
    space = env.observation_space
    env.close()
    stacked = {k: np.stack([o[k] for o in batch]) for k in batch[0]}
    assert stacked["mask"][:, -1].sum(-1).min() >= 3, "the test needs tokens to permute"
    assert (stacked["mask"] == 0).any(), "and padding to change"
    return stacked, space


def features(extractor: TokenFeaturesExtractor, obs: dict, space) -> torch.Tensor:
    """The extractor's output on ``obs`` as SB3 hands it in (tensors, Box keys cast to float)."""
    with torch.no_grad():
        return extractor(preprocess_obs(obs_as_tensor(obs, torch.device("cpu")), space))


def make(space, frames: str) -> TokenFeaturesExtractor:
    torch.manual_seed(0)
    return TokenFeaturesExtractor(space, appearance_dim=16, token_dim=32, frames=frames).eval()


CASES = [(env_id, frames) for env_id in ("LobbyGreeting-v0", "LobbyGreeting-v1")
         for frames in FRAME_MODES]


@pytest.mark.parametrize("env_id, frames", CASES)
def test_padded_tokens_do_not_change_the_output(env_id, frames):
    obs, space = observations(env_id)
    ext = make(space, frames)
    before = features(ext, obs, space)
    rng = np.random.default_rng(1)
    pad = obs["mask"] == 0
    changed = {k: v.copy() for k, v in obs.items()}
    changed["features"][pad] = rng.normal(0, 5, changed["features"][pad].shape)
    changed["boxes"][pad] = rng.uniform(0, 1, changed["boxes"][pad].shape)
    changed["classes"][pad] = rng.integers(1, 7, pad.sum())
    if "addressed" in changed:
        changed["addressed"][pad] = rng.uniform(0, 1, changed["addressed"][pad].shape)
    after = features(ext, changed, space)
    assert before.shape == (2, ext.features_dim)
    assert torch.equal(before, after)


@pytest.mark.parametrize("env_id, frames", CASES)
def test_permuting_the_tokens_of_a_frame_does_not_change_the_output(env_id, frames):
    obs, space = observations(env_id)
    ext = make(space, frames)
    rng = np.random.default_rng(2)
    b, n, m = obs["mask"].shape
    perm = np.stack([[rng.permutation(m) for _ in range(n)] for _ in range(b)])  # per frame
    bi, ni = np.arange(b)[:, None, None], np.arange(n)[None, :, None]
    permuted = {k: (v if k == "robot" else v[bi, ni, perm]) for k, v in obs.items()}
    assert not np.array_equal(permuted["mask"], obs["mask"]), "the permutation moved tokens"
    torch.testing.assert_close(features(ext, permuted, space), features(ext, obs, space),
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("env_id, frames", CASES)
def test_valid_tokens_and_the_robot_state_do_change_the_output(env_id, frames):
    # The invariances above would also hold for an extractor that reads nothing.
    obs, space = observations(env_id)
    ext = make(space, frames)
    before = features(ext, obs, space)
    keys = ["features", "boxes"] + (["addressed", "robot"] if "robot" in obs else [])
    for key in keys:
        changed = {k: v.copy() for k, v in obs.items()}
        if key == "robot":
            changed["robot"][0, -1] = 1.0 - changed["robot"][0, -1]
        else:
            slot = int(np.flatnonzero(obs["mask"][0, -1])[0])  # a valid token, latest frame
            changed[key][0, -1, slot] = 0.5 + 0.25 * changed[key][0, -1, slot]
        after = features(ext, changed, space)
        assert not torch.allclose(before[0], after[0]), key
        assert torch.equal(before[1], after[1]), f"{key}: only the changed observation moves"


def test_a_frame_without_tokens_is_zeros():
    obs, space = observations("LobbyGreeting-v0")
    ext = make(space, "last_mean")
    empty = {k: v.copy() for k, v in obs.items()}
    empty["mask"][:] = 0
    empty["features"][:] = 3.0
    summaries = ext.frame_summaries(preprocess_obs(obs_as_tensor(empty, torch.device("cpu")),
                                                   space))
    assert torch.count_nonzero(summaries) == 0


@pytest.mark.parametrize("env_id", ["LobbyGreeting-v0", "LobbyGreeting-v1"])
def test_stock_ppo_trains_with_it_on_the_full_size_observation(env_id, tmp_path):
    env = gym.make(env_id)  # D 512, N 10, M 20: the size the default extractor makes 13.4M of
    kwargs = {"features_extractor_class": TokenFeaturesExtractor}
    model = PPO("MultiInputPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                device="cpu", policy_kwargs=kwargs)
    before = [p.detach().clone() for p in model.policy.features_extractor.parameters()]
    model.learn(128)
    assert model.num_timesteps == 128
    params = sum(p.numel() for p in model.policy.parameters())
    assert params < 1_000_000, params  # the default MultiInputPolicy has about 13.4M
    moved = [not torch.equal(a, b) for a, b in
             zip(before, model.policy.features_extractor.parameters(), strict=True)]
    assert all(moved), "every extractor weight gets a gradient"
    # save / load round-trips (the class is importable by its module path)
    model.save(tmp_path / "ppo")
    loaded = PPO.load(tmp_path / "ppo", device="cpu")
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0],
                                  loaded.predict(obs, deterministic=True)[0])


def test_stock_a2c_trains_with_it_and_the_gru():
    env = gym.make("LobbyGreeting-v1", overrides=SMALL)
    model = A2C("MultiInputPolicy", env, n_steps=8, seed=0, device="cpu", policy_kwargs={
        "features_extractor_class": TokenFeaturesExtractor,
        "features_extractor_kwargs": {"frames": "gru", "token_dim": 32}})
    model.learn(16)
    assert model.num_timesteps == 16
    assert isinstance(model.policy.features_extractor.gru, torch.nn.GRU)


@pytest.mark.parametrize("kwargs, message", [
    ({"frames": "lstm"}, r"^frames: expected one of \('last_mean', 'gru'\), got 'lstm'$"),
    ({"token_dim": 0}, r"^token_dim: expected a positive integer, got 0$"),
    ({"appearance_dim": 2.5}, r"^appearance_dim: expected a positive integer, got 2.5$"),
])
def test_bad_arguments_name_the_argument(kwargs, message):
    _, space = observations("LobbyGreeting-v0", steps=2)
    with pytest.raises(ValueError, match=message):
        TokenFeaturesExtractor(space, **kwargs)


def test_a_space_that_is_not_the_lobbys_is_named():
    with pytest.raises(ValueError, match=r"^observation_space: expected a LobbyGreeting Dict"):
        TokenFeaturesExtractor(gym.spaces.Box(0, 1, (4,)))
    _, space = observations("LobbyGreeting-v1", steps=2)
    broken = gym.spaces.Dict({**space.spaces, "boxes": gym.spaces.Box(0, 1, (10, 20, 5))})
    with pytest.raises(ValueError, match=r"^observation_space\['boxes'\]: expected shape "
                                         r"\(10, 20, 4\)"):
        TokenFeaturesExtractor(broken)
    without = gym.spaces.Dict({k: v for k, v in space.spaces.items() if k != "mask"})
    with pytest.raises(ValueError, match=r"^observation_space: missing key\(s\) \['mask'\]"):
        TokenFeaturesExtractor(without)


def test_doctest():
    result = doctest.testmod(policies.train.sb3_extractor)
    assert result.attempted >= 1 and result.failed == 0
