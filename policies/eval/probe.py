"""Does the action head use what its features hold? Linear probes on a frozen TFVT.

At each of the expert's greetings in a dataset, the model encodes the window (frozen, as PPO on
the heads keeps it, :mod:`policies.train.ppo_policy`) and its action head picks a category (the
one with the most probability mass, as greedy decoding does). Beside it, linear probes are fit
on the same features: the pooled scene vector o (what the action head reads, eq. 7), the
expert target's slot output, and both, each to the expert's category and to the target's
intention (ground truth the model never sees). Probes are trained on the first episodes and
scored on the last ``test_fraction`` of them.

How to read it: if the best probe scores no better than the head on the test episodes, the
frozen features are the limit, and no head trained on them, by BC or by RL, can choose the
category much better. A probe far above the head says the information is there and the head
(its training signal) is what falls short. The agreement at steps before and after the
expert's greeting says whether acting earlier or later would choose better.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from envs.dataset import DatasetError, EpisodeDataset
from lobby_sim.actions import CATEGORIES, ActionLibrary
from lobby_sim.config import INTENTIONS
from policies.model.action_groups import ActionGroups, action_groups, category_mass
from policies.model.tfvt import TFVT
from policies.train.pretrained import resolve_run
from policies.train.run_dir import check_complete
from policies.train.run_manifest import RunError, read_manifest, run_library

BATCH = 64
"""Windows encoded per forward pass."""

FEATURES: tuple[str, ...] = ("pooled o", "target slot", "pooled o + target slot")
"""The probes' inputs, in report order."""


def greetings(ds: EpisodeDataset, library: ActionLibrary) -> np.ndarray:
    """(G, 5) int64 rows ``shard, step, expert category id, target intention id, target slot``.

    One row per expert greeting whose first target slot shows a person with an intention
    (a greeting aimed at a false detection has none and is left out); the category is that of
    the expert's action in ``library`` (:data:`lobby_sim.actions.CATEGORIES` order).
    """
    rows = []
    for si in range(len(ds.shards)):
        expert = np.asarray(ds.shards[si]["expert"])
        for step in np.flatnonzero(expert[:, 0] > 0):
            slots = np.flatnonzero(expert[step, 1:])
            if not len(slots):
                continue
            intention = ds.slot_truth(si, int(step))["intentions"][slots[0]]
            if intention >= 0:
                rows.append((si, step, library.category_ids[expert[step, 0]], intention,
                             slots[0]))
    return np.array(rows, np.int64).reshape(-1, 5)


@torch.no_grad()
def encode_at(model: TFVT, ds: EpisodeDataset, shard_steps: np.ndarray, slots: np.ndarray,
              groups: ActionGroups) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frozen features and the head's category at (shard, step) pairs.

    Args:
        model: the TFVT (eval mode, no gradients).
        ds: the dataset the windows are read from.
        shard_steps: (G, 2) shard index and step of each window's latest frame.
        slots: (G,) the slot whose output is returned.
        groups: the library's action groups (:func:`policies.model.action_groups.action_groups`).

    Returns:
        pooled (G, d), the slot output of ``slots`` (G, d), and the action head's
        probability mass per category (G, C), in :data:`lobby_sim.actions.CATEGORIES` order.
    """
    model.eval()
    pooled, slot_out, mass = [], [], []
    history = model.config.history
    for lo in range(0, len(shard_steps), BATCH):
        chunk = shard_steps[lo:lo + BATCH]
        wins = [ds.window(int(s), int(t), history) for s, t in chunk]
        obs = {k: torch.as_tensor(np.stack([w[k] for w in wins])) for k in wins[0]}
        enc = model.encode(obs)
        out = model.heads(enc)
        pooled.append(enc.pooled.numpy())
        rows = torch.arange(len(chunk))
        slot_out.append(enc.slot_outputs[rows, torch.as_tensor(slots[lo:lo + BATCH])].numpy())
        # As greedy decoding weighs them; the last column (NULL's own id) is left out.
        mass.append(category_mass(out.action_logits.float(), groups)[:, :len(CATEGORIES)].numpy())
    d = model.config.d_model
    empty = np.zeros((0, d), np.float32)
    return (np.concatenate(pooled) if pooled else empty,
            np.concatenate(slot_out) if slot_out else empty,
            np.concatenate(mass) if mass else np.zeros((0, len(CATEGORIES))))


def linear_probe(x: np.ndarray, y: np.ndarray, train: np.ndarray, classes: int,
                 l2: float = 1e-3, iterations: int = 300) -> tuple[np.ndarray, float, float]:
    """Multinomial logistic regression on standardised ``x``; deterministic (zero start).

    Args:
        x: (G, F) inputs.
        y: (G,) class ids in [0, classes).
        train: (G,) bool, the rows fit on.
        classes: the number of classes.
        l2: weight decay on the weights (a convex problem: L-BFGS from zeros finds its one
            minimum, so no seed is needed).
        iterations: L-BFGS iterations at most.

    Returns:
        (G,) the predicted class of every row, the accuracy on the rows not in ``train``
        (NaN if none) and on the training rows.
    """
    mu = x[train].mean(0)
    sd = x[train].std(0) + 1e-6
    inputs = torch.as_tensor((x - mu) / sd, dtype=torch.float32)
    labels = torch.as_tensor(y, dtype=torch.int64)
    fit = torch.as_tensor(train)
    weight = torch.zeros(x.shape[1], classes, requires_grad=True)
    bias = torch.zeros(classes, requires_grad=True)
    opt = torch.optim.LBFGS([weight, bias], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = inputs[fit] @ weight + bias
        loss = torch.nn.functional.cross_entropy(logits, labels[fit]) + l2 * weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        pred = (inputs @ weight + bias).argmax(1).numpy()
    test = ~train
    test_acc = float(np.mean(pred[test] == y[test])) if test.any() else float("nan")
    return pred, test_acc, float(np.mean(pred[train] == y[train]))


def probe(model: TFVT, ds: EpisodeDataset, library: ActionLibrary, test_fraction: float = 0.25,
          offsets: Sequence[int] = (-4, 0, 4)) -> dict[str, Any]:
    """The head against linear probes at the expert's greetings of ``ds`` (module docstring).

    Args:
        model: a TFVT (kept frozen; eval mode).
        ds: a dataset with the expert's labels and each slot's ground truth.
        library: the action library the model was trained with (the categories of its ids).
        test_fraction: the last episodes (by shard order) the probes are scored on, in (0, 1).
        offsets: steps after the expert's greeting (negative: before) at which the head's
            category is compared with the expert's, for each target intention.

    Returns:
        A dict: ``greetings``, ``test_greetings``, ``counts`` (per intention and per expert
        category), ``head`` (test agreement with the expert's category, overall and per
        intention), ``probes`` (per input: test and train accuracy to the category and to
        the intention), ``offsets`` (per offset: greetings and agreement, overall and per
        intention) and the ``step_seconds`` of one step.
    """
    if not 0 < test_fraction < 1:
        raise ValueError(f"test_fraction: expected a fraction in (0, 1), got {test_fraction}")
    rows = greetings(ds, library)
    groups = action_groups(library)
    pooled, slot_out, mass = encode_at(model, ds, rows[:, :2], rows[:, 4], groups)
    first_test = int(np.ceil(len(ds.shards) * (1 - test_fraction)))
    train = rows[:, 0] < first_test
    test = ~train
    cat, intent = rows[:, 2], rows[:, 3]
    head = mass.argmax(1)

    def by_intention(pred: np.ndarray, rows_in: np.ndarray, truth: np.ndarray,
                     intents: np.ndarray) -> dict[str, float]:
        """Agreement of ``pred`` with ``truth`` per target intention, over rows ``rows_in``."""
        return {INTENTIONS[i]: float(np.mean(pred[rows_in & (intents == i)]
                                             == truth[rows_in & (intents == i)]))
                for i in np.unique(intents[rows_in])}

    res: dict[str, Any] = {
        "greetings": int(len(rows)), "test_greetings": int(test.sum()),
        "test_episodes": int(len(ds.shards) - first_test),
        "counts": {
            "intention": {INTENTIONS[i]: int((intent == i).sum()) for i in np.unique(intent)},
            "category": {CATEGORIES[c]: int((cat == c).sum()) for c in np.unique(cat)}},
        "head": {"all": float(np.mean(head[test] == cat[test])) if test.any() else float("nan"),
                 **by_intention(head, test, cat, intent)},
        "probes": {}, "offsets": {},
        "step_seconds": 1.0 / ds.manifest["config"]["episode"]["policy_hz"],
    }
    inputs = {"pooled o": pooled, "target slot": slot_out,
              "pooled o + target slot": np.hstack([pooled, slot_out])}
    if train.any() and len(np.unique(cat[train])) > 1:
        for name in FEATURES:
            to_cat, cat_test, cat_train = linear_probe(inputs[name], cat, train, len(CATEGORIES))
            _, int_test, int_train = linear_probe(inputs[name], intent, train, len(INTENTIONS))
            res["probes"][name] = {"category_test": cat_test, "category_train": cat_train,
                                   "intention_test": int_test, "intention_train": int_train,
                                   **{f"category_{k}": v for k, v in
                                      by_intention(to_cat, test, cat, intent).items()}}
    # The head alone (no fitting) at other steps: all greetings, train and test episodes.
    lengths = np.array([ds.shards[s].steps for s in rows[:, 0]])
    for k in offsets:
        ok = (rows[:, 1] + k >= 0) & (rows[:, 1] + k < lengths)
        if not ok.any():
            continue
        if k:
            shifted = rows[ok][:, :2] + np.array([0, k])
            pred = encode_at(model, ds, shifted, np.zeros(len(shifted), np.int64),
                             groups)[2].argmax(1)
        else:
            pred = head[ok]
        every = np.ones(len(pred), bool)
        res["offsets"][int(k)] = {"greetings": int(ok.sum()),
                                  "all": float(np.mean(pred == cat[ok])),
                                  **by_intention(pred, every, cat[ok], intent[ok])}
    return res


def probe_run(run: str | os.PathLike[str], data: str | os.PathLike[str],
              test_fraction: float = 0.25, offsets: Sequence[int] = (-4, 0, 4)
              ) -> dict[str, Any]:
    """:func:`probe` of a train-bc run's best model (``pretrained``: the shipped one)."""
    path = check_complete(resolve_run(run))
    if not (path / "best.pt").is_file():
        raise RunError(f"--run {run}: no best.pt (expected a train-bc run directory)")
    library = run_library(path, read_manifest(path))
    model = TFVT.from_checkpoint(path / "best.pt").eval()
    ds = EpisodeDataset(data)
    if ds.feature_dim != model.config.feature_dim:
        raise DatasetError(f"--data {data}: features are {ds.feature_dim}-d, the model expects "
                           f"{model.config.feature_dim}")
    if ds.self_memory != model.config.use_self_memory:
        raise DatasetError(f"--data {data}: self-memory {ds.self_memory}, the model was trained "
                           f"with {model.config.use_self_memory}")
    return probe(model, ds, library, test_fraction, offsets)


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.0f}%"


def format_probe(res: dict[str, Any], run: str, data: str) -> str:
    """A markdown report of :func:`probe`."""
    intents = list(res["counts"]["intention"])
    lines = [
        f"# Category probe: `{run}` on `{data}`", "",
        f"{res['greetings']} expert greetings of a visible person "
        f"({', '.join(f'{k} {v}' for k, v in res['counts']['intention'].items())}); "
        f"the probes are fit on the first episodes and scored on the last "
        f"{res['test_episodes']} ({res['test_greetings']} greetings). Expert categories: "
        + ", ".join(f"{k} {v}" for k, v in res["counts"]["category"].items()) + ".", "",
        "Agreement with the expert's category on the test episodes (intention: of the "
        "expert's target):", "",
        "| chooser | all | " + " | ".join(intents) + " | train |",
        "|---|---:|" + "---:|" * len(intents) + "---:|",
        "| the action head (greedy category) | " + _pct(res["head"]["all"]) + " | "
        + " | ".join(_pct(res["head"].get(i, float("nan"))) for i in intents) + " | - |",
    ]
    for name, p in res["probes"].items():
        lines.append(f"| linear probe on {name} | {_pct(p['category_test'])} | "
                     + " | ".join(_pct(p.get(f"category_{i}", float("nan"))) for i in intents)
                     + f" | {_pct(p['category_train'])} |")
    if res["probes"]:
        lines += ["", "The target's intention (ground truth) from the same features: "
                  + "; ".join(f"{name} {_pct(p['intention_test'])} (train "
                              f"{_pct(p['intention_train'])})"
                              for name, p in res["probes"].items()) + "."]
    if res["offsets"]:
        lines += ["", "The action head's category at steps around the expert's greeting, "
                  "against the expert's category then (all episodes):", "",
                  "| step | seconds | greetings | all | " + " | ".join(intents) + " |",
                  "|---:|---:|---:|---:|" + "---:|" * len(intents)]
        for k, o in sorted(res["offsets"].items()):
            lines.append(f"| {k:+d} | {k * res['step_seconds']:+.2f} | {o['greetings']} | "
                         f"{_pct(o['all'])} | "
                         + " | ".join(_pct(o.get(i, float("nan"))) for i in intents) + " |")
    return "\n".join(lines) + "\n"
