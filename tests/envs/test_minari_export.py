"""Export to Minari and read it back with Minari: the same episodes, and an env that replays."""

from __future__ import annotations

import numpy as np
import pytest

from envs.dataset import EpisodeDataset, generate
from policies.cli.main import main

minari = pytest.importorskip("minari")

SMALL = {"sensor.feature_dim": 16, "episode.seconds": 10.0}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    data = root / "data"
    generate(data, "a_lobby", episodes=2, seed=30, overrides=SMALL, progress=False,
             policy="random")  # not the expert, so actions and expert labels differ
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        assert main(["export", "minari", str(data), "--dataset-id", "lobby/a-random-v1"]) == 0
        yield EpisodeDataset(data), minari.load_dataset("lobby/a-random-v1")


def test_every_episode_reads_back_as_the_source(exported):
    ds, md = exported
    assert md.total_episodes == len(ds.shards) == 2
    assert md.total_steps == sum(sh.steps - 1 for sh in ds.shards)
    for i, ep in enumerate(md.iterate_episodes()):
        sh, t = ds.shards[i], ds.shards[i].steps
        assert ep.id == i and md.episode_indices[i] == i
        for step in (0, 1, t // 2, t - 1):  # the rebuilt windows are the dataset's, exactly
            w = ds.window(i, step, 10)
            for k in ("features", "boxes", "classes", "mask"):
                np.testing.assert_array_equal(ep.observations[k][step], w[k], err_msg=k)
        assert ep.observations["features"].shape == (t, 10, 20, 16)
        np.testing.assert_array_equal(ep.actions, np.asarray(sh["acted"][:-1]))
        np.testing.assert_array_equal(ep.rewards, np.asarray(sh["reward"][:-1]))
        assert not ep.terminations.any() and ep.truncations[-1] and not ep.truncations[:-1].any()
        np.testing.assert_array_equal(ep.infos["expert_action"], np.asarray(sh["expert"]))
        assert (ep.infos["expert_action"] != ep.actions[0]).any()  # labels are not the actions
        truth = ds.slot_truth(i, t // 2)
        np.testing.assert_array_equal(ep.infos["token_person_ids"][t // 2], truth["person_ids"])
        np.testing.assert_array_equal(ep.infos["token_intention_ids"][t // 2],
                                      truth["intentions"])
        np.testing.assert_allclose(ep.infos["time"], np.asarray(sh["time"]))


def test_the_recovered_env_replays_an_episode(exported):
    ds, md = exported
    env = md.recover_environment()
    assert env.observation_space == md.observation_space
    assert env.action_space == md.action_space
    ep = next(iter(md.iterate_episodes()))
    obs, _ = env.reset(seed=ds.shards[0].seed)
    for t, action in enumerate(ep.actions):
        for k in ("boxes", "classes", "mask"):
            np.testing.assert_array_equal(obs[k], ep.observations[k][t], err_msg=f"{k} at {t}")
        np.testing.assert_allclose(obs["features"], ep.observations["features"][t], atol=2e-3)
        obs, reward, term, trunc, _ = env.step(action)
        assert reward == pytest.approx(ep.rewards[t]) and not term
        assert trunc == ep.truncations[t]
    env.close()


def test_an_existing_id_is_refused_in_one_line(exported, tmp_path, monkeypatch, capsys):
    ds, md = exported
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(md.storage.data_path.parents[2]))
    code = main(["export", "minari", str(ds.root), "--dataset-id", "lobby/a-random-v1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "lobby/a-random-v1" in err, err


def test_a_self_memory_dataset_exports_its_keys_and_a_v1_env(tmp_path, monkeypatch):
    data = tmp_path / "data"
    generate(data, "a_lobby", episodes=1, seed=4, overrides=SMALL, progress=False,
             self_memory=True)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["export", "minari", str(data), "--dataset-id", "lobby/a-mem-v1"]) == 0
    ds, md = EpisodeDataset(data), minari.load_dataset("lobby/a-mem-v1")
    ep = next(iter(md.iterate_episodes()))
    for step in range(ds.shards[0].steps):
        w = ds.window(0, step, 10)
        for k in ("addressed", "robot"):
            np.testing.assert_array_equal(ep.observations[k][step], w[k], err_msg=k)
    assert ep.observations["robot"][:, -1, 1].any(), "the expert acted"
    env = md.recover_environment()
    assert env.observation_space == md.observation_space
    assert {"addressed", "robot"} <= set(env.observation_space.spaces)
    obs, _ = env.reset(seed=4)
    np.testing.assert_allclose(obs["addressed"], ep.observations["addressed"][0], atol=1e-3)
