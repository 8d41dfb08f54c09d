"""The native vector envs: equal to SyncVectorEnv and to the single env, bit for bit."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode

import envs  # noqa: F401  (registers the ids)
from envs.lobby_env import LobbyGreetingEnv
from envs.vector import LobbyVectorEnv, vector_seeds
from envs.vector_processes import ProcessLobbyVectorEnv, split

# 3 s episodes (12 steps): the runs below cross an autoreset.
SHORT = {"overrides": {"episode.seconds": 3.0, "sensor.feature_dim": 32}, "warmup": 10.0}


def rollout(vec, steps: int, seed: int = 5):
    """(reset, [step results]) of ``steps`` seeded random actions."""
    first = vec.reset(seed=seed)
    rng = np.random.default_rng(0)
    nvec = np.broadcast_to(vec.single_action_space.nvec, vec.action_space.shape)
    out = []
    for _ in range(steps):
        a = (rng.random(nvec.shape) * nvec).astype(np.int64)
        a[:, 0] = np.where(rng.random(len(a)) < 0.3, a[:, 0], 0)  # mostly NULL, as policies
        out.append(vec.step(a))
    return first, out


def test_make_vec_vector_entry_point_builds_the_native_env():
    vec = gym.make_vec("LobbyGreeting-v1", num_envs=3, vectorization_mode="vector_entry_point",
                       **SHORT)
    assert isinstance(vec.unwrapped, LobbyVectorEnv)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.observation_space["features"].shape == (3, 10, 20, 32)
    assert vec.action_space.shape == (3, 21)
    vec.close()


@pytest.mark.parametrize("processes, mode", [(1, AutoresetMode.NEXT_STEP),
                                             (2, AutoresetMode.NEXT_STEP),
                                             (1, AutoresetMode.SAME_STEP),
                                             (2, AutoresetMode.SAME_STEP)])
def test_equals_sync_vector_env_across_autoresets(processes, mode):
    kw = dict(SHORT, processes=processes) if processes > 1 else SHORT
    native = gym.make_vec("LobbyGreeting-v1", num_envs=3,
                          vectorization_mode="vector_entry_point", autoreset_mode=mode, **kw)
    sync = gym.make_vec("LobbyGreeting-v1", num_envs=3, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": mode}, **SHORT)
    assert native.metadata["autoreset_mode"] == mode
    (o1, i1), steps1 = rollout(native, 30)
    (o2, i2), steps2 = rollout(sync, 30)
    native.close()
    sync.close()
    assert data_equivalence(o1, o2, exact=True) and data_equivalence(i1, i2, exact=True)
    ended = 0
    for t, (a, b) in enumerate(zip(steps1, steps2)):
        assert data_equivalence(a, b, exact=True), f"step {t} differs"
        assert a[0] in native.observation_space
        ended += int(a[3].sum())
    # Every lobby truncated twice in 30 steps of 12-step episodes (SAME_STEP: 12, 24; NEXT_STEP
    # spends a step on each reset: 12, 25).
    assert ended == 6
    if mode == AutoresetMode.SAME_STEP:
        last = steps1[11][4]
        assert last["_final_obs"].all() and last["final_obs"][0]["features"].shape == (10, 20, 32)


def test_lobby_i_equals_the_single_env_seeded_s_plus_i():
    vec = LobbyVectorEnv(3, self_memory=True, **SHORT)
    obs, _ = vec.reset(seed=40)
    single = LobbyGreetingEnv(self_memory=True, **SHORT)
    o, _ = single.reset(seed=42)
    for k in o:
        assert np.array_equal(obs[k][2], o[k]), k
    a = np.zeros((3, 21), np.int64)
    a[2, 0], a[2, 1:4] = 17, 1
    for _ in range(5):
        obs, rew, _, _, info = vec.step(a)
        o, r, _, _, inf = single.step(a[2])
        assert rew[2] == r and np.array_equal(obs["features"][2], o["features"])
        assert np.array_equal(info["expert_action"][2], inf["expert_action"])


def test_reset_with_the_same_seed_repeats_the_episode_and_seeds_differ_per_lobby():
    vec = LobbyVectorEnv(2, **SHORT)
    (a, _), sa = rollout(vec, 6, seed=3)
    (b, _), sb = rollout(vec, 6, seed=3)
    assert data_equivalence((a, sa), (b, sb), exact=True)
    assert not np.array_equal(a["boxes"][0], a["boxes"][1])


def test_float16_features_are_the_float32_features_rounded():
    full = LobbyVectorEnv(2, **SHORT)
    half = LobbyVectorEnv(2, features_dtype="float16", **SHORT)
    assert half.single_observation_space["features"].dtype == np.float16
    (f, _), sf = rollout(full, 4)
    (h, _), sh = rollout(half, 4)
    assert h["features"].dtype == np.float16 and h in half.observation_space
    assert np.array_equal(h["features"], f["features"].astype(np.float16))
    # The rest of the observation and the rewards do not change.
    assert np.array_equal(sh[-1][0]["boxes"], sf[-1][0]["boxes"])
    assert np.array_equal(sh[-1][1], sf[-1][1])


def test_copy_false_returns_the_buffer_that_the_next_step_overwrites():
    vec = LobbyVectorEnv(2, copy=False, **SHORT)
    obs, _ = vec.reset(seed=0)
    before = obs["boxes"].copy()
    obs2, *_ = vec.step(np.zeros((2, 21), np.int64))
    assert obs2["boxes"] is obs["boxes"] and not np.array_equal(before, obs2["boxes"])


def test_max_episode_steps_truncates_each_lobby():
    vec = LobbyVectorEnv(2, max_episode_steps=4, **SHORT)
    assert vec.episode_steps == 4
    vec.reset(seed=0)
    trunc = [vec.step(np.zeros((2, 21), np.int64))[3].copy() for _ in range(5)]
    assert [t.all() for t in trunc] == [False, False, False, True, False]


def test_split_is_even_and_covers_every_lobby():
    assert split(7, 2) == [(0, 4), (4, 3)]
    assert split(4, 4) == [(0, 1), (1, 1), (2, 1), (3, 1)]


def test_process_env_get_attr_and_render():
    vec = ProcessLobbyVectorEnv(3, processes=2, render_mode="rgb_array", **SHORT)
    vec.reset(seed=1)
    assert vec.get_attr("history") == (10, 10, 10)
    pictures = vec.render()
    assert len(pictures) == 3 and pictures[0].ndim == 3 and pictures[0].dtype == np.uint8
    vec.close()


@pytest.mark.parametrize("make, message", [
    (lambda: LobbyVectorEnv(0, **SHORT), "num_envs: expected a positive"),
    (lambda: ProcessLobbyVectorEnv(2, processes=3, **SHORT), "processes: expected at most"),
    (lambda: LobbyVectorEnv(2, features_dtype="float64", **SHORT), "features_dtype: expected"),
    (lambda: LobbyVectorEnv(2, max_episode_steps=0, **SHORT), "max_episode_steps: expected"),
    (lambda: LobbyVectorEnv(2, autoreset_mode="disabled", **SHORT),
     "autoreset_mode: expected .* got .disabled."),
])
def test_bad_arguments_get_one_line_errors(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_bad_actions_and_seeds_are_refused_by_name():
    vec = LobbyVectorEnv(2, **SHORT)
    with pytest.raises(ValueError, match="seed: expected an int or a list of 2"):
        vec.reset(seed=[1, 2, 3])
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 21\)"):
        vec.step(np.zeros((3, 21), np.int64))
    bad = np.zeros((2, 21), np.int64)
    bad[1, 0] = 10**6
    with pytest.raises(ValueError, match=r"action\[0\]: expected an action id"):
        vec.step(bad)
    assert vector_seeds([None, 4], 2) == [None, 4]


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    # A parent that dies without closing its workers (SIGKILL; SIGTERM and running out of
    # memory are alike): its forked workers must not wait for commands forever.
    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        "from envs.vector_processes import ProcessLobbyVectorEnv\n"
        "vec = ProcessLobbyVectorEnv(2, processes=2, overrides={'sensor.feature_dim': 16})\n"
        "print(' '.join(str(p.pid) for p in vec.worker_processes), flush=True)\n"
        "time.sleep(600)\n")
    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(root)})
    workers = [int(p) for p in parent.stdout.readline().split()]
    assert len(workers) == 2
    parent.send_signal(signal.SIGKILL)
    parent.wait()

    def alive(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/status") as f:
                return "zombie" not in f.read()
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 20
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [p for p in workers if alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived their parent"


def test_a_worker_error_reaches_the_caller_as_raised():
    vec = ProcessLobbyVectorEnv(2, processes=2, **SHORT)
    vec.reset(seed=0)
    bad = np.zeros((2, 21), np.int64)
    bad[1, 1] = 5
    with pytest.raises(ValueError, match=r"action\[1:\]: expected target bits"):
        vec.step(bad)
    vec.close()


def _same_vector_info(a: dict, b: dict) -> bool:
    """Equal keys in the same order, and equal arrays of the same type, dtype and shape."""
    if list(a) != list(b):
        return False
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, dict):
            if not (isinstance(y, dict) and _same_vector_info(x, y)):
                return False
        elif not (type(x) is type(y) and x.dtype == y.dtype and x.shape == y.shape
                  and data_equivalence(list(x), list(y), exact=True)):
            return False
    return True


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_merged_infos_are_what_gymnasiums_add_info_makes(mode):
    from envs.vector import _merged_alike, merge_infos

    vec = LobbyVectorEnv(3, autoreset_mode=mode, **SHORT)
    vec.reset(seed=2)
    rng = np.random.default_rng(0)
    batched = ended = 0
    for _ in range(26):  # across two autoresets
        a = (rng.random(vec.action_space.shape) * vec.single_action_space.nvec).astype(np.int64)
        _, _, terminated, truncated, infos = vec.step_per_lobby(a)
        gymnasium_way: dict = {}
        for i, info in enumerate(infos):
            gymnasium_way = vec._add_info(gymnasium_way, info, i)
        assert _same_vector_info(merge_infos(vec, infos), gymnasium_way)
        batched += _merged_alike(infos, 3) is not None
        ended += int((terminated | truncated).any())
    assert ended == 2 and batched == 26  # the lobbies end together: their infos are alike
    # Kinds the env does not return: numpy scalars that are no np.number, values whose type
    # or dtype differs between lobbies, lists, nested dicts, keys in another order.
    odd = [
        [{"b": np.bool_(True), "s": "x", "l": [1, 2], "d": {"f": 1.5, "i": 2}},
         {"b": np.bool_(False), "s": "y", "l": [3], "d": {"f": 0.5, "i": 3}},
         {"b": np.bool_(True), "s": "z", "l": [], "d": {"f": 2.0, "i": 4}}],
        [{"v": 1}, {"v": 2.5}, {"v": 3}],
        [{"a": 1, "b": 2}, {"b": 2, "a": 1}, {"a": 0, "b": 0}],
        [{"x": np.zeros(2, np.float32)}, {"x": np.ones(2, np.float32)}, {"x": np.ones(2)}],
    ]
    for infos in odd:
        gymnasium_way = {}
        for i, info in enumerate(infos):
            gymnasium_way = vec._add_info(gymnasium_way, info, i)
        assert _same_vector_info(merge_infos(vec, infos), gymnasium_way), infos
    vec.close()
