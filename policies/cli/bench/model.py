"""TFVT model throughput and latency on CPU; prints a markdown table.

Measures, with a realistic token mask (history 10, M 20, D 512, about 5 valid tokens per frame):

* batch-1 decision latency (``policies.model.inference.decide`` on a numpy observation, as an
  env loop calls it) for the ``paper`` and ``cpu`` presets, trimmed (``trim=True``, packed valid
  tokens) and untrimmed (all N·M tokens);
* behaviour-cloning training throughput of the ``cpu`` preset at batch 64 (forward, eq. 8 loss,
  backward, Adam step), plus the cost of collating 64 float16 samples;
* ``train_bc`` end to end on windows with real-data token counts (~1.8 per frame): one process
  with 2 threads or 1, and two data-parallel processes of one thread, on an idle machine and
  with another process keeping one core busy;
* achieved training GFLOP/s (FLOPs counted with ``torch.utils.flop_counter.FlopCounterMode``)
  beside a plain 2048² fp32 matmul measured in the same run.

Timings on shared machines are noisy: every figure is the median of interleaved repeats (the best
repeat is shown too). Run ``python benchmarks/bench_model.py --help`` for options.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from policies.model.inference import decide
from policies.model.losses import tfvt_loss
from policies.model.tfvt import PRESETS, TFVT
from policies.train.bc import collate

N_FRAMES, N_SLOTS, FEAT_DIM, N_ACTIONS = 10, 20, 512, 1000
GOAL_LATENCY_MS = 30.0  # paper preset, batch 1
GOAL_TRAIN_SPS = 300.0  # cpu preset, batch 64
GOAL_MATMUL_SHARE = 0.40


def action_table(k: int = N_ACTIONS, seed: int = 0):
    """A synthetic action table with the library's sizes (K actions + NULL, 30 / 12 ids)."""
    g = np.random.default_rng(seed)
    text = g.standard_normal((k + 1, 384)).astype(np.float32)
    text /= np.linalg.norm(text, axis=1, keepdims=True)
    text[0] = 0
    return text, g.integers(0, 30, k + 1), g.integers(0, 12, k + 1), 30, 12


def sample(g: np.random.Generator, mean_tokens: float = 5.0) -> dict[str, np.ndarray]:
    """One observation window with Poisson(mean) valid tokens per frame (top-M slots)."""
    counts = np.clip(g.poisson(mean_tokens, N_FRAMES), 0, N_SLOTS)
    mask = (np.arange(N_SLOTS)[None, :] < counts[:, None]).astype(np.int8)
    feats = np.zeros((N_FRAMES, N_SLOTS, FEAT_DIM), np.float16)  # drawn for valid slots only
    feats[mask > 0] = g.standard_normal((int(mask.sum()), FEAT_DIM))
    x1, y1 = g.uniform(0, 0.8, (N_FRAMES, N_SLOTS)), g.uniform(0, 0.4, (N_FRAMES, N_SLOTS))
    boxes = np.stack([x1, y1, x1 + 0.15, y1 + 0.5], -1).astype(np.float32) * mask[..., None]
    classes = np.where(mask, np.where(g.random((N_FRAMES, N_SLOTS)) < 0.6, 1,
                                      g.integers(2, 7, (N_FRAMES, N_SLOTS))), 0)
    y = float(g.random() < 0.5)
    targets = np.zeros(N_SLOTS, np.float32)
    if y and counts[-1]:
        targets[0] = 1
    return {"features": feats, "boxes": boxes, "classes": classes.astype(np.int64),
            "mask": mask, "trigger": np.float32(y),
            "action": np.int64(g.integers(1, N_ACTIONS + 1) if y else 0), "targets": targets}


def timed(fn: Callable[[], object], repeats: int, warmup: int = 2) -> np.ndarray:
    """Seconds per call of ``fn`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out


def matmul_gflops(repeats: int, n: int = 2048) -> np.ndarray:
    """GFLOP/s of an n×n fp32 matmul, one value per repeat."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / timed(lambda: a @ b, repeats) / 1e9


def bench_latency(repeats: int, seed: int) -> list[dict]:
    g = np.random.default_rng(seed)
    pool = [sample(g) for _ in range(16)]
    obs = [{k: s[k] for k in ("features", "boxes", "classes", "mask")} for s in pool]
    rows = []
    for preset in ("paper", "cpu"):
        torch.manual_seed(0)
        model = TFVT(PRESETS[preset], *action_table()).eval()
        for trim in (True, False):
            it = iter(range(10**9))
            gen = torch.Generator().manual_seed(0)

            def call(model=model, trim=trim, it=it, gen=gen):
                decide(model, obs[next(it) % len(obs)], generator=gen, trim=trim)

            t = timed(call, repeats, warmup=3) * 1e3
            goal = GOAL_LATENCY_MS if preset == "paper" else None
            rows.append({"what": "decision latency, batch 1", "preset": preset,
                         "trim": "pack" if trim else "none", "median": np.median(t),
                         "best": t.min(), "unit": "ms", "goal": goal,
                         "met": None if goal is None else bool(np.median(t) < goal)})
    return rows


def bench_training(repeats: int, seed: int, batch_size: int = 64, untrimmed: bool = True
                   ) -> tuple[list[dict], dict]:
    g = np.random.default_rng(seed + 1)
    batches = [collate([sample(g) for _ in range(batch_size)]) for _ in range(4)]
    torch.manual_seed(0)
    model = TFVT(PRESETS["cpu"], *action_table()).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)  # as policies.train.bc
    rows, info = [], {}
    for trim in ("pack", "none") if untrimmed else ("pack",):
        it = iter(range(10**9))

        def step(trim=trim, it=it):
            b = batches[next(it) % len(batches)]
            loss, _ = tfvt_loss(model(b, trim=trim), b)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()

        from torch.utils.flop_counter import FlopCounterMode

        step()
        with FlopCounterMode(display=False) as counter:
            step()
        flops = counter.get_total_flops()
        t = timed(step, repeats if trim == "pack" else max(3, repeats // 3), warmup=1)
        sps = batch_size / t
        info[trim] = {"flops": flops, "median_s": float(np.median(t)), "best_s": float(t.min())}
        rows.append({"what": f"BC training, batch {batch_size}", "preset": "cpu", "trim": trim,
                     "median": np.median(sps), "best": sps.max(), "unit": "samples/s",
                     "goal": GOAL_TRAIN_SPS if trim == "pack" else None,
                     "met": bool(np.median(sps) >= GOAL_TRAIN_SPS) if trim == "pack" else None})
    gen = np.random.default_rng(seed + 2)
    raw = [sample(gen) for _ in range(batch_size)]
    tc = timed(lambda: collate(raw), max(3, repeats // 2)) * 1e3
    rows.append({"what": f"collate {batch_size} float16 samples", "preset": "-", "trim": "-",
                 "median": np.median(tc), "best": tc.min(), "unit": "ms", "goal": None,
                 "met": None})
    return rows, info


REAL_TOKENS_PER_FRAME = 1.8
"""Mean valid tokens per frame in generated A-lobby data (17,470 tokens in 9,640 steps, 40
episodes): the end-to-end BC rows use this, not the 5 of the model rows above."""
GOAL_BC_SPS = 600.0  # issue #15: 2 idle cores


class SyntheticWindows:
    """A picklable dataset of :func:`sample` windows (data-parallel workers rebuild it).

    ``packed``: features of the valid tokens only, as ``train_run`` reads its datasets
    (:meth:`envs.dataset.EpisodeDataset.window`); False: dense (N, M, D) windows.
    """

    def __init__(self, n: int, mean_tokens: float, seed: int, packed: bool = True):
        self.n, self.mean_tokens, self.seed, self.packed = n, mean_tokens, seed, packed

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        out = sample(np.random.default_rng([self.seed, i]), self.mean_tokens)
        if self.packed:
            out["features"] = out["features"][out["mask"] > 0]
        return out


def _busy_core() -> subprocess.Popen:
    """Another process that keeps one core busy (the "loaded" case)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def bench_bc_end_to_end(seed: int, samples: int) -> list[dict]:
    """``train_bc`` samples/s of its second epoch: threads vs processes, idle vs one core busy.

    The cpu preset at batch 64 on windows with real-data token counts; the figure is what
    ``train_bc`` logs (loading, forward, loss, backward, gradient exchange, Adam).
    """
    import tempfile

    from policies.train.bc import BCConfig, train_bc

    # The last setup reads dense windows, as training did before packed features: the ratio
    # to the row above it is what packing saves, measured in the same run.
    setups = (("1 process x 2 threads", 1, 2, True), ("1 process x 1 thread", 1, 1, True),
              ("2 processes x 1 thread", 2, None, True),
              ("2 processes x 1 thread, dense windows", 2, None, False))
    rows = []
    for load in ("idle", "1 core busy"):
        busy = _busy_core() if load != "idle" else None
        try:
            for name, procs, threads, packed in setups:
                data = SyntheticWindows(samples, REAL_TOKENS_PER_FRAME, seed, packed=packed)
                torch.manual_seed(0)
                model = TFVT(PRESETS["cpu"], *action_table())
                with tempfile.TemporaryDirectory() as tmp:
                    res = train_bc(model, data, None, tmp, BCConfig(
                        epochs=2, batch_size=64, progress=False, processes=procs,
                        num_threads=threads))
                sps = res["history"][-1]["train_samples_per_s"]
                goal = GOAL_BC_SPS if load == "idle" and procs == 2 and packed else None
                rows.append({"what": f"train_bc end to end, {name}, {load}", "preset": "cpu",
                             "trim": "pack", "median": sps, "best": None, "unit": "samples/s",
                             "goal": goal, "met": None if goal is None else bool(sps >= goal)})
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    return rows


def fmt(x: float | None) -> str:
    if x is None:
        return ""
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark and print a markdown table.

    Args:
        argv: command-line arguments (None: ``sys.argv[1:]``).

    Returns:
        The table rows (dicts), for callers such as ``lobby-sim bench``.
    """
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--repeats", type=int, default=15, help="timed repeats per measurement")
    ap.add_argument("--quick", action="store_true", help="few repeats, pack-only training")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    repeats = 4 if args.quick else args.repeats
    old_threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        mm_before = matmul_gflops(max(3, repeats // 2))
        rows = bench_latency(repeats, args.seed)
        train_rows, info = bench_training(repeats, args.seed, untrimmed=not args.quick)
        mm_after = matmul_gflops(max(3, repeats // 2))
    finally:
        torch.set_num_threads(old_threads)
    mm = np.concatenate([mm_before, mm_after])
    rows += train_rows
    rows += bench_bc_end_to_end(args.seed, 640 if args.quick else 1920)
    achieved = info["pack"]["flops"] / info["pack"]["median_s"] / 1e9
    share = achieved / float(np.median(mm))
    rows.append({"what": "plain fp32 matmul 2048²", "preset": "-", "trim": "-",
                 "median": float(np.median(mm)), "best": float(mm.max()), "unit": "GFLOP/s",
                 "goal": None, "met": None})
    rows.append({"what": "BC training achieved (FlopCounterMode "
                 f"{info['pack']['flops'] / 1e9:.1f} GFLOP/step)", "preset": "cpu",
                 "trim": "pack", "median": achieved,
                 "best": info["pack"]["flops"] / info["pack"]["best_s"] / 1e9,
                 "unit": "GFLOP/s", "goal": None, "met": None})
    rows.append({"what": "training / matmul GFLOP/s", "preset": "cpu", "trim": "pack",
                 "median": 100 * share, "best": None, "unit": "%",
                 "goal": 100 * GOAL_MATMUL_SHARE, "met": bool(share >= GOAL_MATMUL_SHARE)})

    print(f"TFVT benchmark: torch {torch.__version__}, {args.threads} threads, history "
          f"{N_FRAMES}, M {N_SLOTS}, D {FEAT_DIM}, K {N_ACTIONS}+NULL, ~5 valid tokens/frame; "
          f"median (best) of {repeats} repeats\n")
    print("| measurement | preset | trim | median | best | unit | goal | met |")
    print("|---|---|---|---:|---:|---|---:|---|")
    for r in rows:
        met = "" if r["met"] is None else ("yes" if r["met"] else "no")
        goal = "" if r["goal"] is None else (("< " if r["unit"] == "ms" else ">= ")
                                              + fmt(r["goal"]))
        print(f"| {r['what']} | {r['preset']} | {r['trim']} | {fmt(r['median'])} | "
              f"{fmt(r['best'])} | {r['unit']} | {goal} | {met} |")
    return rows


if __name__ == "__main__":
    main()
