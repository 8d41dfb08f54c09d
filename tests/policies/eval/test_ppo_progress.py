"""`lobby-sim ppo-summary`: a finetune run's progress.csv averaged over parts of the run."""

from __future__ import annotations

import doctest

import pytest

import policies.eval.ppo_progress as ppo_progress
from policies.cli.main import main
from policies.eval.ppo_progress import format_summary, summarize

HEADER = ("time/total_timesteps,rollout/trigger_rate,train/kl_to_bc,"
          "rollout/category_photo_pose,rollout/category_welcome_service,rollout/category_farewell")


def _write_run(tmp_path, rows):
    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    return run


def test_doctest():
    assert doctest.testmod(ppo_progress).failed == 0


def test_each_part_averages_its_own_rows_and_skips_unlogged_cells(tmp_path):
    # Eight updates; the KL to BC is not logged on the first (SB3 leaves the cell empty).
    rows = [f"{1024 * (i + 1)},{0.01 * (i + 1)},{'' if i == 0 else 0.1 * i},"
            f"{0.5 - 0.05 * i},{0.5 + 0.05 * i},0" for i in range(8)]
    summary = summarize(_write_run(tmp_path, rows), parts=2)
    assert [(p["first"], p["last"]) for p in summary] == [(1024, 4096), (5120, 8192)]
    first, second = (p["means"] for p in summary)
    assert first["rollout/trigger_rate"] == pytest.approx(0.025)
    assert second["rollout/trigger_rate"] == pytest.approx(0.065)
    assert first["train/kl_to_bc"] == pytest.approx(0.2)  # mean of 0.1, 0.2, 0.3 (row 1 empty)
    assert second["rollout/category_welcome_service"] == pytest.approx(0.775)


def test_the_report_leaves_out_signals_never_logged_and_categories_never_chosen(tmp_path):
    rows = [f"{1024 * (i + 1)},0.02,0.05,0.4,0.6,0" for i in range(4)]
    report = format_summary(summarize(_write_run(tmp_path, rows), parts=2), "run")
    assert "| 1024-2048 | 0.020 | 0.050 |" in report
    assert "explained variance" not in report  # this CSV has no such column
    assert "photo_pose | welcome_service |" in report and "farewell" not in report
    assert "| 3072-4096 | 40% | 60% |" in report


def test_more_parts_than_updates_gives_one_part_per_update(tmp_path):
    rows = [f"{1024 * (i + 1)},0.02,0.05,0.4,0.6,0" for i in range(3)]
    assert len(summarize(_write_run(tmp_path, rows), parts=10)) == 3


def test_the_command_prints_and_writes_the_report(tmp_path, capsys):
    run = _write_run(tmp_path, [f"{1024 * (i + 1)},0.02,0.05,0.4,0.6,0" for i in range(4)])
    out = tmp_path / "summary.md"
    assert main(["ppo-summary", "--run", str(run), "--parts", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed == out.read_text() and "in 2 parts" in printed


def test_bad_parts_and_a_folder_without_progress_are_one_line(tmp_path, capsys):
    run = _write_run(tmp_path, ["1024,0.02,0.05,0.4,0.6,0"])
    assert main(["ppo-summary", "--run", str(run), "--parts", "0"]) == 2
    assert "--parts: expected at least 1, got 0" in capsys.readouterr().err
    assert main(["ppo-summary", "--run", str(tmp_path / "missing")]) == 2
    assert "--run: expected a finetune run folder with a progress.csv" in capsys.readouterr().err


def test_an_empty_progress_file_is_named_in_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "progress.csv").write_text("")
    assert main(["ppo-summary", "--run", str(run)]) == 2
    assert "progress.csv: expected rows of a finetune run" in capsys.readouterr().err
