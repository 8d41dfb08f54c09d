"""Datasets on disk: exact reload, resume, corruption, sampling as the paper did."""

from __future__ import annotations

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.dataset import (
    DatasetError,
    EpisodeDataset,
    WindowSamples,
    generate,
    sample_index,
    shard_name,
    split_by_seed,
)

SMALL = {"sensor.feature_dim": 24, "episode.seconds": 15.0}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "a"
    generate(root, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False)
    return root


def test_reload_equals_what_the_env_emitted(dataset):
    ds = EpisodeDataset(dataset)
    env = gym.make("LobbyGreeting-v0", overrides=SMALL).unwrapped
    obs, info = env.reset(seed=11)
    shard = ds.seeds.index(11)
    step = 0
    while True:
        w = ds.window(shard, step, 10)
        for k in ("boxes", "classes", "mask"):
            np.testing.assert_array_equal(w[k], obs[k], err_msg=f"{k} at step {step}")
        np.testing.assert_allclose(w["features"], obs["features"], rtol=1e-3, atol=1e-3)
        lab = ds.labels(shard, step)
        assert lab["action"] == info["expert_action"][0]
        np.testing.assert_array_equal(lab["targets"], info["expert_action"][1:])
        obs, _, _, trunc, info = env.step(info["expert_action"])
        step += 1
        if trunc:
            break
    assert step + 1 == ds.shards[shard].steps


def test_frames_are_stored_once_and_sparse(dataset):
    ds = EpisodeDataset(dataset)
    sh = ds.shards[0]
    assert sh["features"].dtype == np.float16
    assert sh["features"].shape[0] == sh["frame_offsets"][-1]  # valid tokens only, once each
    assert sh["features"].shape[0] < sh.steps * ds.max_tokens


def test_manifest_describes_the_data(dataset):
    m = json.loads((dataset / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["seeds"] == [10, 11, 12]
    assert m["rows"]["steps"] == sum(s["steps"] for s in m["shards"].values())
    assert m["action_library"]["size"] > 1000 and m["config"]["name"] == "a_lobby"


def test_resume_equals_uninterrupted(tmp_path, dataset):
    part = tmp_path / "part"
    generate(part, "a_lobby", episodes=2, seed=10, overrides=SMALL, progress=False)
    # Simulate a crash: a half-written temp shard and no final manifest for the rest.
    (part / "shards" / (shard_name(12) + ".tmp999")).mkdir()
    generate(part, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False, resume=True)
    a, b = EpisodeDataset(part), EpisodeDataset(dataset)
    for sa, sb in zip(a.shards, b.shards):
        assert sa.meta["sha256"] == sb.meta["sha256"]
    done = json.loads((part / "manifest.json").read_text())["generation"]["steps"]
    assert done == b.shards[2].steps  # only the missing episode was generated


def test_refuses_to_overwrite_without_resume(dataset):
    with pytest.raises(DatasetError, match="not empty"):
        generate(dataset, "a_lobby", episodes=1, seed=0, overrides=SMALL, progress=False)


def test_corrupt_and_truncated_shards_are_named(tmp_path, dataset):
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    f = bad / "shards" / shard_name(11) / "features.npy"
    data = bytearray(f.read_bytes())
    data[-10] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=f"{shard_name(11)}.*checksum"):
        EpisodeDataset(bad)
    f.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(DatasetError, match=f"{shard_name(11)}.*(truncated|checksum)"):
        EpisodeDataset(bad)
    (bad / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="manifest"):
        EpisodeDataset(bad)


def test_sampling_positives_negatives_and_split(dataset):
    ds = EpisodeDataset(dataset)
    idx = sample_index(ds)
    for shard, step in idx.positives:
        assert ds.shards[shard]["expert"][step, 0] > 0
    for shard, step in idx.negatives:
        t = ds.shards[shard]["time"]
        trig = t[np.asarray(ds.shards[shard]["expert"][:, 0]) > 0]
        assert trig.size == 0 or np.abs(trig - t[step]).min() >= 1.0
        assert not ds.shards[shard]["busy"][step]
    train = WindowSamples(ds, None, 10, balanced=True, seed=0)
    if len(idx.positives):
        assert len(train) == 2 * len(idx.positives)
        first = train.items.copy()
        train.set_epoch(1)
        assert not np.array_equal(first, train.items)  # fresh negatives each epoch
    test = WindowSamples(ds, None, 10, balanced=False)
    assert len(test) == len(idx.positives) + len(idx.negatives)
    tr, va = split_by_seed(ds, 0.34)
    assert set(tr).isdisjoint(va) and sorted(tr + va) == [0, 1, 2]


def test_parallel_workers_give_the_same_shards(tmp_path, dataset):
    par = tmp_path / "par"
    generate(par, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False, workers=2)
    for sa, sb in zip(EpisodeDataset(par).shards, EpisodeDataset(dataset).shards):
        assert sa.meta["sha256"] == sb.meta["sha256"]
