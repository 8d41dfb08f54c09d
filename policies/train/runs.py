"""A behaviour-cloning run from dataset directories: the model built, trained, and recorded.

``train_run`` builds a TFVT model (a preset, ablations, history) for one or more datasets,
trains it with :func:`policies.train.bc.train_bc` and leaves a run directory with
``manifest.json`` (what made it: data, validation seeds, action library, config, versions; the
data named so that the run can move, :mod:`policies.train.run_manifest`). Scoring a run on a
test dataset is :func:`policies.eval.offline.evaluate_run`; its operating threshold comes from
:func:`policies.train.validation.operating_threshold`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset

from envs.dataset import DatasetError, EpisodeDataset, WindowSamples, split_by_seed
from lobby_sim.actions import EXPRESSIONS, MOTIONS, ActionLibrary, default_library
from lobby_sim.atomic_write import save_json
from policies.model.tfvt import TFVT, TFVTConfig
from policies.train.bc import BCConfig, train_bc
from policies.train.run_dir import check_run_folder, claim_run_folder, release_run_folder
from policies.train.run_manifest import data_record, library_record

VAL_NEGATIVES_PER_POSITIVE = 8.0
"""Negatives per positive in the validation sets (the test sets hold ~1:60)."""

ABLATIONS = {"visual": "use_visual", "position": "use_position", "class": "use_class",
             "self_memory": "use_self_memory"}
"""``--ablate`` names and the TFVTConfig switch each turns off."""

PARALLEL_MIN_SAMPLES = 20_000
"""Training samples (per epoch × epochs) from which ``processes=None`` trains on two processes:
below it, starting the second process (~3 s) costs more than it saves."""


class EpochConcat(ConcatDataset):
    """A concatenation of sample sets that forwards ``set_epoch`` (fresh negatives)."""

    def set_epoch(self, epoch: int) -> None:  # noqa: D102
        for d in self.datasets:
            d.set_epoch(epoch)
        self.cumulative_sizes = self.cumsum(self.datasets)

    def token_counts(self) -> np.ndarray:
        """Valid tokens per sample, the parts' counts in order (data-parallel load balance)."""
        return np.concatenate([d.token_counts() for d in self.datasets])


def build_model(preset: str, feature_dim: int, history: int, ablate: Sequence[str] = (),
                library: ActionLibrary | None = None, self_memory: bool = False,
                **model_changes: Any) -> TFVT:
    """A fresh TFVT of ``preset`` for features of size ``feature_dim`` and N = ``history``.

    Its action table is ``library``'s (None: the shipped one). ``self_memory``: the model reads
    the robot's self-memory (v1 observations) unless ``ablate`` names ``"self_memory"``.
    ``model_changes`` overrides other :class:`TFVTConfig` fields (e.g. ``dropout``).
    """
    changes: dict[str, Any] = {"feature_dim": feature_dim, "history": history,
                               "use_self_memory": bool(self_memory), **model_changes}
    for name in ablate:
        if name not in ABLATIONS:
            raise ValueError(f"--ablate {name!r}: expected one of {sorted(ABLATIONS)}")
        changes[ABLATIONS[name]] = False
    cfg = TFVTConfig.preset(preset, **changes)
    lib = default_library() if library is None else library
    return TFVT(cfg, lib.text_embeddings, lib.expression_ids, lib.motion_ids,
                len(EXPRESSIONS), len(MOTIONS))


def nested_split(ds: EpisodeDataset, episodes: int, val_fraction: float
                 ) -> tuple[list[int], list[int]]:
    """Shard indices (train, validation) of the first ``episodes`` episodes of ``ds`` by seed.

    The split depends on an episode's rank k (0-based, in seed order) alone: it validates iff
    ``floor(f k) > floor(f (k - 1))`` with f = ``val_fraction`` (k = 0 always does), i.e. every
    1/f-th episode from the first (episodes 0, 5, 10, ... at f = 0.2), ``floor(f (n - 1)) + 1``
    of the first n (as many as :func:`envs.dataset.split_by_seed` takes, give or take one).
    So a prefix's training and validation sets are subsets of a longer prefix's. Episode seeds
    are independent draws, so taking every k-th is as good a split as a random one.

    Raises:
        DatasetError: ``ds`` holds fewer than ``episodes`` episodes.
        ValueError: ``val_fraction`` is not in (0, 1).
    """
    from fractions import Fraction
    from math import floor

    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction: expected a number in (0, 1), got {val_fraction}")
    if len(ds.shards) < episodes:
        raise DatasetError(f"{ds.root}: holds {len(ds.shards)} episodes, max_episodes asks for "
                           f"the first {episodes} (generate more, or ask for fewer)")
    f = Fraction(val_fraction).limit_denominator(10_000)
    first = sorted(range(len(ds.shards)), key=lambda i: ds.seeds[i])[:episodes]
    train, val = [], []
    for k, i in enumerate(first):
        (val if k == 0 or floor(f * k) > floor(f * (k - 1)) else train).append(i)
    return sorted(train), sorted(val)


def train_run(data: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
              preset: str = "cpu", ablate: Sequence[str] = (), history: int = 10,
              epochs: int = 20, batch_size: int = 64, lr: float = 3e-4, seed: int = 0,
              val_fraction: float = 0.2, device: str = "cpu", resume: bool = False,
              progress: bool = True, command: str = "", negatives_per_positive: float = 4.0,
              weight_decay: float = 0.0, dropout: float | None = None,
              visual_dropout: float | None = None, visual_scale: float | None = None,
              action_targets: str = "expert", overwrite: bool = False,
              in_progress: bool = False, max_episodes: int | None = None,
              processes: int | None = None, encoder: str = "transformer",
              lr_schedule: str = "constant", lead_in: float = 0.0,
              near_negatives: float = 0.0) -> dict[str, Any]:
    """Behaviour-clone TFVT on the union of ``data`` directories; return the manifest.

    ``out`` must be missing or empty unless ``resume`` (continue from ``out/last.pt``) or
    ``overwrite`` (clear it first); until the run has finished it holds an ``INCOMPLETE``
    marker and no ``manifest.json`` (:mod:`policies.train.run_dir`). ``in_progress``: the
    caller (DAgger) already claimed ``out`` and releases it itself; no folder check.

    ``negatives_per_positive`` sets the training epochs' negatives per positive (fresh each
    epoch); validation always draws :data:`VAL_NEGATIVES_PER_POSITIVE`, nearer the test sets'
    imbalance, so the kept checkpoint is the one that best ranks rare positives. ``dropout``,
    ``visual_dropout`` and ``visual_scale`` override the preset's (None keeps it);
    ``action_targets`` is :attr:`policies.train.bc.BCConfig.action_targets`.

    Datasets generated with the robot's self-memory (``--self-memory``, env v1) train a model
    that reads it (``use_self_memory``), unless ``ablate`` names ``"self_memory"`` (the Table I
    row "w/o self-memory"); mixing datasets with and without it is an error.

    ``processes``: data-parallel training processes (:attr:`BCConfig.processes`); None = two
    where two cores are free to use and the run is large enough to gain
    (:data:`PARALLEL_MIN_SAMPLES`), else one.

    ``encoder``: :data:`policies.model.tfvt.ENCODERS` (``token_gru``: the attention-free
    baseline of Table I, same tokens, heads and loss).

    ``lr_schedule``: :attr:`policies.train.bc.BCConfig.lr_schedule` (``lr`` is its peak).

    ``lead_in``: seconds; the training epochs also hold the steps this long before each expert
    trigger, which teach *how* to greet only (:class:`envs.dataset.WindowSamples`); 0 = none,
    as the paper. Validation never holds them, so the kept checkpoint is chosen as before.

    ``near_negatives``: per positive, the training epochs also hold this many negatives drawn
    from the idle steps 0.5-3 s before an expert trigger (a greeting there is early;
    :class:`envs.dataset.WindowSamples`'s ``near_negatives_per_positive``); 0 = none, as the
    paper. Validation draws its negatives as before.

    ``max_episodes``: use only the first ``max_episodes`` episodes (by seed) of each dataset,
    split by :func:`nested_split` (not :func:`envs.dataset.split_by_seed`), so that runs with
    growing ``max_episodes`` on the same datasets train on growing sets (the 40-episode run's
    training episodes are among the 80-episode run's, its validation episodes among the
    80-episode run's too); recorded in the manifest. A dataset with fewer episodes is a
    :class:`DatasetError`. None: every episode, split by :func:`split_by_seed`.
    """
    if max_episodes is not None and (isinstance(max_episodes, bool)
                                     or not isinstance(max_episodes, (int, np.integer))
                                     or max_episodes < 2):
        raise ValueError(f"max_episodes: expected an integer >= 2 (episodes to train and "
                         f"validate on), got {max_episodes!r}")
    if not in_progress:
        check_run_folder(out, resume=resume, overwrite=overwrite)
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    datasets = [EpisodeDataset(d) for d in data]
    dims = {ds.feature_dim for ds in datasets}
    if len(dims) != 1:
        raise DatasetError(f"--data: datasets disagree on the feature size D: {sorted(dims)}")
    kinds = {ds.features_kind for ds in datasets}
    if len(kinds) != 1:
        raise DatasetError(f"--data: datasets disagree on what their features hold: "
                           f"{sorted(kinds)} (tokens or privileged state)")
    # Datasets are generated with the shipped library (envs.dataset.generate takes no other), so
    # the model's action ids index it; a dataset recording another one cannot be trained on.
    library = default_library()
    for ds in datasets:
        made_with = ds.manifest.get("action_library", {})
        # Identity by content where the dataset records it (older datasets: version and size).
        same = (made_with.get("sha256") == library.sha256 if "sha256" in made_with else
                (made_with.get("version"), made_with.get("size")) == (library.version,
                                                                      len(library)))
        if not same:
            raise DatasetError(f"{ds.root / 'manifest.json'}: action_library {made_with}: "
                               f"expected the shipped library (version {library.version!r}, "
                               f"size {len(library)}, sha256 {library.sha256[:12]}...)")
    out = Path(out)
    train_sets, val_sets, splits = [], [], []
    for ds in datasets:
        if max_episodes is None:
            tr, va = split_by_seed(ds, val_fraction, seed)
        else:
            tr, va = nested_split(ds, int(max_episodes), val_fraction)
        splits.append({"data": data_record(ds, out), "train_seeds": [ds.seeds[i] for i in tr],
                       "val_seeds": [ds.seeds[i] for i in va]})
        # Packed features: a window's valid tokens only (a dense one is ~91% padding).
        train_sets.append(WindowSamples(ds, tr, history, balanced=True, seed=seed,
                                        negatives_per_positive=negatives_per_positive,
                                        packed_features=True, lead_in=lead_in,
                                        near_negatives_per_positive=near_negatives))
        val_sets.append(WindowSamples(ds, va, history, balanced=True, seed=seed + 1,
                                      negatives_per_positive=VAL_NEGATIVES_PER_POSITIVE,
                                      packed_features=True))
    train_ds = EpochConcat(train_sets)
    val_ds = ConcatDataset(val_sets)
    if len(train_ds) == 0:
        raise DatasetError(f"--data: no expert trigger in the training episodes of "
                           f"{[str(d) for d in data]}")
    memory = {ds.self_memory for ds in datasets}
    if len(memory) != 1:
        raise DatasetError("--data: some datasets hold the robot's self-memory (generated with "
                           "--self-memory) and some do not; train on one kind")
    changes = {k: v for k, v in (("dropout", dropout), ("visual_dropout", visual_dropout),
                                 ("visual_scale", visual_scale)) if v is not None}
    changes["encoder"] = encoder
    model = build_model(preset, dims.pop(), history, ablate, library,
                        self_memory=memory.pop(), **changes)
    if processes is None:
        processes = 0 if len(train_ds) * epochs >= PARALLEL_MIN_SAMPLES else 1
    if not in_progress:
        claim_run_folder(out, overwrite=overwrite, command=command)
    # One process trains on one thread: two threads were only ~7% faster on idle cores and
    # ~3x slower with another job on a core (docs/benchmarks.md, `lobby-sim bench model`:
    # 256 vs 238 samples/s idle, 82 vs 262 with one core busy).
    cfg = BCConfig(epochs=epochs, batch_size=batch_size, lr=lr, lr_schedule=lr_schedule,
                   seed=seed, device=device,
                   weight_decay=weight_decay, select_by="val_trigger_ap", progress=progress,
                   num_threads=1, action_targets=action_targets, processes=processes)
    t0 = time.perf_counter()
    result = train_bc(model, train_ds, val_ds if len(val_ds) else None, out, cfg, resume=resume,
                      library=library)
    wall = time.perf_counter() - t0
    from lobby_sim import __version__

    manifest = {
        "kind": "bc", "command": command, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "data": [str(Path(d).resolve()) for d in data], "splits": splits,
        "action_library": library_record(library, out),
        "preset": preset, "ablate": list(ablate), "history": history,
        "model_config": model.config.to_dict(), "bc_config": cfg.__dict__,
        "features": next(iter(kinds)),
        "lobby_sim_version": __version__, "torch_version": torch.__version__,
        "train_samples_per_epoch": len(train_ds), "val_samples": len(val_ds),
        "negatives_per_positive": negatives_per_positive, "lead_in_s": float(lead_in),
        "near_negatives_per_positive": float(near_negatives),
        "max_episodes": None if max_episodes is None else int(max_episodes),
        "split": "split_by_seed" if max_episodes is None else "nested",
        "best_epoch": result["best_epoch"], "best_val_trigger_ap": result["best_value"],
        "wall_seconds": wall, "processes": result["processes"],
        "samples_per_second": len(train_ds) * epochs / wall if wall > 0 and epochs else None,
    }
    save_json(out / "manifest.json", manifest)
    if not in_progress:
        release_run_folder(out)
    return manifest


# ------------------------------------------------------------------------------------------
# scoring


