"""The command line: the front door's commands, and one-line errors on bad input."""

from __future__ import annotations

import json

import pytest

from policies.cli.main import main


def test_simulate_prints_a_summary_table(capsys):
    assert main(["simulate", "--scenario", "a_lobby", "--seconds", "400", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "| intention | visitors |" in out
    assert "passing" in out and "mean walking speed" in out


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--scenario", "nope"], "scenario 'nope'"),
    (["simulate", "--seconds", "-1"], "--seconds"),
    (["simulate", "--set", "sensor.light=7"], "sensor.light"),
    (["generate", "--episodes", "0", "--out", "x"], "--episodes"),
    (["generate", "--episodes", "2", "--lobbies", "0", "--out", "x"], "--lobbies"),
    (["evaluate", "--run", "/nonexistent", "--data", "/nonexistent"], "manifest.json"),
    (["simulate", "--scenario", "/nonexistent/lobby.yaml"], "/nonexistent/lobby.yaml"),
    (["train-bc", "--data", "/nonexistent", "--out", "/nonexistent/run"], "manifest.json"),
    (["evaluate-online", "--policy", "/nonexistent/run"], "/nonexistent/run"),
    (["finetune", "--run", "R", "--steps", "8", "--out", "F", "--keep-checkpoints", "-1"],
     "--keep-checkpoints"),
    (["finetune", "--run", "R", "--steps", "8", "--out", "F", "--batch-size", "0"],
     "--batch-size"),
    (["finetune", "--run", "R", "--steps", "8", "--out", "F", "--kl-coef", "0.1",
      "--kl-coef-min", "0.2"], "--kl-coef-min"),
    (["evaluate-online", "--policy", "reactive", "--workers", "0"], "--workers"),
    (["evaluate-online", "--policy", "reactive", "--category-confidence", "1.5"],
     "--category-confidence"),
])
def test_bad_input_exits_2_with_one_line(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_generate_train_evaluate_round_trip(tmp_path, capsys):
    data, test, run = tmp_path / "d", tmp_path / "t", tmp_path / "run"
    small = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=30"]
    assert main(["generate", "--scenario", "a_lobby", "--episodes", "3", "--seed", "0",
                 "--out", str(data), *small]) == 0
    assert main(["generate", "--scenario", "a_lobby", "--episodes", "1", "--seed", "99",
                 "--out", str(test), *small]) == 0
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8"]) == 0
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["kind"] == "bc" and (run / "best.pt").is_file()
    assert main(["evaluate", "--run", str(run), "--data", str(test)]) == 0
    out = capsys.readouterr().out
    assert "| trigger_only |" in out and "Event level" in out
    # The run's own validation episodes: the same metrics, at the run's operating point.
    from envs.dataset import EpisodeDataset
    from policies.eval.offline import evaluate_validation
    from policies.train.validation import operating_threshold

    (val_seed,) = manifest["splits"][0]["val_seeds"]
    assert main(["evaluate", "--run", str(run), "--validation"]) == 0
    out = capsys.readouterr().out
    assert f"validation episodes of a_lobby (seeds {val_seed}-{val_seed})" in out
    assert "| trigger_only |" in out
    res = evaluate_validation(run, progress=False)
    assert list(res) == ["a_lobby"] and res["a_lobby"]["episodes"] == [val_seed]
    assert res["a_lobby"]["threshold"] == pytest.approx(operating_threshold(run, "a_lobby"))
    ds = EpisodeDataset(data)
    expert = ds.shards[ds.seeds.index(val_seed)]["expert"][:, 0]
    assert res["a_lobby"]["positives"] == int((expert > 0).sum()) > 0
    for argv in (["evaluate", "--run", str(run)],
                 ["evaluate", "--run", str(run), "--data", str(test), "--validation"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "--data / --validation: expected exactly one" in err and "\n" not in err


def test_evaluate_validation_of_the_shipped_model_says_it_has_no_episodes(capsys):
    # Its record names no training episodes: an empty report with exit 0 would read as success.
    assert main(["evaluate", "--run", "pretrained", "--validation"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no validation episodes to score" in err and "\n" not in err


def test_dagger_round_relabels_learner_rollouts_with_the_expert(tmp_path):
    data, run = tmp_path / "d", tmp_path / "run"
    small = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=20"]
    assert main(["generate", "--episodes", "2", "--out", str(data), *small]) == 0
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8", "--dagger", "1", "--dagger-episodes", "1"]) == 0
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["dagger"]["rounds"] == 1
    rollouts = json.loads((run / "dagger_0" / "manifest.json").read_text())
    assert rollouts["policy"] == "dagger_round_0" and rollouts["rows"]["steps"] > 0


def test_generate_self_memory_writes_a_v1_dataset_that_trains(tmp_path):
    data, run = tmp_path / "d", tmp_path / "run"
    small = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=20"]
    assert main(["generate", "--episodes", "2", "--seed", "3", "--self-memory", "--out",
                 str(data), *small]) == 0
    manifest = json.loads((data / "manifest.json").read_text())
    assert manifest["self_memory"] is True and manifest["env_id"] == "LobbyGreeting-v1"
    assert "--self-memory" in manifest["command"]
    # The extra keys ride along in the batches; training on the v0 keys is unaffected.
    assert main(["train-bc", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--batch-size", "8"]) == 0


def test_make_pretrained_defaults_to_the_recipe_and_refuses_nan(capsys):
    from policies.cli.main import build_parser
    from policies.experiments import make_pretrained as recipe

    args = build_parser().parse_args(["make-pretrained"])
    assert (args.episodes, args.epochs, args.lead_in, args.lr, args.lr_schedule,
            args.near_negatives, args.acting_episodes) == (
        recipe.EPISODES, recipe.EPOCHS, recipe.LEAD_IN, recipe.LR, recipe.LR_SCHEDULE,
        recipe.NEAR_NEGATIVES, recipe.ACTING_EPISODES)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["make-pretrained", "--lead-in", "nan"])
    assert "argument --lead-in: expected a finite number >= 0" in capsys.readouterr().err


def test_make_pretrained_with_lead_in_asks_to_turn_the_near_negatives_off(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["make-pretrained", "--out", str(out), "--lead-in", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "give --near-negatives 0 with --lead-in" in err
    assert not out.exists()
