"""The command line's failure modes: input errors, bugs, stop signals; its help and version."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from policies.cli.main import build_parser, main

cli = importlib.import_module("policies.cli.main")  # the module (policies.cli.main is main)

ROOT = Path(__file__).resolve().parents[3]


def _raising(exc: BaseException):
    def command(args):
        raise exc
    return command


# ------------------------------------------------------------------------------------------
# input errors vs programming errors


def test_only_input_errors_exit_2_others_keep_their_traceback(monkeypatch, tmp_path, capsys):
    missing = tmp_path / "missing.yaml"
    # A file named on the command line that cannot be opened is bad input ...
    monkeypatch.setattr(cli, "cmd_simulate", _raising(
        FileNotFoundError(2, "No such file or directory", str(missing))))
    assert main(["simulate", "--scenario", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"lobby-sim simulate: {missing}: No such file or directory"
    # ... a file the program itself failed to find is a bug: it keeps its traceback.
    monkeypatch.setattr(cli, "cmd_simulate", _raising(
        FileNotFoundError(2, "No such file or directory", str(tmp_path / "internal.json"))))
    with pytest.raises(FileNotFoundError):
        main(["simulate", "--scenario", str(missing)])
    for bug in (ValueError("a bug"), OSError("a bug"), KeyError("a bug"), TypeError("a bug")):
        monkeypatch.setattr(cli, "cmd_simulate", _raising(bug))
        with pytest.raises(type(bug)):
            main(["simulate"])
    # The project's own input errors, whatever module raised them, stay one line, status 2.
    from envs.dataset import DatasetError
    from lobby_sim.actions import ActionLibraryError
    from lobby_sim.config import ConfigError
    from policies.train.run_manifest import RunError

    for exc in (ConfigError("x.yaml: a.b: bad"), DatasetError("d: bad"),
                ActionLibraryError("a.csv: bad"), RunError("--run r: bad"), cli.CliError("bad")):
        monkeypatch.setattr(cli, "cmd_simulate", _raising(exc))
        assert main(["simulate"]) == 2
        assert capsys.readouterr().err.strip() == f"lobby-sim simulate: {exc}"


# ------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM


@pytest.mark.parametrize("argv, needle", [
    (["generate", "--episodes", "2", "--out", "D"], "D keeps the finished episodes"),
    (["train-bc", "--data", "D", "--out", "R"], "--resume"),
    (["finetune", "--run", "R", "--steps", "8", "--out", "F"], "--resume"),
    (["simulate"], "interrupted"),
])
def test_ctrl_c_exits_130_with_one_line_saying_what_was_kept(argv, needle, monkeypatch, capsys):
    name = "cmd_" + argv[0].replace("-", "_")
    monkeypatch.setattr(cli, name, _raising(KeyboardInterrupt()))
    try:
        status = main(argv)
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped main (a traceback)")
    assert status == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err
    if argv[0] == "simulate":
        assert err == "lobby-sim simulate: interrupted"


@pytest.mark.parametrize("signum, status, prefix", [
    (signal.SIGINT, 130, "lobby-sim generate: "),
    (signal.SIGTERM, 143, "lobby-sim generate (SIGTERM): "),
])
def test_a_stop_signal_to_the_job_during_generate_says_what_was_kept_and_resume_finishes_it(
        tmp_path, signum, status, prefix):
    out = tmp_path / "data"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONHASHSEED": "0"}
    # Python keeps SIGINT ignored in a child started while its parent ignores it (an earlier
    # test's worker set-up, a background shell): restore the default handler, as a terminal has.
    cmd = [sys.executable, "-c", "import signal, sys; signal.signal(signal.SIGINT, "
           "signal.default_int_handler); from policies.cli.main import main; "
           "sys.exit(main(sys.argv[1:]))", "generate", "--episodes", "40", "--out", str(out),
           "--workers", "2", "--set", "sensor.feature_dim=16", "--set", "episode.seconds=20"]
    # Its own process group, signalled whole as a terminal (Ctrl-C) or `kill -- -PGID` does:
    # the two generating workers get the signal too.
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    shards = out / "shards"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if shards.is_dir() and any(not p.name.startswith(".") for p in shards.iterdir()):
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(prefix + "interrupted")
    assert "--resume" in last and str(out) in last
    kept = [p for p in shards.iterdir() if not p.name.startswith(".")]
    assert kept and not (out / "manifest.json").exists()
    # What was kept is reused: --resume of the same job makes only the missing episodes.
    assert main(["generate", "--episodes", "40", "--out", str(out), "--resume",
                 "--set", "sensor.feature_dim=16", "--set", "episode.seconds=20"]) == 0
    assert (out / "manifest.json").is_file()


def test_main_restores_the_handlers_it_found(monkeypatch):
    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal
    seen = []
    monkeypatch.setattr(cli, "cmd_simulate", lambda args: seen.append(
        (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT))))
    try:
        assert main(["simulate"]) == 0
        # SIGTERM stops the command as Ctrl-C does; both wait for a file being written.
        assert seen == [(cli._raise_terminated, cli._raise_interrupt)]
        assert signal.getsignal(signal.SIGTERM) is before
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # An ignored Ctrl-C (a job started in the background) stays ignored.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        assert main(["simulate"]) == 0
        assert seen[-1] == (cli._raise_terminated, signal.SIG_IGN)
    finally:
        signal.signal(signal.SIGINT, before_int)


def test_ctrl_c_during_a_write_stops_the_command_once_the_file_is_whole(tmp_path, monkeypatch):
    from lobby_sim.atomic_write import save_text

    before_int = signal.signal(signal.SIGINT, signal.default_int_handler)

    def write_then_more(args):
        with cli.stops.held():  # as inside a save: the signal arrives mid-write
            os.kill(os.getpid(), signal.SIGINT)
            save_text(tmp_path / "kept.txt", "whole\n")
        raise AssertionError("the stop should have been raised when the write ended")

    monkeypatch.setattr(cli, "cmd_simulate", write_then_more)
    try:
        assert main(["simulate"]) == cli.EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGINT, before_int)
    assert (tmp_path / "kept.txt").read_text() == "whole\n"


@pytest.mark.parametrize("vec_env", ["native", "subproc"])
def test_finetune_workers_leave_ctrl_c_to_the_main_process_and_end_on_sigterm(vec_env):
    from policies.train.finetune import make_vec

    # The handler the command line installs, which forked workers would otherwise inherit.
    before = signal.signal(signal.SIGTERM, cli._raise_terminated)
    try:
        vec = make_vec("a_lobby", 2, 0, {"sensor.feature_dim": 16, "episode.seconds": 5.0},
                       vec_env=vec_env)
    finally:
        signal.signal(signal.SIGTERM, before)
    try:
        vec.reset()
        # SubprocVecEnv's processes, or the native env's (under VecMonitor and the adapter).
        procs = vec.processes if vec_env == "subproc" else vec.venv.vec.worker_processes
        assert len(procs) == 2
        for proc in procs:  # what the terminal does to the whole process group
            os.kill(proc.pid, signal.SIGINT)
        time.sleep(0.5)
        assert all(proc.is_alive() for proc in procs)
        assert vec.reset()["features"].shape[0] == 2  # and they still answer
        # SIGTERM ends a worker at once, by its default action: not by the inherited handler
        # (which would raise in the worker's loop and exit with status 1 and a traceback).
        os.kill(procs[0].pid, signal.SIGTERM)
        procs[0].join(timeout=10)
        assert procs[0].exitcode == -signal.SIGTERM
    finally:
        if vec_env == "native":
            vec.close()  # with a dead worker too
        else:  # SB3's close() meets the dead worker's broken pipe (finetune suppresses it)
            for proc in procs:
                proc.terminate()
            with contextlib.suppress(OSError):
                vec.close()


# ------------------------------------------------------------------------------------------
# help and version


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    parser = build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return [("lobby-sim", parser)] + [(f"lobby-sim {n}", p) for n, p in
                                      subs[0].choices.items()]


def test_every_option_has_help_showing_its_default_and_no_markup():
    parsers = _parsers()
    assert len(parsers) > 10
    for name, parser in parsers:
        text = parser.format_help()
        for markup in ("``", ":func:", ":class:", ":mod:", ":data:", ":meth:"):
            assert markup not in text, (name, markup)
        fmt = parser.formatter_class(parser.prog)
        for action in parser._actions:
            if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            label = f"{name} {'/'.join(action.option_strings) or action.dest}"
            assert action.help and action.help.strip(), f"{label}: no help"
            shown = fmt._get_help_string(action)
            if not action.required and not isinstance(action, argparse._VersionAction):
                assert "default" in shown, f"{label}: help does not show the default"


def test_version_prints_the_package_version(capsys):
    from lobby_sim import __version__

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"lobby-sim {__version__}"
