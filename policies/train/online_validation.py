"""Selection without peeking: score PPO's policy on validation episodes as it trains, keep the best.

:class:`OnlineValidation` is an SB3 callback. Every ``every`` env-steps (at the start of a
rollout, so it scores the policy the last update made) and once more at the end, it runs the
policy's deterministic action (the BC run's operating point and greedy decoding, as
``evaluate-online`` scores a run) on ``episodes`` whole episodes of the training scenario, all
stepped at once in a :class:`envs.vector.LobbyVectorEnv` with one batched forward per step. The
validation episodes have their own seeds (:data:`VALIDATION_SEED` on), apart from training
(from ``--seed``) and from every test range of this project, so choosing a checkpoint on them
never touches test seeds.

Each evaluation logs ``val/reward`` (mean episode reward), ``val/success`` (engaged receptive
visitors / receptive visitors who reached the social zone), ``val/annoyance`` (annoyed responses
/ responses) and ``val/trigger_rate`` (started actions per step) to SB3's logger (the run's CSV,
and TensorBoard with ``--tensorboard``), appends them to ``validation.json``, and saves the
policy as ``best_val.zip`` whenever the mean reward is the best so far.

Before the first evaluation the scripted expert and the reactive (wake-word) policy are scored
on the same validation episodes once: they are the curve's reference lines, with the BC start
(the first evaluation). ``validation.png`` draws reward, success and annoyance against env-steps
with those three lines, and TensorBoard gets them as ``val_ref/<policy>_<score>``.

``finetune --resume`` keeps ``validation.json``. Evaluations of policies after the checkpoint it
resumes from are marked ``"abandoned": true``: they stay candidates for the best, because each
scored a real policy, but they leave the curve and the schedule. That includes the evaluation at
the checkpoint's own step count, which scored the policy after that rollout's update (SB3 saves
the checkpoint before it).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from envs.vector import LobbyVectorEnv
from lobby_sim.atomic_write import atomic_path, save_figure, save_json
from lobby_sim.reactive import ReactivePolicy
from policies.common.stats import mean_ci

VALIDATION_SEED = 600_000
"""First seed of the validation episodes (training, test and study ranges lie elsewhere)."""

BEST_FILE = "best_val.zip"
"""The policy of the best validation reward, in the run folder."""

HISTORY_FILE = "validation.json"
"""Every validation's scores and the reference policies', in the run folder."""

CURVE_FILE = "validation.png"
"""Reward, success and annoyance against env-steps, with the reference lines."""

SCORES = ("reward", "success", "annoyance", "trigger_rate")
"""What a validation measures (:func:`score_episodes`)."""


def score_episodes(vec: LobbyVectorEnv, act, seed: int) -> dict[str, float]:
    """Run one whole episode in each lobby of ``vec`` with ``act(obs, info)``; its scores.

    Args:
        vec: the lobbies (in-process), reset here with ``seed`` (lobby i: ``seed + i``).
        act: the batched policy: ``(B, ...)`` observations and the vector info to
            ``(B, 1 + M)`` actions.
        seed: the first episode's seed.

    Returns:
        ``reward`` (mean episode reward) with ``reward_ci95`` (its 95% interval's half-width,
        normal approximation over the episodes), ``success``, ``annoyance`` and
        ``trigger_rate`` (NaN where nothing was there to count).
    """
    obs, info = vec.reset(seed=seed)
    steps = vec.episode_steps
    reward = np.zeros(vec.num_envs)
    responses = annoyed = started = 0
    for _ in range(steps):
        obs, r, _, _, info = vec.step(act(obs, info))
        reward += r
        for per_lobby in info["responses"]:
            responses += len(per_lobby)
            annoyed += sum(kind == "annoyed" for _, kind in per_lobby)
        started += int(np.count_nonzero(info["executed_action"]["id"]))
    receptive = [v for env in vec.envs for v in env.receptive_visitors()]
    engaged = sum(v["engaged"] for v in receptive)

    def ratio(a: int, b: int) -> float:
        return a / b if b else math.nan

    mean, low, _ = mean_ci(reward)
    return {"reward": mean, "reward_ci95": mean - low, "success": ratio(engaged, len(receptive)),
            "annoyance": ratio(annoyed, responses),
            "trigger_rate": started / (steps * vec.num_envs)}


def reference_policies(vec: LobbyVectorEnv, seed: int) -> dict[str, Any]:
    """The reference lines' batched policies on ``vec``: the expert and the reactive policy."""
    first = vec.envs[0]
    reactive = [ReactivePolicy.for_episode(first.library, seed + i, first.cfg.sensor.max_tokens)
                for i in range(vec.num_envs)]

    def answer(obs, info):
        return np.stack([pol.act(env.last_snapshot, env.last_frame.person_ids,
                                 env.last_frame.classes) for pol, env in zip(reactive, vec.envs)])

    return {"expert": lambda obs, info: info["expert_action"], "reactive": answer}


def report_line(scores: dict[str, float], best: dict[str, float],
                expert: dict[str, float]) -> str:
    """One evaluation as a line: its scores, the best so far and the expert's reward."""
    return (f"validation at {scores['steps']:,} env-steps: reward {scores['reward']:.2f}, "
            f"success {scores['success']:.0%}, annoyance {scores['annoyance']:.1%} "
            f"(best {best['reward']:.2f} at {best['steps']:,}; expert {expert['reward']:.2f})")


def lineage_of(evaluations: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The evaluations of the policies the run's final model descends from.

    That is, all but those a resume abandoned (see :meth:`OnlineValidation._on_training_start`).
    """
    return [e for e in evaluations if not e.get("abandoned")]


def late_drop(evaluations: list[dict[str, Any]], half_width: float | None = None
              ) -> dict[str, Any]:
    """Did validation reward fall, late in the run, by more than its noise below its best?

    Issue #18's no-collapse check: over the last half of the run's env-steps, the lowest
    validation reward is compared with the best of the whole run (both over the run's lineage,
    :func:`lineage_of`). ``half_width`` is the best evaluation's 95% half-width
    (``reward_ci95``) unless given (runs from before it was recorded).

    Returns:
        ``best``/``best_steps``, ``lowest_late``/``lowest_late_steps``, ``half_width``,
        ``drop`` (best - lowest late, reward units) and ``held`` (drop <= half width).
    """
    lineage = lineage_of(evaluations)
    if not lineage:
        raise ValueError("late_drop: expected at least one validation")
    best = max(lineage, key=lambda e: e["reward"])
    end = max(e["steps"] for e in lineage)
    late = [e for e in lineage if e["steps"] >= end / 2]
    lowest = min(late, key=lambda e: e["reward"])
    if half_width is None:
        half_width = best.get("reward_ci95", math.nan)
    drop = best["reward"] - lowest["reward"]
    return {"best": best["reward"], "best_steps": best["steps"],
            "lowest_late": lowest["reward"], "lowest_late_steps": lowest["steps"],
            "half_width": half_width, "drop": drop, "held": bool(drop <= half_width)}


def plot_curve(evaluations: list[dict[str, float]], references: dict[str, dict[str, float]],
               path: Path) -> None:
    """Reward, success and annoyance against env-steps, with BC start, reactive and expert.

    Evaluations a resume abandoned are not drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evaluations = lineage_of(evaluations)
    steps = [e["steps"] for e in evaluations]
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    lines = {"BC start": evaluations[0], **references}
    styles = {"BC start": ":", "reactive": "--", "expert": "-."}
    for ax, key in zip(axes, ("reward", "success", "annoyance")):
        ax.plot(steps, [e[key] for e in evaluations], "o-", color="C0", label="PPO")
        if key == "reward" and all("reward_ci95" in e for e in evaluations):
            ax.errorbar(steps, [e[key] for e in evaluations], color="C0", fmt="none",
                        yerr=[e["reward_ci95"] for e in evaluations], capsize=2, alpha=0.6)
        for k, (name, ref) in enumerate(lines.items()):
            ax.axhline(ref[key], linestyle=styles[name], color=f"C{k + 1}", label=name)
        ax.set_xlabel("env-steps")
        ax.set_title(f"validation {key}")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)
    plt.close(fig)


class OnlineValidation(BaseCallback):
    """Score the policy on validation episodes every ``every`` env-steps; keep the best.

    Args:
        out: the run folder (``best_val.zip``, ``validation.json``).
        every: env-steps between evaluations (checked at rollout starts).
        episodes: validation episodes (lobbies stepped together).
        env_kwargs: :class:`envs.lobby_env.LobbyGreetingEnv`'s arguments of the training env
            (scenario, overrides, self_memory).
        seed: the first validation seed.
        report: print one line per evaluation on stderr (beside the progress bar), so that
            a long run shows how it is doing without opening its files.
    """

    def __init__(self, out: str | Path, every: int, episodes: int, env_kwargs: dict[str, Any],
                 seed: int = VALIDATION_SEED, report: bool = False):
        super().__init__()
        if every < 1 or episodes < 1:
            raise ValueError(f"--val-every and --val-episodes: expected positive numbers, got "
                             f"{every}, {episodes}")
        self.out, self.every, self.episodes, self.seed = Path(out), every, episodes, seed
        self.report = report
        self.env_kwargs = dict(env_kwargs)
        self.history: list[dict[str, float]] = []
        self.references: dict[str, dict[str, float]] = {}
        self._next = 0
        self._vec: LobbyVectorEnv | None = None

    @property
    def best_evaluation(self) -> dict[str, Any] | None:
        """The evaluation of the best reward so far; None before the first.

        The first of equals wins, and abandoned evaluations count (``best_val.zip`` may hold
        their policy).
        """
        return max(self.history, key=lambda h: h["reward"], default=None)

    @property
    def best(self) -> float:
        """The best validation reward so far (-inf before the first)."""
        best = self.best_evaluation
        return -math.inf if best is None else best["reward"]

    def _on_training_start(self) -> None:
        path = self.out / HISTORY_FILE
        if path.is_file():  # a resumed run keeps its earlier validations and best
            saved = json.loads(path.read_text())
            self.history, self.references = saved["evaluations"], saved["references"]
            # Resumed from a checkpoint of S env-steps, the run redoes what came after it. SB3
            # saves that checkpoint during the rollout ending at S, before its update, and this
            # callback scored the updated policy at S: so the evaluations at S and after are
            # not the resumed run's. They are kept, marked abandoned, and stay candidates for the
            # best (each scored a real policy, and best_val.zip may hold one of them), but they
            # leave the curve and the schedule (the checkpoint's own policy is scored at S).
            for h in self.history:
                if h["steps"] >= self.num_timesteps > 0:
                    h["abandoned"] = True
        lineage = lineage_of(self.history)
        self._next = self.num_timesteps if not lineage else (
            lineage[-1]["steps"] + self.every)

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self._next:
            self.evaluate()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        lineage = lineage_of(self.history)
        if not lineage or lineage[-1]["steps"] != self.num_timesteps:
            self.evaluate()
        if self._vec is not None:
            self._vec.close()
            self._vec = None

    def evaluate(self) -> dict[str, float]:
        """Score the current policy now; log, record and keep it if it is the best."""
        if self._vec is None:
            self._vec = LobbyVectorEnv(self.episodes, copy=False, **self.env_kwargs)
        if not self.references:
            self.references = {name: score_episodes(self._vec, act, self.seed) for name, act in
                               reference_policies(self._vec, self.seed).items()}
        policy = self.model.policy
        was_training = policy.training
        policy.set_training_mode(False)
        try:
            scores = score_episodes(
                self._vec, lambda obs, info: self.model.predict(obs, deterministic=True)[0],
                self.seed)
        finally:
            policy.set_training_mode(was_training)
        scores["steps"] = int(self.num_timesteps)
        is_best = scores["reward"] > self.best
        self.history.append(scores)
        for k in SCORES:
            self.logger.record(f"val/{k}", scores[k])
            for name, ref in self.references.items():  # flat lines beside the curve
                self.logger.record(f"val_ref/{name}_{k}", ref[k])
        if is_best:
            with atomic_path(self.out / BEST_FILE) as tmp:
                self.model.save(tmp)
        save_json(self.out / HISTORY_FILE, {"first_seed": self.seed, "episodes": self.episodes,
                                            "references": self.references,
                                            "evaluations": self.history}, indent=1)
        plot_curve(self.history, self.references, self.out / CURVE_FILE)
        self._next = self.num_timesteps + self.every
        if self.report:
            from tqdm import tqdm

            tqdm.write(report_line(scores, self.best_evaluation, self.references["expert"]),
                       file=sys.stderr)
        return scores
