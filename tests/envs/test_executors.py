"""Executors without Ray: the same results in any order, and one-line errors for a missing
extra or a malformed address (these run on a core install)."""

from __future__ import annotations

import sys

import pytest

from envs.executors import (
    MissingExtra,
    ProcessExecutor,
    RayUnavailable,
    SerialExecutor,
    connect,
    import_ray,
    make_executor,
)
from policies.cli.main import main


def square(x):
    return x * x


def dies_on_three(x):
    import os
    import signal

    if x == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # as the out-of-memory killer does
    return x


def fails_on_two(x):
    if x == 2:
        raise ValueError(f"episode {x} is broken")
    return x


def test_serial_and_process_executors_give_every_result():
    items = list(range(6))
    assert list(SerialExecutor().imap_unordered(square, items)) == [x * x for x in items]
    with ProcessExecutor(2) as ex:
        assert sorted(ex.imap_unordered(square, items)) == [x * x for x in items]
    assert isinstance(make_executor(1), SerialExecutor)
    assert isinstance(make_executor(3), ProcessExecutor) and make_executor(3).workers == 3


def test_a_worker_that_dies_or_raises_fails_the_job_at_once():
    # multiprocessing.Pool waited for ever for a task whose worker was killed.
    import time

    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"worker process ended \(exit code -9\)"):
        list(ProcessExecutor(2).imap_unordered(dies_on_three, range(8)))
    with pytest.raises(ValueError, match="episode 2 is broken") as info:
        list(ProcessExecutor(2).imap_unordered(fails_on_two, range(8)))
    assert "in a worker process" in "".join(getattr(info.value, "__notes__", []))
    assert time.perf_counter() - t0 < 60


def test_a_missing_extra_is_named(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(MissingExtra, match=r"lobby-sim\[ray\]"):
        import_ray()
    code = main(["generate", "--episodes", "1", "--out", str(tmp_path / "d"), "--ray"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.endswith("pip install 'lobby-sim[ray]'") and "\n" not in err


@pytest.mark.parametrize("address", ["nonsense", "host:", ":6379", "ray://x:port"])
def test_a_malformed_address_is_refused_in_one_line(address):
    pytest.importorskip("ray")
    with pytest.raises(RayUnavailable, match="expected 'auto', HOST:PORT"):
        connect(address)


@pytest.mark.parametrize("argv", [
    ["generate", "--episodes", "1", "--out", "d"],
    ["evaluate-online", "--policy", "expert"],
    ["table1"],
    ["finetune", "--run", "r", "--steps", "1", "--out", "o"],
])
def test_ray_flag_without_address_means_a_local_cluster(argv):
    from policies.cli.main import build_parser

    parser = build_parser()
    assert parser.parse_args(argv).ray is None
    assert parser.parse_args([*argv, "--ray"]).ray == "local"
    assert parser.parse_args([*argv, "--ray", "auto"]).ray == "auto"


def test_pool_workers_leave_ctrl_c_to_the_main_process_and_end_on_sigterm():
    # The terminal sends SIGINT to every process of the group: the pool's workers ignore it,
    # so only the main process reports the interrupt (no traceback from each worker). SIGTERM
    # keeps its default: the executor stops its workers with it.
    import signal

    from envs.executors import ProcessExecutor

    stops = [signal.SIGINT, signal.SIGTERM]
    handlers = sorted(ProcessExecutor(2).imap_unordered(signal.getsignal, stops))
    assert handlers == sorted([signal.SIG_IGN, signal.SIG_DFL])
