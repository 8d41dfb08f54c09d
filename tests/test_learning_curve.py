"""``lobby-sim learning-curve`` and ``train_run(max_episodes=...)`` at a test scale."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest

from envs.dataset import DatasetError
from policies.cli.main import main
from policies.experiments import learning_curve as lc
from policies.train import runs

D16 = {"sensor.feature_dim": 16}


def _tiny(out, **changes):
    kwargs = dict(sizes=(2, 4), test_episodes=2, online_episodes=1, epochs=1, overrides=D16,
                  progress=False, workers=1, train_kwargs={"batch_size": 8})
    kwargs.update(changes)
    return lc.run_learning_curve(out, **kwargs)


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    """A tiny curve (2 and 4 episodes per lobby, D 16, 1 epoch), made once for the module."""
    out = tmp_path_factory.mktemp("curve") / "lc"
    _tiny(out)
    return out


def test_curve_writes_results_table_and_plot_with_nested_training_sets(curve):
    res = json.loads((curve / "results.json").read_text())
    rows = res["rows"]
    assert [r["episodes_per_lobby"] for r in rows] == [2, 4]
    first = {"a_lobby": 0, "b_lobby": 100_000}
    small, large = rows
    for lob, s0 in first.items():
        for row, n in ((small, 2), (large, 4)):
            used = row["train_seeds"][lob] + row["val_seeds"][lob]
            assert sorted(used) == list(range(s0, s0 + n))  # exactly the first n, by seed
            assert row["train_seeds"][lob] and row["val_seeds"][lob]
        assert set(small["train_seeds"][lob]) < set(large["train_seeds"][lob])
        assert set(small["val_seeds"][lob]) <= set(large["val_seeds"][lob])
        for row in rows:
            m = row["lobbies"][lob]
            assert 0 <= m["f1"] <= 1 and 0 <= m["ap"] <= 1
            assert m["test_positives"] > 0 and "actor_f1" in m
            assert m["online_seeds"][0] > 60_000  # held out of the train and test seeds
            success = m["success"]
            assert len(success) == 3
            assert success[0] is None or success[1] <= success[0] <= success[2]
    # The runs record their size; the row's positives are those of its training episodes.
    for row in rows:
        manifest = json.loads((curve / "runs" / row["run"] / "manifest.json").read_text())
        assert manifest["max_episodes"] == row["episodes_per_lobby"]
        assert manifest["train_samples_per_epoch"] == row["train_samples"]
        assert row["positives"] == sum(m["train_positives"] for m in row["lobbies"].values())
    assert large["positives"] >= small["positives"]
    text = (curve / "learning_curve.md").read_text()
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert table[0].startswith("| episodes per lobby | positives | train samples | wall")
    assert "a_lobby F1" in table[0] and "b_lobby success" in table[0]
    assert [line.split("|")[1].strip() for line in table[1:]] == ["2", "4"]
    assert table[2].split("|")[2].strip() == str(large["positives"])
    png = (curve / "learning_curve.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 5000
    manifest = json.loads((curve / "manifest.json").read_text())
    assert manifest["kind"] == "learning_curve" and manifest["sizes"] == [2, 4]
    assert manifest["lobby_sim_version"] and manifest["torch_version"]
    assert manifest["overrides"] == D16 and manifest["runs"] == [r["run"] for r in rows]


def test_second_call_reuses_finished_sizes_and_rescores_only_a_missing_row(curve,
                                                                           monkeypatch):
    calls = {"train": 0, "evaluate": 0}
    real_train, real_eval = runs.train_run, lc.evaluate_run

    def counting_train(*a, **k):
        calls["train"] += 1
        return real_train(*a, **k)

    def counting_eval(*a, **k):
        calls["evaluate"] += 1
        return real_eval(*a, **k)

    monkeypatch.setattr(runs, "train_run", counting_train)
    monkeypatch.setattr(lc, "evaluate_run", counting_eval)
    best = {p: p.stat().st_mtime_ns for p in (curve / "runs").glob("*/best.pt")}
    assert len(best) == 2
    before = json.loads((curve / "results.json").read_text())["rows"]
    _tiny(curve)
    assert calls == {"train": 0, "evaluate": 0}
    # A size whose scores are gone is scored again, not trained again.
    (curve / "runs" / "episodes_00004" / lc.ROW_FILE).unlink()
    _tiny(curve)
    assert calls == {"train": 0, "evaluate": 2}  # size 4, both lobbies
    assert {p: p.stat().st_mtime_ns for p in best} == best
    after = json.loads((curve / "results.json").read_text())["rows"]
    assert [r["train_seeds"] for r in after] == [r["train_seeds"] for r in before]
    assert after[1]["lobbies"]["a_lobby"]["f1"] == pytest.approx(
        before[1]["lobbies"]["a_lobby"]["f1"])
    # Other settings are refused, not mixed into the same folder.
    with pytest.raises(lc.LearningCurveError, match="epochs is 1 there, 2 here"):
        _tiny(curve, epochs=2)
    # A larger size than the training data holds says so (it needs a new folder).
    with pytest.raises(lc.LearningCurveError, match="holds 4 episodes"):
        _tiny(curve, sizes=(2, 4, 8))
    assert calls["train"] == 0


def test_train_run_max_episodes_uses_exactly_the_first_episodes(curve, tmp_path):
    data = curve / "data" / "a_lobby_train"  # seeds 0..3
    manifest = runs.train_run([data], tmp_path / "run3", epochs=1, batch_size=8,
                              progress=False, max_episodes=3)
    assert manifest["max_episodes"] == 3 and manifest["split"] == "nested"
    (split,) = manifest["splits"]
    assert split["val_seeds"] == [0] and split["train_seeds"] == [1, 2]
    with pytest.raises(DatasetError) as err:
        runs.train_run([data], tmp_path / "run5", epochs=1, progress=False, max_episodes=5)
    msg = str(err.value)
    assert "holds 4 episodes" in msg and "first 5" in msg and "\n" not in msg
    assert not (tmp_path / "run5").exists()  # refused before anything was written
    with pytest.raises(ValueError, match="max_episodes"):
        runs.train_run([data], tmp_path / "run1", epochs=1, progress=False, max_episodes=1)


def test_nested_split_prefixes_are_nested_and_sized_like_split_by_seed():
    seeds = list(range(1000, 1040))
    ds = SimpleNamespace(shards=[None] * 40, seeds=seeds[::-1], root="fake")  # any order
    prev = None
    for n in range(2, 41):
        tr, va = runs.nested_split(ds, n, 0.2)
        tr_s, va_s = {ds.seeds[i] for i in tr}, {ds.seeds[i] for i in va}
        assert tr_s | va_s == set(seeds[:n]) and not tr_s & va_s
        assert len(va_s) == 1 + math.floor(0.2 * (n - 1))
        if prev:
            assert prev[0] <= tr_s and prev[1] <= va_s
        prev = (tr_s, va_s)
    assert len(runs.nested_split(ds, 40, 0.2)[1]) == 8


@pytest.mark.parametrize("sizes, says", [(["4", "2"], "increasing"), (["4", "4"], "increasing"),
                                         (["1", "4"], ">= 2")])
def test_cli_bad_sizes_exit_2_with_one_line(tmp_path, capsys, sizes, says):
    out = tmp_path / "lc"
    assert main(["learning-curve", "--out", str(out), "--sizes", *sizes, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lobby-sim learning-curve: --sizes") and says in err
    assert "\n" not in err
    assert not out.exists()
