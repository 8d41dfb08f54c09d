"""Fixtures shared by the test packages: one local Ray cluster per session, a tiny BC run,
one torch thread for tests of tiny models."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ray_cluster():
    """A local 2-CPU Ray cluster for the whole session (skipped without the ``ray`` extra).

    Started through :func:`envs.executors.connect`, as the command lines start theirs, so the
    workers import this checkout; code that asks for a cluster then reuses this one.
    """
    ray = pytest.importorskip("ray")
    from envs.executors import connect

    connect("local", num_cpus=2)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def tiny_bc_run(tmp_path_factory):
    """A tiny real train-bc run (D 16, one epoch): finetune and the studies start from a run,
    its validation threshold and its action library."""
    from envs.dataset import generate
    from policies.train.runs import train_run

    root = tmp_path_factory.mktemp("bcrun")
    generate(root / "data", "a_lobby", 4, 0,
             overrides={"sensor.feature_dim": 16, "episode.seconds": 30.0}, progress=False)
    train_run([root / "data"], root / "bc", epochs=1, batch_size=8, val_fraction=0.5,
              progress=False)
    return root / "bc"


@pytest.fixture
def one_torch_thread():
    """Torch on one thread for the test: at tiny sizes a second thread only adds
    synchronisation, badly so on a busy 2-core machine. Modules of tiny models use it with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
