"""Stops held back while a file is written: a signal mid-write stops the job once it is whole."""

from __future__ import annotations

import doctest
import os
import signal
import threading

import numpy as np
import pytest

from lobby_sim import atomic_write, stops


class Stop(Exception):
    """Stands in for the command line's KeyboardInterrupt (pytest would take that as its own)."""


def test_doctest():
    assert doctest.testmod(stops).failed == 0


def test_a_stop_outside_a_write_is_raised_at_once():
    with pytest.raises(Stop):
        stops.stop(Stop())


def test_a_stop_inside_nested_blocks_waits_for_the_outermost_to_end():
    done = []
    with pytest.raises(Stop, match="first"):
        with stops.held():
            with stops.held():
                stops.stop(Stop("first"))
                stops.stop(Stop("second"))  # a second signal changes nothing
                done.append("inner")
            done.append("outer")  # the inner block's end did not raise
    assert done == ["inner", "outer"]
    with stops.held():  # nothing was left pending
        pass


def test_a_kept_stop_replaces_the_error_the_block_raised():
    with pytest.raises(Stop):
        with stops.held():
            stops.stop(Stop())
            raise ValueError("the write failed too")


def test_a_real_signal_mid_write_leaves_the_file_whole_then_stops(tmp_path):
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stops.stop(Stop()))
    target = tmp_path / "shard.npy"
    try:
        with pytest.raises(Stop):
            with atomic_write.atomic_path(target) as tmp:
                os.kill(os.getpid(), signal.SIGTERM)  # the handler runs at the next bytecode
                np.save(tmp, np.arange(1000), allow_pickle=False)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert np.load(target).tolist() == list(range(1000))
    assert os.listdir(tmp_path) == ["shard.npy"]  # renamed, no temporary left


def test_a_write_in_another_thread_does_not_hold_the_main_threads_stop():
    inside, release = threading.Event(), threading.Event()

    def write():
        with stops.held():
            inside.set()
            release.wait(10)

    worker = threading.Thread(target=write)
    worker.start()
    inside.wait(10)
    try:
        with pytest.raises(Stop):
            stops.stop(Stop())
    finally:
        release.set()
        worker.join()
