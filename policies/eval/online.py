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

Each comes with a 95% confidence interval: normal for the mean reward, a seeded percentile
bootstrap for the latency (over greetings: never below 0) and for the rates (over episodes).

With an output folder, :func:`evaluate_online` writes ``online.md``, ``online.json``,
``online.png`` and, last, ``manifest.json`` (command, scenario, overrides, episode seeds,
policies, threshold, versions).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from lobby_sim.atomic_write import save_figure, save_json, save_text
from lobby_sim.responses import is_receptive
from policies.common.provenance import provenance
from policies.common.stats import bootstrap_mean_ci, mean_ci, paired_sign_test, ratio_ci
from policies.eval.agents import BUILTIN, load_run_model, make_policy
from policies.train.pretrained import resolve_run

OUTCOMES = ("engaged", "greeted, not engaged", "never greeted")
"""What became of a receptive visitor who reached the social zone (the success rate's base)."""

WAIT = "wait"
"""The expert's "category" at a step where it would not have started an action."""

CATEGORY_KEY = "{intention}|{expert}|{chosen}"
"""Key of :func:`run_episode`'s ``categories`` counts (JSON keys are strings)."""


def _episode_env(policy_name: str, scenario: str, overrides: dict | None):
    """The unwrapped env a policy is studied in (a run's model sets the feature size).

    Always ``LobbyGreeting-v1``: its v0 keys, rewards and infos equal v0's on the same seed and
    actions, and a model that reads the robot's self-memory finds it there.
    """
    overrides = dict(overrides or {})
    if policy_name not in BUILTIN:  # the sensor must give the model its feature size
        overrides["sensor.feature_dim"] = load_run_model(policy_name).config.feature_dim
    return gym.make("LobbyGreeting-v1", scenario=scenario, overrides=overrides).unwrapped


def run_episode(env, policy, reset_hook, seed: int) -> dict[str, Any]:
    """One seeded episode of a policy; its counts (the inputs of :func:`summarise`).

    Args:
        env: the unwrapped env.
        policy: ``(env, info) -> action``, from :func:`policies.eval.agents.make_policy`.
        reset_hook: the policy's episode start, from the same.
        seed: the episode seed (it also reseeds the policy's own randomness).
    """
    _, info = env.reset(seed=seed)
    reset_hook(seed)
    total, greetings, false_greetings, responses, annoyed = 0.0, 0, 0, 0, 0
    terms: dict[str, float] = dict.fromkeys(info["rewards"], 0.0)
    categories: dict[str, int] = {}
    library = env.library
    trunc = False
    while not trunc:
        action = policy(env, info)
        snap = env.last_snapshot
        expert_id = int(info["expert_action"][0])  # the expert's label for this same step
        _, r, _, trunc, info = env.step(action)
        total += r
        for k, v in info["rewards"].items():
            terms[k] += float(v)
        ex = info["executed_action"]
        if ex["id"]:
            greetings += 1
            intentions = [str(snap.intentions[snap.index_of(t)]) for t in ex["targets"]
                          if snap.index_of(t) >= 0]
            wanted = [i for i in intentions if is_receptive(i) or i == "group"]
            false_greetings += not wanted
            receptive_here = sorted({i for i in intentions if is_receptive(i)})
            if receptive_here:
                # How the robot greeted a receptive visitor, beside what the expert would have
                # done at that step (WAIT: the expert would not have started an action).
                key = CATEGORY_KEY.format(
                    intention=receptive_here[0],
                    expert=library.actions[expert_id].category if expert_id else WAIT,
                    chosen=library.actions[int(ex["id"])].category)
                categories[key] = categories.get(key, 0) + 1
        responses += len(info["responses"])
        annoyed += sum(k == "annoyed" for _, k in info["responses"])
    receptive = env.receptive_visitors()
    outcomes = {}
    for v in receptive:
        row = outcomes.setdefault(v["intention"], dict.fromkeys(OUTCOMES, 0))
        row["engaged" if v["engaged"] else "greeted, not engaged"
            if v["greeted_time"] is not None else "never greeted"] += 1
    latency = [v["greeted_time"] - v["zone_time"] for v in receptive
               if v["greeted_time"] is not None and v["greeted_time"] >= v["zone_time"]]
    return {"seed": seed, "reward": total, "receptive": len(receptive),
            "engaged": sum(v["engaged"] for v in receptive), "greetings": greetings,
            "false_greetings": false_greetings, "responses": responses,
            "annoyed": annoyed, "latencies": latency, "reward_terms": terms,
            "outcomes": outcomes, "categories": categories}


_TASK_CACHE: dict[str, tuple] = {}
"""(env, policy, reset hook) of the last policy an episode task used, in this process: a Ray
worker runs many episodes of one policy, and a model is loaded once per worker."""


def checkpoint_stamp(policy_name: str) -> list[tuple[str, int]]:
    """(file, modification time [ns]) of each checkpoint a policy loads.

    A run folder's ``*.pt``, or an exported model's ``.pt`` file itself; none for a built-in
    policy or for ``pretrained`` (unpacked by content digest). An episode task whose cached
    policy has another stamp (a checkpoint rewritten since) loads it again.
    """
    if policy_name in BUILTIN:
        return []
    path = Path(policy_name)
    files = [path] if path.is_file() else sorted(path.glob("*.pt"))
    return [(str(f), f.stat().st_mtime_ns) for f in files]


def _episode_task(args: tuple) -> tuple[str, dict[str, Any]]:
    """One episode as an executor task: ``(policy name, its counts)``."""
    policy_name, scenario, overrides, threshold, confidence, seed = args
    key = json.dumps([policy_name, str(scenario), overrides, threshold, confidence,
                      checkpoint_stamp(policy_name)],
                     sort_keys=True, default=str)
    if key not in _TASK_CACHE:
        _TASK_CACHE.clear()
        env = _episode_env(policy_name, scenario, overrides)
        _TASK_CACHE[key] = (env, *make_policy(policy_name, env, seed, threshold,
                                              category_confidence=confidence))
    env, policy, reset_hook = _TASK_CACHE[key]
    return policy_name, run_episode(env, policy, reset_hook, seed)


def _resolved_threshold(policy_name: str, scenario: str, overrides: dict | None,
                        threshold: float | None) -> float | None:
    """A run's operating threshold, found once here rather than by every episode task."""
    if threshold is not None or policy_name in BUILTIN:
        return threshold
    from lobby_sim.config import load_scenario
    from policies.eval.agents import run_threshold

    return run_threshold(policy_name, load_scenario(scenario, overrides).name)


def run_many(policies: list[str], scenario: str, episodes: int, seed: int,
             overrides: dict | None = None, threshold: float | None = None,
             progress: bool = False, executor=None, category_confidence: float = 0.0
             ) -> dict[str, list[dict[str, Any]]]:
    """Every policy on the same seeded episodes, one task per (policy, episode).

    ``category_confidence`` is the TFVT policies' (:func:`policies.model.inference.decide`):
    a trigger waits until one category holds that share of the action mass (0: never waits).

    Each episode depends on its seed only (:func:`run_episode`), so the counts are the same
    whether the tasks run here or on an executor (:mod:`envs.executors`, e.g. Ray).

    Returns:
        Per policy, its episodes' counts in seed order.
    """
    from tqdm import tqdm

    from envs.executors import SerialExecutor

    thresholds = {name: _resolved_threshold(name, scenario, overrides, threshold)
                  for name in policies}
    jobs = [(name, scenario, dict(overrides or {}), thresholds[name], category_confidence,
             seed + ep)
            for name in policies for ep in range(episodes)]
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in policies}
    executor = executor or SerialExecutor()
    with tqdm(total=len(jobs), desc="episodes", disable=not progress, unit="ep") as bar:
        for name, counts in executor.imap_unordered(_episode_task, jobs):
            out[name].append(counts)
            bar.update(1)
    _TASK_CACHE.clear()  # this process's; a Ray worker keeps its own for the next run
    for eps in out.values():
        eps.sort(key=lambda e: e["seed"])
    return out


def run_episodes(policy_name: str, scenario: str, episodes: int, seed: int,
                 overrides: dict | None = None, threshold: float | None = None,
                 progress: bool = False, executor=None
                 ) -> list[dict[str, Any]]:
    """Run a policy on ``episodes`` seeded episodes; per-episode counts (in seed order).

    ``executor`` says where the episodes run (:mod:`envs.executors`; default: here, in turn).
    """
    return run_many([policy_name], scenario, episodes, seed, overrides, threshold, progress,
                    executor)[policy_name]


def summarise(episodes: list[dict[str, Any]], seed: int = 0) -> dict[str, tuple]:
    """Rates and means with 95% intervals over episodes."""
    rng = np.random.default_rng(seed)
    col = {k: np.array([e[k] for e in episodes], float) for k in
           ("receptive", "engaged", "greetings", "false_greetings", "responses", "annoyed",
            "reward")}
    lat = np.array([x for e in episodes for x in e["latencies"]], float)
    return {
        "success": ratio_ci(col["engaged"], col["receptive"], rng),
        "annoyance": ratio_ci(col["annoyed"], col["responses"], rng),
        "false_greeting": ratio_ci(col["false_greetings"], col["greetings"], rng),
        "latency": bootstrap_mean_ci(lat, rng),  # bounded below by 0, so no normal interval
        "reward": mean_ci(col["reward"]),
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
        if np.isnan(lo) or np.isnan(hi):  # a single value: no interval to show
            return f"{100 * m:.0f}%" if pct else f"{m:.2f}"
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


def reward_terms_table(raw: dict[str, list[dict[str, Any]]]) -> str:
    """Mean per episode of each reward term (their sum is the episode reward), per policy.

    ``raw``: policy name -> its episodes (:func:`run_episode` records). Says which terms earn a
    policy its reward, and which cost it.
    """
    names = list(next(iter(raw.values()))[0]["reward_terms"]) if raw else []
    lines = ["| policy | " + " | ".join(names) + " | episode reward |",
             "|---|" + "---:|" * (len(names) + 1)]
    for policy, eps in raw.items():
        means = [float(np.mean([e["reward_terms"][k] for e in eps])) for k in names]
        lines.append(f"| {policy} | " + " | ".join(f"{m:.3f}" for m in means)
                     + f" | {float(np.mean([e['reward'] for e in eps])):.3f} |")
    return "\n".join(lines)


def outcomes_table(raw: dict[str, list[dict[str, Any]]]) -> str:
    """Receptive visitors per intention: engaged, greeted but not engaged, never greeted.

    Tells a policy that greets the wrong way (greeted, not engaged) from one that does not
    greet (never greeted); the success rate is the first column's share.
    """
    intentions = sorted({i for eps in raw.values() for e in eps for i in e["outcomes"]})
    lines = ["| policy | intention | receptive visitors | "
             + " | ".join(OUTCOMES) + " |", "|---|---|---:|" + "---:|" * len(OUTCOMES)]
    for name, eps in raw.items():
        for i in intentions:
            counts = [sum(e["outcomes"].get(i, {}).get(o, 0) for e in eps) for o in OUTCOMES]
            n = sum(counts)
            cells = [f"{c} ({100 * c / n:.0f}%)" if n else "0" for c in counts]
            lines.append(f"| {name} | {i} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def category_table(raw: dict[str, list[dict[str, Any]]], top: int = 6) -> str:
    """Per policy and intention, how receptive visitors were greeted against the expert.

    Each greeting that addressed a receptive visitor is counted under the visitor's intention
    (of several addressed at once, the first in alphabetical order),
    the action category the expert's label named at that same step (``wait``: the expert would
    not have acted then) and the category the policy chose; the ``top`` most frequent pairs per
    (policy, intention) are listed. A learned policy that greets at the expert's moments with
    another category fails on *how*, not *when*.
    """
    lines = ["| policy | intention | expert's category at that step | chosen category | "
             "greetings |", "|---|---|---|---|---:|"]
    for name, eps in raw.items():
        pairs: dict[tuple[str, str, str], int] = {}
        for e in eps:
            for key, c in e["categories"].items():
                k = tuple(key.split("|"))
                pairs[k] = pairs.get(k, 0) + c
        for i in sorted({k[0] for k in pairs}):
            rows = sorted(((c, k) for k, c in pairs.items() if k[0] == i), reverse=True)[:top]
            lines += [f"| {name} | {i} | {k[1]} | {k[2]} | {c} |" for c, k in rows]
    return "\n".join(lines)


def paired_table(raw: dict[str, list[dict[str, Any]]]) -> str:
    """Each policy against the first on the same seeded episodes: mean differences, paired p.

    Per episode: reward, engaged visitors and annoyed responses, the policy's minus the first
    policy's on the same seed; p is the two-sided paired sign-flip test
    (:func:`policies.common.stats.paired_sign_test`) that the mean difference is 0.

    Raises:
        ValueError: the policies were not run on the same seeds.
    """
    names = list(raw)
    base = raw[names[0]]
    lines = [f"| policy − {names[0]} | episodes | reward | engaged visitors per episode | "
             "annoyed responses per episode |", "|---|---:|---|---|---|"]
    for name in names[1:]:
        eps = raw[name]
        if [e["seed"] for e in eps] != [e["seed"] for e in base]:
            raise ValueError(f"paired comparison: {name!r} and {names[0]!r} ran on different "
                             f"episode seeds")
        cells = []
        for key in ("reward", "engaged", "annoyed"):
            a = np.array([e[key] for e in eps], float)
            b = np.array([e[key] for e in base], float)
            cells.append(f"{(a - b).mean():+.2f} (p = {paired_sign_test(a, b):.3f})")
        lines.append(f"| {name} | {len(eps)} | " + " | ".join(cells) + " |")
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
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def policy_labels(policies: list[str]) -> dict[str, str]:
    """Each policy's name in the study's tables (keys: the policies as given).

    A run directory's own name, an exported model's run name (its file name and content digest,
    :func:`policies.train.pretrained.pretrained_run`), a built-in policy's name; the policy as
    given wherever two of those would be the same (two runs both called ``run``).
    """

    def short(name: str) -> str:
        if name in BUILTIN:
            return name
        return resolve_run(name).name if name.endswith(".pt") else Path(name).name

    labels = {name: short(name) for name in policies}
    taken = list(labels.values())
    return {name: label if taken.count(label) == 1 else name for name, label in labels.items()}


def evaluate_online(policies: list[str], scenario: str, episodes: int, seed: int,
                    out_dir: str | os.PathLike[str] | None = None,
                    overrides: dict | None = None, threshold: float | None = None,
                    progress: bool = True, command: str = "", ray: str | None = None,
                    workers: int = 1, category_confidence: float = 0.0
                    ) -> tuple[dict[str, dict[str, tuple]], str]:
    """Run each policy on the same seeded episodes; write table, chart, raw results, manifest.

    ``threshold`` None lets each run act at its own operating point
    (:func:`policies.eval.agents.run_threshold`); ``category_confidence`` is the TFVT
    policies' hold while unsure how to greet (:func:`run_many`); ``command`` is recorded in the
    manifest.
    With ``ray`` (a Ray address, ``"local"`` to start a local cluster; :mod:`envs.executors`)
    each (policy, episode) is one Ray task; the results are the same as without, and the same
    with ``workers`` processes (each episode depends on its seed alone).
    """
    from envs.executors import make_executor

    with make_executor(workers, ray) as executor:
        raw = run_many(policies, scenario, episodes, seed, overrides, threshold, progress,
                       executor, category_confidence)
    results, named = {}, {}
    labels = policy_labels(policies)
    for name, eps in raw.items():
        results[labels[name]], named[labels[name]] = summarise(eps), eps
    table = (markdown_table(results) + "\n\nEpisode reward by term (mean per episode):\n\n"
             + reward_terms_table(named)
             + ("\n\nPaired on the same episodes, against the first policy:\n\n"
                + paired_table(named) if len(named) > 1 else "")
             + "\n\nReceptive visitors by intention and outcome:\n\n" + outcomes_table(named)
             + "\n\nGreetings of receptive visitors: the category chosen against the expert's "
             "label at the same step (most frequent pairs):\n\n" + category_table(named))
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        save_text(out / "online.md", table + "\n")
        save_json(out / "online.json", {"summary": results, "episodes": raw})
        bar_chart(results, out / "online.png")
        save_json(out / "manifest.json", provenance(
            "online", command, scenario=scenario, overrides=dict(overrides or {}),
            episodes=episodes, seeds=list(range(seed, seed + episodes)),
            policies=[{"name": name, "run": None if name in BUILTIN else
                       str(resolve_run(name).resolve())} for name in policies],
            threshold=threshold if threshold is not None else "each run's own",
            # What each TFVT acted at (its acting threshold, else its max-F1 point).
            thresholds={name: _resolved_threshold(name, scenario, overrides, threshold)
                        for name in policies if name not in BUILTIN},
            category_confidence=category_confidence,
            outputs=["online.md", "online.json", "online.png"]))
    return results, table
