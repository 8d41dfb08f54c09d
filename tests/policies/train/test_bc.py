from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from policies.model.tfvt import TFVT, TFVTConfig, load_checkpoint
from policies.train.bc import BCConfig, collate, evaluate, scheduled_lr, train_bc

N, M, D, K = 3, 5, 16, 6
CFG = TFVTConfig(feature_dim=D, d_model=32, n_heads=2, ffn_dim=64, n_blocks=2, history=N,
                 max_tokens=M, class_emb_dim=4, text_dim=8, action_emb_dim=4)


def make_model(cfg: TFVTConfig = CFG, seed: int = 0) -> TFVT:
    g = np.random.default_rng(0)
    text = g.standard_normal((K + 1, cfg.text_dim)).astype(np.float32)
    torch.manual_seed(seed)
    return TFVT(cfg, text, g.integers(0, 3, K + 1), g.integers(0, 2, K + 1), 3, 2)


class Toy(Dataset):
    """Trigger iff a latest-frame person token carries the direction u; that token is the target.

    Positives take action 1 + (slot of the target) % K, negatives NULL. Features are float16, as
    the datasets store them. ``set_epoch`` redraws the noise (fresh samples each epoch).
    """

    def __init__(self, n: int = 32, seed: int = 0):
        self.n, self.seed, self.epoch, self.epochs_seen = n, seed, 0, []
        self.u = np.random.default_rng(123).standard_normal(D).astype(np.float32)
        self.u /= np.linalg.norm(self.u)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.epochs_seen.append(epoch)

    def __len__(self) -> int:
        return self.n

    def token_counts(self) -> np.ndarray:
        """Valid tokens per sample (data-parallel training balances its shares by them)."""
        return np.array([int(self[i]["mask"].sum()) for i in range(self.n)])

    def __getitem__(self, i: int) -> dict:
        g = np.random.default_rng([self.seed, i])  # labels fixed per index
        noise = np.random.default_rng([self.seed, i, self.epoch])
        mask = np.zeros((N, M), np.int8)
        counts = g.integers(1, M + 1, N)
        for t in range(N):
            mask[t, : counts[t]] = 1
        feats = (noise.standard_normal((N, M, D)) * 0.3).astype(np.float32)
        classes = np.where(mask, 1, 0).astype(np.int64)
        x1 = g.uniform(0, 0.7, (N, M))
        boxes = np.stack([x1, x1 * 0, x1 + 0.2, x1 * 0 + 0.5], -1).astype(np.float32)
        y = i % 2
        targets = np.zeros(M, np.float32)
        action = 0
        if y:
            slot = int(g.integers(0, counts[-1]))
            feats[-1, slot] += 3.0 * self.u
            targets[slot] = 1.0
            action = 1 + slot % K
        feats[mask == 0] = 0
        return {"features": feats.astype(np.float16), "boxes": boxes, "classes": classes,
                "mask": mask, "trigger": np.float32(y), "action": np.int64(action),
                "targets": targets}


def test_collate_converts_dtypes():
    ds = Toy(4)
    b = collate([ds[i] for i in range(4)] )
    assert b["features"].dtype == torch.float32 and b["features"].shape == (4, N, M, D)
    assert b["mask"].dtype == torch.bool and b["classes"].dtype == torch.int64
    assert b["trigger"].dtype == torch.float32 and b["trigger"].shape == (4,)
    assert b["action"].dtype == torch.int64 and b["targets"].shape == (4, M)
    np.testing.assert_array_equal(b["features"][1].numpy(), ds[1]["features"].astype(np.float32))
    tb = collate([{"features": torch.zeros(N, M, D, dtype=torch.float16), "name": "a"}])
    assert tb["features"].dtype == torch.float32 and tb["name"] == ["a"]


class PackedToy(Toy):
    """:class:`Toy` with packed features: each sample's valid tokens only, as training reads."""

    def __getitem__(self, i: int) -> dict:
        out = super().__getitem__(i)
        return {**out, "features": out["features"][out["mask"].astype(bool)]}


def test_collate_concatenates_packed_features_in_mask_order():
    dense, packed = Toy(5), PackedToy(5)
    b = collate([dense[i] for i in range(5)])
    p = collate([packed[i] for i in range(5)])
    assert p["features"].dtype == torch.float32
    assert torch.equal(p["features"], b["features"][b["mask"]])
    assert all(torch.equal(p[k], b[k]) for k in b if k != "features")
    with pytest.raises(ValueError, match="packed .* in some samples and dense"):
        collate([packed[0], dense[1]])
    short = {**packed[0], "features": packed[0]["features"][1:]}
    with pytest.raises(ValueError, match="sample 0: packed features hold"):
        collate([short])


def fast_cfg(**kw) -> BCConfig:
    base = dict(epochs=3, batch_size=8, lr=1e-3, seed=0, progress=False, num_threads=1)
    base.update(kw)
    return BCConfig(**base)


def test_bc_overfits_a_tiny_dataset(tmp_path):
    train, val = Toy(32, seed=0), Toy(16, seed=1)
    model = make_model()
    res = train_bc(model, train, val, tmp_path, fast_cfg(epochs=25))
    hist = res["history"]
    assert hist[-1]["train_loss"] < 0.3 * hist[0]["train_loss"]
    ev = evaluate(model, train, batch_size=32)
    assert ev["trigger_acc"] > 0.95, ev
    assert train.epochs_seen == list(range(25))  # fresh negatives hook called every epoch
    for f in ("best.pt", "last.pt", "history.json", "loss_curve.png", "bc_config.json"):
        assert os.path.getsize(tmp_path / f) > 0, f
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]
    assert len(json.loads((tmp_path / "history.json").read_text())) == 25
    best, extra = load_checkpoint(tmp_path / "best.pt")
    assert extra["epoch"] == res["best_epoch"]
    assert res["best_value"] == pytest.approx(min(h["val_loss"] for h in hist))


def test_bc_is_repeatable(tmp_path):
    cfg = CFG.replace(dropout=0.1)  # dropout makes the RNG matter
    runs = []
    for name in ("a", "b"):
        model = make_model(cfg, seed=5)
        res = train_bc(model, Toy(24), Toy(8, seed=1), tmp_path / name, fast_cfg())
        runs.append(([h["train_loss"] for h in res["history"]],
                     [h["val_loss"] for h in res["history"]], model.state_dict()))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    assert all(torch.equal(runs[0][2][k], runs[1][2][k]) for k in runs[0][2])


def test_resume_equals_uninterrupted(tmp_path):
    cfg = CFG.replace(dropout=0.1)
    full = make_model(cfg, seed=7)
    ref = train_bc(full, Toy(24), Toy(8, seed=1), tmp_path / "full", fast_cfg(epochs=4))
    part = make_model(cfg, seed=7)
    train_bc(part, Toy(24), Toy(8, seed=1), tmp_path / "part", fast_cfg(epochs=2))
    resumed_model = make_model(cfg, seed=99)  # weights come from last.pt
    res = train_bc(resumed_model, Toy(24), Toy(8, seed=1), tmp_path / "part", fast_cfg(epochs=4),
                   resume=True)
    assert res["resumed_from_epoch"] == 1
    key = ("train_loss", "val_loss", "train_trigger_acc")
    assert [[h[k] for k in key] for h in res["history"]] == \
        [[h[k] for k in key] for h in ref["history"]]
    sd_a, sd_b = full.state_dict(), resumed_model.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    assert res["best_epoch"] == ref["best_epoch"]
    # Resuming a finished run trains nothing more.
    again = train_bc(resumed_model, Toy(24), Toy(8, seed=1), tmp_path / "part",
                     fast_cfg(epochs=4), resume=True)
    assert len(again["history"]) == 4
    with pytest.raises(ValueError):
        train_bc(make_model(CFG.replace(d_model=16)), Toy(8), None, tmp_path / "part",
                 fast_cfg(epochs=5), resume=True)


def test_on_epoch_can_stop_and_no_validation(tmp_path):
    seen = []
    res = train_bc(make_model(), Toy(16), None, tmp_path, fast_cfg(epochs=5),
                   on_epoch=lambda e: seen.append(e["epoch"]) or e["epoch"] == 1)
    assert seen == [0, 1] and len(res["history"]) == 2
    assert "val_loss" not in res["history"][0]
    assert os.path.exists(tmp_path / "best.pt")


# ---------------------------------------------------------------- data-parallel processes
def test_two_processes_train_as_one(tmp_path):
    # No dropout: then each process's half-batch losses, divided by the whole batch's counts
    # and summed, give the one-process gradients, so both runs follow the same path.
    runs = []
    for procs in (1, 2):
        model = make_model(seed=3)
        res = train_bc(model, Toy(40), Toy(12, seed=1), tmp_path / str(procs),
                       fast_cfg(epochs=2, processes=procs))
        assert res["processes"] == procs
        runs.append((res["history"], model.eval()))
    for one, two in zip(runs[0][0], runs[1][0]):
        assert two["train_samples"] == one["train_samples"] == 40
        for key in ("train_loss", "train_trigger", "train_target", "val_loss", "val_trigger_ap"):
            assert two[key] == pytest.approx(one[key], rel=1e-4, abs=1e-6), key
    # Compare what the models compute, not raw weights: the key bias gets a gradient of pure
    # rounding noise (softmax ignores it), which Adam turns into lr-sized steps either way.
    batch = collate([Toy(8, seed=2)[i] for i in range(8)])
    with torch.no_grad():
        a, b = runs[0][1](batch), runs[1][1](batch)
    for name in ("trigger_logit", "action_logits", "pooled"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-3), name
    # Only the calling process writes the run's files.
    assert json.loads((tmp_path / "2" / "history.json").read_text())[-1]["epoch"] == 1


def test_a_two_process_run_leaves_no_semaphore_behind(tmp_path):
    # A spawned rank ends with os._exit, so whatever multiprocessing lock it made is never
    # cleaned up, and the resource tracker warns at the end of the run (a disabled tqdm bar
    # made one). The warning comes when the whole program ends: run one in a subprocess.
    script = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
              "from test_bc import Toy, fast_cfg, make_model\n"
              "from policies.train.bc import train_bc\n"
              f"res = train_bc(make_model(seed=3), Toy(40), Toy(12, seed=1), {str(tmp_path)!r},"
              " fast_cfg(epochs=1, processes=2))\n"
              "assert res['processes'] == 2\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "leaked" not in proc.stderr, proc.stderr


def test_training_on_packed_features_equals_dense(tmp_path):
    runs = []
    for name, data in (("dense", Toy), ("packed", PackedToy)):
        res = train_bc(make_model(seed=4), data(24), data(8, seed=1), tmp_path / name,
                       fast_cfg(epochs=2))
        runs.append(res["history"])
    for dense, packed in zip(*runs):
        for key in ("train_loss", "val_loss", "val_trigger_ap"):
            assert packed[key] == pytest.approx(dense[key], rel=1e-6, abs=1e-7), key


def test_data_parallel_shares_partition_each_batch_and_balance_its_tokens():
    from policies.train.bc import _rank_batches
    from policies.train.data_parallel import Group

    # Heavy-tailed, as real windows' valid tokens (median ~15, a few near 100).
    costs = np.round(np.random.default_rng(0).lognormal(2.7, 0.6, 200)) + 1
    strided, balanced = [], []
    for per_rank, store in ((None, strided), (costs, balanced)):
        shares = [_rank_batches(200, 64, torch.Generator().manual_seed(5), Group(r, 2),
                                per_rank) for r in (0, 1)]
        one = _rank_batches(200, 64, torch.Generator().manual_seed(5), Group(), per_rank)
        for whole, a, b in zip(one, *shares):
            assert sorted(a + b) == sorted(whole) and not set(a) & set(b)
            store.append(abs(costs[a].sum() - costs[b].sum()) / costs[whole].sum())
    assert np.mean(balanced) < 0.02 < np.mean(strided)


def test_a_last_batch_smaller_than_the_processes_joins_the_one_before():
    from policies.train.bc import _rank_batches
    from policies.train.data_parallel import Group

    costs = np.arange(129, dtype=float) + 1
    for per_rank in (None, costs):
        # 129 = 2 x 64 + 1: the last sample alone would leave one process an empty batch
        # (a data-parallel run of that size once failed with "empty batch").
        shares = [_rank_batches(129, 64, torch.Generator().manual_seed(5), Group(r, 2),
                                per_rank) for r in (0, 1)]
        assert [len(a) + len(b) for a, b in zip(*shares)] == [64, 65]
        assert all(a and b for a, b in zip(*shares))
        assert sorted(sum(shares[0] + shares[1], [])) == list(range(129))
    # One process keeps the plain batches.
    one = _rank_batches(129, 64, torch.Generator().manual_seed(5), Group(), None)
    assert [len(b) for b in one] == [64, 64, 1]


def test_two_processes_train_a_set_whose_last_batch_has_one_sample(tmp_path):
    res = train_bc(make_model(), Toy(17), None, tmp_path, fast_cfg(processes=2))
    assert all(np.isfinite(h["train_loss"]) for h in res["history"])


class FailsInWorker(Toy):
    """A dataset that breaks in every process but the one that made it."""

    def __init__(self, n: int):
        super().__init__(n)
        self.parent = os.getpid()

    def __getitem__(self, i: int) -> dict:
        if os.getpid() != self.parent:
            raise ValueError("shard 7 is unreadable")
        return super().__getitem__(i)


def test_a_failing_worker_process_is_reported(tmp_path):
    with pytest.raises(RuntimeError, match="shard 7 is unreadable"):
        train_bc(make_model(), FailsInWorker(16), None, tmp_path, fast_cfg(processes=2))


def _refuse_to_load():
    raise ValueError("shard 3 cannot be loaded here")


class LoadsOnlyHere(Toy):
    """A dataset the other processes cannot unpickle: they stop before joining the group."""

    def __reduce__(self):
        return (_refuse_to_load, ())


def test_a_process_that_dies_before_joining_fails_the_run_at_once(tmp_path):
    # Rank 0 used to wait for it in init_process_group for the whole 30-minute timeout.
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match="stopped before joining.*shard 3 cannot be loaded"):
        train_bc(make_model(), LoadsOnlyHere(16), None, tmp_path, fast_cfg(processes=2))
    assert time.perf_counter() - t0 < 120


def _finish_then_crash_in_rank_1(group, delay_s: float) -> int:
    """A task every rank finishes; rank 1 then dies (SIGABRT) while it waits to leave."""
    import threading

    group.all_sum(torch.ones(3))
    if group.rank == 1:
        threading.Timer(delay_s, os.abort).start()
    else:
        time.sleep(4 * delay_s)  # rank 1 is in the leaving barrier when it dies
    return group.rank


def _crash_in_rank_1(group) -> int:
    """A task rank 1 does not finish: it dies (SIGABRT) inside it."""
    group.all_sum(torch.ones(3))
    if group.rank == 1:
        os.abort()
    return group.rank


def test_a_peer_that_dies_after_its_share_keeps_the_result_with_a_warning():
    from policies.train.data_parallel import run_parallel

    with pytest.warns(RuntimeWarning, match="bc-rank-1 ended with exit code -6 after its share"):
        assert run_parallel(2, _finish_then_crash_in_rank_1, (0.5,)) == 0
    with pytest.raises(RuntimeError, match="bc-rank-1 failed: exit code -6"):
        run_parallel(2, _crash_in_rank_1, ())


@pytest.mark.parametrize("epochs", [2, 3, 5])
def test_loss_curve_ticks_only_whole_epochs(epochs):
    from policies.train.bc import loss_figure

    history = [{"epoch": e, "train_loss": 1.0 / (e + 1), "val_loss": 1.2 / (e + 1),
                "val_trigger_ap": 0.5} for e in range(epochs)]
    fig = loss_figure(history)
    fig.canvas.draw()  # the locator places the ticks at draw time
    ax = fig.axes[0]
    lo, hi = ax.get_xlim()
    ticks = [t for t in ax.get_xticks() if lo <= t <= hi]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert labels and all(lab.lstrip("−-").isdigit() for lab in labels), labels
    # Every epoch the run had is plotted, first to last.
    assert list(ax.lines[0].get_xdata()) == list(range(1, epochs + 1))


def test_scheduled_lr_follows_half_a_cosine_to_zero():
    assert scheduled_lr(3e-4, "constant", 0.7) == 3e-4
    assert scheduled_lr(3e-4, "cosine", 0.0) == pytest.approx(3e-4)
    assert scheduled_lr(3e-4, "cosine", 0.5) == pytest.approx(1.5e-4)
    assert scheduled_lr(3e-4, "cosine", 1.0) == pytest.approx(0.0, abs=1e-12)
    assert scheduled_lr(3e-4, "cosine", 0.25) > scheduled_lr(3e-4, "cosine", 0.75)
    with pytest.raises(ValueError, match="lr_schedule"):
        scheduled_lr(3e-4, "linear", 0.5)
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        BCConfig(lr_schedule="linear")


def test_cosine_schedule_ends_on_small_steps_and_resumes_on_its_curve(tmp_path):
    cfg = CFG.replace(dropout=0.1)
    full = make_model(cfg, seed=7)
    ref = train_bc(full, Toy(24), Toy(8, seed=1), tmp_path / "full",
                   fast_cfg(epochs=4, lr_schedule="cosine"))
    _, extra = load_checkpoint(tmp_path / "full" / "last.pt")
    steps = 3  # 24 samples in batches of 8
    last = extra["optimizer"]["param_groups"][0]["lr"]
    assert last == pytest.approx(scheduled_lr(1e-3, "cosine", (3 + (steps - 1) / steps) / 4))
    assert last < 0.02 * 1e-3
    # Stopped after epoch 2 of 4 and resumed: the same curve, so the same weights.
    part = make_model(cfg, seed=7)
    train_bc(part, Toy(24), Toy(8, seed=1), tmp_path / "part",
             fast_cfg(epochs=4, lr_schedule="cosine"), on_epoch=lambda e: e["epoch"] == 1)
    resumed = make_model(cfg, seed=99)
    res = train_bc(resumed, Toy(24), Toy(8, seed=1), tmp_path / "part",
                   fast_cfg(epochs=4, lr_schedule="cosine"), resume=True)
    assert res["resumed_from_epoch"] == 1
    assert [h["train_loss"] for h in res["history"]] == [h["train_loss"] for h in ref["history"]]
    sd_a, sd_b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    # And it is not the constant rate's run.
    const = make_model(cfg, seed=7)
    other = train_bc(const, Toy(24), Toy(8, seed=1), tmp_path / "const", fast_cfg(epochs=4))
    assert [h["train_loss"] for h in other["history"]] != \
        [h["train_loss"] for h in ref["history"]]
