"""A re-run reuses finished datasets and runs only when they were made at the settings asked."""

from __future__ import annotations

import pytest

from envs.dataset import generate
from policies.eval.online import evaluate_online
from policies.experiments.make_pretrained import SEEDS, make_pretrained
from policies.experiments.reuse import check_dataset, check_run, check_study
from policies.train.runs import train_run

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHORT = {"episode.seconds": 10.0, "sensor.feature_dim": 32}


def test_a_dataset_and_a_run_pass_at_their_settings_and_are_named_at_others(tmp_path):
    data = tmp_path / "data" / "a_lobby_train"
    generate(data, "a_lobby", 3, 7, overrides=SHORT, progress=False, self_memory=True)
    check_dataset(tmp_path, data, 3, 7, feature_dim=32)
    check_dataset(tmp_path, tmp_path / "data" / "unfinished", 99, 0)  # nothing to check
    for kwargs, message in (({"episodes": 4, "first_seed": 7}, "episodes 3, .* asks for 4"),
                            ({"episodes": 3, "first_seed": 0}, "first seed 7, .* asks for 0"),
                            ({"episodes": 3, "first_seed": 7, "feature_dim": 512},
                             "feature_dim 32, .* asks for 512"),
                            ({"episodes": 3, "first_seed": 7, "video": True},
                             "video False, .* asks for True")):
        with pytest.raises(ValueError, match=f"^--out {tmp_path}: its dataset 'a_lobby_train' "
                                             f"has {message}; use a new --out$"):
            check_dataset(tmp_path, data, **kwargs)
    run = tmp_path / "run"
    train_run([data], run, epochs=1, seed=3, progress=False)
    check_run(tmp_path, run, 1, 3)
    with pytest.raises(ValueError, match="its run 'run' has epochs 1, this command asks for 2"):
        check_run(tmp_path, run, 2, 3)
    with pytest.raises(ValueError, match="its run 'run' has seed 3, this command asks for 0"):
        check_run(tmp_path, run, 1, 0)
    with pytest.raises(ValueError, match="its run 'run' has lr_schedule constant, this command "
                                         "asks for cosine"):
        check_run(tmp_path, run, 1, 3, lr_schedule="cosine")
    check_run(tmp_path, run, 1, 3, lr=3e-4)
    with pytest.raises(ValueError, match="its run 'run' has lr 0.0003, this command asks for "
                                         "0.0006"):
        check_run(tmp_path, run, 1, 3, lr=6e-4)
    with pytest.raises(ValueError, match="its run 'run' has lead_in 0.0, this command asks for "
                                         "1.0"):
        check_run(tmp_path, run, 1, 3, lead_in=1.0)
    with pytest.raises(ValueError, match="its run 'run' has near_negatives 0.0, this command "
                                         "asks for 1.0"):
        check_run(tmp_path, run, 1, 3, near_negatives=1.0)


def test_make_pretrained_refuses_a_folder_of_other_episodes_before_any_work(tmp_path):
    data = tmp_path / "data" / "a_lobby_train"
    generate(data, "a_lobby", 2, SEEDS["a_lobby"]["train"], overrides={"episode.seconds": 10.0},
             progress=False, self_memory=True)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(ValueError, match="dataset 'a_lobby_train' has episodes 2, this command "
                                         "asks for 3"):
        make_pretrained(tmp_path, episodes=3, progress=False)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_a_user_study_of_other_episodes_or_seeds_is_refused(tmp_path):
    study = tmp_path / "online_a_lobby"
    check_study(tmp_path, study, 3, 270_000)  # not run yet: nothing to check
    evaluate_online(["reactive"], "a_lobby", 2, 270_000, out_dir=study,
                    overrides={"episode.seconds": 5.0}, progress=False)
    check_study(tmp_path, study, 2, 270_000)
    with pytest.raises(ValueError, match=f"^--out {tmp_path}: its user study 'online_a_lobby' "
                                         f"has episodes 2, this command asks for 100; use a new "
                                         f"--out$"):
        check_study(tmp_path, study, 100, 270_000)
    with pytest.raises(ValueError, match="has first seed 270000, this command asks for 0"):
        check_study(tmp_path, study, 2, 0)


def test_make_pretrained_train_only_stops_before_any_test_seed_and_keeps_the_recipe(
        tmp_path, monkeypatch):
    monkeypatch.setenv("LOBBY_SIM_CACHE", str(tmp_path / "cache"))
    record = make_pretrained(tmp_path / "out", episodes=3, test_episodes=1, epochs=1,
                             progress=False, lr=6e-4, lr_schedule="cosine", train_only=True)
    out = tmp_path / "out"
    assert (out / "export" / "tfvt_cpu_v1.pt").is_file()
    assert record["training"]["bc_config"]["lr"] == 6e-4
    assert record["training"]["bc_config"]["lr_schedule"] == "cosine"
    # No user study and no offline score ran: the report and the final manifest are not made.
    assert not list(out.glob("online_*"))
    assert not (out / "pretrained.md").exists() and not (out / "manifest.json").exists()
    # A rerun at another recipe is refused before any work (its run was trained at 6e-4).
    with pytest.raises(ValueError, match="its run 'run' has lr 0.0006, this command asks for "
                                         "0.0003"):
        make_pretrained(out, episodes=3, test_episodes=1, epochs=1, progress=False, lr=3e-4,
                        lr_schedule="cosine")
    # Resumed without train_only: the thresholds the robot acts at are chosen on validation
    # seeds before any test seed, kept in the record and said in the report.
    record = make_pretrained(out, episodes=3, test_episodes=1, online_episodes=1, epochs=1,
                             progress=False, lr=6e-4, lr_schedule="cosine", acting_episodes=1,
                             acting_candidates=(0.5,))
    for lob in ("a_lobby", "b_lobby"):
        choice = record["acting_choice"][f"acting:{lob}"]
        assert choice["seeds"] == [600_000, 600_000]
        assert record["thresholds"][f"acting:{lob}"] in [r["threshold"]
                                                         for r in choice["candidates"]]
    assert "The robot acts (the user study below) at the threshold of highest mean episode " \
           "reward" in (out / "pretrained.md").read_text()


def test_the_reports_say_where_the_event_level_loses_greetings():
    from policies.eval.offline import event_losses

    eb = {"tp": 110, "n_pred": 140, "n_expert": 150, "blocked": 12, "early": 9}
    assert event_losses(eb) == (
        "40 of 150 expert greetings missed, 12 of them while the robot was busy with an "
        "earlier action; 30 of 140 greetings false, 9 of them 0.5-3 s early")
    assert event_losses({"tp": 1, "n_pred": 1, "n_expert": 1}) == ""  # older record


def test_restudy_makes_the_installed_models_study_and_scores_again_and_keeps_the_rest(
        tmp_path, monkeypatch, capsys):
    import json
    import shutil

    from policies.experiments import make_pretrained as recipe
    from policies.train.pretrained import WEIGHTS_DIR, WEIGHTS_NAME

    monkeypatch.setenv("LOBBY_SIM_CACHE", str(tmp_path / "cache"))
    weights = tmp_path / "pkg" / "weights"  # a copy of the shipped files as "the installed"
    weights.mkdir(parents=True)
    (tmp_path / "docs").mkdir()
    for suffix in (".pt", ".json"):
        shutil.copyfile(WEIGHTS_DIR / f"{WEIGHTS_NAME}{suffix}", weights / f"{WEIGHTS_NAME}"
                        f"{suffix}")
    record = json.loads((weights / f"{WEIGHTS_NAME}.json").read_text())
    for lob in recipe.LOBBIES:  # as a record made before the acting thresholds existed
        record["thresholds"].pop(f"acting:{lob}", None)
    record.pop("acting_choice", None)
    for lob in recipe.LOBBIES:  # two test episodes per lobby to score again (the record: 60)
        first = recipe.SEEDS[lob]["test"]
        record["results"]["seeds"][lob]["test"] = [first, first + 1]
    (weights / f"{WEIGHTS_NAME}.json").write_text(json.dumps(record))
    monkeypatch.setattr(recipe, "WEIGHTS_DIR", weights)
    out = tmp_path / "out"
    new = recipe.restudy(out, online_episodes=1, acting_episodes=1, acting_candidates=(0.9,),
                         install=True, progress=False, command="lobby-sim make-pretrained "
                                                               "--restudy")
    installed = json.loads((weights / f"{WEIGHTS_NAME}.json").read_text())
    assert installed == json.loads(json.dumps(new))  # (tuples in memory, lists in JSON)
    # The test episodes scored again (here 2 of the record's 60: other figures, and a line
    # says so), now with the event level at the acting thresholds.
    said = capsys.readouterr().out
    for lob in recipe.LOBBIES:
        row = new["results"]["offline"][lob]
        assert row["acting_threshold"] == new["thresholds"][f"acting:{lob}"]
        assert row["event_busy_acting"]["n_expert"] == row["event_busy"]["n_expert"] > 0
        assert row["positives"] != record["results"]["offline"][lob]["positives"]
        assert f"{lob}: the test scores differ from the record's in" in said
    assert (out / "data" / "a_lobby_test" / "manifest.json").is_file()
    assert new["results"]["seeds"]["a_lobby"]["online"] == [270_000, 270_000]
    assert new["results"]["online"]["a_lobby"]["TFVT (pretrained)"]["episodes"][0] == 1
    for lob in recipe.LOBBIES:
        assert f"acting:{lob}" in new["thresholds"]
    # The weights are the same file; the report says what was made again, and by what.
    assert (weights / f"{WEIGHTS_NAME}.pt").read_bytes() == (
        WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt").read_bytes()
    text = (tmp_path / "docs" / "pretrained.md").read_text()
    assert "test scores and user study were made again by `lobby-sim make-pretrained " \
        "--restudy`" in text
    assert "The robot acts (the user study below) at the threshold" in text
    assert "At the thresholds the robot acts at, event F1 (busy): " in text
    # A finished study is reused only where it was made at the acting threshold: one from
    # before the choice (another threshold in its manifest) is run again when resumed.
    shipped = recipe.pretrained_run(out / "export" / f"{WEIGHTS_NAME}.pt")
    assert all(recipe._finished_study(out / f"online_{lob}", shipped, lob)
               for lob in recipe.LOBBIES)
    stale = out / "online_a_lobby" / "manifest.json"
    manifest = json.loads(stale.read_text())
    manifest["thresholds"] = {str(shipped): 0.5}
    stale.write_text(json.dumps(manifest))
    assert not recipe._finished_study(out / "online_a_lobby", shipped, "a_lobby")
    again = recipe.restudy(out, online_episodes=1, acting_episodes=1, acting_candidates=(0.9,),
                           progress=False)
    assert json.loads(stale.read_text())["thresholds"][str(shipped)] == new["thresholds"][
        "acting:a_lobby"]
    for lob in recipe.LOBBIES:  # the same seeds, again
        assert list(again["results"]["online"][lob]["TFVT (pretrained)"]["success"]) == list(
            new["results"]["online"][lob]["TFVT (pretrained)"]["success"])
    # The resumed call chose no threshold: the record keeps the first call's time for that
    # stage, and the user study's (one lobby run again) is the new call's.
    first, second = new["results"]["stage_seconds"], again["results"]["stage_seconds"]
    assert second["acting thresholds"] == first["acting thresholds"] > 0.5
    assert second["user study"] != first["user study"]


def test_the_report_gives_the_event_level_at_the_acting_thresholds_it_was_scored_at():
    import copy
    import json

    from policies.experiments import make_pretrained as recipe
    from policies.train.pretrained import WEIGHTS_DIR, WEIGHTS_NAME

    shipped = json.loads((WEIGHTS_DIR / f"{WEIGHTS_NAME}.json").read_text())
    tables = {lob: "" for lob in recipe.LOBBIES}
    line = "At the thresholds the robot acts at, event F1 (busy): "
    before = copy.deepcopy(shipped)  # a record from before it was kept
    for lob in recipe.LOBBIES:
        for key in ("acting_threshold", "event_busy_acting"):
            before["results"]["offline"][lob].pop(key, None)
    assert line not in recipe.report(before, tables, "cmd")
    record = copy.deepcopy(shipped)
    res = {"threshold": 0.86, "positives": 10, "negatives": 90,
           "trigger_only": {"precision": 0.8, "recall": 0.7, "f1": 0.75, "ap": 0.8, "ar": 0.9},
           "actor_only": {"precision": 0.5, "recall": 0.5, "f1": 0.5},
           "event_busy": {"precision": 0.8, "recall": 0.7, "f1": 0.747, "tp": 7, "n_pred": 9,
                          "n_expert": 10, "blocked": 1, "early": 1},
           "category_agreement": 0.8}
    for lob in recipe.LOBBIES:
        acting = record["thresholds"][f"acting:{lob}"]
        record["results"]["offline"][lob] = recipe._offline_row(
            {**res, "acting_threshold": acting,
             "event_busy_acting": {**res["event_busy"], "f1": 0.612, "precision": 0.9}})
    text = recipe.report(record, tables, "cmd")
    assert line in text
    assert f"a_lobby 0.612 at H {record['thresholds']['acting:a_lobby']:.3f} (P 0.900" in text
    # Offline results scored at a threshold the record no longer acts at are not shown.
    record["thresholds"]["acting:b_lobby"] += 0.01
    assert line not in recipe.report(record, tables, "cmd")
