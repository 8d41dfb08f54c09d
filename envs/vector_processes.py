"""B lobbies over P worker processes, observations in shared memory (for more than one core).

Each worker holds a :class:`envs.vector.LobbyVectorEnv` of its share of the lobbies and writes
their observations into shared-memory arrays that the parent reads as its batch: what travels
through the pipes is the actions, rewards, flags and infos (about 1 KB per lobby), never the
frames (400 KB per lobby at D 512, float32). ``SyncVectorEnv``'s semantics throughout:
``NEXT_STEP`` autoreset, lobby i of ``reset(seed=s)`` seeded ``s + i``; lobby i equals lobby i of
a one-process :class:`LobbyVectorEnv` of the same B, bit for bit.

Workers are forked where the platform can (as ``AsyncVectorEnv`` does: fast, and scripts need no
``if __name__ == "__main__"`` guard; the workers use numpy and pymunk only, never torch), else
spawned; ``context`` picks another start method. Spawned workers get one BLAS thread each, so P
workers on P cores do not fight over them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Sequence
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from envs.executors import leave_stops_to_parent
from envs.lobby_env import LobbyGreetingEnv
from envs.vector import (
    LobbyVectorEnv,
    PerLobbyVectorEnv,
    check_autoreset_mode,
    check_num_envs,
    check_processes,
    checked_actions,
)

ORPHAN_CHECK_SECONDS = 1.0
"""How often an idle worker checks that its parent process still lives [s]."""

_ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def split(num_envs: int, processes: int) -> list[tuple[int, int]]:
    """``(first lobby, count)`` per process, as even as possible (the first ones get more)."""
    base, extra = divmod(num_envs, processes)
    out, start = [], 0
    for p in range(processes):
        n = base + (p < extra)
        out.append((start, n))
        start += n
    return out


def _views(shared: dict[str, Any], layout: dict[str, tuple[tuple[int, ...], str]]
           ) -> dict[str, np.ndarray]:
    return {k: np.frombuffer(shared[k], dtype=np.dtype(dt)).reshape(shape)
            for k, (shape, dt) in layout.items()}


def _worker(pipe: Connection, shared: dict[str, Any],
            layout: dict[str, tuple[tuple[int, ...], str]], start: int, count: int,
            kwargs: dict[str, Any]) -> None:
    """A worker's loop: build its lobbies on views of the shared arrays, answer commands.

    Ctrl-C is ignored here: the terminal sends it to the whole process group, and the parent
    alone stops (it closes the workers, or its exit ends these daemonic ones), with one message
    instead of a traceback from each worker. SIGTERM ends the worker at once, never the handler
    a forked worker would inherit (:func:`envs.executors.leave_stops_to_parent`). A worker
    whose parent died without closing it exits within ``ORPHAN_CHECK_SECONDS``.
    """
    leave_stops_to_parent()
    parent = os.getppid()
    try:
        full = _views(shared, layout)
        env = LobbyVectorEnv(count, copy=False,
                             obs_buffers={k: v[start:start + count] for k, v in full.items()},
                             **kwargs)
        pipe.send(("ok", None))
    except Exception as exc:  # the parent re-raises it
        pipe.send(("error", exc))
        return
    while True:
        # A parent killed outright (SIGTERM, SIGKILL, out of memory) never closes its pipes,
        # and a forked sibling holds copies of them, so recv() alone would wait forever.
        while not pipe.poll(ORPHAN_CHECK_SECONDS):
            if os.getppid() != parent:
                return
        try:
            cmd, arg = pipe.recv()
        except EOFError:  # the parent is gone
            return
        try:
            if cmd == "step":
                result = env.step_lobbies(arg)
            elif cmd == "reset":
                result = env.reset_lobbies(*arg)
            elif cmd == "get_attr":
                result = env.get_attr(arg)
            elif cmd == "render":
                result = env.render()
            elif cmd == "close":
                env.close()
                pipe.send(("ok", None))
                return
            else:
                raise ValueError(f"unknown command {cmd!r}")
            pipe.send(("ok", result))
        except Exception as exc:
            pipe.send(("error", exc))


class ProcessLobbyVectorEnv(PerLobbyVectorEnv):
    """B lobbies split over ``processes`` worker processes; observations in shared memory.

    Args:
        num_envs: B, the number of lobbies.
        processes: P >= 1 worker processes (at most B); lobbies are split as evenly as possible.
        copy: return copies of the shared batch arrays (True); False returns the shared arrays,
            which the next step overwrites.
        context: the multiprocessing start method; None: "fork" where available, else "spawn".
        kwargs: :class:`LobbyVectorEnv`'s and :class:`LobbyGreetingEnv`'s arguments.
    """

    def __init__(self, num_envs: int = 8, processes: int = 2, *, copy: bool = True,
                 context: str | None = None, **kwargs: Any):
        self.num_envs = check_num_envs(num_envs)
        if check_processes(processes) > self.num_envs:
            raise ValueError(f"processes: expected at most num_envs = {self.num_envs} worker"
                             f" processes, got {processes}")
        self.autoreset_mode = check_autoreset_mode(kwargs.get("autoreset_mode",
                                                              AutoresetMode.NEXT_STEP))
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        env_kwargs = {k: v for k, v in kwargs.items()
                      if k not in ("max_episode_steps", "autoreset_mode")}
        probe = LobbyGreetingEnv(**env_kwargs)  # the spaces, and a clear error in this process
        self.render_mode = probe.render_mode
        self.single_observation_space = probe.observation_space
        self.single_action_space = probe.action_space
        probe.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.copy = bool(copy)
        self.processes = processes
        if context is None:
            context = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        if context not in mp.get_all_start_methods():
            raise ValueError(f"context: expected one of {mp.get_all_start_methods()}, got"
                             f" {context!r}")
        ctx = mp.get_context(context)
        layout = {k: (s.shape, s.dtype.str) for k, s in self.observation_space.spaces.items()}
        shared = {k: ctx.RawArray("b", int(np.prod(shape)) * np.dtype(dt).itemsize)
                  for k, (shape, dt) in layout.items()}
        self._obs = _views(shared, layout)
        self._parts = split(self.num_envs, processes)
        self._pipes: list[Connection] = []
        self.worker_processes: list[mp.process.BaseProcess] = []
        """The worker processes, one per share of the lobbies."""
        saved = {k: os.environ.get(k) for k in _ONE_THREAD}
        os.environ.update(_ONE_THREAD)  # the children inherit the environment at spawn
        try:
            for start, count in self._parts:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, daemon=True, name=f"lobby-vec-{start}",
                                   args=(child, shared, layout, start, count, kwargs))
                proc.start()
                child.close()
                self._pipes.append(parent)
                self.worker_processes.append(proc)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self._closed_workers = False
        try:
            self._gather()
        except BaseException:
            self.close_extras()
            raise

    def _gather(self) -> list[Any]:
        """Each worker's answer; a worker's exception is raised here, as it was raised there."""
        answers, error = [], None
        for pipe in self._pipes:
            try:
                status, value = pipe.recv()
            except EOFError:
                status, value = "error", RuntimeError("a lobby worker process died")
            if status == "error" and error is None:
                error = value
            answers.append(value)
        if error is not None:
            raise error
        return answers

    def reset_per_lobby(self, seeds: Sequence[int | None], options: dict[str, Any] | None = None
                        ) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
        """:meth:`reset` with one seed per lobby, infos as a list of per-lobby dicts."""
        for pipe, (start, count) in zip(self._pipes, self._parts):
            pipe.send(("reset", (list(seeds[start:start + count]), options)))
        infos = [info for part in self._gather() for info in part]
        return self._out(), infos  # after the gather: the workers have written the frames

    def step_per_lobby(self, actions: np.ndarray) -> tuple[
            dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """:meth:`step` with the infos as a list of per-lobby dicts (what SB3 wants)."""
        actions = checked_actions(self.action_space, actions)
        for pipe, (start, count) in zip(self._pipes, self._parts):
            pipe.send(("step", actions[start:start + count]))
        parts = self._gather()
        rewards = np.concatenate([p[0] for p in parts])
        terminated = np.concatenate([p[1] for p in parts])
        truncated = np.concatenate([p[2] for p in parts])
        infos = [info for p in parts for info in p[3]]
        return self._out(), rewards, terminated, truncated, infos

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute ``name`` of every lobby's env (pickled back from the workers)."""
        for pipe in self._pipes:
            pipe.send(("get_attr", name))
        return tuple(v for part in self._gather() for v in part)

    def render(self) -> tuple[np.ndarray | None, ...] | None:
        """Each lobby's top-down picture (``render_mode="rgb_array"``), else None."""
        if self.render_mode is None:
            return None
        for pipe in self._pipes:
            pipe.send(("render", None))
        return tuple(v for part in self._gather() for v in part)

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the worker processes (asked first, terminated after 10 s)."""
        if self._closed_workers:
            return
        self._closed_workers = True
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for pipe, proc in zip(self._pipes, self.worker_processes):
            try:
                if pipe.poll(10):
                    pipe.recv()
            except (EOFError, OSError):
                pass
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
            pipe.close()

    def __del__(self) -> None:
        if getattr(self, "worker_processes", None) and not getattr(self, "_closed_workers", True):
            self.close_extras()
