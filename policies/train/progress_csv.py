"""SB3's ``progress.csv`` log, continued by a resumed run instead of started afresh.

SB3's ``CSVOutputFormat`` opens its file with ``"w+"``, so ``finetune --resume`` used to lose
every row logged before the interruption, i.e. the first part of the learning curve of a long
run. :class:`ContinuedCSV` keeps the rows up to the checkpoint the run resumes from and writes
on after them; rows logged after that checkpoint belong to rollouts the resumed run collects
again, and are dropped. The file stays one table with one header, as SB3 writes it (a key that
first appears later widens the earlier rows, as SB3 does).

It is a streamed log written row by row while training runs, like SB3's own; the one rewrite,
at the start, goes through a temporary file (:mod:`lobby_sim.atomic_write`), so that an
interruption there loses nothing.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from stable_baselines3.common.logger import CSVOutputFormat

from lobby_sim.atomic_write import save_text

STEP_KEY = "time/total_timesteps"
"""The column SB3 writes the env-steps of a row in."""


def rows_until(text: str, steps: int) -> tuple[list[str], list[str]]:
    """The header and the raw data lines of a progress CSV with at most ``steps`` env-steps.

    Args:
        text: the CSV's content.
        steps: env-steps of the checkpoint the run resumes from.

    Returns:
        (keys of the header, kept lines without their newline); ([], []) for an empty file.

    Raises:
        ValueError: a non-empty file without the ``time/total_timesteps`` column.
    """
    lines = text.splitlines()
    if not lines or not lines[0]:
        return [], []
    keys = lines[0].split(",")  # SB3 writes the keys unquoted
    if STEP_KEY not in keys:
        raise ValueError(f"progress.csv: expected a {STEP_KEY!r} column in its header, got "
                         f"{lines[0][:80]!r}")
    col = keys.index(STEP_KEY)
    kept = []
    for line in lines[1:]:
        (row,) = csv.reader(io.StringIO(line))
        value = row[col] if col < len(row) else ""
        if value and float(value) <= steps:
            kept.append(line)
    return keys, kept


class ContinuedCSV(CSVOutputFormat):
    """SB3's CSV writer, continuing ``filename``'s rows up to ``steps`` env-steps.

    Args:
        filename: the progress CSV (need not exist).
        steps: env-steps of the checkpoint the run resumes from (0: a fresh run, nothing kept).
    """

    def __init__(self, filename: str | os.PathLike[str], steps: int):
        path = Path(filename)
        keys: list[str] = []
        if steps > 0 and path.is_file():
            keys, kept = rows_until(path.read_text(), steps)
        if not keys:
            super().__init__(str(path))
            return
        save_text(path, ",".join(keys) + "\n" + "".join(f"{line}\n" for line in kept))
        # SB3's attributes, without its "w+" on the log (which would empty it).
        super().__init__(os.devnull)
        self.file.close()
        # "r+": SB3 rewrites the file in place (seek 0, read, write) when a new key appears.
        self.file = open(path, "r+")  # noqa: SIM115 - closed by SB3's close()
        self.file.seek(0, os.SEEK_END)
        self.keys = keys
