"""The simulated user study: policies acting in the env on the same seeded episodes.

Metrics per policy (paper §IV-C, simulated):

* success rate: share of receptive visitors (lost, photo-taking, approaching) who came into the
  robot's social zone (<= 3.6 m) and engaged with it;
* annoyance rate: share of responses that were "annoyed";
* false-greeting rate: share of started actions that addressed no receptive visitor and no
  group (a greeting nobody wanted);
* greeting latency: seconds from a receptive visitor entering the social zone to the robot's
  first action addressed to them;
* episode reward.

Each comes with a 95% confidence interval: normal for the mean reward and latency, a seeded
bootstrap over episodes for the rates.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from lobby_sim.reactive import ReactivePolicy
from lobby_sim.responses import is_receptive

Policy = Callable[[Any, dict], np.ndarray]
"""(env, info) -> env action."""

BUILTIN = ("expert", "reactive", "random")


INFERENCE_THREADS = 1
"""torch threads for batch-1 decisions: at this size a second thread buys nothing, and when
the other core is busy OpenMP's waiting makes a decision 20x slower (17 ms vs 400 ms seen)."""


def make_policy(name: str, env, seed: int, threshold: float | None = None, device: str = "cpu"
                ) -> tuple[Policy, Callable[[], None]]:
    """A policy by name (expert, reactive, random) or run directory; plus its reset hook."""
    lib, m = env.library, env.cfg.sensor.max_tokens
    if name == "expert":
        return (lambda e, info: info["expert_action"]), (lambda: None)
    if name == "random":
        rng = np.random.default_rng([seed, 3])

        def random_policy(e, info):
            a = np.zeros(1 + m, np.int64)
            if rng.random() < 0.05:
                a[0] = rng.integers(1, len(lib))
                a[1:] = rng.random(m) < 0.2
            return a

        return random_policy, (lambda: None)
    if name == "reactive":
        pol = ReactivePolicy(lib, np.random.default_rng([seed, 4]), m)
        return (lambda e, info: pol.act(e.last_snapshot, e.last_frame.person_ids,
                                        e.last_frame.classes)), pol.reset
    model = load_run_model(name, device)
    import torch

    if threshold is None:
        threshold = run_threshold(name, env.cfg.name)

    from policies.inference import action_groups, decide

    torch.set_num_threads(INFERENCE_THREADS)
    groups = action_groups(len(lib))

    def tfvt_policy(e, info):
        obs = e._obs()
        return decide(model, obs, mode="trigger_only", threshold=threshold,
                      target_threshold=0.5, greedy=True, groups=groups)

    return tfvt_policy, (lambda: None)


def run_threshold(run: str | os.PathLike[str], scenario: str | None = None) -> float:
    """A run's own operating point in ``scenario``, else 0.5.

    For a BC run, the max-F1 threshold on its validation episodes of that lobby
    (:func:`policies.offline.operating_threshold`, cached beside the checkpoint); a fine-tuning
    run acts at the threshold its PPO policy was trained at.
    """
    from policies.offline import operating_threshold

    run = Path(run)
    manifest = run / "manifest.json"
    if manifest.is_file():
        data = json.loads(manifest.read_text())
        if data.get("trigger_threshold") is not None:
            return float(data["trigger_threshold"])
        if (run / "best.pt").is_file():
            value = operating_threshold(run, scenario)
            return 0.5 if value is None else float(value)
    return 0.5


def load_run_model(run: str | os.PathLike[str], device: str = "cpu"):
    """The TFVT model of a behaviour-cloning or fine-tuning run directory."""
    from policies.tfvt import TFVT

    run = Path(run)
    for name in ("tfvt_finetuned.pt", "best.pt"):
        if (run / name).is_file():
            return TFVT.from_checkpoint(run / name, map_location=device).eval()
    raise FileNotFoundError(f"{run}: expected a run directory with best.pt (train-bc) or "
                            "tfvt_finetuned.pt (finetune), or one of " + ", ".join(BUILTIN))


def run_episodes(policy_name: str, scenario: str, episodes: int, seed: int,
                 overrides: dict | None = None, threshold: float | None = None,
                 progress: bool = False
                 ) -> list[dict[str, Any]]:
    """Run a policy on ``episodes`` seeded episodes; per-episode counts."""
    from tqdm import tqdm

    overrides = dict(overrides or {})
    if policy_name not in BUILTIN:  # the sensor must give the model its feature size
        overrides["sensor.feature_dim"] = load_run_model(policy_name).config.feature_dim
    env = gym.make("LobbyGreeting-v0", scenario=scenario, overrides=overrides).unwrapped
    policy, reset_hook = make_policy(policy_name, env, seed, threshold)
    out = []
    for ep in tqdm(range(episodes), desc=policy_name, disable=not progress, unit="ep"):
        _, info = env.reset(seed=seed + ep)
        reset_hook()
        total, greetings, false_greetings, responses, annoyed = 0.0, 0, 0, 0, 0
        trunc = False
        while not trunc:
            action = policy(env, info)
            snap = env.last_snapshot
            _, r, _, trunc, info = env.step(action)
            total += r
            ex = info["executed_action"]
            if ex["id"]:
                greetings += 1
                wanted = [t for t in ex["targets"] if snap.index_of(t) >= 0 and (
                    is_receptive(str(snap.intentions[snap.index_of(t)]))
                    or snap.intentions[snap.index_of(t)] == "group")]
                false_greetings += not wanted
            responses += len(info["responses"])
            annoyed += sum(k == "annoyed" for _, k in info["responses"])
        receptive = [v for v in env.visitors.values()
                     if is_receptive(v["intention"]) and v["zone_time"] is not None]
        latency = [v["greeted_time"] - v["zone_time"] for v in receptive
                   if v["greeted_time"] is not None and v["greeted_time"] >= v["zone_time"]]
        out.append({"seed": seed + ep, "reward": total, "receptive": len(receptive),
                    "engaged": sum(v["engaged"] for v in receptive), "greetings": greetings,
                    "false_greetings": false_greetings, "responses": responses,
                    "annoyed": annoyed, "latencies": latency})
    return out


def _ratio_ci(num: np.ndarray, den: np.ndarray, rng: np.random.Generator, n_boot: int = 2000
              ) -> tuple[float, float, float]:
    if den.sum() == 0:
        return float("nan"), float("nan"), float("nan")
    idx = rng.integers(0, len(num), (n_boot, len(num)))
    boot = num[idx].sum(1) / np.maximum(den[idx].sum(1), 1e-12)
    return float(num.sum() / den.sum()), float(np.percentile(boot, 2.5)), float(
        np.percentile(boot, 97.5))


def _mean_ci(x: np.ndarray) -> tuple[float, float, float]:
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(np.mean(x))
    half = 1.96 * float(np.std(x, ddof=1)) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return m, m - half, m + half


def summarise(episodes: list[dict[str, Any]], seed: int = 0) -> dict[str, tuple]:
    """Rates and means with 95% intervals over episodes."""
    rng = np.random.default_rng(seed)
    col = {k: np.array([e[k] for e in episodes], float) for k in
           ("receptive", "engaged", "greetings", "false_greetings", "responses", "annoyed",
            "reward")}
    lat = np.array([x for e in episodes for x in e["latencies"]], float)
    return {
        "success": _ratio_ci(col["engaged"], col["receptive"], rng),
        "annoyance": _ratio_ci(col["annoyed"], col["responses"], rng),
        "false_greeting": _ratio_ci(col["false_greetings"], col["greetings"], rng),
        "latency": _mean_ci(lat),
        "reward": _mean_ci(col["reward"]),
        "episodes": (len(episodes),) * 3,
        "receptive_visitors": (int(col["receptive"].sum()),) * 3,
        "greetings": (int(col["greetings"].sum()),) * 3,
    }


def markdown_table(results: dict[str, dict[str, tuple]]) -> str:
    """The user-study table: one row per policy, value [95% CI] per metric."""
    def fmt(v, pct=False):
        m, lo, hi = v
        if np.isnan(m):
            return "-"
        if pct:
            return f"{100 * m:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"
        return f"{m:.2f} [{lo:.2f}, {hi:.2f}]"

    lines = ["| policy | success rate | annoyance rate | false-greeting rate | latency [s] "
             "| episode reward | receptive visitors | greetings |",
             "|---|---|---|---|---|---|---:|---:|"]
    for name, r in results.items():
        lines.append(f"| {name} | {fmt(r['success'], True)} | {fmt(r['annoyance'], True)} | "
                     f"{fmt(r['false_greeting'], True)} | {fmt(r['latency'])} | "
                     f"{fmt(r['reward'])} | {r['receptive_visitors'][0]} | "
                     f"{r['greetings'][0]} |")
    return "\n".join(lines)


def bar_chart(results: dict[str, dict[str, tuple]], path: str | os.PathLike[str]) -> None:
    """Success, annoyance and false-greeting rates per policy with 95% intervals (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = ("success", "annoyance", "false_greeting")
    names = list(results)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        vals = np.array([results[name][m][0] for m in metrics])
        lo = np.array([results[name][m][1] for m in metrics])
        hi = np.array([results[name][m][2] for m in metrics])
        x = np.arange(len(metrics)) + i * width
        ax.bar(x, vals, width, yerr=np.nan_to_num([vals - lo, hi - vals]), capsize=3,
               label=name)
    ax.set_xticks(np.arange(len(metrics)) + width * (len(names) - 1) / 2)
    ax.set_xticklabels(["success", "annoyance", "false greeting"])
    ax.set_ylim(0, 1)
    ax.set_ylabel("rate")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = Path(str(path) + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def evaluate_online(policies: list[str], scenario: str, episodes: int, seed: int,
                    out_dir: str | os.PathLike[str] | None = None,
                    overrides: dict | None = None, threshold: float | None = None,
                    progress: bool = True) -> tuple[dict[str, dict[str, tuple]], str]:
    """Run each policy on the same seeded episodes; write table, chart and raw results."""
    results, raw = {}, {}
    for name in policies:
        eps = run_episodes(name, scenario, episodes, seed, overrides, threshold, progress)
        raw[name] = eps
        results[Path(name).name if name not in BUILTIN else name] = summarise(eps)
    table = markdown_table(results)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "online.md.tmp").write_text(table + "\n")
        os.replace(out / "online.md.tmp", out / "online.md")
        (out / "online.json.tmp").write_text(json.dumps({"summary": results, "episodes": raw},
                                                        indent=1, default=float))
        os.replace(out / "online.json.tmp", out / "online.json")
        bar_chart(results, out / "online.png")
    return results, table
