r"""Atomic file writing: the one place where the project writes an output file.

Every writer puts its bytes under a unique temporary name in the target's own folder, then
``os.replace``s it onto the final name, so a reader sees either the old file or the new one,
never half of one, and two writers of the same file cannot trample each other's temporary file
(the name carries the process id and a random part). A crash leaves at most a hidden
``.NAME.*.tmp*`` file behind, never a truncated output.

Nothing here imports torch, matplotlib or rerun (the world package must not depend on them):
the helpers that need them take the object (a figure) or use the torch its caller loaded.

A stop (Ctrl-C, SIGTERM) that comes while a file or folder is being written is held back until
it is written and renamed (:mod:`lobby_sim.stops`): an exception raised inside numpy's writer
would come out as an unrelated ``TypeError``.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> save_json(d / "manifest.json", {"seed": 0}).read_text()
    '{\n "seed": 0\n}\n'
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lobby_sim import stops

__all__ = [
    "atomic_dir",
    "atomic_path",
    "is_temporary",
    "json_safe",
    "save_bytes",
    "save_figure",
    "save_json",
    "save_npy",
    "save_text",
    "save_torch",
    "temporary_name",
]

TMP_MARK = ".tmp"
"""Marker in every temporary name (``.NAME.<pid>-<hex>.tmp<suffix>``); see ``is_temporary``."""


def temporary_name(path: str | os.PathLike[str]) -> Path:
    """A unique temporary sibling of ``path`` that keeps its suffix.

    The suffix is kept because ``np.save`` and ``savefig`` pick the format from it.
    """
    path = Path(path)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    return path.with_name(f".{path.stem}.{tag}{TMP_MARK}{path.suffix}")


def is_temporary(name: str) -> bool:
    """Whether a file name is one of this module's temporary names (left by a crash)."""
    return name.startswith(".") and TMP_MARK in name


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on error it is removed.

    Args:
        path: the final file. Its folder is created if missing.

    Example:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
        >>> with atomic_path(out) as tmp:
        ...     _ = tmp.write_text("hello")
        >>> out.read_text()
        'hello'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        with stops.held():
            yield tmp
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a fresh temporary folder; on success it replaces the folder ``path`` whole.

    An existing ``path`` is removed just before the rename (a folder cannot be replaced onto a
    non-empty one), so readers see the old folder, then briefly none, then the new one, never a
    half-written one. On error the temporary folder is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    tmp.mkdir()
    try:
        with stops.held():
            yield tmp
            if path.exists():
                shutil.rmtree(path)
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_with(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> Path:
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def save_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically. Returns the path."""
    return _write_with(path, lambda tmp: tmp.write_bytes(data))


def save_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically. Returns the path."""
    return _write_with(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _json_default(x: Any) -> Any:
    """Convert numpy scalars and arrays, paths and other objects as JSON can hold them."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def json_safe(x: Any) -> Any:
    """``x`` with non-finite floats (NaN, inf) replaced by ``None``, recursively (JSON has none)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def save_json(path: str | os.PathLike[str], data: Any, indent: int = 1,
              sort_keys: bool = False) -> Path:
    """Write ``data`` as JSON (numpy values converted, anything else by ``str``) atomically."""
    text = json.dumps(data, indent=indent, sort_keys=sort_keys, default=_json_default)
    return save_text(path, text + "\n")


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """``np.save`` to ``path`` (which should end in ``.npy``) atomically, no pickles."""
    return _write_with(path, lambda tmp: np.save(tmp, np.asarray(array), allow_pickle=False))


def save_torch(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save`` of ``obj`` (tensors, state dicts) to ``path`` atomically.

    The world package never imports torch: whoever holds tensors has loaded it already, so the
    module is taken from ``sys.modules``.

    Raises:
        RuntimeError: torch is not loaded (then there is nothing of torch's to save).
    """
    torch = sys.modules.get("torch")
    if torch is None:
        raise RuntimeError("save_torch: torch is not loaded; import torch before saving its "
                           "objects")
    return _write_with(path, lambda tmp: torch.save(obj, tmp))


def save_figure(fig: Any, path: str | os.PathLike[str], **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` (a matplotlib figure; the format from the suffix) to ``path`` atomically."""
    return _write_with(path, lambda tmp: fig.savefig(tmp, **savefig_kwargs))
