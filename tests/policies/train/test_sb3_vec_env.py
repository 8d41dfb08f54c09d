"""The SB3 VecEnv over the native lobby vector envs gives DummyVecEnv's transitions."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

import envs  # noqa: F401  (registers the ids)
from envs.vector import LobbyVectorEnv
from policies.train.sb3_vec_env import LobbySB3VecEnv, make_lobby_vec_env

SHORT = {"overrides": {"episode.seconds": 2.0, "sensor.feature_dim": 16}, "warmup": 10.0}


def run(vec, steps: int):
    obs = [vec.reset()]
    out = []
    rng = np.random.default_rng(1)
    nvec = vec.action_space.nvec
    for _ in range(steps):
        a = (rng.random((vec.num_envs, nvec.size)) * nvec).astype(np.int64)
        a[:, 0] = np.where(rng.random(vec.num_envs) < 0.3, a[:, 0], 0)
        out.append(vec.step(a))
    return obs, out, list(getattr(vec, "venv", vec).reset_infos)  # VecMonitor keeps none


@pytest.mark.parametrize("processes", [1, 2])
def test_same_transitions_as_dummy_vec_env(processes):
    ours = make_lobby_vec_env("LobbyGreeting-v1", 2, seed=7, processes=processes, **SHORT)
    dummy = make_vec_env("envs:LobbyGreeting-v1", n_envs=2, seed=7, env_kwargs=SHORT)
    (o1,), s1, r1 = run(ours, 20)
    (o2,), s2, r2 = run(dummy, 20)
    ours.close()
    dummy.close()
    for k in o2:
        assert np.array_equal(o1[k], o2[k]), k
    ends = 0
    for (oa, ra, da, ia), (ob, rb, db, ib) in zip(s1, s2):
        for k in ob:
            assert np.array_equal(oa[k], ob[k]), k
        assert np.array_equal(ra, rb) and ra.dtype == rb.dtype and np.array_equal(da, db)
        for x, y in zip(ia, ib):
            assert np.array_equal(x["expert_action"], y["expert_action"])
            assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
            assert ("terminal_observation" in x) == ("terminal_observation" in y)
            if "terminal_observation" in y:
                ends += 1
                for k in y["terminal_observation"]:
                    assert np.array_equal(x["terminal_observation"][k],
                                          y["terminal_observation"][k])
                assert x["episode"]["r"] == pytest.approx(y["episode"]["r"])
                assert x["episode"]["l"] == y["episode"]["l"]
    assert ends == 4  # 8-step episodes, 2 lobbies, 20 steps
    assert [i["time"] for i in r1] == [i["time"] for i in r2]


def test_refuses_a_next_step_env():
    with pytest.raises(ValueError, match="vec: expected a lobby vector env with autoreset_mode"):
        LobbySB3VecEnv(LobbyVectorEnv(1, **SHORT))
