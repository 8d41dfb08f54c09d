"""Scoring episodes step by step, and the operating threshold chosen on a run's validation seeds.

Choosing a trigger threshold H is part of training (it is picked on the validation episodes,
never on the test ones), so it lives here; ``policies.eval`` reads it. There is no default H:
a run whose validation episodes cannot be found is an error (:class:`RunError`), not 0.5 or a
threshold chosen on test data.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from envs.dataset import EpisodeDataset, sample_index
from lobby_sim.atomic_write import save_json
from policies.common.metrics import (
    max_f1_threshold,
)
from policies.model.inference import argmax_action, sample_top_k, uniforms
from policies.model.tfvt import TFVT
from policies.train.bc import collate
from policies.train.run_manifest import MANIFEST, RunError, open_data, read_manifest, run_splits

ACTOR_TOP_K = 5
"""k of the actor's top-k weighted sampling (the public code's default)."""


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
                progress: bool = False, top_k: int = ACTOR_TOP_K,
                generator: torch.Generator | np.random.Generator | int | None = 0
                ) -> dict[str, np.ndarray]:
    """Model scores at every step of ``shards``, in (shard, step) order.

    Args:
        model: the TFVT model (put in eval mode).
        ds: the dataset.
        shards: shard indices to score.
        batch_size: windows per forward pass.
        progress: show a progress bar.
        top_k: k of the actor's top-k weighted sampling.
        generator: randomness of the actor's pick, as :func:`policies.model.inference.decide`'s
            (an int seeds a fresh torch.Generator once, so the default 0 is reproducible).

    Returns:
        ``items`` (S, 2) (shard, step); ``trigger`` σ(ŷ); ``actor`` 1 - p̂(NULL);
        ``actor_pick`` the actor's top-k sampled action, NULL included
        (:func:`policies.model.inference.sample_top_k`: batch by batch the same actions as
        ``decide(mode="actor_only", generator=...)`` before its no-person veto);
        ``argmax_action`` the most probable action other than NULL
        (:func:`policies.model.inference.argmax_action`, never 0).
    """
    from tqdm import tqdm

    model.eval()
    if isinstance(generator, (int, np.integer)) and not isinstance(generator, bool):
        generator = torch.Generator().manual_seed(int(generator))
    data = AllSteps(ds, shards, model.config.history)
    loader = DataLoader(data, batch_size=batch_size, shuffle=False, collate_fn=collate)
    trig, actor, picks, best = [], [], [], []
    for batch in tqdm(loader, desc="score", disable=not progress, leave=False):
        out = model(batch)
        logits = out.action_logits.float()
        trig.append(torch.sigmoid(out.trigger_logit.float()).numpy())
        actor.append((1.0 - torch.softmax(logits, dim=-1)[:, 0]).numpy())
        u = uniforms(logits.shape[0], generator, logits.device)
        picks.append(sample_top_k(logits, top_k, u).numpy())
        best.append(argmax_action(logits).numpy())
    items = np.asarray(data.items, np.int64).reshape(-1, 2)
    return {"items": items, "trigger": np.concatenate(trig), "actor": np.concatenate(actor),
            "actor_pick": np.concatenate(picks), "argmax_action": np.concatenate(best)}


def validation_sets(run: Path, manifest: dict[str, Any], scenario: str | None
                    ) -> tuple[list[tuple[EpisodeDataset, list[int]]], str]:
    """The validation datasets and shards a threshold for ``scenario`` is chosen on.

    Returns:
        ([(dataset, validation shard indices)], a description of what they are).

    Raises:
        RunError: when the run has no validation episodes, or a dataset holding them is gone.
    """
    where = run / MANIFEST
    splits = [s for s in run_splits(run, manifest) if s["val_seeds"]]
    if not splits:
        raise RunError(f"{where}: the run has no validation episodes (expected some: the "
                       "operating threshold is chosen on them, never on test data)")
    opened = []
    for split in splits:
        recorded = split["data"].get("scenario")
        if scenario is not None and recorded is not None and recorded != scenario:
            opened.append((None, split, recorded))  # not needed unless no split fits
            continue
        ds = open_data(run, split["data"], "validation data")
        opened.append((ds, split, ds.manifest.get("scenario")))
    chosen = [o for o in opened if scenario is None or o[2] == scenario]
    what = "the validation episodes" + ("" if scenario is None else f" of {scenario}")
    if not chosen:
        # A lobby the run has no validation episodes of (a cross-lobby test): its threshold is
        # still chosen on validation data, all of it, and the description says so.
        chosen = opened
        what = f"the validation episodes of all the run's lobbies (none of {scenario})"
    out = []
    for ds, split, _ in chosen:
        if ds is None:
            ds = open_data(run, split["data"], "validation data")
        missing = [s for s in split["val_seeds"] if s not in ds.seeds]
        if missing:
            raise RunError(f"{ds.root}: lacks the validation episodes {missing} that {where} "
                           "records (expected the dataset the run was trained on)")
        out.append((ds, [ds.seeds.index(s) for s in split["val_seeds"]]))
    return out, what


SCORES = ("trigger", "actor")
"""What a threshold can be chosen for: σ(ŷ) (trigger-only, trigger-actor) or 1 - p̂(NULL) (the
calibrated actor-only mode, :func:`policies.eval.offline.offline_metrics`)."""


def validation_threshold(model: TFVT, run: str | os.PathLike[str], scenario: str | None = None,
                         manifest: dict[str, Any] | None = None, score: str = "trigger"
                         ) -> float:
    """The max-F1 threshold of ``score`` (:data:`SCORES`) on the run's validation episodes.

    With ``scenario``, only the validation episodes of datasets of that scenario count: a robot
    is tuned in the lobby it serves, and one threshold for a bright and a backlit lobby fits
    neither (their score distributions differ). A scenario the run has no validation episodes
    of uses all of them (:func:`threshold_source` says which were used).

    Args:
        model: the run's model.
        run: the run directory (its data is found from there, whatever the working directory).
        scenario: the lobby, or None for all validation episodes.
        manifest: the run's manifest (read when None).
        score: ``"trigger"`` (σ(ŷ)) or ``"actor"`` (1 - p̂(NULL)).

    Raises:
        RunError: when the run has no validation episodes, their dataset is gone, or they hold
            no expert trigger (max F1 is undefined then).
    """
    return validation_thresholds(model, run, [(scenario, score)], manifest)[0]


def validation_thresholds(model: TFVT, run: str | os.PathLike[str],
                          requests: list[tuple[str | None, str]],
                          manifest: dict[str, Any] | None = None) -> list[float]:
    """:func:`validation_threshold` of each (scenario, score) in ``requests``, in order.

    Each validation set is scored once for all of them (scoring is the cost: the pooled
    scenario None reuses the per-lobby sets' scores, the actor score the trigger's pass).

    Raises:
        RunError: as :func:`validation_threshold`.
    """
    run = Path(run)
    manifest = read_manifest(run) if manifest is None else manifest
    scored: dict[tuple[str, tuple[int, ...]], tuple[dict[str, np.ndarray], np.ndarray,
                                                      np.ndarray]] = {}
    out = []
    for scenario, score in requests:
        if score not in SCORES:
            raise ValueError(f"score: expected one of {SCORES}, got {score!r}")
        sets, what = validation_sets(run, manifest, scenario)
        s_all, y_all = [], []
        for ds, shards in sets:
            key = (str(ds.root), tuple(shards))
            if key not in scored:
                scores = score_steps(model, ds, shards)
                scored[key] = (scores, *labelled_rows(scores, ds, shards))
            scores, rows, labels = scored[key]
            s_all.append(scores[score][rows])
            y_all.append(labels)
        out.append(max_f1_on(np.concatenate(s_all), np.concatenate(y_all), run, what))
    return out


def labelled_rows(scores: dict[str, np.ndarray], ds: EpisodeDataset, shards: Sequence[int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``scores`` (:func:`score_steps` over ``shards``) at the paper's samples, labels.

    The samples are every positive and every negative (:func:`envs.dataset.sample_index`);
    returns (rows into the scores, their 0/1 trigger labels).
    """
    idx = sample_index(ds, shards)
    pairs = np.concatenate([idx.positives, idx.negatives])
    return step_rows(scores, pairs), np.r_[np.ones(len(idx.positives)),
                                           np.zeros(len(idx.negatives))]


def max_f1_on(s: np.ndarray, y: np.ndarray, run: Path, what: str) -> float:
    """The max-F1 threshold of scores ``s`` against labels ``y`` (``what``: of ``run``).

    Raises:
        RunError: when ``y`` holds no positive (max F1 is undefined then).
    """
    if not y.sum():
        raise RunError(f"{run / MANIFEST}: {what} hold no expert trigger (expected at "
                       "least one to choose a max-F1 threshold on)")
    return float(max_f1_threshold(s, y)[0])


def threshold_source(run: str | os.PathLike[str], scenario: str | None = None,
                     manifest: dict[str, Any] | None = None) -> str:
    """What :func:`validation_threshold` chooses ``scenario``'s threshold on, in words."""
    run = Path(run)
    manifest = read_manifest(run) if manifest is None else manifest
    if "threshold_source" in manifest:  # a pretrained model's run: chosen before it shipped
        return str(manifest["threshold_source"])
    return validation_sets(run, manifest, scenario)[1]


CACHE_FORMAT = 2
"""Version of ``val_threshold.json``; caches of another version are recomputed (format 1 could
hold thresholds chosen without validation data)."""


def operating_threshold(run: str | os.PathLike[str], scenario: str | None = None,
                        model: TFVT | None = None, manifest: dict[str, Any] | None = None,
                        score: str = "trigger") -> float:
    """A BC run's operating point H in ``scenario``: :func:`validation_threshold`'s.

    It depends on the run alone, so it is computed once per scenario (and score) and kept
    beside the checkpoint (``val_threshold.json``, recomputed when ``best.pt`` changes).
    ``score="actor"`` gives the calibrated actor-only mode's threshold on 1 - p̂(NULL).

    Raises:
        RunError: as :func:`validation_threshold` (there is no default threshold).
    """
    run = Path(run)
    cached = _threshold_cache(run)
    key = scenario or "*"
    if score != "trigger":  # the trigger's keys stay as they were (older caches remain valid)
        key = f"{score}:{key}"
    thresholds = cached["thresholds"]
    if key in thresholds:
        return float(thresholds[key])
    if model is None:
        model = TFVT.from_checkpoint(run / "best.pt").eval()
    thresholds[key] = validation_threshold(model, run, scenario, manifest, score)
    save_json(run / "val_threshold.json", cached)
    return thresholds[key]


ACTING = "acting:"
"""Prefix of the keys of acting thresholds in a threshold cache or pretrained record."""


def _threshold_cache(run: Path) -> dict[str, Any]:
    """``run``'s ``val_threshold.json`` (empty when absent or made for another ``best.pt``)."""
    cache = run / "val_threshold.json"
    best_mtime = (run / "best.pt").stat().st_mtime
    cached = json.loads(cache.read_text()) if cache.is_file() else {}
    if cached.get("best_mtime") != best_mtime or cached.get("format") != CACHE_FORMAT:
        cached = {"format": CACHE_FORMAT, "best_mtime": best_mtime, "thresholds": {}}
    cached.setdefault("thresholds", {})
    return cached


def acting_threshold(run: str | os.PathLike[str], scenario: str | None = None,
                     manifest: dict[str, Any] | None = None) -> float:
    """The threshold H at which a BC run's robot acts in ``scenario``.

    The one chosen online on validation seeds (:func:`policies.eval.acting.choose_acting_threshold`,
    kept as ``acting:<scenario>`` in the run's threshold cache) where the run has one, else
    its max-F1 operating point (:func:`operating_threshold`). Offline metrics (Table I) always
    use the max-F1 point: per-step F1 is what it maximises.
    """
    recorded = recorded_acting_threshold(run, scenario)
    if recorded is not None:
        return recorded
    return operating_threshold(run, scenario, manifest=manifest)


def recorded_acting_threshold(run: str | os.PathLike[str], scenario: str | None = None
                              ) -> float | None:
    """The acting threshold chosen online for ``scenario`` and kept in the run, else None."""
    recorded = _threshold_cache(Path(run))["thresholds"].get(f"{ACTING}{scenario or '*'}")
    return None if recorded is None else float(recorded)


def put_acting(store: dict[str, Any], scenario: str | None, threshold: float,
               choice: dict[str, Any]) -> None:
    """Set an acting threshold in ``store`` (a threshold cache or a pretrained record).

    ``store["thresholds"]["acting:<scenario>"]`` is the threshold and
    ``store["acting_choice"]`` keeps how it was chosen under the same key.
    """
    key = f"{ACTING}{scenario or '*'}"
    store["thresholds"][key] = float(threshold)
    store.setdefault("acting_choice", {})[key] = choice


def record_acting_threshold(run: str | os.PathLike[str], scenario: str | None, threshold: float,
                            choice: dict[str, Any]) -> None:
    """Keep an acting threshold in ``run``'s threshold cache (with how it was chosen)."""
    run = Path(run)
    cached = _threshold_cache(run)
    put_acting(cached, scenario, threshold, choice)
    save_json(run / "val_threshold.json", cached)


def step_rows(scores: dict[str, np.ndarray], pairs: np.ndarray) -> np.ndarray:
    """Rows of ``scores['items']`` equal to the (shard, step) ``pairs``."""
    lookup = {tuple(x): i for i, x in enumerate(scores["items"].tolist())}
    return np.array([lookup[tuple(p)] for p in pairs.tolist()], np.int64)
