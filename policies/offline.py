"""Behaviour cloning from dataset directories, and the paper's offline evaluation (Table I).

``train_run`` builds a TFVT model (a preset, ablations, history) for one or more datasets,
trains it with :func:`policies.bc.train_bc` and leaves a run directory with ``manifest.json``
(what made it: data, validation seeds, config, versions). ``evaluate_run`` scores a test
dataset: precision / recall / F1 at the threshold of maximum F1 chosen on the run's validation
data of the test set's lobby, AP and AR over thresholds, for the three inference modes; an
event-level score and the action-category agreement with the expert.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from envs.dataset import EpisodeDataset, WindowSamples, sample_index, split_by_seed
from lobby_sim.actions import CATEGORIES, EXPRESSIONS, MOTIONS, default_library
from policies.bc import BCConfig, collate, train_bc
from policies.metrics import (
    average_precision,
    average_recall,
    category_agreement,
    combine_event_scores,
    event_scores,
    max_f1_threshold,
    precision_recall_f1,
)
from policies.tfvt import TFVT, TFVTConfig

ACTOR_TOP_K = 5
"""k of the actor's top-k weighted sampling (the public code's default)."""

VAL_NEGATIVES_PER_POSITIVE = 8.0
"""Negatives per positive in the validation sets (the test sets hold ~1:60)."""

ABLATIONS = {"visual": "use_visual", "position": "use_position", "class": "use_class"}
"""``--ablate`` names and the TFVTConfig switch each turns off."""


class EpochConcat(ConcatDataset):
    """A concatenation of sample sets that forwards ``set_epoch`` (fresh negatives)."""

    def set_epoch(self, epoch: int) -> None:  # noqa: D102
        for d in self.datasets:
            d.set_epoch(epoch)
        self.cumulative_sizes = self.cumsum(self.datasets)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


def build_model(preset: str, feature_dim: int, history: int, ablate: Sequence[str] = (),
                **model_changes: Any) -> TFVT:
    """A fresh TFVT of ``preset`` for features of size ``feature_dim`` and N = ``history``.

    ``model_changes`` overrides other :class:`TFVTConfig` fields (e.g. ``dropout``).
    """
    changes: dict[str, Any] = {"feature_dim": feature_dim, "history": history, **model_changes}
    for name in ablate:
        if name not in ABLATIONS:
            raise ValueError(f"--ablate {name!r}: expected one of {sorted(ABLATIONS)}")
        changes[ABLATIONS[name]] = False
    cfg = TFVTConfig.preset(preset, **changes)
    lib = default_library()
    return TFVT(cfg, lib.text_embeddings, lib.expression_ids, lib.motion_ids,
                len(EXPRESSIONS), len(MOTIONS))


def train_run(data: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
              preset: str = "cpu", ablate: Sequence[str] = (), history: int = 10,
              epochs: int = 20, batch_size: int = 64, lr: float = 3e-4, seed: int = 0,
              val_fraction: float = 0.2, device: str = "cpu", resume: bool = False,
              progress: bool = True, command: str = "", negatives_per_positive: float = 4.0,
              weight_decay: float = 0.0, dropout: float | None = None,
              visual_dropout: float | None = None, visual_scale: float | None = None,
              action_targets: str = "expert") -> dict[str, Any]:
    """Behaviour-clone TFVT on the union of ``data`` directories; return the manifest.

    ``negatives_per_positive`` sets the training epochs' negatives per positive (fresh each
    epoch); validation always draws :data:`VAL_NEGATIVES_PER_POSITIVE`, nearer the test sets'
    imbalance, so the kept checkpoint is the one that best ranks rare positives. ``dropout``,
    ``visual_dropout`` and ``visual_scale`` override the preset's (None keeps it);
    ``action_targets`` is :attr:`policies.bc.BCConfig.action_targets`.
    """
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    datasets = [EpisodeDataset(d) for d in data]
    dims = {ds.feature_dim for ds in datasets}
    if len(dims) != 1:
        raise ValueError(f"--data: datasets disagree on the feature size D: {sorted(dims)}")
    train_sets, val_sets, splits = [], [], {}
    for d, ds in zip(data, datasets):
        tr, va = split_by_seed(ds, val_fraction, seed)
        splits[str(d)] = {"train_seeds": [ds.seeds[i] for i in tr],
                          "val_seeds": [ds.seeds[i] for i in va]}
        train_sets.append(WindowSamples(ds, tr, history, balanced=True, seed=seed,
                                        negatives_per_positive=negatives_per_positive))
        val_sets.append(WindowSamples(ds, va, history, balanced=True, seed=seed + 1,
                                      negatives_per_positive=VAL_NEGATIVES_PER_POSITIVE))
    train_ds = EpochConcat(train_sets)
    val_ds = ConcatDataset(val_sets)
    if len(train_ds) == 0:
        raise ValueError(f"--data: no expert trigger in the training episodes of {list(data)}")
    changes = {k: v for k, v in (("dropout", dropout), ("visual_dropout", visual_dropout),
                                 ("visual_scale", visual_scale)) if v is not None}
    model = build_model(preset, dims.pop(), history, ablate, **changes)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = BCConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, device=device,
                   weight_decay=weight_decay, select_by="val_trigger_ap", progress=progress,
                   num_threads=2, action_targets=action_targets)
    t0 = time.perf_counter()
    result = train_bc(model, train_ds, val_ds if len(val_ds) else None, out, cfg, resume=resume)
    wall = time.perf_counter() - t0
    from lobby_sim import __version__

    manifest = {
        "kind": "bc", "command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "data": [str(Path(d).resolve()) for d in data], "splits": splits,
        "preset": preset, "ablate": list(ablate), "history": history,
        "model_config": model.config.to_dict(), "bc_config": cfg.__dict__,
        "lobby_sim_version": __version__, "torch_version": torch.__version__,
        "train_samples_per_epoch": len(train_ds), "val_samples": len(val_ds),
        "negatives_per_positive": negatives_per_positive,
        "best_epoch": result["best_epoch"], "best_val_trigger_ap": result["best_value"],
        "wall_seconds": wall,
        "samples_per_second": len(train_ds) * epochs / wall if wall > 0 and epochs else None,
    }
    _write_json(out / "manifest.json", manifest)
    return manifest


# ------------------------------------------------------------------------------------------
# scoring


class AllSteps(Dataset):
    """Every step of some shards as an N-frame window with its label (test sets use all)."""

    def __init__(self, ds: EpisodeDataset, shards: Sequence[int], history: int):
        self.ds, self.history = ds, history
        self.items = [(i, s) for i in shards for s in range(ds.shards[i].steps)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> dict[str, Any]:
        shard, step = self.items[k]
        out = self.ds.window(shard, step, self.history)
        out.update(self.ds.labels(shard, step))
        return out


@torch.no_grad()
def score_steps(model: TFVT, ds: EpisodeDataset, shards: Sequence[int], batch_size: int = 128,
                progress: bool = False) -> dict[str, np.ndarray]:
    """Model scores at every step of ``shards`` (arrays aligned with (shard, step) items)."""
    from tqdm import tqdm

    model.eval()
    # The actor's pick is top-k weighted sampling, as the paper's inference (seeded here).
    gen = torch.Generator().manual_seed(0)
    data = AllSteps(ds, shards, model.config.history)
    loader = DataLoader(data, batch_size=batch_size, shuffle=False, collate_fn=collate)
    trig, actor, arg_all, arg_act = [], [], [], []
    for batch in tqdm(loader, desc="score", disable=not progress, leave=False):
        out = model(batch)
        p = torch.softmax(out.action_logits, dim=-1)
        trig.append(torch.sigmoid(out.trigger_logit).numpy())
        actor.append((1.0 - p[:, 0]).numpy())
        top_p, top_i = p.topk(ACTOR_TOP_K, dim=-1)
        pick = torch.multinomial(top_p / top_p.sum(-1, keepdim=True), 1, generator=gen)
        arg_all.append(top_i.gather(1, pick).squeeze(1).numpy())
        arg_act.append((p[:, 1:].argmax(-1) + 1).numpy())
    items = np.asarray(data.items, np.int64).reshape(-1, 2)
    return {"items": items, "trigger": np.concatenate(trig), "actor": np.concatenate(actor),
            "actor_pick": np.concatenate(arg_all), "argmax_action": np.concatenate(arg_act)}


def _subset(scores: dict[str, np.ndarray], pairs: np.ndarray) -> np.ndarray:
    """Rows of ``scores['items']`` equal to the (shard, step) ``pairs``."""
    lookup = {tuple(x): i for i, x in enumerate(scores["items"].tolist())}
    return np.array([lookup[tuple(p)] for p in pairs.tolist()], np.int64)


def offline_metrics(scores: dict[str, np.ndarray], ds: EpisodeDataset,
                    threshold: float | None) -> dict[str, Any]:
    """Table I metrics on a scored test set: the paper's samples (every positive, all negatives).

    Args:
        scores: from :func:`score_steps` over the test shards.
        ds: the test dataset.
        threshold: H for trigger-only / trigger-actor (chosen on validation data); None picks
            the max-F1 threshold on these scores (flagged in the result).
    """
    shards = sorted({int(s) for s in scores["items"][:, 0]})
    idx = sample_index(ds, shards)
    pairs = np.concatenate([idx.positives, idx.negatives])
    rows = _subset(scores, pairs)
    y = np.r_[np.ones(len(idx.positives)), np.zeros(len(idx.negatives))]
    trig = scores["trigger"][rows]
    chosen_on = "validation"
    if threshold is None or not np.isfinite(threshold):
        threshold = max_f1_threshold(trig, y)[0]
        chosen_on = "test (no validation data)"
    res: dict[str, Any] = {"threshold": float(threshold), "threshold_chosen_on": chosen_on,
                           "positives": int(len(idx.positives)),
                           "negatives": int(len(idx.negatives))}
    p, r, f = precision_recall_f1(trig, y, threshold)
    res["trigger_only"] = {"precision": p, "recall": r, "f1": f,
                           "ap": average_precision(trig, y), "ar": average_recall(trig, y)}
    actor_pred = scores["actor_pick"][rows] != 0
    p, r, f = precision_recall_f1(actor_pred.astype(float), y, 0.5)
    res["actor_only"] = {"precision": p, "recall": r, "f1": f}
    both = ((trig >= threshold) & actor_pred).astype(float)
    p, r, f = precision_recall_f1(both, y, 0.5)
    res["trigger_actor"] = {"precision": p, "recall": r, "f1": f}
    # Event level: every step of each test episode, a trigger within +-0.5 s of the expert's.
    events = []
    lib = default_library()
    pred_cat, exp_cat = [], []
    for shard in shards:
        sel = scores["items"][:, 0] == shard
        sh = ds.shards[shard]
        t = np.asarray(sh["time"], float)
        expert_ids = np.asarray(sh["expert"][:, 0])
        fired = scores["trigger"][sel] >= threshold
        events.append(event_scores(t, fired, t[expert_ids > 0], tolerance=0.5))
        for k in np.flatnonzero(expert_ids > 0):
            pred_cat.append(lib.actions[int(scores["argmax_action"][sel][k])].category)
            exp_cat.append(lib.actions[int(expert_ids[k])].category)
    res["event"] = combine_event_scores(events)
    res["category_agreement"] = category_agreement(pred_cat, exp_cat) if pred_cat else float(
        "nan")
    res["_curve"] = {"scores": trig.tolist(), "labels": y.tolist()}
    return res


def validation_threshold(model: TFVT, manifest: dict[str, Any], scenario: str | None = None
                         ) -> float | None:
    """The max-F1 trigger threshold on the run's validation episodes (None if unavailable).

    With ``scenario``, only the validation episodes of datasets of that scenario count: a robot
    is tuned in the lobby it serves, and one threshold for a bright and a backlit lobby fits
    neither (their score distributions differ).
    """
    s_all, y_all = [], []
    for d, split in manifest.get("splits", {}).items():
        if not Path(d).is_dir() or not split["val_seeds"]:
            continue
        ds = EpisodeDataset(d, verify=False)
        if scenario is not None and ds.manifest.get("scenario") != scenario:
            continue
        shards = [ds.seeds.index(s) for s in split["val_seeds"] if s in ds.seeds]
        scores = score_steps(model, ds, shards)
        idx = sample_index(ds, shards)
        pairs = np.concatenate([idx.positives, idx.negatives])
        s_all.append(scores["trigger"][_subset(scores, pairs)])
        y_all.append(np.r_[np.ones(len(idx.positives)), np.zeros(len(idx.negatives))])
    if not s_all:
        return None if scenario is None else validation_threshold(model, manifest)
    s, y = np.concatenate(s_all), np.concatenate(y_all)
    return max_f1_threshold(s, y)[0] if y.sum() else None


def operating_threshold(run: str | os.PathLike[str], scenario: str | None = None,
                        model: TFVT | None = None, manifest: dict[str, Any] | None = None
                        ) -> float | None:
    """A BC run's operating point H in ``scenario``.

    That is the max-F1 threshold on the run's validation episodes of that scenario (all of them
    when it has none, or for ``scenario=None``). It depends on the run alone, so it is computed
    once per scenario and kept beside the checkpoint (``val_threshold.json``, recomputed when
    ``best.pt`` changes). None when the run has no validation data.
    """
    run = Path(run)
    cache = run / "val_threshold.json"
    best_mtime = (run / "best.pt").stat().st_mtime
    cached = json.loads(cache.read_text()) if cache.is_file() else {}
    if cached.get("best_mtime") != best_mtime:
        cached = {"best_mtime": best_mtime, "thresholds": {}}
    key = scenario or "*"
    thresholds = cached.setdefault("thresholds", {})
    if key in thresholds:
        return thresholds[key]
    if model is None:
        model = TFVT.from_checkpoint(run / "best.pt").eval()
    if manifest is None:
        manifest = json.loads((run / "manifest.json").read_text())
    thresholds[key] = validation_threshold(model, manifest, scenario)
    _write_json(cache, cached)
    return thresholds[key]


def evaluate_run(run: str | os.PathLike[str], data: str | os.PathLike[str],
                 write: bool = True, progress: bool = True) -> dict[str, Any]:
    """Evaluate a BC run on a test dataset; write ``RUN/eval_<data>.md`` and a PR curve PNG."""
    run = Path(run)
    mpath = run / "manifest.json"
    if not mpath.is_file():
        raise FileNotFoundError(f"{mpath}: not a train-bc run directory")
    manifest = json.loads(mpath.read_text())
    model = TFVT.from_checkpoint(run / "best.pt").eval()
    ds = EpisodeDataset(data)
    if ds.feature_dim != model.config.feature_dim:
        raise ValueError(f"--data {data}: features are {ds.feature_dim}-d, the model expects "
                         f"{model.config.feature_dim}")
    threshold = operating_threshold(run, ds.manifest.get("scenario"), model, manifest)
    scores = score_steps(model, ds, range(len(ds.shards)), progress=progress)
    res = offline_metrics(scores, ds, threshold)
    if write:
        name = Path(data).name
        (run / f"eval_{name}.md").write_text(format_report(res, run, data))
        pr_curve_png(res["_curve"]["scores"], res["_curve"]["labels"], run / f"pr_{name}.png")
        _write_json(run / f"eval_{name}.json", {k: v for k, v in res.items() if k != "_curve"})
    return res


def format_report(res: dict[str, Any], run, data) -> str:
    """A markdown report of :func:`evaluate_run`'s results."""
    lines = [f"# Offline evaluation of `{run}` on `{data}`", "",
             f"{res['positives']} positives, {res['negatives']} negatives (all of them, as the "
             f"paper's test set); threshold H = {res['threshold']:.3f} (max F1 on "
             f"{res['threshold_chosen_on']}).", "",
             "| mode | precision | recall | AP | AR | F1 |", "|---|---:|---:|---:|---:|---:|"]
    for mode in ("trigger_only", "actor_only", "trigger_actor"):
        m = res[mode]
        ap = f"{m['ap']:.3f}" if "ap" in m else "-"
        ar = f"{m['ar']:.3f}" if "ar" in m else "-"
        lines.append(f"| {mode} | {m['precision']:.3f} | {m['recall']:.3f} | {ap} | {ar} | "
                     f"{m['f1']:.3f} |")
    ev = res["event"]
    lines += ["", f"Event level (a trigger within ±0.5 s of the expert's): precision "
              f"{ev['precision']:.3f}, recall {ev['recall']:.3f}, F1 {ev['f1']:.3f}.",
              f"Action-category agreement with the expert at its triggers: "
              f"{res['category_agreement']:.3f} (categories: {', '.join(CATEGORIES)})."]
    return "\n".join(lines) + "\n"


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
    tmp = Path(str(path) + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
