"""The threshold a robot acts at, chosen online on validation seeds.

A BC run's operating point H is the max-F1 threshold of its per-step trigger scores on its
validation episodes (:func:`policies.train.validation.operating_threshold`): the point Table I
reports. A robot that acts is scored otherwise: a greeting starts an action that keeps it busy,
a visitor greeted too early or twice responds worse, and what counts is whether visitors engage.
So the threshold it acts at is chosen here on what it does: each candidate H runs the simulated
user study (:func:`policies.eval.online.run_many`) on the same validation seeds, and the one with
the highest mean episode reward (the env's own objective) is kept. The seeds are not the test
seeds of any study in this repo (:data:`VALIDATION_SEED`), and the candidates run on the same
episodes, so their differences are paired.

The choice is recorded where :func:`policies.train.validation.acting_threshold` reads it: the
run's threshold cache, or a pretrained model's record (``acting:<scenario>``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

from policies.eval.online import run_many, summarise

VALIDATION_SEED = 600_000
"""First validation seed of the choice: used by no test set or user study of this repo."""

CANDIDATES = (0.80, 0.85, 0.90, 0.93, 0.95, 0.97)
"""Candidate thresholds, besides the run's own max-F1 point (which is always tried)."""

CRITERION = "mean episode reward"
"""What the choice maximises (ties: the lower threshold, which greets sooner)."""


def check_candidates(candidates: Sequence[float]) -> list[float]:
    """The candidates as floats in (0, 1), or a ``ValueError`` naming the bad one."""
    out = []
    for h in candidates:
        h = float(h)
        if not (math.isfinite(h) and 0.0 < h < 1.0):
            raise ValueError(f"candidates: expected thresholds in (0, 1), got {h}")
        out.append(h)
    return out


def choose_acting_threshold(policy: str | os.PathLike[str], scenario: str,
                            candidates: Sequence[float] = CANDIDATES, episodes: int = 100,
                            seed: int = VALIDATION_SEED, executor=None, progress: bool = False,
                            overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Each candidate H (and the run's max-F1 point) on the same validation seeds; the best.

    Args:
        policy: a BC run directory, ``pretrained`` or an exported pretrained ``.pt``.
        scenario: the lobby (a preset name or a scenario YAML path).
        candidates: thresholds to try besides the max-F1 point.
        episodes: validation episodes per candidate.
        seed: the first validation seed; the episodes are ``seed .. seed + episodes - 1``.
        executor: where the episodes run (:mod:`envs.executors`; default: here).
        progress: show a progress bar per candidate.
        overrides: scenario fields to override (as ``evaluate-online --set``), recorded.

    Returns:
        ``threshold`` (the chosen H), ``max_f1_threshold``, ``criterion``, ``seeds`` (first,
        last), ``scenario`` (its name) and ``candidates``: per H, in increasing order, its
        ``success``, ``annoyance``, ``false_greeting`` and ``reward`` as (value, low, high) of a
        95% interval, and its ``greetings``.

    Raises:
        RunError: ``policy`` is a fine-tuning run (it acts at the threshold it was trained at)
            or has no validation data to find its max-F1 point on.
        ValueError: a candidate outside (0, 1), or ``episodes`` < 1.
    """
    from lobby_sim.config import load_scenario
    from policies.train.pretrained import resolve_run
    from policies.train.run_dir import check_complete
    from policies.train.run_manifest import RunError, read_manifest
    from policies.train.validation import operating_threshold

    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    run = check_complete(resolve_run(policy), option="--policy")
    manifest = read_manifest(run)
    if manifest.get("kind") != "bc":
        raise RunError(f"--policy {policy}: kind {manifest.get('kind')!r}, expected a "
                       "behaviour-cloning run or pretrained model (a fine-tuned policy acts at "
                       "the threshold it was trained at)")
    name = load_scenario(scenario, overrides).name
    max_f1 = operating_threshold(run, name, manifest=manifest)
    tried = sorted(set(check_candidates(candidates)) | {round(max_f1, 4)})
    rows = []
    for h in tried:
        eps = run_many([str(policy)], scenario, episodes, seed, overrides, h, progress,
                       executor)[str(policy)]
        s = summarise(eps)
        rows.append({"threshold": h, **{k: [float(x) for x in s[k]] for k in (
            "success", "annoyance", "false_greeting", "reward")},
            "greetings": int(s["greetings"][0])})
    best = max(rows, key=lambda r: (r["reward"][0], -r["threshold"]))
    return {"scenario": name, "threshold": best["threshold"], "max_f1_threshold": max_f1,
            "criterion": CRITERION, "seeds": [seed, seed + episodes - 1],
            "overrides": dict(overrides or {}), "candidates": rows}


def record_choice(policy: str | os.PathLike[str], choice: dict[str, Any]) -> str:
    """Keep ``choice``'s threshold where ``policy`` acts from; returns where it went.

    A pretrained model (``pretrained`` or a ``.pt``) keeps it in its record (the ``.json``
    beside the weights); a run directory in its threshold cache (``val_threshold.json``).
    """
    from policies.train.pretrained import PRETRAINED, record_pretrained_acting
    from policies.train.validation import record_acting_threshold

    details = {k: v for k, v in choice.items() if k != "threshold"}
    if str(policy) == PRETRAINED or str(policy).endswith(".pt"):
        path = None if str(policy) == PRETRAINED else policy
        return str(record_pretrained_acting(path, choice["scenario"], choice["threshold"],
                                            details))
    record_acting_threshold(policy, choice["scenario"], choice["threshold"], details)
    return str(os.path.join(policy, "val_threshold.json"))


def format_choice(choice: dict[str, Any]) -> str:
    """The candidates as a markdown table, the chosen one in bold."""
    def ci(v, pct):
        m, lo, hi = v
        return (f"{100 * m:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]" if pct
                else f"{m:.2f} [{lo:.2f}, {hi:.2f}]")

    s = choice["seeds"]
    lines = [f"Acting threshold for {choice['scenario']}: H = {choice['threshold']:.3f} "
             f"(highest {choice['criterion']} on validation seeds {s[0]}-{s[1]}; the max-F1 "
             f"point is {choice['max_f1_threshold']:.3f})", "",
             "| H | success | annoyance | false greetings | episode reward | greetings |",
             "|---:|---|---|---|---|---:|"]
    for r in choice["candidates"]:
        h = f"{r['threshold']:.3f}"
        if r["threshold"] == choice["threshold"]:
            h = f"**{h}**"
        if abs(r["threshold"] - round(choice["max_f1_threshold"], 4)) < 1e-9:
            h += " (max F1)"
        lines.append(f"| {h} | {ci(r['success'], True)} | {ci(r['annoyance'], True)} | "
                     f"{ci(r['false_greeting'], True)} | {ci(r['reward'], False)} | "
                     f"{r['greetings']} |")
    return "\n".join(lines) + "\n"
