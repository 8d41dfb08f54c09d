"""Run folders (refused, overwritten, marked incomplete), PPO's step count, manifests."""

from __future__ import annotations

import importlib
import json
import shutil

import pytest

from policies.cli.main import main

runs = importlib.import_module("policies.train.runs")

SMALL = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=20"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A tiny dataset and a finished train-bc run on it (shared: copy before changing)."""
    root = tmp_path_factory.mktemp("cli_runs")
    data, run = root / "data", root / "run"
    assert main(["generate", "--episodes", "2", "--out", str(data), *SMALL]) == 0
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8"]) == 0
    return data, run


def _copy(run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


# ------------------------------------------------------------------------------------------
# train-bc --out: refused, overwritten, incomplete


def test_train_bc_lr_schedule_reaches_the_run_and_offers_every_schedule(made, tmp_path):
    from policies.cli.main import build_parser
    from policies.train.bc import LR_SCHEDULES

    data, _ = made
    run = tmp_path / "cosine"
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8", "--lr", "6e-4", "--lr-schedule", "cosine"]) == 0
    bc = json.loads((run / "manifest.json").read_text())["bc_config"]
    assert (bc["lr"], bc["lr_schedule"]) == (6e-4, "cosine")
    sub = next(a for a in build_parser()._actions if hasattr(a, "choices") and
               isinstance(a.choices, dict)).choices["train-bc"]
    option = next(a for a in sub._actions if "--lr-schedule" in a.option_strings)
    assert tuple(option.choices) == LR_SCHEDULES


@pytest.mark.parametrize("option, value, key", [("--lead-in", "1.0", "lead_in_s"),
                                                ("--near-negatives", "1",
                                                 "near_negatives_per_positive")])
def test_train_bc_extra_training_samples_are_trained_and_recorded(made, tmp_path, capsys,
                                                                  option, value, key):
    data, _ = made
    # Split seed 3 trains on the episode whose greetings come while the robot is idle.
    runs = {}
    for name, extra in (("plain", []), ("extra", [option, value])):
        assert main(["train-bc", "--data", str(data), "--out", str(tmp_path / name), "--epochs",
                     "1", "--batch-size", "8", "--seed", "3", *extra]) == 0
        runs[name] = json.loads((tmp_path / name / "manifest.json").read_text())
    plain, made_with = runs["plain"], runs["extra"]
    assert (plain[key], made_with[key]) == (0.0, float(value))
    # The same decisions plus steps before the expert's greetings (lead-ins: how to greet;
    # near negatives: not yet); validation unchanged.
    assert made_with["train_samples_per_epoch"] > plain["train_samples_per_epoch"]
    assert made_with["val_samples"] == plain["val_samples"]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["train-bc", "--data", str(data), "--out", str(tmp_path / "bad"), option, "-1"])
    assert f"argument {option}: expected a finite number >= 0, got -1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_train_bc_refuses_lead_in_with_near_negatives(made, tmp_path, capsys):
    data, _ = made
    assert main(["train-bc", "--data", str(data), "--out", str(tmp_path / "both"),
                 "--near-negatives", "1", "--lead-in", "1"]) == 2
    err = _one_line(capsys)
    assert "--near-negatives" in err and "--lead-in" in err
    assert not (tmp_path / "both").exists()


def test_train_bc_refuses_an_existing_run_folder(made, tmp_path, capsys):
    data, run = made
    run = _copy(run, tmp_path)
    (run / "eval_old_test.md").write_text("the old model's report\n")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    capsys.readouterr()
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8"]) == 2
    err = _one_line(capsys)
    assert str(run) in err and "--resume" in err and "--overwrite" in err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_train_bc_overwrite_clears_the_old_runs_outputs(made, tmp_path):
    data, run = made
    run = _copy(run, tmp_path)
    for stale in ("eval_old_test.md", "eval_old_test.json", "pr_old_test.png"):
        (run / stale).write_text("stale\n")
    (run / "dagger_0").mkdir()
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8", "--overwrite"]) == 0
    names = {p.name for p in run.iterdir()}
    assert not {"eval_old_test.md", "eval_old_test.json", "pr_old_test.png", "dagger_0"} & names
    assert {"manifest.json", "best.pt", "last.pt"} <= names and "INCOMPLETE" not in names


def test_overwrite_never_clears_a_folder_that_is_not_a_run(made, tmp_path, capsys):
    data, _ = made
    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "thesis.tex").write_text("precious\n")
    assert main(["train-bc", "--data", str(data), "--out", str(folder), "--epochs", "1",
                 "--overwrite"]) == 2
    assert "not a run" in _one_line(capsys)
    assert (folder / "thesis.tex").read_text() == "precious\n"


def test_a_crashed_run_is_marked_incomplete_refused_by_loaders_and_resumable(
        made, tmp_path, monkeypatch, capsys):
    data, _ = made
    run = tmp_path / "run"
    real = runs.train_bc

    def crash_after_training(*args, **kwargs):
        real(*args, **kwargs)  # best.pt, last.pt, history.json are there ...
        raise RuntimeError("killed before the manifest")

    monkeypatch.setattr(runs, "train_bc", crash_after_training)
    argv = ["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
            "--batch-size", "8"]
    with pytest.raises(RuntimeError):
        main(argv)
    monkeypatch.undo()
    assert (run / "best.pt").is_file() and (run / "INCOMPLETE").is_file()
    assert not (run / "manifest.json").exists()
    from policies.eval.agents import load_run_model
    from policies.train.run_manifest import RunError

    with pytest.raises(RunError, match="incomplete run"):
        load_run_model(run)
    capsys.readouterr()
    for cmd in (["evaluate", "--run", str(run), "--data", str(data)],
                ["evaluate-online", "--policy", str(run), "--episodes", "1", *SMALL],
                ["visualize", "--policy", str(run), "--seconds", "1",
                 "--out", str(tmp_path / "x.rrd")],
                ["finetune", "--run", str(run), "--steps", "8", "--envs", "1",
                 "--out", str(tmp_path / "ft")]):
        assert main(cmd) == 2, cmd
        err = _one_line(capsys)
        assert "incomplete run" in err and "--resume" in err, err
    assert not (tmp_path / "ft").exists() and not (tmp_path / "x.rrd").exists()
    # Without --resume the folder is refused; with it the run finishes and is complete.
    assert main(argv) == 2
    assert main(argv + ["--resume"]) == 0
    assert (run / "manifest.json").is_file() and not (run / "INCOMPLETE").exists()
    load_run_model(run)


# ------------------------------------------------------------------------------------------
# finetune: PPO runs whole rollouts


def test_finetune_says_how_it_rounds_the_steps_before_starting_and_records_both(
        made, tmp_path, capsys):
    _, run = made
    out = tmp_path / "ft"
    capsys.readouterr()
    assert main(["finetune", "--run", str(run), "--steps", "20", "--envs", "1",
                 "--n-steps", "64", "--batch-size", "32", "--epochs", "2", "--out", str(out),
                 *SMALL]) == 0
    captured = capsys.readouterr()
    notes = [line for line in captured.err.splitlines() if "rounds up" in line]
    assert len(notes) == 1
    assert "--steps 20 rounds up to 64" in notes[0] and "--n-steps 64 x --envs 1" in notes[0]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["steps_requested"] == 20 and manifest["steps"] == 64
    assert manifest["ppo"]["batch_size"] == 32 and manifest["ppo"]["n_epochs"] == 2
    assert "64 steps" in captured.out
    # Asked for a whole number of rollouts: nothing to say.
    from policies.train.finetune import planned_steps

    assert planned_steps(256, 256, 2) == 512 and planned_steps(512, 256, 2) == 512
    assert planned_steps(96, 32, 1, done=64) == 96 and planned_steps(97, 32, 1, done=64) == 128


# ------------------------------------------------------------------------------------------
# manifests of visualize and evaluate-online


def _check_provenance(manifest, command_word):
    assert manifest["command"].startswith(f"lobby-sim {command_word} ")
    assert manifest["lobby_sim_version"] and manifest["torch_version"]
    assert manifest["created"] and manifest["python_version"]


def test_visualize_writes_a_manifest_beside_the_recording(tmp_path, capsys):
    rrd = tmp_path / "rec" / "lobby.rrd"
    assert main(["visualize", "--policy", "reactive", "--seconds", "2", "--seed", "3",
                 "--out", str(rrd), *SMALL]) == 0
    path = tmp_path / "rec" / "lobby.manifest.json"
    assert rrd.is_file() and path.is_file()
    manifest = json.loads(path.read_text())
    _check_provenance(manifest, "visualize")
    assert manifest["kind"] == "recording" and manifest["policy"] == "reactive"
    assert manifest["scenario"] == "a_lobby" and manifest["seed"] == 3
    assert manifest["overrides"]["sensor.feature_dim"] == 16 and manifest["steps"] == 8
    assert str(path) in capsys.readouterr().out
    # The viewer opens on the lobby, the camera and the model's curves (the blueprint's views).
    from lobby_sim.viz.rerun_logger import recorded_views

    kinds = {v["origin"]: v["kind"] for v in recorded_views(rrd)}
    assert kinds["/world"] == "2D" and kinds["/camera"] == "2D"
    assert kinds["/model"] == "TimeSeries"


def test_evaluate_online_writes_a_manifest(made, tmp_path):
    _, run = made
    out = tmp_path / "online"
    assert main(["evaluate-online", "--policy", "reactive", str(run), "--episodes", "2",
                 "--seed", "11", "--out", str(out), *SMALL]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    _check_provenance(manifest, "evaluate-online")
    assert manifest["kind"] == "online" and manifest["seeds"] == [11, 12]
    assert manifest["scenario"] == "a_lobby" and manifest["episodes"] == 2
    assert [p["name"] for p in manifest["policies"]] == ["reactive", str(run)]
    assert manifest["policies"][1]["run"] == str(run.resolve())
    assert {"online.md", "online.json", "online.png"} <= {p.name for p in out.iterdir()}
