"""Offline evaluation: the operating threshold is chosen per lobby, on validation episodes."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from envs.dataset import EpisodeDataset, generate, sample_index
from lobby_sim.actions import ActionLibrary, default_library
from policies.model.tfvt import TFVT
from policies.train.runs import train_run
from policies.train.validation import (
    operating_threshold,
    score_steps,
    validation_threshold,
)

SMALL = {"sensor.feature_dim": 16, "episode.seconds": 30.0}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run trained from ``root`` on relative paths, as ``train-bc --data a_lobby`` would be."""
    root = tmp_path_factory.mktemp("offline")
    dirs = []
    for lobby, seed in (("a_lobby", 0), ("b_lobby", 100)):
        d = root / lobby
        generate(d, lobby, 5, seed, overrides=SMALL, progress=False)
        dirs.append(d)
    cwd = os.getcwd()
    os.chdir(root)
    try:
        train_run(["a_lobby", "b_lobby"], "run", epochs=1, batch_size=8, val_fraction=0.4,
                  progress=False)
    finally:
        os.chdir(cwd)
    return root / "run", dirs


def _val_seeds(out, lobby):
    manifest = json.loads((out / "manifest.json").read_text())
    (split,) = [s for s in manifest["splits"] if s["data"]["scenario"] == lobby]
    return split["val_seeds"]


def _fake_scorer(out, dirs, trigger_score):
    """A score_steps stand-in: ``trigger_score(lobby, shard, steps, expert)`` at validation shards.

    Training shards score their triggers 0 and everything else 1, so a threshold chosen with
    any of their steps would differ from the one the validation steps give.
    """
    val = {d.name: set(_val_seeds(out, d.name)) for d in dirs}

    def score(model, ds, shards, **kwargs):
        items, trig = [], []
        for i in shards:
            sh = ds.shards[i]
            expert = np.asarray(sh["expert"][:, 0]) > 0
            if sh.seed in val[ds.manifest["scenario"]]:
                s = trigger_score(ds.manifest["scenario"], i, sh.steps, expert)
            else:
                s = np.where(expert, 0.0, 1.0)
            items += [(i, k) for k in range(sh.steps)]
            trig.append(s)
        trig = np.concatenate(trig)
        # The actor's score (1 - p(NULL)) ranks the same steps at half the trigger's level.
        return {"items": np.asarray(items, np.int64), "trigger": trig, "actor": trig / 2}

    return score


def test_threshold_is_chosen_on_the_same_lobbys_validation_episodes(run, monkeypatch):
    from policies.train import validation

    out, dirs = run
    # Each lobby's validation triggers score its own level, everything else 0.1: the max-F1
    # threshold (precision and recall 1) is that level; over both lobbies, the lower one.
    level = {"a_lobby": 0.8, "b_lobby": 0.3}
    monkeypatch.setattr(validation, "score_steps", _fake_scorer(
        out, dirs, lambda lobby, i, n, expert: np.where(expert, level[lobby], 0.1)))
    assert validation_threshold(None, out, "a_lobby") == pytest.approx(0.8)
    assert validation_threshold(None, out, "b_lobby") == pytest.approx(0.3)
    assert validation_threshold(None, out) == pytest.approx(0.3)
    # A lobby without validation episodes of its own uses all of them, and says so.
    assert validation_threshold(None, out, "elsewhere") == pytest.approx(0.3)
    assert "none of elsewhere" in validation.threshold_source(out, "elsewhere")
    assert validation.threshold_source(out, "a_lobby") == "the validation episodes of a_lobby"
    # The calibrated actor-only mode's threshold is chosen the same way on 1 - p(NULL).
    assert validation_threshold(None, out, "a_lobby", score="actor") == pytest.approx(0.4)
    with pytest.raises(ValueError, match="score"):
        validation_threshold(None, out, "a_lobby", score="target")


def test_threshold_is_the_brute_force_max_f1_of_the_validation_samples(run, monkeypatch):
    from policies.train import validation

    out, dirs = run
    rng = np.random.default_rng(0)
    given = {}

    def noisy(lobby, i, n, expert):
        given[i] = np.round(np.where(expert, rng.uniform(0.3, 1.0, n), rng.uniform(0, 0.7, n)),
                            3)
        return given[i]

    monkeypatch.setattr(validation, "score_steps", _fake_scorer(out, dirs, noisy))
    got = validation_threshold(None, out, "a_lobby")
    # Brute force over every score as a candidate: F1 of ``score >= t`` counted directly on the
    # paper's samples (expert triggers; negatives away from them), highest t among equal F1s.
    ds = EpisodeDataset(dirs[0], verify=False)
    shards = [ds.seeds.index(s) for s in _val_seeds(out, "a_lobby")]
    idx = sample_index(ds, shards)
    pos = np.array([given[i][k] for i, k in idx.positives])
    neg = np.array([given[i][k] for i, k in idx.negatives])
    assert len(pos) > 2 and len(neg) > 10
    best_f1, best_t = -1.0, None
    for t in sorted(set(pos) | set(neg)):
        tp, fp = int((pos >= t).sum()), int((neg >= t).sum())
        f1 = 2 * tp / (2 * tp + fp + (len(pos) - tp))
        if f1 >= best_f1:
            best_f1, best_t = f1, t
    assert got == pytest.approx(best_t)
    assert 0.3 < got < 1.0  # not a degenerate answer


def test_a_moved_run_finds_its_validation_data_from_any_directory(run, tmp_path, monkeypatch):
    from policies.train.run_manifest import open_data

    out, dirs = run
    model = TFVT.from_checkpoint(out / "best.pt").eval()
    want = {lobby: validation_threshold(model, out, lobby) for lobby in ("a_lobby", "b_lobby")}
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    # Moved alone, beside a different dataset of the same name: the absolute path is used.
    alone = tmp_path / "alone"
    shutil.copytree(out, alone / "run")
    shutil.copytree(dirs[1], alone / "a_lobby")
    (alone / "run" / "val_threshold.json").unlink(missing_ok=True)
    # Moved together with its data: the path relative to the run folder is used.
    together = tmp_path / "together"
    for d in (out, *dirs):
        shutil.copytree(d, together / d.name)
    (together / "run" / "val_threshold.json").unlink(missing_ok=True)
    manifest = json.loads((out / "manifest.json").read_text())
    record = next(s["data"] for s in manifest["splits"] if s["data"]["scenario"] == "a_lobby")
    assert record["path"] == "../a_lobby"
    assert open_data(together / "run", record).root == together / "run" / "../a_lobby"
    assert open_data(alone / "run", record).root.resolve() == dirs[0].resolve()
    for moved in (alone / "run", together / "run"):
        for lobby, h in want.items():
            assert validation_threshold(model, moved, lobby) == pytest.approx(h)
            assert operating_threshold(moved, lobby) == pytest.approx(h)


def test_a_run_whose_validation_data_is_gone_is_a_one_line_error(run, tmp_path):
    from policies.eval.agents import run_threshold
    from policies.train.run_manifest import RunError

    out, dirs = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "val_threshold.json").unlink(missing_ok=True)
    away = dirs[0].with_name("a_lobby.away")
    dirs[0].rename(away)
    try:
        for call in (lambda: operating_threshold(copy, "a_lobby"),
                     lambda: run_threshold(copy, "a_lobby")):
            with pytest.raises(RunError) as err:
                call()
            msg = str(err.value)
            assert len(msg.splitlines()) == 1
            assert f"validation data {dirs[0].resolve()} not found" in msg
            assert str(copy / "manifest.json") in msg
    finally:
        away.rename(dirs[0])


def test_a_run_without_validation_episodes_has_no_threshold(run, tmp_path):
    from policies.train.run_manifest import RunError

    out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "val_threshold.json").unlink(missing_ok=True)
    manifest = json.loads((copy / "manifest.json").read_text())
    for split in manifest["splits"]:
        split["val_seeds"] = []
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(RunError, match="no validation episodes"):
        operating_threshold(copy, "a_lobby")


def test_the_run_records_its_action_library(run):
    from policies.train.run_manifest import run_library

    out, _ = run
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["action_library"]["sha256"] == default_library().sha256
    assert run_library(out) is default_library()


def test_a_policy_refuses_an_env_with_another_library_of_the_same_size(run):
    import gymnasium as gym

    import envs  # noqa: F401
    from policies.eval.agents import make_policy
    from policies.train.run_manifest import RunError

    out, _ = run
    lib = default_library()
    reversed_actions = [lib.actions[0]] + [dataclasses.replace(a, id=i)
                                          for i, a in enumerate(lib.actions[:0:-1], 1)]
    emb = np.concatenate([lib.text_embeddings[:1], lib.text_embeddings[:0:-1]])
    same_size = ActionLibrary(reversed_actions, emb, version=lib.version)
    assert len(same_size) == len(lib)
    env = gym.make("LobbyGreeting-v0", overrides=SMALL, actions=same_size).unwrapped
    with pytest.raises(RunError, match="is not the run's"):
        make_policy(str(out), env, 0, threshold=0.5)


def _batches(ds, shards, history, batch_size):
    from torch.utils.data import DataLoader

    from policies.train.bc import collate
    from policies.train.validation import AllSteps

    return DataLoader(AllSteps(ds, shards, history), batch_size=batch_size, shuffle=False,
                      collate_fn=collate)


def test_score_steps_samples_the_actions_decide_samples(run):
    import torch

    from policies.model.inference import decide, run_model

    out, dirs = run
    model = TFVT.from_checkpoint(out / "best.pt").eval()
    ds = EpisodeDataset(dirs[0], verify=False)
    shards = list(range(len(ds.shards)))
    scores = score_steps(model, ds, shards, batch_size=32)  # default: a generator seeded 0
    gen = torch.Generator().manual_seed(0)
    got_pick, got_best, present = [], [], []
    for batch in _batches(ds, shards, model.config.history, 32):
        # actor_only: the action is the actor's top-k pick unless nobody is there to greet.
        got_pick.append(decide(model, batch, mode="actor_only", generator=gen)[:, 0])
        # trigger_only, greedy, H = 0: the action every trigger takes, never NULL.
        got_best.append(decide(model, batch, mode="trigger_only", threshold=0.0, greedy=True)[:, 0])
        present.append(run_model(model, batch).target_mask.any(1).numpy())
    got_pick, got_best, present = map(np.concatenate, (got_pick, got_best, present))
    assert present.sum() > 20 and len(set(scores["actor_pick"][present].tolist())) > 3
    np.testing.assert_array_equal(got_pick, np.where(present, scores["actor_pick"], 0))
    assert (scores["argmax_action"] > 0).all()
    np.testing.assert_array_equal(got_best, np.where(present, scores["argmax_action"], 0))


def test_argmax_action_never_means_null():
    import torch

    from policies.model.inference import argmax_action, sample_top_k

    logits = torch.tensor([[5.0, 1.0, 3.0, 2.0], [0.0, 4.0, 1.0, -1.0]])
    np.testing.assert_array_equal(argmax_action(logits).numpy(), [2, 1])
    # Top-k sampling keeps NULL as a choice; u = 0 takes the most probable, NULL in row 0.
    np.testing.assert_array_equal(sample_top_k(logits, 2, torch.zeros(2)).numpy(), [0, 1])
