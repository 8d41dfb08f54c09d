"""The category probe: linear probes that learn what is learnable, and a report of a real run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.dataset import EpisodeDataset
from lobby_sim.actions import CATEGORIES, default_library
from policies.cli.main import main
from policies.eval.probe import greetings, linear_probe, probe
from policies.model.action_groups import action_groups, category_mass
from policies.model.tfvt import TFVT

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_linear_probe_learns_a_linear_rule_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 8))
    train = np.arange(400) < 300
    rule = (x[:, 2] - x[:, 5] > 0).astype(np.int64)
    pred, test_acc, train_acc = linear_probe(x, rule, train, 2)
    assert test_acc > 0.95 and train_acc > 0.95
    again, *_ = linear_probe(x, rule, train, 2)
    assert np.array_equal(pred, again)  # deterministic: a convex fit from zeros
    noise = rng.integers(0, 2, 400)
    _, test_acc, _ = linear_probe(x, noise, train, 2)
    assert test_acc < 0.7  # chance is 0.5; nothing to find


@pytest.fixture(scope="module")
def run_and_data(tiny_bc_run):
    ds = EpisodeDataset(tiny_bc_run.parent / "data")
    model = TFVT.from_checkpoint(tiny_bc_run / "best.pt").eval()
    return model, ds


def test_greetings_are_the_expert_triggers_at_a_person(run_and_data):
    _, ds = run_and_data
    rows = greetings(ds, default_library())
    triggers = sum(int((np.asarray(sh["expert"])[:, 0] > 0).sum()) for sh in ds.shards)
    assert 0 < len(rows) <= triggers
    for shard, step, category, intention, slot in rows:
        label = ds.labels(int(shard), int(step))
        assert label["trigger"] == 1 and label["targets"][slot] == 1
        assert default_library().category_ids[label["action"]] == category >= 0
        assert ds.slot_truth(int(shard), int(step))["intentions"][slot] == intention >= 0


def test_the_probe_reports_the_heads_greedy_category_at_each_greeting(run_and_data):
    model, ds = run_and_data
    lib = default_library()
    groups = action_groups(lib)
    res = probe(model, ds, lib, test_fraction=0.5, offsets=(0, 2))
    rows = greetings(ds, default_library())
    assert res["greetings"] == len(rows) == sum(res["counts"]["intention"].values())
    # The head's choice, recomputed here window by window from the model's own forward.
    agree, agree_later = [], []
    for shard, step, _, _, _ in rows.tolist():
        expert = lib.category_ids[int(np.asarray(ds.shards[shard]["expert"])[step, 0])]
        for offset, seen in ((0, agree), (2, agree_later)):
            if step + offset >= len(ds.shards[shard]["expert"]):
                continue
            window = ds.window(shard, step + offset, model.config.history)
            with torch.no_grad():
                out = model({k: torch.as_tensor(v[None]) for k, v in window.items()})
            mass = category_mass(out.action_logits, groups)[0, :len(CATEGORIES)]  # not NULL
            seen.append(int(mass.argmax()) == expert)
    assert res["offsets"][0]["all"] == pytest.approx(np.mean(agree))
    assert res["offsets"][2]["greetings"] == len(agree_later)
    assert res["offsets"][2]["all"] == pytest.approx(np.mean(agree_later))


def test_probe_command_writes_its_report_and_refuses_a_bad_fraction(tiny_bc_run, tmp_path,
                                                                     capsys):
    data = tiny_bc_run.parent / "data"
    out = tmp_path / "probe.md"
    assert main(["probe", "--run", str(tiny_bc_run), "--data", str(data), "--out", str(out),
                 "--test-fraction", "0.5", "--offsets", "0"]) == 0
    report = out.read_text()
    assert "| the action head (greedy category) |" in report and report in capsys.readouterr().out
    assert main(["probe", "--run", str(tiny_bc_run), "--data", str(data),
                 "--test-fraction", "1.5"]) == 2
    assert capsys.readouterr().err.strip() == ("lobby-sim probe: --test-fraction: expected a "
                                               "fraction in (0, 1), got 1.5")
