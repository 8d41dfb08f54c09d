"""A run evaluated on a test dataset: the paper's Table I metrics, event level, actions.

``evaluate_run`` scores a test dataset: precision / recall / F1 at the threshold of maximum F1
chosen on the run's validation data of the test set's lobby, AP and AR over thresholds, for the
three inference modes; an event-level score and the action-category agreement with the expert.
``evaluate_validation`` gives the same on the run's own validation episodes, to compare
settings before any test set is touched.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from envs.dataset import DatasetError, EpisodeDataset
from lobby_sim.actions import CATEGORIES, ActionLibrary
from lobby_sim.atomic_write import save_figure, save_json, save_text
from policies.common.metrics import (
    average_precision,
    average_recall,
    category_agreement,
    combine_event_scores,
    event_scores,
    max_f1_threshold,
    precision_recall_f1,
)
from policies.model.tfvt import TFVT
from policies.train.pretrained import resolve_run
from policies.train.run_dir import check_complete
from policies.train.run_manifest import RunError, read_manifest, run_library, run_splits
from policies.train.validation import (
    SCORES,
    labelled_rows,
    max_f1_on,
    operating_threshold,
    recorded_acting_threshold,
    score_steps,
    threshold_source,
    validation_sets,
)


def offline_metrics(scores: dict[str, np.ndarray], ds: EpisodeDataset,
                    threshold: float | None, library: ActionLibrary,
                    threshold_chosen_on: str = "validation",
                    actor_threshold: float | None = None,
                    acting_threshold: float | None = None) -> dict[str, Any]:
    """Table I metrics on a scored test set: the paper's samples (every positive, all negatives).

    Args:
        scores: from :func:`score_steps` over the test shards.
        ds: the test dataset.
        threshold: H for trigger-only / trigger-actor (chosen on validation data); None picks
            the max-F1 threshold on these scores (flagged in the result).
        library: the action library of the model and the dataset (the run's,
            :func:`policies.train.run_manifest.run_library`): the categories compared are its.
        threshold_chosen_on: what ``threshold`` was chosen on, for the report.
        actor_threshold: H_a on 1 - p̂(NULL), chosen on the same validation data, for the
            ``actor_calibrated`` mode (None: that mode is left out). The paper's actor-only
            mode samples the actor's pick (top-k, NULL included): trained on 1:4 negatives and
            tested at ~1:60, its NULL is under-weighted and it over-fires, where the trigger
            head's threshold is calibrated on validation data; ``actor_calibrated`` gives the
            actor the same calibration (initiate iff 1 - p̂(NULL) >= H_a).
        acting_threshold: the H the robot acts at (chosen online on validation seeds,
            :func:`policies.eval.acting.choose_acting_threshold`), for the event level as
            the robot acts there too (``event_busy_acting``; None: left out). The per-step
            metrics keep ``threshold``, the point that maximises per-step F1.

    Raises:
        ValueError: on a NaN or infinite threshold.
    """
    shards = sorted({int(s) for s in scores["items"][:, 0]})
    rows, y = labelled_rows(scores, ds, shards)
    trig = scores["trigger"][rows]
    chosen_on = threshold_chosen_on
    if threshold is None:
        threshold = max_f1_threshold(trig, y)[0]
        chosen_on = "test (no validation data)"
    elif not np.isfinite(threshold):
        raise ValueError(f"threshold: expected a finite number, got {threshold}")
    res: dict[str, Any] = {"threshold": float(threshold), "threshold_chosen_on": chosen_on,
                           "positives": int(y.sum()), "negatives": int(len(y) - y.sum())}
    p, r, f = precision_recall_f1(trig, y, threshold)
    res["trigger_only"] = {"precision": p, "recall": r, "f1": f,
                           "ap": average_precision(trig, y), "ar": average_recall(trig, y)}
    actor_pred = scores["actor_pick"][rows] != 0
    p, r, f = precision_recall_f1(actor_pred.astype(float), y, 0.5)
    res["actor_only"] = {"precision": p, "recall": r, "f1": f}
    if actor_threshold is not None:
        p, r, f = precision_recall_f1(scores["actor"][rows], y, actor_threshold)
        res["actor_calibrated"] = {"precision": p, "recall": r, "f1": f,
                                   "ap": average_precision(scores["actor"][rows], y),
                                   "threshold": float(actor_threshold)}
    both = ((trig >= threshold) & actor_pred).astype(float)
    p, r, f = precision_recall_f1(both, y, 0.5)
    res["trigger_actor"] = {"precision": p, "recall": r, "f1": f}
    # Event level: every step of each test episode, a trigger within +-0.5 s of the expert's.
    # Raw: every firing step counts. "busy": as the robot acts, a firing step starts the action
    # the model picks and the robot is busy for its duration, so the steps inside are no acts.
    events, events_busy, events_acting = [], [], []
    durations = np.array([library.duration(k) if k else 0.0 for k in range(len(library))])
    lib = library
    pred_cat, exp_cat = [], []
    for shard in shards:
        sel = scores["items"][:, 0] == shard
        sh = ds.shards[shard]
        t = np.asarray(sh["time"], float)
        expert_ids = np.asarray(sh["expert"][:, 0])
        fired = scores["trigger"][sel] >= threshold
        events.append(event_scores(t, fired, t[expert_ids > 0], tolerance=0.5))
        busy = durations[np.asarray(scores["argmax_action"][sel], np.int64)]
        events_busy.append(event_scores(t, fired, t[expert_ids > 0], tolerance=0.5,
                                        refractory=busy))
        if acting_threshold is not None:
            events_acting.append(event_scores(t, scores["trigger"][sel] >= acting_threshold,
                                              t[expert_ids > 0], tolerance=0.5,
                                              refractory=busy))
        for k in np.flatnonzero(expert_ids > 0):
            pred_cat.append(lib.actions[int(scores["argmax_action"][sel][k])].category)
            exp_cat.append(lib.actions[int(expert_ids[k])].category)
    res["event"] = combine_event_scores(events)
    res["event_busy"] = combine_event_scores(events_busy)
    if acting_threshold is not None:
        res["acting_threshold"] = float(acting_threshold)
        res["event_busy_acting"] = combine_event_scores(events_acting)
    res["category_agreement"] = category_agreement(pred_cat, exp_cat) if pred_cat else float(
        "nan")
    res["_curve"] = {"scores": trig.tolist(), "labels": y.tolist()}
    return res


def _open_run(run: str | os.PathLike[str]) -> tuple[Path, dict[str, Any], ActionLibrary, TFVT]:
    """A finished BC run's folder, manifest, action library and best model (in eval mode).

    ``run`` may be ``pretrained``, the shipped model.

    Raises:
        RunError: the run is incomplete or has no ``best.pt``.
    """
    run = check_complete(resolve_run(run))
    manifest = read_manifest(run)
    library = run_library(run, manifest)
    if not (run / "best.pt").is_file():
        raise RunError(f"--run {run}: no best.pt (expected a train-bc run directory)")
    return run, manifest, library, TFVT.from_checkpoint(run / "best.pt").eval()


def evaluate_run(run: str | os.PathLike[str], data: str | os.PathLike[str],
                 write: bool = True, progress: bool = True) -> dict[str, Any]:
    """Evaluate a BC run on a test dataset; write ``RUN/eval_<data>.md`` and a PR curve PNG."""
    run, manifest, library, model = _open_run(run)
    ds = EpisodeDataset(data)
    if ds.feature_dim != model.config.feature_dim:
        raise DatasetError(f"--data {data}: features are {ds.feature_dim}-d, the model expects "
                           f"{model.config.feature_dim}")
    scenario = ds.manifest.get("scenario")
    threshold = operating_threshold(run, scenario, model, manifest)
    actor_threshold = operating_threshold(run, scenario, model, manifest, score="actor")
    chosen_on = threshold_source(run, scenario, manifest)
    scores = score_steps(model, ds, range(len(ds.shards)), progress=progress)
    res = offline_metrics(scores, ds, threshold, library, chosen_on, actor_threshold,
                          recorded_acting_threshold(run, scenario))
    if write:
        name = Path(data).name
        save_text(run / f"eval_{name}.md", format_report(res, run, data))
        pr_curve_png(res["_curve"]["scores"], res["_curve"]["labels"], run / f"pr_{name}.png")
        save_json(run / f"eval_{name}.json", {k: v for k, v in res.items() if k != "_curve"})
    return res


def evaluate_validation(run: str | os.PathLike[str], progress: bool = True
                        ) -> dict[str, dict[str, Any]]:
    """:func:`evaluate_run`'s metrics on a run's own validation episodes, per lobby.

    These are the episodes its checkpoint and thresholds were chosen on, never a test set: for
    comparing training settings (and choosing one) before the test episodes are touched. The
    threshold is each lobby's operating point, the max-F1 one on these same episodes, so F1 is
    the best the run reaches on them (optimistic against a test set's); AP, AR and the category
    agreement do not depend on it.

    Returns:
        {name: results}: the name is the lobby (its dataset's folder too, when the run holds
        several datasets of one lobby); results as :func:`offline_metrics`', with
        ``episodes`` (the validation seeds) added.

    Raises:
        RunError: as :func:`policies.train.validation.validation_sets` (no validation
            episodes, or their dataset is gone: the shipped model's are not shipped).
    """
    run, manifest, library, model = _open_run(run)
    scenarios = dict.fromkeys(s["data"].get("scenario") for s in run_splits(run, manifest)
                              if s["val_seeds"])
    if not scenarios:  # e.g. the shipped model: its record names no training episodes
        raise RunError(f"{run / 'manifest.json'}: the run has no validation episodes to score"
                       " (expected a train-bc run that kept some; the shipped model's are not"
                       " shipped, `make-pretrained --out OUT` makes them in OUT/run)")
    out: dict[str, dict[str, Any]] = {}
    for scenario in scenarios:
        sets, what = validation_sets(run, manifest, scenario)
        # Scored once: the operating points (:func:`operating_threshold`'s, chosen on these
        # very episodes) come from the same scores as the metrics.
        scored = [(ds, shards, score_steps(model, ds, shards, progress=progress))
                  for ds, shards in sets]
        labelled = [labelled_rows(scores, ds, shards) for ds, shards, scores in scored]
        y = np.concatenate([labels for _, labels in labelled])
        thresholds = {}
        for score in SCORES:  # over the lobby's validation sets together, as operating points
            s = np.concatenate([scores[score][rows]
                                for (_, _, scores), (rows, _) in zip(scored, labelled)])
            thresholds[score] = max_f1_on(s, y, run, what)
        for ds, shards, scores in scored:
            res = offline_metrics(scores, ds, thresholds["trigger"], library, what,
                                  thresholds["actor"], recorded_acting_threshold(run, scenario))
            res["episodes"] = [ds.seeds[i] for i in shards]
            name = str(scenario) if len(sets) == 1 else f"{scenario} ({ds.root.name})"
            out[name] = res
    return out


def format_report(res: dict[str, Any], run, data, on: str | None = None) -> str:
    """A markdown report of :func:`evaluate_run`'s results.

    ``on``: what the episodes are, in words, instead of ``data``'s path.
    """
    lines = [f"# Offline evaluation of `{run}` on {on or f'`{data}`'}", "",
             f"{res['positives']} positives, {res['negatives']} negatives (all of them, as the "
             f"paper's test set); threshold H = {res['threshold']:.3f} (max F1 on "
             f"{res['threshold_chosen_on']}).", "",
             "| mode | precision | recall | AP | AR | F1 |", "|---|---:|---:|---:|---:|---:|"]
    for mode in ("trigger_only", "actor_only", "actor_calibrated", "trigger_actor"):
        if mode not in res:
            continue
        m = res[mode]
        ap = f"{m['ap']:.3f}" if "ap" in m else "-"
        ar = f"{m['ar']:.3f}" if "ar" in m else "-"
        lines.append(f"| {mode} | {m['precision']:.3f} | {m['recall']:.3f} | {ap} | {ar} | "
                     f"{m['f1']:.3f} |")
    ev, eb = res["event"], res["event_busy"]
    losses = event_losses(eb)
    lines += ["", f"Event level (a trigger within ±0.5 s of the expert's): precision "
              f"{ev['precision']:.3f}, recall {ev['recall']:.3f}, F1 {ev['f1']:.3f} counting "
              f"every firing step; as the robot acts (busy for the picked action's duration "
              f"after it fires, so the steps inside start nothing): precision "
              f"{eb['precision']:.3f}, recall {eb['recall']:.3f}, F1 {eb['f1']:.3f}."
              + (f" Where it loses greetings: {losses}." if losses else "")]
    if "event_busy_acting" in res:
        ea = res["event_busy_acting"]
        losses = event_losses(ea)
        lines += [f"At the threshold the robot acts at, H = {res['acting_threshold']:.3f} "
                  f"(chosen online on validation seeds), as the robot acts: precision "
                  f"{ea['precision']:.3f}, recall {ea['recall']:.3f}, F1 {ea['f1']:.3f}."
                  + (f" Where it loses greetings: {losses}." if losses else "")]
    lines.append(f"Action-category agreement with the expert at its triggers: "
                 f"{res['category_agreement']:.3f} (categories: {', '.join(CATEGORIES)}).")
    return "\n".join(lines) + "\n"


def event_losses(eb: dict[str, Any]) -> str:
    """Why the busy event score loses greetings, in words ("" for results without the counts).

    E.g. "40 of 150 expert greetings missed, 12 of them while the robot was busy with an earlier
    action; 30 of 140 greetings false, 9 of them 0.5-3 s early".
    """
    if eb.get("blocked") is None or eb.get("n_expert") is None:
        return ""
    missed, false = int(eb["n_expert"]) - int(eb["tp"]), int(eb["n_pred"]) - int(eb["tp"])
    return (f"{missed} of {eb['n_expert']} expert greetings missed, {eb['blocked']} of them "
            f"while the robot was busy with an earlier action; {false} of {eb['n_pred']} "
            f"greetings false, {eb['early']} of them 0.5-3 s early")


def pr_curve_png(scores: Sequence[float], labels: Sequence[float], path) -> None:
    """Precision-recall curve of the trigger scores (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, y = np.asarray(scores), np.asarray(labels)
    order = np.argsort(-s)
    tp = np.cumsum(y[order])
    fp = np.cumsum(1 - y[order])
    prec = tp / np.maximum(tp + fp, 1)
    rec = tp / max(y.sum(), 1)
    fig, ax = plt.subplots(figsize=(4, 3.2))
    ax.plot(rec, prec)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title("trigger-only PR curve")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
