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


def test_a_loaded_dataset_holds_one_open_file_per_shard(dataset):
    # Each memory map holds a file descriptor; mapping all 14 arrays of each shard ran a
    # 1280-episode training out of open files (errno 24). Only the features stay mapped.
    import os

    before = len(os.listdir("/proc/self/fd"))
    ds = EpisodeDataset(dataset)
    opened = len(os.listdir("/proc/self/fd")) - before
    assert opened <= len(ds.shards)
    sh = ds.shards[0]
    assert isinstance(sh["features"], np.memmap)
    assert not isinstance(sh["boxes"], np.memmap)
    with pytest.raises(ValueError):  # read-only, as the mapped arrays
        sh["boxes"][0, 0] = 1.0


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
    # The fixture's episodes hold expert triggers (else nothing below would be tested).
    assert len(idx.positives) > 0
    assert len(idx.positives) == ds.manifest["rows"]["positives"]
    want_pos, want_neg, near = set(), set(), 0
    for i, sh in enumerate(ds.shards):
        e, t, busy = np.asarray(sh["expert"][:, 0]), np.asarray(sh["time"]), sh["busy"]
        trig = t[e > 0]
        for step in range(sh.steps):
            far = trig.size == 0 or np.abs(trig - t[step]).min() >= 1.0
            if e[step] > 0:
                want_pos.add((i, step))
            elif far and not busy[step]:
                want_neg.add((i, step))
            elif not far:
                near += 1
    assert near > 0  # the margin around triggers excluded some steps
    assert {tuple(x) for x in idx.positives.tolist()} == want_pos
    assert {tuple(x) for x in idx.negatives.tolist()} == want_neg
    train = WindowSamples(ds, None, 10, balanced=True, seed=0)
    assert len(train) == 2 * len(idx.positives)
    items = {tuple(x) for x in train.items.tolist()}
    assert want_pos <= items and items - want_pos <= want_neg
    first = train.items.copy()
    train.set_epoch(1)
    assert not np.array_equal(first, train.items)  # fresh negatives each epoch
    sample = train[0]
    assert sample["trigger"] == 1.0 and sample["features"].shape == (10, ds.max_tokens, 24)
    test = WindowSamples(ds, None, 10, balanced=False)
    assert len(test) == len(idx.positives) + len(idx.negatives)
    # Packed features: the valid tokens' rows of the dense window, in the mask's row-major
    # order, as stored (float16); everything else as in the dense window.
    counts = test.token_counts()
    assert [int(test[i]["mask"].sum()) for i in range(0, len(test), 7)] == counts[::7].tolist()
    packed = WindowSamples(ds, None, 10, balanced=False, packed_features=True)
    for i in (0, len(test) // 2, len(test) - 1):
        dense, pk = test[i], packed[i]
        assert pk["features"].dtype == np.float16
        np.testing.assert_array_equal(pk["features"].astype(np.float32),
                                      dense["features"][dense["mask"].astype(bool)])
        for key in dense.keys() - {"features"}:
            np.testing.assert_array_equal(pk[key], dense[key], err_msg=key)
    tr, va = split_by_seed(ds, 0.34)
    assert set(tr).isdisjoint(va) and sorted(tr + va) == [0, 1, 2]


def test_lead_in_steps_precede_a_trigger_and_carry_its_action(dataset):
    ds = EpisodeDataset(dataset)
    assert len(sample_index(ds).lead_ins) == 0  # none unless asked for (the paper's sampling)
    idx = sample_index(ds, lead_in=1.0)
    want = set()
    for i, sh in enumerate(ds.shards):
        e, t, busy = np.asarray(sh["expert"][:, 0]), np.asarray(sh["time"]), sh["busy"]
        trig_steps = np.flatnonzero(e > 0)
        for step in range(sh.steps):
            later = trig_steps[trig_steps > step]
            if e[step] == 0 and not busy[step] and later.size and t[later[0]] - t[step] <= 1.0:
                want.add((i, step, int(later[0])))
    assert len(want) > 0
    assert {tuple(x) for x in idx.lead_ins.tolist()} == want
    plain = WindowSamples(ds, None, 10, balanced=True, seed=0)
    train = WindowSamples(ds, None, 10, balanced=True, seed=0, lead_in=1.0)
    assert len(train) == len(plain) + len(want)
    np.testing.assert_array_equal(train.items[:len(plain)], plain.items)  # the same draws
    leads = [k for k in range(len(train)) if train[k]["lead_in"] == 1.0]
    assert len(leads) == len(want)
    for k in leads[:5]:
        sample = train[k]
        shard, step = (int(v) for v in train.items[k])
        trigger_step = next(w[2] for w in want if w[:2] == (shard, step))
        assert sample["step"] == step  # its own window ...
        np.testing.assert_array_equal(sample["mask"], ds.window(shard, step, 10)["mask"])
        # ... the coming trigger's action, but neither its trigger nor its target bits.
        assert sample["action"] == ds.labels(shard, trigger_step)["action"] > 0
        assert sample["trigger"] == 0.0 and not sample["targets"].any()
    assert all(train[k]["lead_in"] == 0.0 for k in range(len(plain)))
    with pytest.raises(ValueError, match="lead_in"):
        WindowSamples(ds, None, 10, balanced=True, lead_in=-1.0)


def test_near_negatives_are_idle_steps_just_too_early_to_greet(dataset):
    ds = EpisodeDataset(dataset)
    assert len(sample_index(ds).near) == 0  # none unless asked for (the paper's sampling)
    idx = sample_index(ds, near=True)
    want = set()
    for i, sh in enumerate(ds.shards):
        e, t, busy = np.asarray(sh["expert"][:, 0]), np.asarray(sh["time"]), sh["busy"]
        trig = t[e > 0]
        for step in range(sh.steps):
            ahead = trig[trig > t[step]] - t[step]
            # 0.5 s or less before a greeting counts as on time (the event metric's window).
            if e[step] == 0 and not busy[step] and ahead.size and 0.5 < ahead[0] <= 3.0:
                want.add((i, step))
    assert len(want) > 0
    assert {tuple(x) for x in idx.near.tolist()} == want
    # Some of them lie inside the 1 s margin that keeps ordinary negatives off the triggers.
    assert want - {tuple(x) for x in idx.negatives.tolist()}
    plain = WindowSamples(ds, None, 10, balanced=True, seed=0)
    train = WindowSamples(ds, None, 10, balanced=True, seed=0, near_negatives_per_positive=1.0)
    n_pos = len(idx.positives)
    extra = min(n_pos, len(want))
    assert len(train) == len(plain) + extra
    np.testing.assert_array_equal(train.items[:len(plain)], plain.items)  # the same draws
    added = {tuple(x) for x in train.items[len(plain):].tolist()}
    assert len(added) == extra and added <= want
    for k in range(len(plain), len(train)):
        sample = train[k]  # a negative: no greeting, no target, the NULL action
        assert sample["trigger"] == 0.0 and not sample["targets"].any()
        assert sample["action"] == 0
    first = train.items[len(plain):].copy()
    train.set_epoch(1)
    if len(want) > extra:
        assert not np.array_equal(first, train.items[len(train) - extra:])  # fresh each epoch
    # Testing keeps the paper's samples: near negatives never change a test set.
    test = WindowSamples(ds, None, 10, balanced=False, near_negatives_per_positive=1.0)
    assert len(test) == n_pos + len(idx.negatives)
    with pytest.raises(ValueError, match="near_negatives_per_positive"):
        WindowSamples(ds, None, 10, balanced=True, near_negatives_per_positive=-1.0)
    with pytest.raises(ValueError, match="use one of them"):
        WindowSamples(ds, None, 10, balanced=True, lead_in=1.0, near_negatives_per_positive=1.0)


def test_parallel_workers_and_lobbies_give_the_same_shards(tmp_path, dataset):
    # The fixture ran its 3 episodes as 3 lobbies of one vector env; 2 workers split them
    # into tasks of 2 and 1; lobbies=1 runs each episode in a single env.
    for name, kwargs in (("par", {"workers": 2}), ("one", {"lobbies": 1})):
        generate(tmp_path / name, "a_lobby", episodes=3, seed=10, overrides=SMALL,
                 progress=False, **kwargs)
        for sa, sb in zip(EpisodeDataset(tmp_path / name).shards,
                          EpisodeDataset(dataset).shards):
            assert sa.meta["sha256"] == sb.meta["sha256"], name
    with pytest.raises(ValueError, match="lobbies: expected a positive number"):
        generate(tmp_path / "bad", "a_lobby", episodes=1, seed=0, lobbies=0, progress=False)


# ------------------------------------------------------------------------------------------
# jobs: a resume must be the same job; a dataset must be one job


def _interrupted(root, after=1, **kwargs):
    """Run a 3-episode job on ``root`` and interrupt it after ``after`` shards."""
    import envs.dataset as dataset_module

    real, calls = dataset_module._generate_some, []

    def crash_after(args):
        if len(calls) == after:
            raise KeyboardInterrupt
        calls.append(args)
        return real(args)

    with pytest.MonkeyPatch.context() as mp, pytest.raises(KeyboardInterrupt):
        mp.setattr(dataset_module, "_generate_some", crash_after)
        generate(root, "a_lobby", **{"episodes": 3, "seed": 10, "overrides": SMALL,
                                     "progress": False, "lobbies": 1, **kwargs})
    return root


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    return _interrupted(tmp_path_factory.mktemp("job") / "int")


def _snapshot(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_job_is_recorded_before_the_first_shard(interrupted, dataset):
    job = json.loads((interrupted / "job.json").read_text())
    assert len(job["key"]) == 64 and job["episodes"] == 3 and job["first_seed"] == 10
    assert job["config"]["sensor"]["feature_dim"] == 24 and job["policy"] == "expert"
    assert len(job["action_library"]["sha256"]) == 64
    assert not (interrupted / "manifest.json").exists()
    meta = json.loads((interrupted / "shards" / shard_name(10) / "meta.json").read_text())
    assert meta["job"] == job["key"]
    # The finished dataset records the same key in its manifest and in every shard.
    m = json.loads((dataset / "manifest.json").read_text())
    assert m["job"]["key"] == job["key"]
    assert all(EpisodeDataset(dataset).shards[i].meta["job"] == job["key"] for i in range(3))


@pytest.mark.parametrize("change, message", [
    ({"scenario": "b_lobby"}, 'config.name is "a_lobby" there, "b_lobby" here'),
    ({"seed": 0}, r"seed \(the first episode seed\) is 10 there, 0 here"),
    ({"overrides": {**SMALL, "sensor.feature_dim": 64}},
     "config.sensor.feature_dim is 24 there, 64 here"),
    ({"policy": "random"}, 'policy is "expert" there, "random" here'),
    ({"history": 4}, "history is 10 there, 4 here"),
    ({"video": True}, "video is false there, true here"),
    ({"self_memory": True}, "self_memory is false there, true here"),
    ({"library": True}, "action_library.sha256 is "),
])
def test_resume_refuses_another_job(tmp_path, interrupted, monkeypatch, change, message):
    from lobby_sim.actions import default_library

    root = tmp_path / "d"
    shutil.copytree(interrupted, root)
    before = _snapshot(root)
    if change.pop("library", False):
        # Another library's content: its identity digest differs.
        monkeypatch.setattr(default_library(), "sha256", "f" * 64)
    kwargs = {"scenario": "a_lobby", "episodes": 3, "seed": 10, "overrides": SMALL, **change}
    with pytest.raises(DatasetError, match="cannot resume a different job: " + message) as exc:
        generate(root, progress=False, resume=True, **kwargs)
    assert "\n" not in str(exc.value) and str(root) in str(exc.value)
    assert _snapshot(root) == before  # nothing written


def test_resume_compares_the_scenario_content_not_its_name(tmp_path, interrupted):
    same, other = tmp_path / "same.yaml", tmp_path / "other.yaml"
    same.write_text("base: a_lobby\nsensor: {feature_dim: 24}\nepisode: {seconds: 15.0}\n")
    other.write_text("base: a_lobby\nsensor: {feature_dim: 24}\nepisode: {seconds: 15.0}\n"
                     "arrivals: {rate_per_minute: 12}\n")
    root = tmp_path / "d"
    shutil.copytree(interrupted, root)
    with pytest.raises(DatasetError, match="config.arrivals.rate_per_minute is 6.0 there, 12.0"):
        generate(root, other, episodes=3, seed=10, progress=False, resume=True)
    m = generate(root, same, episodes=3, seed=10, progress=False, resume=True)
    assert m["generation"]["steps"] < m["rows"]["steps"]  # kept the interrupted job's shard


def test_resume_may_extend_a_job_but_not_shrink_it(tmp_path, interrupted):
    root = tmp_path / "d"
    shutil.copytree(interrupted, root)
    with pytest.raises(DatasetError, match=r"episodes=2: the job has 3 \(seeds 10..12\)"):
        generate(root, "a_lobby", episodes=2, seed=10, overrides=SMALL, progress=False,
                 resume=True)
    m = generate(root, "a_lobby", episodes=4, seed=10, overrides=SMALL, progress=False,
                 resume=True)
    assert m["seeds"] == [10, 11, 12, 13] and m["job"]["episodes"] == 4
    assert json.loads((root / "job.json").read_text())["episodes"] == 4
    assert len(EpisodeDataset(root).shards) == 4


def test_a_mixed_dataset_is_refused_on_load(tmp_path, dataset):
    other = tmp_path / "other"
    generate(other, "a_lobby", episodes=1, seed=11, progress=False,
             overrides={**SMALL, "arrivals.rate_per_minute": 12.0})
    mixed = tmp_path / "mixed"
    shutil.copytree(dataset, mixed)
    name = shard_name(11)
    shutil.rmtree(mixed / "shards" / name)
    shutil.copytree(other / "shards" / name, mixed / "shards" / name)
    m = json.loads((mixed / "manifest.json").read_text())
    m["shards"][name] = json.loads((other / "manifest.json").read_text())["shards"][name]
    (mixed / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=f"{name}/meta.json: shard of another job") as exc:
        EpisodeDataset(mixed)
    assert "\n" not in str(exc.value)
    with pytest.raises(DatasetError, match=f"{name}/meta.json: shard of another job"):
        generate(mixed, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False,
                 resume=True)


def test_a_manifest_that_misstates_the_feature_size_is_refused_on_load(tmp_path, dataset):
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["feature_dim"] = 64
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"features.npy: features of shape \(\d+, 24\), "
                                           r"expected \(tokens, 64\)"):
        EpisodeDataset(bad)


def test_datasets_without_job_keys_load_but_do_not_resume(tmp_path, dataset):
    old = tmp_path / "old"
    shutil.copytree(dataset, old)
    (old / "job.json").unlink(missing_ok=True)
    m = json.loads((old / "manifest.json").read_text())
    m.pop("job", None)
    for name, record in m["shards"].items():
        record.pop("job", None)
        meta_path = old / "shards" / name / "meta.json"
        meta = json.loads(meta_path.read_text())
        meta.pop("job", None)
        meta_path.write_text(json.dumps(meta))
    (old / "manifest.json").write_text(json.dumps(m))
    assert EpisodeDataset(old).seeds == [10, 11, 12]
    with pytest.raises(DatasetError, match="cannot resume: no job record"):
        generate(old, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False,
                 resume=True)


# ------------------------------------------------------------------------------------------
# empty and truncated files: one line naming the file


def _truncations(shard):
    header = (shard / "boxes.npy").read_bytes()[:40]
    meta = (shard / "meta.json").read_text()
    return [
        ("features.npy", b""),
        ("boxes.npy", header),  # the header cut short
        ("expert.npy", (shard / "expert.npy").read_bytes()[:200]),  # the data cut short
        ("meta.json", b""),
        ("meta.json", meta[: len(meta) // 2].encode()),
        ("meta.json", b"[1, 2]"),
        ("meta.json", json.dumps({k: v for k, v in json.loads(meta).items()
                                  if k != "steps"}).encode()),
    ]


def test_empty_and_truncated_shard_files_are_one_line_errors(tmp_path, dataset):
    shard = dataset / "shards" / shard_name(11)
    for i, (name, data) in enumerate(_truncations(shard)):
        bad = tmp_path / f"bad{i}"
        shutil.copytree(dataset, bad)
        (bad / "shards" / shard_name(11) / name).write_bytes(data)
        for verify in (True, False):
            try:
                EpisodeDataset(bad, verify=verify)
            except DatasetError as exc:
                msg = str(exc)
            except Exception as exc:  # noqa: BLE001  (the bug: a bare traceback)
                pytest.fail(f"{name} cut to {len(data)} bytes: {type(exc).__name__}: {exc}")
            else:
                pytest.fail(f"{name} cut to {len(data)} bytes: loaded")
            assert f"{shard_name(11)}/{name}" in msg and "\n" not in msg, msg
    (tmp_path / "bad0" / "manifest.json").write_bytes(b"")
    with pytest.raises(DatasetError, match="manifest.json: empty manifest"):
        EpisodeDataset(tmp_path / "bad0")


def test_resume_makes_empty_and_truncated_shards_again(tmp_path, dataset):
    shard = dataset / "shards" / shard_name(11)
    for i, (name, data) in enumerate(_truncations(shard)):
        root = tmp_path / f"r{i}"
        shutil.copytree(dataset, root)
        (root / "shards" / shard_name(11) / name).write_bytes(data)
        m = generate(root, "a_lobby", episodes=3, seed=10, overrides=SMALL, progress=False,
                     resume=True)
        assert list(m["generation"]["remade"]) == [shard_name(11)], name
        assert m["generation"]["steps"] == EpisodeDataset(dataset).shards[1].steps
        for sa, sb in zip(EpisodeDataset(root).shards, EpisodeDataset(dataset).shards):
            assert sa.meta["sha256"] == sb.meta["sha256"]


# ------------------------------------------------------------------------------------------
# self-memory datasets (env v1): the robot's own interaction state


@pytest.fixture(scope="module")
def memory_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "mem"
    # Seeds 3 and 4: the expert greets within the 15 s, so the arrays are not all zeros.
    generate(root, "a_lobby", episodes=2, seed=3, overrides=SMALL, progress=False,
             self_memory=True)
    return root


def test_self_memory_round_trips_what_the_env_observed(memory_dataset):
    ds = EpisodeDataset(memory_dataset)
    assert ds.self_memory
    env = gym.make("LobbyGreeting-v1", overrides=SMALL).unwrapped
    recognised = 0
    for shard, seed in enumerate(ds.seeds):
        obs, info = env.reset(seed=seed)
        step, trunc = 0, False
        while True:
            w = ds.window(shard, step, 10)
            assert w["addressed"].dtype == w["robot"].dtype == np.float32
            for k in ("addressed", "robot"):  # stored as float16
                np.testing.assert_allclose(w[k], obs[k], rtol=1e-3, atol=1e-3,
                                           err_msg=f"{k} at step {step}")
            f = ds.frame(shard, step)
            np.testing.assert_allclose(f["addressed"], obs["addressed"][-1], atol=1e-3)
            np.testing.assert_allclose(f["robot"], obs["robot"][-1], atol=1e-3)
            recognised += int((obs["addressed"][-1, :, 1] > 0).sum())
            if trunc:
                break
            obs, _, _, trunc, info = env.step(info["expert_action"])
            step += 1
        assert step + 1 == ds.shards[shard].steps
    assert recognised > 50, "the expert's own greetings are in the data"
    sample = WindowSamples(ds, None, 10, balanced=False)[0]
    assert sample["addressed"].shape == (10, ds.max_tokens, 2) and sample["robot"].shape == (
        10, 2)


def test_self_memory_is_recorded_and_old_datasets_have_none(memory_dataset, dataset):
    m = json.loads((memory_dataset / "manifest.json").read_text())
    assert m["self_memory"] is True and m["env_id"] == "LobbyGreeting-v1"
    assert m["job"]["self_memory"] is True and "self_memory" in m["job"]["config"]
    sh = EpisodeDataset(memory_dataset).shards[0]
    assert sh["addressed"].dtype == sh["robot"].dtype == np.float16
    assert sh["addressed"].shape == (sh["features"].shape[0], 2)
    assert {"addressed", "robot"} <= set(sh.meta["sha256"])
    # Without it: no arrays, no keys, and the job record is as before the memory existed.
    old = EpisodeDataset(dataset)
    assert not old.self_memory and "addressed" not in old.window(0, 5, 10)
    job = json.loads((dataset / "job.json").read_text())
    assert "self_memory" not in job and "self_memory" not in job["config"]


def test_resume_refuses_a_dataset_of_the_other_kind(tmp_path, memory_dataset):
    root = tmp_path / "d"
    shutil.copytree(memory_dataset, root)
    with pytest.raises(DatasetError, match="cannot resume a different job: self_memory is true"
                                           " there, false here"):
        generate(root, "a_lobby", episodes=2, seed=3, overrides=SMALL, progress=False,
                 resume=True)
    m = generate(root, "a_lobby", episodes=2, seed=3, overrides=SMALL, progress=False,
                 resume=True, self_memory=True)
    assert m["generation"]["steps"] == 0  # the same job: nothing to make


def test_self_memory_files_come_in_pairs(tmp_path, memory_dataset):
    bad = tmp_path / "bad"
    shutil.copytree(memory_dataset, bad)
    meta_path = bad / "shards" / shard_name(3) / "meta.json"
    meta = json.loads(meta_path.read_text())
    del meta["sha256"]["robot"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="a checksum of addressed.npy but none of robot.npy"):
        EpisodeDataset(bad, verify=False)


# ------------------------------------------------------------------------------------------
# privileged datasets (issue #20's ceiling): the same episodes, ground-truth state as features


@pytest.fixture(scope="module")
def privileged_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "priv"
    generate(root, "a_lobby", episodes=2, seed=3, overrides=SMALL, progress=False,
             self_memory=True, features="privileged")
    return root


def test_privileged_dataset_holds_the_same_episodes_with_state_features(
        privileged_dataset, memory_dataset):
    from lobby_sim.privileged import PRIVILEGED_DIM

    priv, tok = EpisodeDataset(privileged_dataset), EpisodeDataset(memory_dataset)
    assert priv.features_kind == "privileged" and tok.features_kind == "tokens"
    assert priv.feature_dim == PRIVILEGED_DIM and tok.feature_dim == SMALL["sensor.feature_dim"]
    for a, b in zip(priv.shards, tok.shards):
        for k in ("boxes", "classes", "person_ids", "expert", "acted", "addressed", "robot"):
            assert np.array_equal(a[k], b[k]), k
        assert a["features"].shape == (b["features"].shape[0], PRIVILEGED_DIM)
    w = priv.window(0, 30, 10)
    assert w["features"].shape == (10, priv.max_tokens, PRIVILEGED_DIM)
    # Clutter (false positives) carries nothing; real persons carry their state.
    sh = priv.shards[0]
    fp = np.asarray(sh["false_pos"])
    assert fp.any() and not np.asarray(sh["features"])[fp].any()
    person = np.asarray(sh["person_ids"]) >= 0
    assert (np.asarray(sh["features"])[person, 14] == 1).all()


def test_resume_refuses_privileged_into_a_token_dataset(tmp_path, memory_dataset):
    root = tmp_path / "d"
    shutil.copytree(memory_dataset, root)
    with pytest.raises(DatasetError, match="cannot resume a different job: features"):
        generate(root, "a_lobby", episodes=2, seed=3, overrides=SMALL, progress=False,
                 resume=True, self_memory=True, features="privileged")
    with pytest.raises(ValueError, match="features: expected one of"):
        generate(tmp_path / "e", "a_lobby", episodes=1, seed=3, features="pixels")
