"""The pretrained TFVT: the shipped files, exporting a run as one, and using it as a run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from policies.model.tfvt import TFVT
from policies.train.pretrained import (
    LIBRARY_TENSORS,
    PRETRAINED,
    WEIGHTS_DIR,
    WEIGHTS_NAME,
    export_pretrained,
    load_pretrained,
    pretrained_record,
    pretrained_run,
    resolve_run,
    threshold_keys,
)
from policies.train.run_manifest import RunError


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Each test makes its run directories in its own cache folder."""
    monkeypatch.setenv("LOBBY_SIM_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def exported(tiny_bc_run, tmp_path_factory):
    return export_pretrained(tiny_bc_run, tmp_path_factory.mktemp("export"), name="tiny")


def test_export_rounds_to_float16_and_leaves_the_library_out(tiny_bc_run, exported):
    state = torch.load(exported, weights_only=True)
    assert not set(LIBRARY_TENSORS) & set(state["state_dict"])
    assert {v.dtype for v in state["state_dict"].values() if v.is_floating_point()} == \
        {torch.float16}
    trained = TFVT.from_checkpoint(tiny_bc_run / "best.pt").state_dict()
    loaded = load_pretrained(path=exported).state_dict()
    for k, v in trained.items():  # float16 rounding and nothing else; the library's as trained
        tol = 0 if k in LIBRARY_TENSORS or not v.is_floating_point() else 2e-3
        torch.testing.assert_close(loaded[k].float(), v.float(), atol=tol * (1 + v.abs().max()),
                                   rtol=0)


def test_the_record_holds_every_threshold_and_how_it_was_made(tiny_bc_run, exported):
    record = pretrained_record(exported)
    assert set(record["thresholds"]) == {key for key, _, _ in threshold_keys()}
    assert all(0.0 <= t <= 1.0 for t in record["thresholds"].values())
    manifest = json.loads((tiny_bc_run / "manifest.json").read_text())
    assert record["training"]["splits"][0]["val_seeds"] == manifest["splits"][0]["val_seeds"]
    assert record["action_library"]["sha256"] == manifest["action_library"]["sha256"]


def test_a_pretrained_run_needs_no_validation_data(exported, tmp_path):
    from policies.eval.agents import run_threshold
    from policies.eval.offline import evaluate_run
    from policies.train.validation import threshold_source

    run = pretrained_run(exported)
    assert pretrained_run(exported) == run  # made once
    record = pretrained_record(exported)
    assert run_threshold(run, "a_lobby") == record["thresholds"]["a_lobby"]
    assert "pretrained model's validation episodes" in threshold_source(run, "a_lobby")
    # Scoring it on a dataset works without the data it was validated on.
    from envs.dataset import generate

    generate(tmp_path / "test", "a_lobby", 1, 123, overrides={
        "sensor.feature_dim": 16, "episode.seconds": 15.0}, progress=False)
    res = evaluate_run(run, tmp_path / "test", write=False, progress=False)
    assert res["threshold"] == record["thresholds"]["a_lobby"]


def test_a_missing_weights_file_is_one_clear_error(tmp_path):
    with pytest.raises(RunError, match="make pretrained"):
        load_pretrained(path=tmp_path / "nothing.pt")


def test_resolve_run_names_the_shipped_model_only_by_its_name(tmp_path):
    assert resolve_run(tmp_path / "run") == tmp_path / "run"
    if (WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt").is_file():
        assert (resolve_run(PRETRAINED) / "best.pt").is_file()


def test_resolve_run_takes_an_exported_file_and_names_a_bare_checkpoint(exported, tiny_bc_run):
    assert resolve_run(str(exported)) == pretrained_run(exported)
    # A training checkpoint is no export: its missing record is named.
    with pytest.raises(RunError, match="best.json: the pretrained model's record is missing"):
        resolve_run(tiny_bc_run / "best.pt")


shipped = pytest.mark.skipif(not (WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt").is_file(),
                             reason="no pretrained model in this checkout")


@shipped
def test_the_shipped_model_is_small_and_reads_the_v1_observation():
    import policies

    model = policies.load_pretrained()
    assert model.config.use_self_memory and model.config.feature_dim == 512
    assert (WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt").stat().st_size < 4e6
    record = pretrained_record()
    assert record["results"]["offline"]["a_lobby"]["trigger_only"]["f1"] > 0.5


@shipped
def test_the_shipped_model_serves_more_visitors_than_the_reactive_policy():
    """On a few held-out seeded episodes it acts, engages more, and annoys few."""
    from policies.eval.online import run_many, summarise

    eps = run_many([PRETRAINED, "reactive"], "a_lobby", 6, 95_000)
    tfvt, reactive = summarise(eps[PRETRAINED]), summarise(eps["reactive"])
    assert tfvt["greetings"][0] > 0
    engaged = {k: sum(e["engaged"] for e in v) for k, v in eps.items()}
    assert engaged[PRETRAINED] > engaged["reactive"]
    assert tfvt["success"][0] > reactive["success"][0]
    assert tfvt["annoyance"][0] < 0.2
    assert np.isfinite(tfvt["reward"][0])


@shipped
def test_a_category_confidence_the_model_never_reaches_holds_every_greeting(tmp_path):
    """The online study's hold reaches the TFVT policy, and its manifest records it."""
    from policies.eval.online import evaluate_online

    held, _ = evaluate_online([PRETRAINED], "a_lobby", 2, 95_000, out_dir=tmp_path,
                              progress=False, category_confidence=1.0)
    (summary,) = held.values()
    assert summary["greetings"][0] == 0 and summary["receptive_visitors"][0] > 0
    assert json.loads((tmp_path / "manifest.json").read_text())["category_confidence"] == 1.0


@shipped
def test_finetune_starts_from_the_shipped_model(tmp_path):
    from policies.train.finetune import finetune

    m = finetune(PRETRAINED, "a_lobby", 32, 1, tmp_path / "ft", n_steps=32, batch_size=32,
                 n_epochs=1, checkpoint_every=32, progress=False)
    assert m["steps"] == 32
    # PPO starts from the robot as it acts: at the acting threshold chosen for it online.
    assert m["trigger_threshold"] == pretrained_record()["thresholds"]["acting:a_lobby"]
    assert (tmp_path / "ft" / "tfvt_finetuned.pt").is_file()


def test_a_study_names_an_export_by_its_run_and_keeps_two_of_one_name_apart(exported,
                                                                            tmp_path):
    from policies.eval.online import evaluate_online, policy_labels

    assert policy_labels([str(exported), str(tmp_path / "run"), "reactive"]) == {
        str(exported): pretrained_run(exported).name, str(tmp_path / "run"): "run",
        "reactive": "reactive"}
    copies = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        for suffix in (".pt", ".json"):
            shutil.copyfile(exported.with_suffix(suffix), tmp_path / folder / f"m{suffix}")
        copies.append(str(tmp_path / folder / "m.pt"))
    results, _ = evaluate_online(copies, "a_lobby", 1, 95_000, overrides={
        "sensor.feature_dim": 16, "episode.seconds": 5.0}, progress=False)
    # Both would be called by the same run name: each keeps its own row, under its path.
    assert list(results) == copies
