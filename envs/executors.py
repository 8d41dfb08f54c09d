"""Where independent tasks run: this process, a process pool, or a Ray cluster.

Dataset generation (:func:`envs.dataset.generate`) and the online study
(:mod:`policies.eval.online`) split their work into independent tasks keyed by seed: one
episode each. An executor runs a module-level function over a list of task arguments and yields
the results as they finish; the caller writes them, so what lands on disk does not depend on
where the tasks ran.

* :class:`SerialExecutor`: one after the other, in this process.
* :class:`ProcessExecutor`: ``spawn`` worker processes on this machine (``--workers W``), a
  pipe each.
* :class:`RayExecutor`: one Ray task per item on a Ray cluster (``--ray [ADDRESS]``): a local
  one it starts, ``auto`` (the cluster this machine is part of, e.g. after ``ray start --head``)
  or ``HOST:PORT`` / ``ray://HOST:PORT``. A task whose worker dies (killed, preempted, out of
  memory) is retried ``max_retries`` times; an exception raised by the task itself is not.

Ray is an optional extra (``pip install 'lobby-sim[ray]'``), imported only when used.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, NoReturn

LOCAL = "local"
"""The address meaning "start a local Ray cluster" (what ``--ray`` without ADDRESS gives)."""

CONNECT_TIMEOUT = 5.0
"""How long to wait for a Ray head to answer at HOST:PORT before giving up [s]."""

RAY_EXTRA = "pip install 'lobby-sim[ray]'"
MINARI_EXTRA = "pip install 'lobby-sim[minari]'"


class MissingExtra(ImportError, ValueError):
    """An optional dependency is not installed (the message names the extra to install).

    Also a ``ValueError``, so command lines that report bad input in one line report this too.
    """


class RayUnavailable(ValueError):
    """No Ray cluster could be reached or started (one line naming the address)."""


class TaskLost(RuntimeError):
    """A Ray task's worker died on every try (killed, preempted, out of memory)."""


def import_ray():
    """The ``ray`` module, or :class:`MissingExtra` naming the extra."""
    try:
        import ray
    except ImportError:
        raise MissingExtra(f"Ray is not installed: {RAY_EXTRA}") from None
    return ray


def code_root() -> str:
    """The directory that holds the ``lobby_sim``, ``envs`` and ``policies`` packages in use."""
    return str(Path(__file__).resolve().parents[1])


def _check_reachable(address: str) -> None:
    """Fail fast, in one line, when nothing listens at a HOST:PORT address."""
    hostport = address.split("://", 1)[-1]
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise RayUnavailable(f"--ray {address}: expected 'auto', HOST:PORT or ray://HOST:PORT "
                             "(or --ray alone to start a local cluster)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise RayUnavailable(
            f"--ray {address}: no Ray cluster answers at {host}:{port} ({reason}); start one "
            "with `ray start --head`, join this machine's with --ray auto, or give --ray alone "
            "for a local cluster") from None


def connect(address: str | None = LOCAL, num_cpus: int | None = None) -> bool:
    """Connect this process to a Ray cluster (start a local one for ``LOCAL`` or ``None``).

    Already connected: nothing is done (tests and callers may start one cluster and reuse it).
    The workers get this process's code first on their ``PYTHONPATH`` (``runtime_env``), so a
    local cluster runs exactly the checkout the driver runs; on other machines that path is
    absent and their installed lobby-sim is used.

    Args:
        address: ``None`` / ``"local"`` (start a local cluster), ``"auto"``, ``HOST:PORT`` or
            ``ray://HOST:PORT``.
        num_cpus: CPUs of a local cluster (default: all of this machine's).

    Returns:
        True when this call started (or joined) the cluster, so the caller should disconnect.

    Raises:
        MissingExtra: Ray is not installed.
        RayUnavailable: nothing answers at ``address``.
    """
    ray = import_ray()
    address = LOCAL if address is None else str(address)
    if address not in (LOCAL, "auto"):
        _check_reachable(address)
    if ray.is_initialized():
        return False
    path = os.pathsep.join(p for p in (code_root(), os.environ.get("PYTHONPATH")) if p)
    kwargs: dict[str, Any] = {"runtime_env": {"env_vars": {"PYTHONPATH": path}},
                              "logging_level": "warning", "log_to_driver": True}
    if address == LOCAL:
        kwargs.update(include_dashboard=False, num_cpus=num_cpus)
    try:
        ray.init(address=address, **kwargs)
    except ConnectionError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RayUnavailable(f"--ray {address}: cannot join a Ray cluster ({first}); start one "
                             "with `ray start --head`, or give --ray alone for a local "
                             "cluster") from None
    return True


class SerialExecutor:
    """Runs every task in this process, in order."""

    name = "serial"
    workers = 1

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """``fn(item)`` for each item, in order."""
        for item in items:
            yield fn(item)

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ProcessExecutor(SerialExecutor):
    """A pool of ``workers`` spawned processes on this machine.

    Each worker has a pipe of its own and takes one task at a time; nothing is shared between
    workers. ``multiprocessing.Pool`` shares one task queue and its lock among them, so a worker
    killed while it waits for a task (a SIGTERM to the job's process group, an out-of-memory
    kill) dies holding that lock, and ``Pool.terminate`` then waits for it for ever: the job
    hung instead of stopping. Here a worker that dies is seen at once: the job fails with
    its exit code, or, when the signal that killed it reaches this process too, stops as that
    signal says.

    Args:
        workers: processes (>= 1; one runs the tasks in this process).
    """

    name = "processes"

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError(f"workers: expected at least 1, got {workers}")
        self.workers = workers

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """``fn(item)`` in the pool, yielded as each finishes (``fn`` must be picklable).

        An exception raised by ``fn`` is raised here (the worker's traceback in its notes).
        """
        items = list(items)
        if self.workers == 1 or len(items) < 2:
            yield from super().imap_unordered(fn, items)
            return
        import multiprocessing as mp
        from multiprocessing.connection import wait

        ctx = mp.get_context("spawn")
        workers = []
        for _ in range(min(self.workers, len(items))):
            mine, theirs = ctx.Pipe()
            proc = ctx.Process(target=_pool_worker, args=(fn, theirs), daemon=True)
            proc.start()
            theirs.close()
            workers.append((proc, mine))
        todo = iter(items)
        try:
            busy = {}
            for proc, conn in workers:  # one task each to start
                item = next(todo, _DONE)
                if item is not _DONE:
                    _send(conn, proc, item)
                    busy[conn] = proc
            while busy:
                ready = wait([*busy, *(p.sentinel for p in busy.values())])
                for conn in [c for c in busy if c in ready or busy[c].sentinel in ready]:
                    proc = busy.pop(conn)
                    try:  # a dead worker's pipe end is closed: EOF, once its answers are read
                        ok, value = conn.recv()
                    except EOFError:
                        _worker_died(proc)
                    if not ok:
                        raise value
                    item = next(todo, _DONE)
                    if item is not _DONE:
                        _send(conn, proc, item)
                        busy[conn] = proc
                    yield value
        finally:
            for proc, conn in workers:
                conn.close()  # an idle worker ends when its pipe closes
                if proc.is_alive():
                    proc.terminate()
                proc.join()


_DONE = object()


def _send(conn: Any, proc: Any, item: Any) -> None:
    """Give a worker its next task; one that has died since its last answer fails the job."""
    try:
        conn.send(item)
    except OSError:  # BrokenPipeError, ConnectionResetError
        _worker_died(proc)


def _pool_worker(fn: Callable[[Any], Any], conn: Any) -> None:
    """A :class:`ProcessExecutor` worker: ``fn`` of each item received, until the pipe closes.

    A pipe closed or reset by the main process (the job is done, or stopping) ends the worker
    quietly.
    """
    import traceback

    leave_stops_to_parent()
    try:
        while True:
            item = conn.recv()
            try:
                reply = (True, fn(item))
            except Exception as exc:  # noqa: BLE001 - raised again in the main process
                exc.add_note(f"in a worker process:\n{traceback.format_exc()}")
                reply = (False, exc)
            try:
                conn.send(reply)
            except OSError:
                raise
            except Exception as exc:  # noqa: BLE001 - a result or error that does not pickle
                conn.send((False, RuntimeError(f"a worker's result could not be sent back: "
                                               f"{type(exc).__name__}: {exc}")))
    except (EOFError, OSError):
        return


def _worker_died(proc: Any) -> NoReturn:
    """Raise for a worker that ended without answering its task.

    Killed by a signal sent to the whole process group (Ctrl-C is ignored by workers, so
    SIGTERM): this process gets it too, and its handler, given a moment, stops the job as that
    signal should, rather than this error.
    """
    import time

    proc.join()
    if proc.exitcode is not None and proc.exitcode < 0:
        time.sleep(0.5)
    raise RuntimeError(f"a worker process ended (exit code {proc.exitcode}) before it finished "
                       "its task")


def leave_stops_to_parent() -> None:
    """How a worker process takes the signals that stop a job: call first thing in the worker.

    Ctrl-C is ignored: the terminal sends SIGINT to the whole process group, and the main
    process alone stops, says in one line what was kept, and closes its workers (or its exit
    ends them), instead of a traceback from each worker. SIGTERM keeps (or, in a forked
    worker, gets back) its default, ending the worker at once: it is what a parent uses to
    stop its workers (:class:`ProcessExecutor`, ``Process.terminate``), and a forked worker
    would otherwise inherit the command line's handler (:func:`policies.cli.main.main`) and
    raise in its loop.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class RayExecutor(SerialExecutor):
    """One Ray task per item, on a local cluster or one it joins.

    Ray's presence is checked, and a running cluster (``auto``, HOST:PORT) joined, at
    construction; a local cluster is started on first use. A cluster this executor started or
    joined is left by :meth:`close`. At most ``max_in_flight`` tasks are submitted at once, so
    the results waiting in the object store stay bounded.

    Args:
        address: ``None`` / ``"local"`` (start a local cluster), ``"auto"``, ``HOST:PORT`` or
            ``ray://HOST:PORT``.
        max_retries: times a task is retried when its worker dies (not when it raises).
        num_cpus: CPUs of a local cluster it starts (default: all); a task takes one.
        max_in_flight: tasks submitted at once (default: twice the cluster's CPUs).
    """

    name = "ray"

    def __init__(self, address: str | None = None, max_retries: int = 3,
                 num_cpus: int | None = None, max_in_flight: int | None = None):
        import_ray()  # fail now, in one line, not after work has started
        self.address = LOCAL if address is None else str(address)
        if self.address not in (LOCAL, "auto"):
            _check_reachable(self.address)
        self.max_retries = max_retries
        self.num_cpus = num_cpus
        self.max_in_flight = max_in_flight
        self._started = False
        self._connected = False
        if self.address != LOCAL:  # joining is cheap: find out now whether there is a cluster
            self._connect()

    def _connect(self):
        ray = import_ray()
        if not self._connected:
            self._started = connect(self.address, self.num_cpus)
            self._connected = True
        return ray

    @property
    def workers(self) -> int:
        """CPUs of the cluster (the tasks that run at once); 0 before it is connected."""
        if not self._connected:
            return 0
        return int(import_ray().cluster_resources().get("CPU", 1))

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """``fn(item)`` as Ray tasks, yielded as each finishes.

        ``fn`` must be importable by the workers (a module-level function of lobby-sim) or
        picklable by value (cloudpickle). An exception raised by a task is raised here.
        """
        pending = list(items)[::-1]
        if not pending:
            return
        ray = self._connect()
        remote = ray.remote(max_retries=self.max_retries, num_cpus=1)(fn)
        limit = self.max_in_flight or max(2 * self.workers, 1)
        running: list = []
        try:
            while pending or running:
                while pending and len(running) < limit:
                    running.append(remote.remote(pending.pop()))
                ready, running = ray.wait(running, num_returns=1)
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayTaskError as exc:  # the task raised: raise that
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, Exception):
                        raise cause from exc
                    raise
                except ray.exceptions.RayError as exc:  # lost after every retry
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    raise TaskLost(f"a Ray task of {getattr(fn, '__name__', fn)} was lost "
                                   f"after {self.max_retries} retries ({type(exc).__name__}: "
                                   f"{first})") from exc
                yield result
        finally:
            for ref in running:  # an error or an abandoned generator: stop the rest
                ray.cancel(ref, force=True)

    def close(self) -> None:
        """Shut the cluster down if this executor started it."""
        if self._started:
            import_ray().shutdown()
        self._started = self._connected = False


def make_executor(workers: int = 1, ray: str | None = None) -> SerialExecutor:
    """The executor of a command line: Ray when ``ray`` is given, else ``workers`` processes.

    Args:
        workers: processes on this machine (without ``ray``).
        ray: a Ray address (``"local"`` to start a local cluster), or None for no Ray.
    """
    if ray is not None:
        return RayExecutor(ray)
    return ProcessExecutor(workers) if workers > 1 else SerialExecutor()
