"""Behaviour cloning of the TFVT model on the scripted expert's labels.

Training follows the public code: Adam, learning rate 1e-4, loss eq. 8 with the trigger term ×5
(:func:`policies.model.losses.tfvt_loss`). The public code also adds a *coupled* L2 penalty of 0.1
(``fluid.regularizer.L2Decay(0.1)``); that is very strong for Adam, so the default here is no weight
decay (``BCConfig.weight_decay`` sets a coupled L2 the same way if wanted).

Outputs in ``out_dir`` (each written atomically: temporary name, then ``os.replace``):
``best.pt`` (lowest validation loss by default), ``last.pt`` (also holds the optimizer state and the
history, for ``resume=True``), ``history.json``, ``loss_curve.png`` and ``bc_config.json``.

Repeatability: each epoch reseeds torch's global RNG (dropout) and the shuffle generator from
``(seed, epoch)``, and calls ``train_dataset.set_epoch(epoch)`` when the dataset has it (fresh
negatives each epoch). A run resumed from ``last.pt`` therefore continues exactly as the
uninterrupted run would have (given the same data, thread count and number of processes).

Speed (``BCConfig.processes``, :mod:`policies.train.data_parallel`): on CPU the small cpu preset
trains faster, and degrades gracefully when another job takes a core, as two processes of one
thread each than as one process of two threads (``lobby-sim bench model``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, Subset

from lobby_sim.actions import ActionLibrary
from lobby_sim.atomic_write import json_safe, save_figure, save_json
from policies.common.metrics import average_precision
from policies.model.losses import label_counts, loss_counts, tfvt_loss
from policies.model.tfvt import TFVT
from policies.train.data_parallel import Group, run_parallel, usable_cores

__all__ = ["BCConfig", "action_choices", "collate", "evaluate", "loss_figure", "train_bc"]

# dtype of each known key after collation; other keys are stacked as they come (or kept as lists).
_DTYPES = {
    "features": np.float32,
    "boxes": np.float32,
    "classes": np.int64,
    "mask": np.bool_,
    "trigger": np.float32,
    "action": np.int64,
    "targets": np.float32,
    "addressed": np.float32,  # self-memory datasets (env v1): stored as float16
    "robot": np.float32,
}


LR_SCHEDULES = ("constant", "cosine")
"""Learning-rate schedules of :class:`BCConfig` (``lr_schedule``)."""


def scheduled_lr(lr: float, schedule: str, progress: float) -> float:
    """The learning rate at ``progress`` (0 = first step, 1 = end of the run) of ``schedule``.

    Args:
        lr: the base (peak) rate.
        schedule: one of :data:`LR_SCHEDULES`.
        progress: share of the run's optimisation steps already taken, in [0, 1].
    """
    if schedule == "constant":
        return lr
    if schedule == "cosine":
        return 0.5 * lr * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {schedule!r}")


@dataclass(frozen=True)
class BCConfig:
    """Behaviour-cloning settings.

    Attributes:
        epochs: passes over the training set.
        batch_size: samples per optimisation step.
        lr: Adam learning rate (1e-4 as the public code); the peak rate under a schedule.
        lr_schedule: ``"constant"`` (the public code) or ``"cosine"``: the rate falls from
            ``lr`` to 0 over the run by half a cosine, set before every optimisation step
            from the step's place in the run (epoch and batch), so a resumed run follows the
            same curve. The same number of epochs then ends on small steps, where a
            constant rate keeps jumping around the minimum it has found.
        weight_decay: coupled L2 coefficient of Adam (public code: 0.1; default 0).
        seed: seed of shuffling and dropout.
        trigger_weight: weight of the trigger BCE (×5 as the public code).
        device: torch device.
        num_workers: DataLoader worker processes (0 = load in the main process).
        grad_clip: max global gradient norm, or None for no clipping.
        num_threads: torch intra-op threads during training (None leaves torch's setting);
            restored afterwards. Only with ``processes == 1``: each data-parallel process
            uses one thread.
        processes: data-parallel training processes (:mod:`policies.train.data_parallel`):
            each runs a share of every batch (balanced by valid tokens where the dataset
            has ``token_counts()``) on one thread and the gradients are summed, so the
            result is the one-process result (dropout masks aside). ``0`` = one per
            usable core, at most 2 (a small model scales no further on CPU).
        val_batch_size: batch size of validation (None = 2 × batch_size).
        select_by: ``"val_loss"`` (lowest) or ``"val_trigger_ap"`` (highest) picks ``best.pt``.
        trim: token trimming mode passed to :meth:`TFVT.forward`.
        progress: show tqdm progress bars.
        action_targets: ``"expert"``: the action term's target is the expert's choice
            distribution among the labelled action's equivalents (same category and salutation,
            :func:`lobby_sim.expert.equivalent_action_distribution`; needs the default action
            library, else the labels are used); ``"label"``: the one-hot label, as the paper.
    """

    epochs: int = 20
    batch_size: int = 64
    lr: float = 1e-4
    lr_schedule: str = "constant"
    weight_decay: float = 0.0
    seed: int = 0
    trigger_weight: float = 5.0
    device: str = "cpu"
    num_workers: int = 0
    grad_clip: float | None = 1.0
    num_threads: int | None = None
    processes: int = 1
    val_batch_size: int | None = None
    select_by: str = "val_loss"
    trim: bool | str = True
    progress: bool = True
    action_targets: str = "expert"

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("epochs >= 0, batch_size >= 1 and lr > 0 are required")
        if self.processes < 0:
            raise ValueError(f"processes must be >= 0 (0 = one per core), got {self.processes}")
        if self.select_by not in ("val_loss", "val_trigger_ap"):
            raise ValueError(f"select_by must be 'val_loss' or 'val_trigger_ap', got "
                             f"{self.select_by!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got "
                             f"{self.lr_schedule!r}")
        if self.action_targets not in ("expert", "label"):
            raise ValueError(f"action_targets must be 'expert' or 'label', got "
                             f"{self.action_targets!r}")


def action_choices(model: TFVT, action_targets: str, library: ActionLibrary | None
                   ) -> Tensor | None:
    """The soft action targets of ``action_targets`` for ``model``, or None (one-hot labels).

    ``"expert"`` needs the action library the model's action ids index (it says which actions
    are equivalent); without one (``library=None``, e.g. a toy model) the labels are used.

    Raises:
        ValueError: the library's K+1 is not the model's.
    """
    if action_targets != "expert" or library is None:
        return None
    from lobby_sim.expert import equivalent_action_distribution

    if len(library) != model.n_actions:
        raise ValueError(f"library: {len(library)} actions (with NULL), but the model has "
                         f"{model.n_actions}: pass the library the model was built from")
    return torch.from_numpy(equivalent_action_distribution(library))


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack per-sample dicts into a batch of tensors.

    Args:
        samples: dicts with ``features (N, M, D)`` (float16 or float32), ``boxes (N, M, 4)``,
            ``classes (N, M)``, ``mask (N, M)``, ``trigger ()``, ``action ()``, ``targets (M,)``,
            as numpy arrays, tensors or scalars; extra keys are allowed. ``features`` may
            instead be packed, ``(V_i, D)``: sample i's valid tokens in the row-major order of
            its mask (:meth:`envs.dataset.EpisodeDataset.window`).

    Returns:
        dict of batched tensors (features float32, mask bool, classes / action int64, trigger /
        targets float32, and the self-memory keys ``addressed`` / ``robot`` float32 when
        present); extra numeric keys are stacked as they are, others kept as lists. Packed
        features are concatenated, ``(V, D)`` with V = the batch's valid tokens, in the
        row-major order of the batched mask (the layout :meth:`TFVT.encode` reads).
    """
    if not samples:
        raise ValueError("empty batch")
    out: dict[str, Any] = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        arrays = [v.numpy() if isinstance(v, Tensor) else v for v in vals]
        if key == "features" and np.ndim(arrays[0]) == 2:
            if any(np.ndim(a) != 2 for a in arrays):
                raise ValueError("collate: features are packed (V, D) in some samples and "
                                 "dense (N, M, D) in others")
            for i, (a, s) in enumerate(zip(arrays, samples)):
                if "mask" in s and len(a) != int(np.count_nonzero(np.asarray(s["mask"]))):
                    raise ValueError(f"collate: sample {i}: packed features hold {len(a)} "
                                     f"tokens, its mask {int(np.count_nonzero(s['mask']))}")
            out[key] = torch.from_numpy(np.concatenate(arrays, axis=0, dtype=np.float32))
            continue
        try:
            first = np.asarray(arrays[0])
        except Exception:  # noqa: BLE001 - anything non-numeric is kept as a list
            out[key] = vals
            continue
        if first.dtype == object or first.dtype.kind in "USV":
            out[key] = vals
            continue
        dtype = _DTYPES.get(key, first.dtype)
        # Cast while copying into one preallocated array: a float16 -> float32 conversion then
        # costs one pass over the batch instead of a stack plus a cast.
        batch = np.empty((len(arrays),) + first.shape, dtype=dtype)
        for i, a in enumerate(arrays):
            batch[i] = a
        out[key] = torch.from_numpy(batch)
    return out


def progress_bar(items: Any, show: bool, **kwargs: Any) -> Any:
    """``items`` in a tqdm bar when ``show``, else ``items`` itself.

    Not a disabled tqdm: every tqdm, disabled or not, makes a multiprocessing lock (a named
    semaphore), which a spawned rank's ``os._exit`` leaves behind, and the resource tracker then
    warns of a leaked semaphore when the run ends.
    """
    if not show:
        return items
    from tqdm.auto import tqdm

    return tqdm(items, **kwargs)


def _to(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


def _epoch_seed(seed: int, epoch: int) -> int:
    # Distinct, reproducible streams per (seed, epoch); independent of how many batches ran.
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 12_345) % (2**63 - 1)


def _seed_worker(worker_id: int) -> None:
    # Datasets that draw with numpy in workers get a seed derived from the loader's generator.
    np.random.seed(torch.initial_seed() % 2**32)


def evaluate(model: TFVT, dataset: Dataset, batch_size: int = 128, trigger_weight: float = 5.0,
             device: str | torch.device = "cpu", num_workers: int = 0, trim: bool | str = True,
             progress: bool = False, group: Group | None = None) -> dict[str, float]:
    """Loss parts and trigger quality of ``model`` on ``dataset`` (no gradients, eval mode).

    Args:
        model: the model (its train/eval mode is restored).
        dataset: yields sample dicts (see :func:`collate`).
        batch_size: evaluation batch size.
        trigger_weight: weight of the trigger BCE in ``loss``.
        device: torch device.
        num_workers: DataLoader workers.
        trim: token trimming mode.
        progress: show a tqdm bar.
        group: with a data-parallel group, each process scores every ``world``-th sample and
            all get the whole set's figures.

    Returns:
        ``loss``, ``trigger``, ``action``, ``target`` (the loss parts' means over the whole set:
        trigger and action over samples, target over the positives' person slots),
        ``trigger_ap`` (nan without positives), ``trigger_acc`` (at σ(ŷ) >= 0.5), ``n``.
    """
    device = torch.device(device)
    group = group or Group()
    if group.world > 1:
        dataset = Subset(dataset, range(group.rank, len(dataset), group.world))
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate,
                        num_workers=num_workers)
    # Sums over samples (and labelled person slots), divided once at the end: the figures do
    # not depend on how the set was cut into batches or shared out between processes.
    sums = {"trigger": 0.0, "action": 0.0, "target": 0.0, "pairs": 0.0}
    scores, labels = [], []
    n = 0
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in progress_bar(loader, progress, desc="val", leave=False):
                batch = _to(batch, device)
                out = model(batch, trim=trim)
                _, parts = tfvt_loss(out, batch, trigger_weight=trigger_weight,
                                     totals=torch.ones(3))
                for k in ("trigger", "action", "target"):
                    sums[k] += float(parts[k])
                sums["pairs"] += float(loss_counts(out, batch)[2])
                scores.append(torch.sigmoid(out.trigger_logit).cpu().numpy())
                labels.append(batch["trigger"].cpu().numpy())
                n += int(out.trigger_logit.shape[0])
    finally:
        model.train(was_training)
    if group.world > 1:
        parts = group.gather((sums, n, scores, labels))
        sums = {k: sum(p[0][k] for p in parts) for k in sums}
        n = sum(p[1] for p in parts)
        scores = [a for p in parts for a in p[2]]
        labels = [a for p in parts for a in p[3]]
    res = {"trigger": sums["trigger"] / max(n, 1), "action": sums["action"] / max(n, 1),
           "target": sums["target"] / max(sums["pairs"], 1.0)}
    res = {"loss": trigger_weight * res["trigger"] + res["action"] + res["target"], **res}
    if n:
        s, y = np.concatenate(scores), np.concatenate(labels) > 0.5
        res["trigger_ap"] = average_precision(s, y)
        res["trigger_acc"] = float(np.mean((s >= 0.5) == y))
    else:
        res["trigger_ap"] = float("nan")
        res["trigger_acc"] = float("nan")
    res["n"] = n
    return res


def loss_figure(history: list[dict[str, Any]]) -> Any:
    """The loss curves (and validation trigger AP) against the epoch, as a matplotlib Figure.

    Built without pyplot (no global state). Epochs are counted from 1 and only whole epochs
    are ticked: a run of a few epochs would otherwise get ticks such as 1.5.

    Args:
        history: one dict per epoch: ``epoch`` (from 0), ``train_loss``, and optionally
            ``val_loss`` and ``val_trigger_ap``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] + 1 for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="train loss")
    val = [h.get("val_loss") for h in history]
    if any(v is not None for v in val):
        ax.plot(ep, [np.nan if v is None else v for v in val], "s-", label="val loss")
    ax.set_xlabel("epoch")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("loss (eq. 8, trigger ×5)")
    ax.grid(alpha=0.3)
    ap = [h.get("val_trigger_ap") for h in history]
    if any(a is not None and math.isfinite(a) for a in ap):
        ax2 = ax.twinx()
        ax2.plot(ep, [np.nan if a is None else a for a in ap], "^--", color="tab:green",
                 label="val trigger AP")
        ax2.set_ylabel("trigger AP")
        ax2.set_ylim(0, 1)
        ax2.legend(loc="upper center")
    ax.legend(loc="upper right")
    fig.tight_layout()
    return fig


def _plot(history: list[dict[str, Any]], path: str) -> None:
    """:func:`loss_figure` to a PNG at ``path``."""
    save_figure(loss_figure(history), path)


def _adam(model: TFVT, cfg: BCConfig) -> torch.optim.Adam:
    try:
        # The fused kernel does the whole update in one pass: ~3x faster than the default
        # per-tensor loop on CPU, which matters for a small model (a few % of a step).
        return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                                fused=True)
    except (RuntimeError, TypeError, ValueError):  # older torch or an unsupported device
        return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def _is_better(select_by: str, value: float, best: float | None) -> bool:
    if best is None:
        return True
    if select_by == "val_loss":
        return value < best
    return value > best


def train_bc(model: TFVT, train_dataset: Dataset, val_dataset: Dataset | None,
             out_dir: str | os.PathLike, cfg: BCConfig | None = None,
             on_epoch: Callable[[dict[str, Any]], bool | None] | None = None,
             resume: bool = False, library: ActionLibrary | None = None) -> dict[str, Any]:
    """Train ``model`` by behaviour cloning.

    Args:
        model: the TFVT model to train (in place).
        train_dataset: yields sample dicts (see :func:`collate`); may have ``set_epoch(e)``.
            With ``cfg.processes > 1`` it (and ``val_dataset``) must pickle.
        val_dataset: validation set, evaluated after every epoch (None: no validation; then
            ``best.pt`` follows the training loss).
        out_dir: output directory (created).
        cfg: settings (default :class:`BCConfig`).
        on_epoch: called with each epoch's history entry; returning True stops training.
        resume: continue from ``out_dir/last.pt`` if it exists (model, optimizer, epoch,
            history, best); otherwise start afresh.
        library: the action library the model's action ids index, for the ``"expert"`` action
            targets (:func:`action_choices`); None uses the one-hot labels.

    Returns:
        ``history`` (list of per-epoch dicts), ``best_epoch``, ``best_value`` (of
        ``cfg.select_by``), ``resumed_from_epoch`` (None if fresh), ``processes``, and the paths
        ``best_path``, ``last_path``, ``history_path``, ``plot_path``.
    """
    cfg = cfg or BCConfig()
    world = cfg.processes or min(2, usable_cores())
    os.makedirs(os.fspath(out_dir), exist_ok=True)
    old_threads = torch.get_num_threads()
    if cfg.num_threads and world == 1:
        torch.set_num_threads(cfg.num_threads)
    try:
        result = run_parallel(world, _fit, (model, train_dataset, val_dataset, os.fspath(out_dir),
                                            cfg, resume, library), {"on_epoch": on_epoch})
    finally:
        torch.set_num_threads(old_threads)
    return {**result, "processes": world}


def _rank_batches(n: int, batch_size: int, gen: torch.Generator, group: Group,
                  costs: np.ndarray | None = None) -> list[list[int]]:
    """This process's share of each shuffled batch.

    The processes add their gradients once per step, so each step takes as long as its
    slowest share. With ``costs`` (per sample, e.g. valid tokens: the work is about linear in
    them) each batch is dealt out largest first to the least loaded process (LPT); without,
    every ``world``-th sample. Real windows are heavy-tailed (median 15 valid tokens, up to
    ~110): strided halves of a 64-sample batch differ by ~16% of a half in tokens on average,
    LPT halves by ~0.1% (``benchmarks/compare_bc_speed.py --parts``). Either way the batches,
    and so the summed gradients, are the same. A last batch of fewer samples than processes
    joins the one before, so that every process has a share of every step.
    """
    perm = torch.randperm(n, generator=gen).tolist()
    batches = [perm[i:i + batch_size] for i in range(0, n, batch_size)]
    if len(batches) > 1 and len(batches[-1]) < group.world:
        # A last batch smaller than the processes would leave one without a sample (and the
        # steps' gradient sum waiting on it): it joins the batch before.
        batches[-2].extend(batches.pop())
    if costs is None or group.world == 1:
        return [b[group.rank::group.world] for b in batches]
    shares = []
    for b in batches:
        load = [0.0] * group.world
        mine = []
        # Stable sort: ties go by position in the batch, so every process deals the same.
        for pos in np.argsort(-np.asarray(costs)[b], kind="stable"):
            r = min(range(group.world), key=load.__getitem__)
            load[r] += float(costs[b[pos]])
            if r == group.rank:
                mine.append(int(pos))
        shares.append([b[pos] for pos in sorted(mine)])
    return shares


def _sample_costs(dataset: Dataset) -> np.ndarray | None:
    """Per-sample work for :func:`_rank_batches`: valid tokens + 1, where the set tells them."""
    counts = getattr(dataset, "token_counts", None)
    return None if counts is None else np.asarray(counts(), np.float64) + 1.0


def _fit(group: Group, model: TFVT, train_dataset: Dataset, val_dataset: Dataset | None,
         out: str, cfg: BCConfig, resume: bool, library: ActionLibrary | None,
         on_epoch: Callable[[dict[str, Any]], bool | None] | None = None) -> dict[str, Any]:
    """The training loop of :func:`train_bc` on one process of ``group``."""
    paths = {k: os.path.join(out, f) for k, f in (("best_path", "best.pt"),
                                                  ("last_path", "last.pt"),
                                                  ("history_path", "history.json"),
                                                  ("plot_path", "loss_curve.png"))}
    device = torch.device(cfg.device)
    show = cfg.progress and group.main
    model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = _adam(model, cfg)
    choices = action_choices(model, cfg.action_targets, library)
    choices = None if choices is None else choices.to(device)
    history: list[dict[str, Any]] = []
    best_value: float | None = None
    best_epoch: int | None = None
    start_epoch = 0
    resumed_from = None
    if resume and os.path.exists(paths["last_path"]):
        state = torch.load(paths["last_path"], map_location=device, weights_only=True)
        if state.get("config") != model.config.to_dict():
            raise ValueError(f"{paths['last_path']} was written for another model config")
        model.load_state_dict(state["state_dict"])
        extra = state["extra"]
        opt.load_state_dict(extra["optimizer"])
        history = list(extra["history"])
        best_value, best_epoch = extra["best_value"], extra["best_epoch"]
        start_epoch = int(extra["epoch"]) + 1
        resumed_from = int(extra["epoch"])
    if group.main:
        save_json(os.path.join(out, "bc_config.json"),
                  {"bc": dataclasses.asdict(cfg), "model": model.config.to_dict()}, indent=2)

    val_bs = cfg.val_batch_size or 2 * cfg.batch_size
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        if hasattr(train_dataset, "set_epoch"):
            train_dataset.set_epoch(epoch)
        seed = _epoch_seed(cfg.seed, epoch)
        # Dropout: each process its own stream (rank 0's is the one-process stream).
        torch.manual_seed(seed + 7_919 * group.rank)
        gen = torch.Generator().manual_seed(seed)
        # The same shuffled batches whatever the number of processes; each takes its share.
        loader = DataLoader(train_dataset, collate_fn=collate, num_workers=cfg.num_workers,
                            batch_sampler=_rank_batches(len(train_dataset), cfg.batch_size, gen,
                                                        group, _sample_costs(train_dataset)
                                                        if group.world > 1 else None),
                            worker_init_fn=_seed_worker if cfg.num_workers else None)
        model.train()
        # loss, trigger, action, target, correct, decisions (samples less lead-ins), samples
        sums = torch.zeros(7, dtype=torch.float64)
        bar = progress_bar(loader, show, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False)
        steps = len(loader)  # the same on every process: each takes a share of every batch
        for step, batch in enumerate(bar):
            lr = scheduled_lr(cfg.lr, cfg.lr_schedule, (epoch + step / steps) / cfg.epochs)
            for param_group in opt.param_groups:
                param_group["lr"] = lr
            batch = _to(batch, device)
            # The whole batch's counts travel while the forward runs (one wait per step less).
            counted = group.start_sum(label_counts(batch)) if group.world > 1 else None
            output = model(batch, trim=cfg.trim)
            totals = None if counted is None else counted()
            loss, parts = tfvt_loss(output, batch, trigger_weight=cfg.trigger_weight,
                                    action_choices=choices, totals=totals)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            group.sum_gradients(params)
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            # Lead-in samples train no trigger: they are not counted as decisions here.
            decision = (batch["lead_in"] == 0) if "lead_in" in batch else None
            rows = int(output.trigger_logit.shape[0])
            b = rows if decision is None else int(decision.sum())
            whole = b if totals is None else float(totals[0])
            with torch.no_grad():
                hit = (output.trigger_logit >= 0) == (batch["trigger"] > 0.5)
                correct = int((hit if decision is None else hit & decision).sum())
            # This process's share of the batch means (they add up over the group).
            sums += torch.tensor([float(parts["total"]) * whole, float(parts["trigger"]) * whole,
                                  float(parts["action"]) * whole,
                                  float(parts["target"]) * whole, correct, b, rows],
                                 dtype=torch.float64)
            if show:
                bar.set_postfix(loss=f"{float(parts['total']):.3f}")
        group.all_sum(sums)
        train_time = time.perf_counter() - t0
        n, rows_seen = int(sums[5]), int(sums[6])
        entry: dict[str, Any] = {
            "epoch": epoch,
            "train_loss": float(sums[0]) / max(n, 1),
            "train_trigger": float(sums[1]) / max(n, 1),
            "train_action": float(sums[2]) / max(n, 1),
            "train_target": float(sums[3]) / max(n, 1),
            "train_trigger_acc": float(sums[4]) / max(n, 1),
            "train_samples": rows_seen,
            "train_time_s": train_time,
            "train_samples_per_s": rows_seen / train_time if train_time > 0 else float("nan"),
        }
        if val_dataset is not None:
            val = evaluate(model, val_dataset, batch_size=val_bs,
                           trigger_weight=cfg.trigger_weight, device=device,
                           num_workers=cfg.num_workers, trim=cfg.trim, progress=show,
                           group=group)
            entry.update({f"val_{k}": v for k, v in val.items() if k != "n"})
            value = val["loss"] if cfg.select_by == "val_loss" else val["trigger_ap"]
            if not math.isfinite(value):
                value = math.inf if cfg.select_by == "val_loss" else -math.inf
        else:
            value = entry["train_loss"] if cfg.select_by == "val_loss" else -entry["train_loss"]
        entry["time_s"] = time.perf_counter() - t0
        entry = json_safe(entry)  # NaN -> None, so a resumed history equals a fresh one
        history.append(entry)
        improved = _is_better(cfg.select_by, value, best_value)
        if improved:
            best_value, best_epoch = value, epoch
        stop = False
        if group.main:
            if improved:
                model.save_checkpoint(paths["best_path"], extra={"epoch": epoch,
                                                                 "metrics": entry})
            model.save_checkpoint(paths["last_path"], extra={
                "epoch": epoch, "optimizer": opt.state_dict(), "history": history,
                "best_value": best_value, "best_epoch": best_epoch,
                "bc_config": dataclasses.asdict(cfg)})
            save_json(paths["history_path"], history, indent=2)
            stop = bool(on_epoch is not None and on_epoch(entry))
        if group.broadcast(stop):
            break
    if history and group.main:
        # Once at the end: rendering costs far more than a small model's epoch.
        _plot(history, paths["plot_path"])
    return {"history": history, "best_epoch": best_epoch, "best_value": best_value,
            "resumed_from_epoch": resumed_from, **paths}
