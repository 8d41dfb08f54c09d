"""An older commit checked out beside this tree, for benchmarks that time both in turns.

This machine's speed drifts by tens of percent within an hour, so a speed-up is only seen by
running both versions alternately, several times, within minutes (``compare_*.py``).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


@contextlib.contextmanager
def commit_worktree(commit: str, folder: Path) -> Iterator[Path]:
    """``commit`` checked out (detached) in ``folder``, a git worktree removed afterwards."""
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(folder),
                    commit], check=True)
    try:
        yield folder
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(folder)],
                       check=False)


def run_in_tree(tree: Path, script: Path, *args: str) -> str:
    """The last line ``script`` prints, run with ``tree`` first on the import path."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, str(script), *args], cwd=tree, env=env, check=True,
                         capture_output=True, text=True).stdout
    return out.strip().splitlines()[-1]
