"""A finetune run's ``progress.csv`` in a few parts: the signals that show drift or collapse.

SB3 logs one row per rollout (``time/total_timesteps``, the update's losses, and this project's
``rollout/trigger_rate``, ``rollout/category_*`` and ``train/kl_to_bc``). A long run has hundreds
of rows; :func:`summarize` splits them, in order, into ``parts`` equal runs of rows and averages
each signal over each part (a row's empty cell, a signal not logged on that update, is skipped),
so that "the KL to BC rose while photo poses gave way to welcomes" is one table to read.

Example (the ``lobby-sim ppo-summary`` command prints the table):
    >>> rows = [{"time/total_timesteps": "1024", "rollout/trigger_rate": "0.02"},
    ...         {"time/total_timesteps": "2048", "rollout/trigger_rate": "0.04"}]
    >>> [round(p["means"]["rollout/trigger_rate"], 3) for p in summarize_rows(rows, 2)]
    [0.02, 0.04]
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from policies.train.progress_csv import STEP_KEY

SIGNALS = {
    "rollout/trigger_rate": "trigger rate",
    "train/kl_to_bc": "KL to BC [nats]",
    "train/kl_coef": "KL weight",
    "train/explained_variance": "explained variance",
    "train/value_loss": "value loss",
    "rollout/ep_rew_mean": "episode reward (rollouts)",
}
"""The per-update signals summarised, with their column titles."""

CATEGORY_PREFIX = "rollout/category_"
MIN_CATEGORY_SHARE = 0.005
"""Categories below this share of the run's greetings in every part are left out."""


def _mean(rows: list[dict[str, str]], key: str) -> float:
    values = [float(r[key]) for r in rows if r.get(key, "") not in ("", None)]
    return sum(values) / len(values) if values else math.nan


def summarize_rows(rows: list[dict[str, str]], parts: int) -> list[dict]:
    """Means of every logged column over ``parts`` consecutive, equal runs of rows.

    Args:
        rows: progress rows in logging order (``csv.DictReader``'s), each with ``STEP_KEY``.
        parts: how many parts (fewer if there are fewer rows).

    Returns:
        One dict per part: ``first`` and ``last`` env-steps of its rows, and ``means`` (column
        -> mean, NaN where the part never logged it).
    """
    if parts < 1:
        raise ValueError(f"parts: expected at least 1, got {parts}")
    parts = min(parts, len(rows))
    keys = list(rows[0]) if rows else []
    out = []
    for i in range(parts):
        chunk = rows[i * len(rows) // parts:(i + 1) * len(rows) // parts]
        out.append({"first": int(float(chunk[0][STEP_KEY])),
                    "last": int(float(chunk[-1][STEP_KEY])),
                    "means": {k: _mean(chunk, k) for k in keys if k != STEP_KEY}})
    return out


def summarize(run: str | Path, parts: int = 4) -> list[dict]:
    """:func:`summarize_rows` of ``RUN/progress.csv``.

    Raises:
        FileNotFoundError: the run has no ``progress.csv`` (not a finetune run).
        ValueError: the file has no rows or no ``time/total_timesteps`` column.
    """
    path = Path(run) / "progress.csv"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: expected rows of a finetune run, got none")
    if STEP_KEY not in rows[0]:
        raise ValueError(f"{path}: expected a {STEP_KEY!r} column")
    return summarize_rows(rows, parts)


def _cell(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def format_summary(summary: list[dict], run: str | Path) -> str:
    """A markdown report: the signals per part, then the category mix of the greetings per part."""
    signals = [k for k in SIGNALS if any(not math.isnan(p["means"].get(k, math.nan))
                                         for p in summary)]
    cats = sorted({k for p in summary for k, v in p["means"].items()
                   if k.startswith(CATEGORY_PREFIX) and v >= MIN_CATEGORY_SHARE})
    lines = [f"# PPO progress of {run}, in {len(summary)} parts (means over each part's updates)",
             "", "| env-steps | " + " | ".join(SIGNALS[k] for k in signals) + " |",
             "|---|" + "---:|" * len(signals)]
    for p in summary:
        lines.append(f"| {p['first']}-{p['last']} | "
                     + " | ".join(_cell(p["means"].get(k, math.nan), 3) for k in signals) + " |")
    if cats:
        lines += ["", "Share of the rollouts' greetings by category:", "",
                  "| env-steps | " + " | ".join(c[len(CATEGORY_PREFIX):] for c in cats) + " |",
                  "|---|" + "---:|" * len(cats)]
        for p in summary:
            lines.append(f"| {p['first']}-{p['last']} | " + " | ".join(
                "-" if math.isnan(v := p["means"].get(c, math.nan)) else f"{100 * v:.0f}%"
                for c in cats) + " |")
    return "\n".join(lines) + "\n"
