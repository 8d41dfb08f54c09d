"""Stop requests (Ctrl-C, SIGTERM) held back while a file is being written.

A signal handler's exception is raised at whatever bytecode the main thread is running. Inside
some C calls it is not an exception the caller can catch as such: numpy's ``tofile`` (under
``np.save``) swallows it and raises ``TypeError: expected str, bytes or os.PathLike object, not
BufferedWriter`` instead, so a job stopped in the middle of writing a shard ended with a
traceback and status 1 rather than its one stop line. The command line's handlers therefore call
:func:`stop`, which raises at once outside a :func:`held` block and, inside one, keeps the
exception until the block ends (the write finished and renamed), then raises it.

Only the main thread runs Python signal handlers, so only its blocks count: a write in another
thread neither holds a stop back nor receives it.

Example:
    >>> written = []
    >>> with held():
    ...     stop(RuntimeError("stop"))  # as a handler would, mid-write: kept for now
    ...     written.append("shard")
    Traceback (most recent call last):
    RuntimeError: stop
    >>> written
    ['shard']
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

__all__ = ["held", "stop"]


class _State(threading.local):
    depth = 0  # nesting of held() blocks in this thread
    pending: BaseException | None = None  # the stop kept for the end of the outermost block


_state = _State()


@contextlib.contextmanager
def held() -> Iterator[None]:
    """Hold stops back for the block; one that came meanwhile is raised when it ends.

    Keep blocks short (one file's write and rename): a stop waits for the block to finish.
    A kept stop replaces an error the block raised (the job is being stopped either way).
    """
    _state.depth += 1
    try:
        yield
    finally:
        _state.depth -= 1
        if _state.depth == 0 and _state.pending is not None:
            kept, _state.pending = _state.pending, None
            raise kept


def stop(exc: BaseException) -> None:
    """Raise ``exc`` now, or at the end of the current :func:`held` block if one is open.

    Called from a signal handler (so in the main thread) with the exception that stops the job.
    """
    if _state.depth > 0:
        if _state.pending is None:  # a second signal during the same write changes nothing
            _state.pending = exc
        return
    raise exc
