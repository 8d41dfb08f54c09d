"""The env through Gymnasium's and SB3's own checkers, determinism, pickling, vector envs."""

from __future__ import annotations

import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import envs
from envs import ENV_IDS

SMALL = {"sensor.feature_dim": 32, "episode.seconds": 10.0}

SB3_IMAGE_DTYPE = (
    "It seems that your observation {} is an image but its `dtype` is (float32) whereas it has"
    " to be `np.uint8`. If your observation is not an image, we recommend you to flatten the"
    " observation to have only a 1D vector")
SB3_IMAGE_BOUNDS = (
    "It seems that your observation space {} is an image but the upper and lower bounds are not"
    " in [0, 255]. Because the CNN policy normalize automatically the observation you may"
    " encounter issue if the values are not in that range.")
SB3_UNCONVENTIONAL = (
    "Your observation {} has an unconventional shape (neither an image, nor a 1D vector). We"
    " recommend you to flatten the observation to have only a 1D vector or use a custom policy"
    " to properly process the data.")

# The exact warnings we accept from the checkers, and why. Anything else fails the test
# (matching substrings such as "inf" would also swallow "The reward is an inf value." or
# "The infos returned by ... share an object").
ALLOWED_WARNINGS = frozenset({
    # Features are unbounded appearance vectors (DESIGN.md); Gymnasium only says so.
    "A Box observation space minimum value is -infinity. This is probably too low.",
    "A Box observation space maximum value is infinity. This is probably too high.",
    # SB3 guesses that rank-3 Boxes are images (`boxes` (N, M, 4) looks like 4 channels,
    # `features` (N, M, D) like D): they are tokens, read by TFVT's extractor, never by a CNN.
    # v1's `addressed` (N, M, 2) is per-token state, not an image either.
    *(msg.format(key) for key in ("boxes", "features", "addressed")
      for msg in (SB3_IMAGE_DTYPE, SB3_IMAGE_BOUNDS)),
    "The minimal resolution for an image is 36x36 for the default `CnnPolicy`. You might need to"
    " use a custom features extractor cf."
    " https://stable-baselines3.readthedocs.io/en/master/guide/custom_policy.html",
    # `classes` and `mask` are (frames x tokens), as DESIGN.md specifies, and v1's `robot`
    # (frames x 2); SB3 only warns that its default CNN/MLP extractors would not know them.
    *(SB3_UNCONVENTIONAL.format(key) for key in ("classes", "mask", "robot")),
})


def _message(w) -> str:
    """A warning's text without Gymnasium's colour codes and "WARN: " prefix."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(w.message))
    return text.removeprefix("WARN: ")


def _check_warnings(record):
    bad = [_message(w) for w in record if _message(w) not in ALLOWED_WARNINGS]
    assert not bad, bad


@pytest.mark.parametrize("message", [
    "The infos returned by `reset()` and the following `step()` share an object, therefore,"
    " modifying one will modify the other. Environments should return new info data on every"
    " call as users commonly keep the data returned to them.",
    "The reward is an inf value.",
    "Step info are not equal although similar given the same seed and action",
    "A Box observation space minimum value is -infinity. This is probably too low. (extra)",
])
def test_checker_allow_list_rejects_other_warnings(message):
    """Only the exact expected messages pass; look-alikes (they contain "inf") do not."""
    from gymnasium import logger

    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        logger.warn(message)
    assert len(record) == 1
    with pytest.raises(AssertionError):
        _check_warnings(record)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, overrides=SMALL)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        gym_check_env(env.unwrapped, skip_render_check=True)
    _check_warnings(record)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env(env_id):
    from stable_baselines3.common.env_checker import check_env

    env = gym.make(env_id, overrides=SMALL)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(env.unwrapped, warn=True)
    _check_warnings(record)


def test_default_spaces_match_the_design():
    env = gym.make("LobbyGreeting-v0")
    obs, info = env.reset(seed=0)
    assert obs["features"].shape == (10, 20, 512) and obs["features"].dtype == np.float32
    assert obs["boxes"].shape == (10, 20, 4)
    assert obs["classes"].shape == (10, 20) and obs["classes"].dtype == np.int64
    assert obs["mask"].shape == (10, 20) and obs["mask"].dtype == np.int8
    nvec = env.action_space.nvec
    assert nvec[0] == len(env.unwrapped.library) >= 1001 and (nvec[1:] == 2).all()
    # Frames before the episode start are padding.
    assert obs["mask"][:-1].sum() == 0
    for key in ("expert_action", "rewards", "token_person_ids"):
        assert key in info
    assert info["token_person_ids"].shape == (20,)


def assert_same(x, y, where="value"):
    """Bit-identical: same keys, types and dtypes; arrays by ``np.array_equal``; floats by ==."""
    if isinstance(x, np.ndarray):
        assert isinstance(y, np.ndarray) and x.dtype == y.dtype, f"{where}: {y!r} vs {x!r}"
        assert x.shape == y.shape and np.array_equal(x, y), f"{where} differs"
    elif isinstance(x, dict):
        assert isinstance(y, dict) and list(x) == list(y), f"{where}: keys {list(y)} vs {list(x)}"
        for k in x:
            assert_same(x[k], y[k], f"{where}[{k!r}]")
    elif isinstance(x, (list, tuple)):
        assert type(x) is type(y) and len(x) == len(y), f"{where}: {y!r} vs {x!r}"
        for i, (u, v) in enumerate(zip(x, y)):
            assert_same(u, v, f"{where}[{i}]")
    else:
        assert type(x) is type(y) and x == y, f"{where}: {y!r} vs {x!r}"


def rollout(env, seed, steps=40, policy="random", options=None):
    """[(obs, info)] of the reset, then (obs, reward, terminated, truncated, info) per step."""
    obs, info = env.reset(seed=seed, options=options)
    env.action_space.seed(seed)
    out = [(obs, info)]
    for _ in range(steps):
        a = info["expert_action"] if policy == "expert" else env.action_space.sample()
        obs, r, term, trunc, info = env.step(a)
        assert env.observation_space.contains(obs)
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            break
    return out


@pytest.mark.parametrize("policy", ["random", "expert"])
def test_seeded_rollouts_identical_and_seeds_differ(policy):
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 32})
    a = rollout(env, 3, policy=policy)
    b = rollout(env, 3, policy=policy)
    c = rollout(env, 4, policy=policy)
    # Everything: observations, rewards, flags and every info key (arrays bit for bit).
    assert_same(a, b, "rollout")
    if policy == "expert":
        assert any(step[-1]["executed_action"]["id"] for step in a[1:]), "the expert acted"
    assert any(not np.array_equal(x[0]["features"], y[0]["features"]) for x, y in zip(a, c))


def test_truncates_at_episode_length():
    env = gym.make("LobbyGreeting-v0", overrides=SMALL)
    env.reset(seed=0)
    steps = 0
    trunc = False
    while not trunc:
        *_, trunc, _ = env.step(np.zeros(21, np.int64))
        steps += 1
    assert steps == 40  # 10 s at 4 Hz


@pytest.mark.parametrize("env_id", ["LobbyGreeting-v0", "LobbyGreeting-v1"])
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id, overrides={"sensor.feature_dim": 32}).unwrapped
    env.reset(seed=5)
    for _ in range(8):
        env.step(env.expert_action)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(12):
        a = env.expert_action
        assert_same(env.step(a), clone.step(a), "step")


@pytest.mark.parametrize("bad, match", [
    (np.zeros(5, np.int64), "shape"),
    (np.r_[99999, np.zeros(20)].astype(np.int64), "action id"),
    (np.r_[np.nan, np.zeros(20)], "NaN"),
    (np.r_[1, 2, np.zeros(19)].astype(np.int64), "target bits"),
])
def test_invalid_actions_raise_clear_errors(bad, match):
    env = gym.make("LobbyGreeting-v0", overrides=SMALL)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(bad)


def test_target_bits_on_padding_are_ignored():
    env = gym.make("LobbyGreeting-v0", overrides=SMALL).unwrapped
    env.reset(seed=0)
    a = np.zeros(21, np.int64)
    a[0] = 1
    pad = np.flatnonzero(env.last_frame.mask == 0)
    a[1 + pad] = 1
    _, r, _, _, info = env.step(a)
    assert info["executed_action"]["targets"] == []
    assert info["rewards"]["no_target"] < 0


def test_expert_labels_come_with_responses():
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 32}).unwrapped
    greeted = 0
    for seed in range(3):
        _, info = env.reset(seed=seed)
        for _ in range(240):
            _, _, _, trunc, info = env.step(info["expert_action"])
            if info["executed_action"]["id"]:
                greeted += 1
                assert info["responses"], "an expert greeting always addresses someone"
            if trunc:
                break
    assert greeted >= 3


def test_info_names_the_intention_of_each_person_token():
    env = gym.make("LobbyGreeting-v0", overrides={"sensor.feature_dim": 32}).unwrapped
    _, info = env.reset(seed=4)
    named = 0
    for _ in range(80):
        _, _, _, _, info = env.step(info["expert_action"])
        intention = {p.ped_id: p.intention for p in env.world.peds}
        want = [intention.get(pid, "") for pid in info["token_person_ids"].tolist()]
        assert info["intentions"] == want
        named += sum(bool(w) for w in want)
    assert named > 50  # persons were in view


def test_render_rgb_array():
    env = gym.make("LobbyGreeting-v0", overrides=SMALL, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    # The frame carries the colour legend (the lobby is drawn smaller to make room for it).
    from lobby_sim.viz.topdown import render_topdown

    base = env.unwrapped
    bare = render_topdown(base.cfg, base.last_snapshot, targets=base.last_snapshot.robot_targets,
                          legend=False)
    assert bare.shape == img.shape and not np.array_equal(img, bare)
    # gym.make's "rgb_array_list" (RenderCollection) still works through the entry point.
    env = gym.make("LobbyGreeting-v0", overrides=SMALL, render_mode="rgb_array_list")
    env.reset(seed=0)
    env.step(np.zeros(21, np.int64))
    frames = env.render()
    assert len(frames) == 2 and frames[0].shape == img.shape


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(mode):
    vec = gym.make_vec("LobbyGreeting-v0", num_envs=2, vectorization_mode=mode,
                       overrides=SMALL)
    obs, info = vec.reset(seed=0)
    assert obs["features"].shape == (2, 10, 20, 32)
    acts = np.stack([info["expert_action"][i] for i in range(2)])
    obs, r, term, trunc, info = vec.step(acts)
    assert r.shape == (2,)
    vec.close()


def test_sb3_subproc_vec_env():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # "module:id" makes the worker processes import (and so register) the envs package.
    vec = make_vec_env("envs:LobbyGreeting-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                       env_kwargs={"overrides": SMALL})
    obs = vec.reset()
    assert obs["mask"].shape == (2, 10, 20)
    obs, r, done, infos = vec.step(np.zeros((2, 21), np.int64))
    assert "expert_action" in infos[0]
    vec.close()


def test_registration_kwargs():
    assert set(ENV_IDS) <= set(gym.registry)
    env = gym.make("LobbyGreeting-BLobby-v0", history=3, overrides=SMALL)
    obs, _ = env.reset(seed=0)
    assert obs["features"].shape[0] == 3
    assert env.unwrapped.cfg.name == "b_lobby"
    assert envs.LobbyGreetingEnv is type(env.unwrapped)


def test_expert_label_repeats_while_the_policy_does_nothing():
    """Issue #14: ``info["expert_action"]`` is the expert's label whoever acts.

    A NULL policy never greets the lone lost visitor, so every idle step on which they stand in
    the social zone facing the robot (and the camera shows them) carries a label addressing
    them; before the fix the expert labelled them once, then stayed silent for 30 s.
    """
    from lobby_sim.expert import FACING_COS, SOCIAL_ZONE
    from lobby_sim.snapshot import CLASS_PERSON

    empty = {**SMALL, "episode.seconds": 60.0, "arrivals.rate_per_minute": 0.0,
             "arrivals.initial_parties": 0.0}
    env = gym.make("LobbyGreeting-v0", overrides=empty).unwrapped
    labelled = 0
    for seed in range(4):
        env.reset(seed=seed)
        (pid,) = env.world.spawn_party("lost", "main_door", carries=())
        for _ in range(160):
            *_, info = env.step(np.zeros(21, np.int64))
            snap, frame = env.last_snapshot, env.last_frame
            row = snap.index_of(pid)
            if row < 0:
                break
            d = snap.distances_to_robot()[row]
            if pid in frame.person_ids[frame.classes == CLASS_PERSON].tolist() and \
                    SOCIAL_ZONE[0] <= d <= SOCIAL_ZONE[1] and \
                    snap.facing_robot()[row] > FACING_COS:
                a = info["expert_action"]
                assert a[0] != 0, f"seed {seed}, t={snap.time:.2f}: no label"
                assert info["token_person_ids"][a[1:].astype(bool)].tolist() == [pid]
                labelled += 1
    assert labelled >= 8


def test_step_is_built_from_highway_env_hooks():
    """Issue #13: step() is _act + physics + HighwayEnv's hooks, so a subclass changes one.

    A subclass that adds a reward term and ends episodes early sees both in step()'s return;
    the hooks and the return types are those of ``envs.type_aliases``.
    """
    from envs.lobby_env import LobbyGreetingEnv

    class Bonus(LobbyGreetingEnv):
        def _rewards(self, action=None):
            return {**super()._rewards(action), "bonus": 0.5}

        def _is_truncated(self):
            return self.world.time >= 1.0

    env = Bonus(overrides=SMALL)
    obs, info = env.reset(seed=0)
    assert info["rewards"]["bonus"] == 0.5
    steps = 0
    trunc = False
    while not trunc and steps < 100:
        obs, r, term, trunc, info = env.step(np.zeros(21, np.int64))
        steps += 1
        assert info["rewards"]["bonus"] == 0.5 and r == pytest.approx(
            sum(info["rewards"].values()))
        assert term is False
    assert env.world.time == pytest.approx(1.0) and steps == 4


@pytest.mark.parametrize("overrides", [SMALL, {"episode.seconds": 10.0}])
def test_reset_config_option_equals_a_fresh_env_of_that_scenario(overrides):
    """``reset(options={"config": ...})`` rebuilds sensor, responses, buffers and substeps.

    Before the fix a B-lobby world was seen through the A-lobby camera (and, with a smaller
    ``sensor.feature_dim`` override, reset crashed with a broadcast error).
    """
    env = gym.make("LobbyGreeting-v0", overrides=overrides).unwrapped  # the A lobby
    rollout(env, 1, steps=3)
    fresh = gym.make("LobbyGreeting-BLobby-v0", overrides=overrides).unwrapped
    got = rollout(env, 3, steps=12, policy="expert", options={"config": "b_lobby"})
    assert env.cfg == fresh.cfg and env.cfg.name == "b_lobby"
    assert_same(got, rollout(fresh, 3, steps=12, policy="expert"), "switched vs fresh")
    # Later episodes keep the new scenario.
    assert_same(rollout(env, 4, steps=4), rollout(fresh, 4, steps=4), "next episode")


def test_reset_config_option_refuses_to_change_the_spaces():
    from lobby_sim import load_scenario

    env = gym.make("LobbyGreeting-v0", overrides=SMALL).unwrapped
    before = rollout(env, 0, steps=2)
    fewer_tokens = load_scenario("b_lobby", {"sensor.max_tokens": 10})
    with pytest.raises(ValueError, match=r"^options\['config'\]: scenario 'b_lobby' has "
                                         r"features \(10, 10, 32\), .* 10 target bits but"):
        env.reset(seed=0, options={"config": fewer_tokens})
    with pytest.raises(ValueError, match=r"^options: unknown key\(s\) \['overrides'\]"):
        env.reset(seed=0, options={"overrides": {"sensor.light": 0.5}})
    assert env.cfg.name == "a_lobby"  # a refused reset changes nothing
    assert_same(rollout(env, 0, steps=2), before, "after the refused resets")


@pytest.mark.parametrize("kwargs, match", [
    ({"overrides": [("sensor.feature_dim", 16)]},
     r"^overrides: expected a mapping of dotted field -> value, .* got a list$"),
    ({"overrides": "sensor.feature_dim=16"}, r"^overrides: expected a mapping .* got a str$"),
    ({"render_mode": "human"}, r"^render_mode: expected None or 'rgb_array' .*'human'$"),
])
def test_bad_make_arguments_give_one_line_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        gym.make("LobbyGreeting-v0", **kwargs)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------------------
# v1: the robot's own interaction state (self_memory)

V0_KEYS = ("features", "boxes", "classes", "mask")


def test_v1_ids_add_the_robot_state_keys():
    assert {"LobbyGreeting-v1", "LobbyGreeting-ALobby-v1", "LobbyGreeting-BLobby-v1"} <= set(
        ENV_IDS) <= set(gym.registry)
    assert gym.make("LobbyGreeting-BLobby-v1", overrides=SMALL).unwrapped.cfg.name == "b_lobby"
    env = gym.make("LobbyGreeting-v1", history=4, overrides=SMALL)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {*V0_KEYS, "addressed", "robot"}
    assert obs["addressed"].shape == (4, 20, 2) and obs["addressed"].dtype == np.float32
    assert obs["robot"].shape == (4, 2) and obs["robot"].dtype == np.float32
    assert env.observation_space.contains(obs)
    # Frames before the episode start are zeros; the robot has not acted yet.
    assert not obs["addressed"].any() and not obs["robot"].any()
    v0, _ = gym.make("LobbyGreeting-v0", overrides=SMALL).reset(seed=0)
    assert set(v0) == set(V0_KEYS)
    with pytest.raises(ValueError, match=r"^self_memory: expected True or False, got 'yes'$"):
        gym.make("LobbyGreeting-v0", self_memory="yes")


@pytest.mark.parametrize("policy", ["random", "expert"])
def test_v1_equals_v0_on_the_v0_keys(policy):
    """The memory draws no random numbers: v0's keys, rewards and infos are v0's, bit for bit."""
    d32 = {"sensor.feature_dim": 32}
    v0 = gym.make("LobbyGreeting-v0", overrides=d32)
    v1 = gym.make("LobbyGreeting-v1", overrides=d32)
    a, b = rollout(v0, 3, policy=policy), rollout(v1, 3, policy=policy)
    for step in b:
        step[0].pop("addressed"), step[0].pop("robot")
    assert_same(a, b, "v0 vs v1")
    assert any(s[-1]["executed_action"]["id"] for s in a[1:]), "something was started"


def test_v1_seeded_rollouts_are_identical():
    env = gym.make("LobbyGreeting-v1", overrides={"sensor.feature_dim": 32})
    a, b = rollout(env, 3, policy="expert"), rollout(env, 3, policy="expert")
    assert_same(a, b, "rollout")
    assert any(s[0]["robot"][-1, 1] > 0 for s in a), "the robot acted"
    assert any(s[0]["addressed"][-1, :, 1].any() for s in a), "and recognised its target"


def test_whom_the_expert_greeted_is_recognised_later():
    """Ground-truth ids only here: the memory itself re-identifies people by appearance."""
    env = gym.make("LobbyGreeting-v1", overrides={"episode.seconds": 40.0,
                                                  "arrivals.rate_per_minute": 10.0}).unwrapped
    greeted_tokens = recognised = other_tokens = false_matches = 0
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        greeted: dict[int, float] = {}
        trunc = False
        while not trunc:
            obs, _, _, trunc, info = env.step(info["expert_action"])
            for pid in info["executed_action"]["targets"]:
                greeted[pid] = info["executed_action"]["time"]
            score, recency = obs["addressed"][-1].T
            for slot, pid in enumerate(info["token_person_ids"].tolist()):
                if pid in greeted:
                    greeted_tokens += 1
                    recognised += recency[slot] > 0
                    t = info["time"] - greeted[pid]
                    if recency[slot] > 0:  # the recency is that of the greeting
                        assert recency[slot] == pytest.approx(
                            np.exp(-t / env.cfg.self_memory.tau), abs=0.02)
                        assert score[slot] >= env.cfg.self_memory.match_threshold
                elif pid >= 0:
                    other_tokens += 1
                    false_matches += recency[slot] > 0
    assert greeted_tokens >= 50, "the expert greeted somebody who stayed in view"
    assert recognised / greeted_tokens > 0.9
    assert false_matches / other_tokens < 0.05
