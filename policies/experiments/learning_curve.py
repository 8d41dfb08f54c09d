"""``lobby-sim learning-curve``: how behaviour cloning improves with the number of episodes.

One training dataset per lobby with ``max(sizes)`` episodes and one test dataset per lobby
(disjoint seed ranges, as :mod:`policies.experiments.table1`) are generated; for each size n one
TFVT is behaviour-cloned on the union of every lobby's first n episodes (one model on both
lobbies, as Table I; :func:`policies.train.runs.train_run` with ``max_episodes=n``, whose nested
split makes the n-episode run's training episodes a subset of every larger run's). Each model is
scored on each lobby's test set (trigger-only precision / recall / F1 at the max-F1 validation
threshold, AP; actor-only F1) and in the simulated user study on seeded held-out episodes of
each lobby (success and annoyance rates with 95% bootstrap intervals, acting at the run's own
validation threshold of that lobby; :mod:`policies.eval.online`).

Layout of ``OUT``::

    settings.json          what every size must share (written first; a rerun must match it)
    data/<lobby>_train/    max(sizes) episodes from TRAIN_SEED[lobby]
    data/<lobby>_test/     test_episodes episodes from TEST_SEED[lobby]
    runs/episodes_<n>/     the run of size n, with curve_row.json: its scores
    results.json           every row and the settings
    learning_curve.md      the table
    learning_curve.png     F1, AP and success against episodes per lobby
    manifest.json          what made them (written last)

Resumable: a dataset with a manifest is reused, an unfinished run continues from its last
epoch, and a size whose run has finished and whose ``curve_row.json`` is newer than its
checkpoint is not redone. More sizes can be added later as long as the largest is not above
the training datasets' episodes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from envs.dataset import EpisodeDataset, generate, shard_name
from lobby_sim.atomic_write import json_safe, save_figure, save_json, save_text
from policies.common.provenance import provenance
from policies.eval.offline import evaluate_run
from policies.eval.online import run_many, summarise
from policies.experiments.table1 import TEST_SEED, TRAIN_SEED
from policies.train.run_dir import INCOMPLETE

SIZES = (40, 80, 160, 320, 640)
"""Default training episodes per lobby, one run each."""

LOBBIES = ("a_lobby", "b_lobby")

ONLINE_SEED = {"a_lobby": 70_000, "b_lobby": 170_000}
"""First seed of each lobby's online episodes (held out from training and test data)."""

SEED_BLOCK = 100_000
"""Seed range per lobby: train from its base, test from base + 50 000, online + 70 000."""

MAX_SIZE = 50_000
"""The largest size: the training seeds must stay below the test seeds."""

ROW_FILE = "curve_row.json"
"""A size's scores, kept in its run folder."""


class LearningCurveError(ValueError):
    """Bad settings or an output folder made with other settings (one line; CLI exit 2)."""


def check_sizes(sizes: Sequence[int]) -> list[int]:
    """``sizes`` as a list of ints, or a :class:`LearningCurveError` saying what is wrong.

    They must be integers >= 2 (one episode per lobby to validate on, one to train on),
    strictly increasing, at most :data:`MAX_SIZE`.
    """
    sizes = list(sizes)
    if not sizes:
        raise LearningCurveError("--sizes: expected at least one size")
    for s in sizes:
        if isinstance(s, bool) or not isinstance(s, int) or s < 2:
            raise LearningCurveError(f"--sizes: expected integers >= 2 (episodes per lobby: "
                                     f"at least one to train and one to validate on), got {s!r}")
    for a, b in zip(sizes, sizes[1:]):
        if b <= a:
            raise LearningCurveError(f"--sizes: expected strictly increasing sizes, got {a} "
                                     f"then {b}")
    if sizes[-1] > MAX_SIZE:
        raise LearningCurveError(f"--sizes: at most {MAX_SIZE} episodes per lobby (the "
                                 f"training seeds must stay below the test seeds), got "
                                 f"{sizes[-1]}")
    return sizes


def seeds_of(scenario: str, index: int) -> dict[str, int]:
    """First train, test and online episode seeds of a lobby (table1's for A and B)."""
    if scenario in TRAIN_SEED:
        return {"train": TRAIN_SEED[scenario], "test": TEST_SEED[scenario],
                "online": ONLINE_SEED[scenario]}
    base = SEED_BLOCK * (index + len(TRAIN_SEED))
    return {"train": base, "test": base + 50_000, "online": base + 70_000}


def _label(scenario: str) -> str:
    """A folder-safe name of a scenario (a preset's name, a YAML file's stem)."""
    return Path(scenario).stem if scenario.endswith((".yaml", ".yml")) else scenario


def _first_difference(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    for k in list(new) + [k for k in old if k not in new]:
        if old.get(k) != new.get(k):
            return (f"{k} is {json.dumps(old.get(k), sort_keys=True)} there, "
                    f"{json.dumps(new.get(k), sort_keys=True)} here")
    return None


def _check_settings(out: Path, settings: dict[str, Any]) -> None:
    """Write ``OUT/settings.json``, or refuse a folder made with other settings."""
    path = out / "settings.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise LearningCurveError(f"{path}: corrupt (not JSON); choose another --out") from None
        diff = _first_difference(old, settings)
        if diff:
            raise LearningCurveError(f"{out}: made with other settings ({diff}); rerun with "
                                     "the same settings or choose another --out")
        return
    if out.is_dir() and any(p.name != "settings.json" for p in out.iterdir()):
        raise LearningCurveError(f"{out}: not empty and not a learning-curve folder (no "
                                 "settings.json); choose another --out")
    save_json(path, settings)


def _finished(run: Path) -> bool:
    return (run / "manifest.json").is_file() and not (run / INCOMPLETE).exists()


def _row_is_current(run: Path) -> bool:
    row = run / ROW_FILE
    return (_finished(run) and row.is_file() and (run / "best.pt").is_file()
            and row.stat().st_mtime >= (run / "best.pt").stat().st_mtime)


def _positives(ds: EpisodeDataset, seeds: Sequence[int]) -> int:
    """Expert triggers in the episodes ``seeds`` of ``ds`` (from its manifest)."""
    shards = ds.manifest["shards"]
    return int(sum(shards[shard_name(s)]["positives"] for s in seeds))


def _score_size(run: Path, n: int, data: dict[str, dict[str, Path]], scenarios: Sequence[str],
                seeds: dict[str, dict[str, int]], online_episodes: int,
                overrides: dict[str, Any], seed: int, progress: bool) -> dict[str, Any]:
    """Offline and online scores of the run of size ``n``; its row of the table."""
    from policies.train.run_manifest import read_manifest

    t0 = time.perf_counter()
    manifest = read_manifest(run)
    lobbies: dict[str, Any] = {}
    train_seeds, val_seeds = {}, {}
    positives = 0
    for lob, split in zip(scenarios, manifest["splits"]):  # in the order of train_run's data
        train_seeds[lob], val_seeds[lob] = split["train_seeds"], split["val_seeds"]
        ds = EpisodeDataset(data[lob]["train"], verify=False)
        lob_positives = _positives(ds, split["train_seeds"])
        positives += lob_positives
        res = evaluate_run(run, data[lob]["test"], progress=progress)
        trig = res["trigger_only"]
        row = {"f1": trig["f1"], "ap": trig["ap"], "precision": trig["precision"],
               "recall": trig["recall"], "ar": trig["ar"], "threshold": res["threshold"],
               "threshold_chosen_on": res["threshold_chosen_on"],
               "actor_f1": res.get("actor_only", {}).get("f1"),
               "test_positives": res["positives"], "test_negatives": res["negatives"],
               "train_positives": lob_positives}
        if online_episodes > 0:
            eps = run_many([str(run)], lob, online_episodes, seeds[lob]["online"],
                           overrides=overrides, progress=progress)[str(run)]
            summ = summarise(eps, seed=seed)
            row.update({"success": list(summ["success"]), "annoyance": list(summ["annoyance"]),
                        "false_greeting": list(summ["false_greeting"]),
                        "reward": list(summ["reward"]),
                        "receptive_visitors": summ["receptive_visitors"][0],
                        "online_seeds": [seeds[lob]["online"], seeds[lob]["online"]
                                         + online_episodes - 1]})
        lobbies[lob] = row
    return {"episodes_per_lobby": n, "run": str(run.name), "positives": positives,
            "train_samples": manifest["train_samples_per_epoch"],
            "val_samples": manifest["val_samples"], "best_epoch": manifest["best_epoch"],
            "train_seconds": manifest["wall_seconds"],
            "eval_seconds": time.perf_counter() - t0,
            "train_seeds": train_seeds, "val_seeds": val_seeds, "lobbies": lobbies}


def _fmt(x: Any, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{100 * x:.0f}%" if pct else f"{x:.3f}"


def _interval(v: Any) -> str:
    if not v or v[0] is None or (isinstance(v[0], float) and math.isnan(v[0])):
        return "-"
    return f"{100 * v[0]:.0f}% [{100 * v[1]:.0f}, {100 * v[2]:.0f}]"


def format_table(rows: Sequence[dict[str, Any]], scenarios: Sequence[str]) -> str:
    """The markdown table: one row per size, per lobby F1 / AP / success [95% CI]."""
    head = ["episodes per lobby", "positives", "train samples", "wall [s]"]
    align = ["---:"] * 4
    for lob in scenarios:
        head += [f"{lob} F1", f"{lob} AP", f"{lob} success"]
        align += ["---:", "---:", "---"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
    for r in rows:
        cells = [str(r["episodes_per_lobby"]), str(r["positives"]), str(r["train_samples"]),
                 f"{r['train_seconds'] + r['eval_seconds']:.0f}"]
        for lob in scenarios:
            m = r["lobbies"][lob]
            cells += [_fmt(m["f1"]), _fmt(m["ap"]), _interval(m.get("success"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_curve(rows: Sequence[dict[str, Any]], scenarios: Sequence[str],
               path: str | os.PathLike[str]) -> None:
    """F1, AP and online success (with its 95% band) against episodes per lobby (log-2 x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FixedLocator, NullLocator

    sizes = [r["episodes_per_lobby"] for r in rows]
    panels = (("f1", "trigger F1"), ("ap", "trigger AP"), ("success", "online success"))
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.4), sharex=True)

    def value(m: dict[str, Any], key: str, i: int = 0) -> float:
        v = m.get(key)
        if isinstance(v, list):
            v = v[i]
        return float("nan") if v is None else float(v)

    for ax, (key, title) in zip(axes, panels):
        for lob in scenarios:
            ms = [r["lobbies"][lob] for r in rows]
            y = np.array([value(m, key) for m in ms])
            (line,) = ax.plot(sizes, y, marker="o", label=lob)
            if key == "success":
                lo = np.array([value(m, key, 1) for m in ms])
                hi = np.array([value(m, key, 2) for m in ms])
                ax.fill_between(sizes, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        ax.set_xscale("log", base=2)
        ax.xaxis.set_major_locator(FixedLocator(sizes))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([str(s) for s in sizes])
        ax.set_ylim(0, 1)
        ax.set_title(title)
        ax.set_xlabel("training episodes per lobby")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def run_learning_curve(out: str | os.PathLike[str], sizes: Sequence[int] = SIZES,
                       scenarios: Sequence[str] = LOBBIES, test_episodes: int = 30,
                       online_episodes: int = 20, epochs: int = 20, preset: str = "cpu",
                       seed: int = 0, overrides: dict[str, Any] | None = None,
                       progress: bool = True, train_kwargs: dict[str, Any] | None = None,
                       generate_kwargs: dict[str, Any] | None = None, workers: int = 2,
                       command: str = "") -> dict[str, Any]:
    """Generate, train one model per size, score each; write results, table, plot, manifest.

    Args:
        out: the output folder (see the module docstring).
        sizes: training episodes per lobby of each run (integers >= 2, increasing).
        scenarios: the lobbies; every model trains on all of them.
        test_episodes: test episodes per lobby (all steps scored, as Table I).
        online_episodes: seeded user-study episodes per lobby and size (0: none).
        epochs: BC epochs of each run.
        preset: the model preset (cpu, paper).
        seed: seed of training (shuffling, negatives, init) and of the bootstrap.
        overrides: scenario overrides for generation and the user study (e.g.
            ``{"sensor.feature_dim": 16}``).
        progress: progress bars and a line per size on stderr.
        train_kwargs: more keyword arguments of :func:`policies.train.runs.train_run`.
        generate_kwargs: more keyword arguments of :func:`envs.dataset.generate`.
        workers: processes that generate the datasets.
        command: the command line, for the manifest.

    Returns:
        ``rows`` (one per size), ``text`` (the markdown), ``wall_seconds``.

    Raises:
        LearningCurveError: bad sizes or settings, or ``out`` made with other settings.
    """
    from envs.executors import make_executor
    from policies.train.run_manifest import read_manifest
    from policies.train.runs import train_run

    sizes = check_sizes(sizes)
    scenarios = list(scenarios)
    if not scenarios or len({_label(s) for s in scenarios}) != len(scenarios):
        raise LearningCurveError(f"--scenarios: expected distinct lobbies, got {scenarios}")
    for name, v, low in (("--test-episodes", test_episodes, 1), ("--epochs", epochs, 1),
                         ("--online-episodes", online_episodes, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise LearningCurveError(f"{name}: expected an integer >= {low}, got {v!r}")
    overrides = dict(overrides or {})
    train_kwargs = dict(train_kwargs or {})
    generate_kwargs = dict(generate_kwargs or {})
    clash = {"data", "out", "preset", "epochs", "seed", "progress", "resume", "command",
             "max_episodes"} & set(train_kwargs)
    if clash:
        raise LearningCurveError(f"train_kwargs: {sorted(clash)} are set by the learning curve")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = json.loads(json.dumps({
        "scenarios": scenarios, "test_episodes": test_episodes,
        "online_episodes": online_episodes, "epochs": epochs, "preset": preset, "seed": seed,
        "overrides": overrides, "train_kwargs": train_kwargs,
        "generate_kwargs": generate_kwargs}, sort_keys=True, default=str))
    _check_settings(out, settings)
    t0 = time.perf_counter()
    tag = command or "learning-curve"
    seeds = {lob: seeds_of(lob, i) for i, lob in enumerate(scenarios)}
    data: dict[str, dict[str, Path]] = {}
    timings: dict[str, float] = {}
    with make_executor(workers) as executor:
        for lob in scenarios:
            data[lob] = {}
            for split, n in (("train", sizes[-1]), ("test", test_episodes)):
                d = out / "data" / f"{_label(lob)}_{split}"
                t = time.perf_counter()
                if (d / "manifest.json").is_file():
                    have = len(EpisodeDataset(d, verify=False).manifest["seeds"])
                    if have < n:
                        raise LearningCurveError(
                            f"{d}: holds {have} episodes, size {n} needs {n} (a larger "
                            f"curve needs a new --out; runs on these data record them)")
                else:
                    generate(d, lob, n, seeds[lob][split], resume=d.exists(),
                             overrides=overrides, progress=progress, executor=executor,
                             command=tag, **generate_kwargs)
                timings[f"generate {lob} {split}"] = time.perf_counter() - t
                data[lob][split] = d
    train_dirs = [data[lob]["train"] for lob in scenarios]
    rows = []
    for n in sizes:
        run = out / "runs" / f"episodes_{n:05d}"
        if _row_is_current(run):
            row = json.loads((run / ROW_FILE).read_text())
            if progress:
                print(f"learning-curve: {n} episodes per lobby: done before, reused",
                      file=sys.stderr)
            rows.append(row)
            continue
        if not _finished(run):
            if progress:
                print(f"learning-curve: training on {n} episodes per lobby", file=sys.stderr)
            # An interrupted run (INCOMPLETE, no manifest yet) continues from its last epoch.
            train_run(train_dirs, run, preset=preset, epochs=epochs, seed=seed,
                      progress=progress, resume=run.exists(), command=tag, max_episodes=n,
                      **train_kwargs)
        made = read_manifest(run).get("max_episodes")
        if made != n:
            raise LearningCurveError(f"{run}: a run on max_episodes={made}, expected {n}; "
                                     "move it away or choose another --out")
        row = _score_size(run, n, data, scenarios, seeds, online_episodes, overrides, seed,
                          progress)
        save_json(run / ROW_FILE, json_safe(row))
        rows.append(json.loads((run / ROW_FILE).read_text()))
    wall = time.perf_counter() - t0
    counts = {lob: {split: EpisodeDataset(d, verify=False).manifest["rows"]
                    for split, d in data[lob].items()} for lob in scenarios}
    table = format_table(rows, scenarios)
    text = "\n".join([
        "# Learning curve of behaviour cloning", "",
        f"One TFVT ({preset} preset, {epochs} epochs, seed {seed}) per size, trained on the "
        f"first n training episodes of each of {', '.join(scenarios)} together; trigger-only F1 "
        "(at the max-F1 threshold of the lobby's validation episodes) and AP on "
        f"{test_episodes} held-out test episodes per lobby; online success rate [95% CI] on "
        f"{online_episodes} seeded episodes per lobby at the same threshold. Positives: expert "
        "triggers in the training episodes (both lobbies); train samples: per epoch; wall: "
        "training and scoring of that size.", "",
        table, "",
        "Data (steps / expert triggers): " + "; ".join(
            f"{lob} train {counts[lob]['train']['steps']} / {counts[lob]['train']['positives']}"
            f", test {counts[lob]['test']['steps']} / {counts[lob]['test']['positives']}"
            for lob in scenarios) + ".",
        f"Wall time of this call: {wall / 60:.1f} min.", ""])
    save_text(out / "learning_curve.md", text)
    plot_curve(rows, scenarios, out / "learning_curve.png")
    save_json(out / "results.json", json_safe({
        "settings": settings, "sizes": sizes, "rows": rows, "counts": counts,
        "timings": timings, "wall_seconds": wall}))
    save_json(out / "manifest.json", provenance(
        "learning_curve", command, sizes=sizes, **settings, workers=workers,
        seeds=seeds, data={lob: {split: str(d) for split, d in data[lob].items()}
                           for lob in scenarios},
        runs=[r["run"] for r in rows],
        outputs=["results.json", "learning_curve.md", "learning_curve.png"],
        wall_seconds=wall))
    return {"rows": rows, "text": text, "wall_seconds": wall}
