"""Data-parallel behaviour cloning over a few processes of one machine, one thread each.

Why processes and not threads: the cpu preset's layers are small (a 64-sample batch holds ~1,200
valid tokens of width 128), so torch's intra-op threads scale poorly on them (2 threads trained
~1.25x faster than 1), and when another process takes one of the two cores, every one of a
step's hundreds of parallel regions waits for the descheduled thread: training fell from ~300 to
~20 samples/s. Two single-threaded processes each run a share of every batch (balanced by its
windows' valid tokens, :func:`policies.train.bc._rank_batches`) and add their gradients once
per step; when a core is taken they slow down to the share of the machine they
get, nothing more.

The result is the single-process result: each process's loss terms are its sums divided by the
*whole* batch's counts (:func:`policies.model.losses.tfvt_loss`'s ``totals``), the gradients are
summed, and a parameter that no process used keeps ``grad = None`` (Adam then skips it, as in one
process). Only dropout differs: each process draws its own masks.

The calling process is rank 0 (it keeps the model, writes the files, calls the callbacks and
shows the progress bars); the others are started with ``spawn`` and get their own copy of the
model, the datasets and the settings by pickling (:class:`envs.dataset.EpisodeDataset` pickles
as its path).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist

from envs.executors import leave_stops_to_parent

__all__ = ["Group", "run_parallel", "usable_cores"]

TIMEOUT = timedelta(minutes=30)
"""How long a collective may wait for a peer (a validation pass of a large run included)."""


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@dataclass
class Group:
    """This process's place in a data-parallel group (``world == 1``: training alone).

    Attributes:
        rank: 0 for the calling process, 1.. for the spawned ones.
        world: number of processes.
    """

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this process writes files, reports progress and calls back."""
        return self.rank == 0

    def all_sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """``tensor`` summed over the group, in place (returned for chaining)."""
        if self.world > 1:
            dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        return tensor

    def start_sum(self, tensor: torch.Tensor) -> Callable[[], torch.Tensor]:
        """Begin summing ``tensor`` over the group, in place; call the result to wait for it.

        Lets a process go on computing while the sum travels (one process: nothing to wait).
        """
        if self.world == 1:
            return lambda: tensor
        work = dist.all_reduce(tensor, op=dist.ReduceOp.SUM, async_op=True)

        def wait() -> torch.Tensor:
            work.wait()
            return tensor

        return wait

    def gather(self, obj: Any) -> list[Any]:
        """Every process's ``obj``, in rank order (picklable objects)."""
        if self.world == 1:
            return [obj]
        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj``, on every process."""
        if self.world == 1:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def sum_gradients(self, params: Sequence[torch.nn.Parameter]) -> None:
        """Add up the gradients of ``params`` over the group, in one collective.

        A parameter with no gradient in any process keeps ``grad = None``.
        """
        if self.world == 1:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flags = torch.tensor([p.grad is not None for p in params], dtype=torch.float32)
        flat = torch.cat([g.reshape(-1) for g in grads] + [flags])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        used = flat[-len(params):] > 0
        offset = 0
        for p, g, ok in zip(params, grads, used.tolist()):
            n = g.numel()
            # Views of this step's fresh buffer (no copy): nothing else holds it.
            p.grad = flat[offset:offset + n].view_as(p) if ok else None
            offset += n


class _Reports:
    """What the spawned ranks tell rank 0: ready to join, task finished, or an error.

    One queue (ranks put ``(rank, kind, detail)``); rank 0 drains it into the sets below.
    """

    def __init__(self, ctx: Any):
        self.queue = ctx.SimpleQueue()
        self.ready: set[int] = set()
        self.finished: set[int] = set()
        self.errors: dict[int, str] = {}

    def put(self, rank: int, kind: str, detail: str = "") -> None:
        """Report from a spawned rank (``kind``: "ready", "finished" or "error")."""
        self.queue.put((rank, kind, detail))

    def drain(self) -> _Reports:
        """Take every report sent so far (rank 0)."""
        while not self.queue.empty():
            rank, kind, detail = self.queue.get()
            if kind == "error":
                self.errors[rank] = detail
            else:
                getattr(self, kind).add(rank)
        return self

    def first_error(self) -> str | None:
        """The lowest failed rank's error and traceback, if any rank reported one."""
        self.drain()
        return self.errors[min(self.errors)] if self.errors else None


def _leave_group(finished: bool) -> None:
    """Leave the group; after a finished task, only once every rank has finished too.

    The barrier keeps a rank from closing its connections while a peer's last collective may
    still be sending to it (a crash in gloo's transport threads otherwise, seldom).
    """
    try:
        if finished:
            dist.barrier()
    except RuntimeError:
        pass  # a peer gone after its task: rank 0's _check_children says which and how
    finally:
        dist.destroy_process_group()


def _child(rank: int, world: int, store: str, payload: bytes, reports: _Reports) -> None:
    """Entry point of a spawned rank: join the group, run ``fn(group, *args)``, leave.

    It reports "ready" once its task is unpickled (rank 0 joins only then) and "finished" once
    the task has returned, before leaving the group; then it ends with ``os._exit(0)``: the
    interpreter's own shutdown, which frees what gloo's threads still hold, once crashed a
    finished rank (SIGABRT, "terminate called without an active exception").
    """
    # Ctrl-C is rank 0's to handle (one line); it then stops this process. SIGTERM ends it.
    leave_stops_to_parent()
    torch.set_num_threads(1)
    try:
        fn, args = pickle.loads(payload)
        reports.put(rank, "ready")
        dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank,
                                world_size=world, timeout=TIMEOUT)
        done = False
        try:
            fn(Group(rank, world), *args)
            done = True
            reports.put(rank, "finished")
        finally:
            _leave_group(done)
    except BaseException as exc:  # noqa: BLE001 - reported to rank 0, then re-raised
        reports.put(rank, "error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
        raise
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


SPAWN_HINT = ("a script that trains with processes > 1 must start training under "
              "`if __name__ == \"__main__\":`, because spawn re-imports it in each process")


def _join_group(store: str, world: int, children: Sequence[Any], reports: _Reports) -> None:
    """Join the group as rank 0 once every peer is ready; fail at once if one dies first.

    ``init_process_group`` would wait for a dead peer for the whole :data:`TIMEOUT` (30 min),
    and cannot be called off: a peer that cannot unpickle its task, runs out of memory loading
    it, or re-imports an unguarded script under spawn never arrives. So rank 0 waits for every
    peer's "ready" (sent just before it joins), watching for deaths, and joins only then.
    """
    while len(reports.drain().ready) < len(children):
        dead = [c for rank, c in enumerate(children, start=1)
                if c.exitcode is not None and rank not in reports.ready]
        if dead:
            c = dead[0]
            detail = reports.first_error() or f"exit code {c.exitcode}; {SPAWN_HINT}"
            raise RuntimeError(f"data-parallel training: process {c.name} stopped before "
                               f"joining the group: {detail}")
        time.sleep(0.05)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=0, world_size=world,
                            timeout=TIMEOUT)


def _check_children(children: Sequence[Any], reports: _Reports) -> None:
    """Raise if a joined peer failed; warn if one that had finished its share crashed after.

    Rank 0 holds the whole result once every rank has finished its task, so a peer that then
    fails while leaving the group costs nothing: the run is kept, with a warning.
    """
    reports.drain()
    for rank, c in enumerate(children, start=1):
        if c.exitcode == 0:
            continue
        error = reports.first_error()
        if error is not None:
            raise RuntimeError(f"data-parallel training: process {c.name} failed: {error}")
        if rank not in reports.finished:
            raise RuntimeError(f"data-parallel training: process {c.name} failed: "
                               f"exit code {c.exitcode}")
        warnings.warn(f"data-parallel training: process {c.name} ended with exit code "
                      f"{c.exitcode} after its share of the training was done; the result is "
                      f"complete", RuntimeWarning, stacklevel=3)


def run_parallel(world: int, fn: Callable[..., Any], args: tuple,
                 main_kwargs: dict[str, Any] | None = None) -> Any:
    """Run ``fn(group, *args)`` on ``world`` processes, this one being rank 0.

    ``fn`` and ``args`` must be picklable (the other ranks are spawned); ``main_kwargs`` are
    passed to rank 0 only (callbacks, which need not pickle). Rank 0's return value is
    returned. This process uses one thread while the group runs (restored afterwards).

    Raises:
        RuntimeError: another rank failed (its error and traceback in the message), or an
            error of rank 0 itself.
    """
    main_kwargs = main_kwargs or {}
    if world <= 1:
        return fn(Group(), *args, **main_kwargs)
    if dist.is_initialized():
        raise RuntimeError("data-parallel training inside another process group is not "
                           "supported: use processes=1")
    tmp = tempfile.mkdtemp(prefix="lobby-sim-dp-")
    store = os.path.join(tmp, "store")
    ctx = mp.get_context("spawn")
    reports = _Reports(ctx)
    # Plain pickle, not multiprocessing's: that one moves tensors to shared memory, so every
    # process would update the same parameters.
    payload = pickle.dumps((fn, args), protocol=pickle.HIGHEST_PROTOCOL)
    children = [ctx.Process(target=_child, args=(r, world, store, payload, reports),
                            daemon=True, name=f"bc-rank-{r}") for r in range(1, world)]
    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for c in children:
            c.start()
        _join_group(store, world, children, reports)
        done = False
        try:
            result = fn(Group(0, world), *args, **main_kwargs)
            done = True
        except Exception as exc:
            # A peer that failed first makes rank 0's collective fail: report the cause.
            for c in children:
                c.join(timeout=10)
            error = reports.first_error()
            if error is not None:
                raise RuntimeError(f"data-parallel training: another process failed: "
                                   f"{error}") from exc
            raise
        finally:
            _leave_group(done)
        for c in children:
            c.join()
        _check_children(children, reports)
        return result
    finally:
        for c in children:
            if c.is_alive():
                c.terminate()
                c.join()
        torch.set_num_threads(old_threads)
        shutil.rmtree(tmp, ignore_errors=True)
