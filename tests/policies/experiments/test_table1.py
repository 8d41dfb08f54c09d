"""Table I's rows pick their datasets: the ceiling trains and tests on privileged state."""

from __future__ import annotations

import json

import pytest

from envs.dataset import EpisodeDataset
from lobby_sim.privileged import PRIVILEGED_DIM
from policies.experiments.table1 import (
    METHODS,
    SCALES,
    SLOW_METHODS,
    default_methods,
    feature_kinds,
    run_table1,
    stage_count,
)

CEILING = "ceiling: privileged state"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_each_kind_of_data_is_made_only_when_a_row_needs_it():
    # By default the slow ceiling row, and so its privileged datasets, are left out.
    assert feature_kinds() == ["tokens"]
    assert feature_kinds(slow_rows=True) == ["tokens", "privileged"]
    assert feature_kinds(["TFVT-HRI"], video=False) == ["tokens"]
    assert feature_kinds([CEILING], video=False) == ["privileged"]
    assert feature_kinds([CEILING], video=True) == ["tokens", "privileged"]
    # 4 datasets per kind, one stage per method, one for the video baseline.
    assert stage_count() == 4 + len(METHODS) - len(SLOW_METHODS) + 1
    assert stage_count(slow_rows=True) == 8 + len(METHODS) + 1
    assert stage_count([CEILING], video=False) == 4 + 1


def test_the_default_rows_are_all_but_the_slow_ones_in_the_tables_order():
    assert CEILING in SLOW_METHODS
    assert default_methods() == [m for m in METHODS if m not in SLOW_METHODS]
    assert default_methods(slow_rows=True) == list(METHODS)
    # small's video clip, chosen on validation once, is a candidate of the choice.
    from policies.experiments.video_rows import CLIP_CANDIDATES
    assert SCALES["small"].video_clip in CLIP_CANDIDATES


def test_the_ceiling_row_trains_and_tests_on_privileged_state(tmp_path):
    stages: list[str] = []
    r = run_table1(tmp_path, "micro", methods=[CEILING], video=False, on_stage=stages.append)
    assert len(stages) == stage_count([CEILING], video=False)
    assert (CEILING, "trigger_only") in r["rows"] and (CEILING, "actor_only") in r["rows"]
    assert f"| {CEILING} | trigger_only |" in r["text"]
    made = sorted(p.name for p in (tmp_path / "data").iterdir())
    assert made == ["a_lobby_test_privileged", "a_lobby_train_privileged",
                    "b_lobby_test_privileged", "b_lobby_train_privileged"]
    ds = EpisodeDataset(tmp_path / "data" / "a_lobby_train_privileged")
    assert ds.features_kind == "privileged" and ds.feature_dim == PRIVILEGED_DIM
    run = next((tmp_path / "runs").iterdir())
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["model_config"]["feature_dim"] == PRIVILEGED_DIM


def test_datasets_or_runs_made_at_other_settings_are_refused_first(tmp_path, monkeypatch):
    from dataclasses import replace

    micro = SCALES["micro"]
    run_table1(tmp_path, "micro", methods=["single-frame TFVT"], video=False)
    made = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(ValueError, match=r"run 'single-frame_TFVT' has seed 0, "
                                         r"this command asks for 1; use a new --out"):
        run_table1(tmp_path, "micro", methods=["single-frame TFVT"], video=False, seed=1)
    with pytest.raises(ValueError, match=r"dataset 'a_lobby_train' has video False, this "
                                         r"command asks for True; use a new --out"):
        run_table1(tmp_path, "micro", methods=["single-frame TFVT"], video=True)
    monkeypatch.setitem(SCALES, "micro", replace(micro, epochs=2))
    with pytest.raises(ValueError, match=r"run 'single-frame_TFVT' has epochs 1, "
                                         r"this command asks for 2; use a new --out"):
        run_table1(tmp_path, "micro", methods=["single-frame TFVT", CEILING], video=False)
    monkeypatch.setitem(SCALES, "micro", replace(micro, lr_schedule="cosine"))
    with pytest.raises(ValueError, match=r"run 'single-frame_TFVT' has lr_schedule constant, "
                                         r"this command asks for cosine; use a new --out"):
        run_table1(tmp_path, "micro", methods=["single-frame TFVT"], video=False)
    monkeypatch.setitem(SCALES, "micro", replace(micro, train_episodes=4))
    with pytest.raises(ValueError, match=r"dataset 'a_lobby_train' has episodes 3, this command "
                                         r"asks for 4; use a new --out"):
        run_table1(tmp_path, "micro", methods=["single-frame TFVT"], video=False)
    assert sorted(p.name for p in tmp_path.rglob("*")) == made  # nothing made or changed


def test_a_video_run_of_other_epochs_is_refused_and_an_interrupted_one_trained_again(
        tmp_path, monkeypatch):
    from dataclasses import replace

    micro = SCALES["micro"]
    run_table1(tmp_path, "micro", methods=[], video=True)  # the video baseline only
    video = tmp_path / "runs" / "video_a_lobby"
    assert json.loads((video / "video_baseline_config.json").read_text())["epochs"] == 1
    made = sorted(p.name for p in tmp_path.rglob("*"))
    monkeypatch.setitem(SCALES, "micro", replace(micro, video_epochs=2))
    with pytest.raises(ValueError, match=r"run 'video_a_lobby' has epochs 1, this command asks "
                                         r"for 2; use a new --out"):
        run_table1(tmp_path, "micro", methods=[], video=True)
    assert sorted(p.name for p in tmp_path.rglob("*")) == made
    # Stopped before its one epoch was recorded (best.pt is there from the first epoch on):
    # not finished, so not reused as it is, and not refused; trained again.
    monkeypatch.setitem(SCALES, "micro", micro)
    (video / "history.json").write_text("[]")
    run_table1(tmp_path, "micro", methods=[], video=True)
    assert len(json.loads((video / "history.json").read_text())) == 1


def test_an_unknown_method_is_named():
    with pytest.raises(ValueError, match=r"--methods: unknown \['TFVT'\]"):
        run_table1("unused", "micro", methods=["TFVT"])


def test_a_ceiling_run_cannot_act_in_the_env(tmp_path):
    from envs.dataset import generate
    from policies.eval.agents import load_run_model
    from policies.train.run_manifest import RunError
    from policies.train.runs import train_run

    data = tmp_path / "priv"
    generate(data, "a_lobby", 3, 0, overrides={"episode.seconds": 10.0}, progress=False,
             self_memory=True, features="privileged")
    run = tmp_path / "run"
    train_run([data], run, epochs=1, progress=False)
    assert json.loads((run / "manifest.json").read_text())["features"] == "privileged"
    with pytest.raises(RunError, match="trained on privileged ground-truth state"):
        load_run_model(run)
