"""PPO fine-tuning callbacks: threads, BC and KL anchors, rollout mix, checkpoints, progress bar.

The rollout mix is what the rollouts' actions were (trigger rate, category shares).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from lobby_sim.actions import CATEGORIES, ActionLibrary
from lobby_sim.atomic_write import atomic_path, save_json
from policies.model.losses import tfvt_loss
from policies.train.ppo_policy import TFVTActorCriticPolicy


class PhaseThreads(BaseCallback):
    """torch threads per PPO phase.

    While the vector env's worker processes step, they take the other cores and the policy's
    batched forward gets ``collect`` threads; during the update the workers wait, and the
    forward and backward passes get ``update`` threads. (One fixed count wastes a core in one
    phase or oversubscribes them in the other: OpenMP threads then spin-wait on a busy core.)
    """

    def __init__(self, collect: int = 1, update: int | None = None):
        super().__init__()
        self.collect = collect
        self.update = update or max(1, os.cpu_count() or 1)

    def _on_training_start(self) -> None:
        torch.set_num_threads(self.collect)

    def _on_rollout_start(self) -> None:
        torch.set_num_threads(self.collect)

    def _on_rollout_end(self) -> None:
        torch.set_num_threads(self.update)

    def _on_step(self) -> bool:
        return True


def balanced_pick(positive: np.ndarray, batch_size: int, positive_share: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Indices of a batch holding ``positive_share`` of positives (drawn with replacement).

    Args:
        positive: (n,) bool, which samples are positives; both kinds must occur.
        batch_size: samples in the batch.
        positive_share: share of positives, in (0, 1).
        rng: the draws' generator.
    """
    pos, neg = np.flatnonzero(positive), np.flatnonzero(~positive)
    n_pos = min(max(1, int(round(positive_share * batch_size))), batch_size - 1)
    return np.concatenate([rng.choice(pos, n_pos), rng.choice(neg, batch_size - n_pos)])


class BCAnchor(BaseCallback):
    """Keeps PPO near behaviour cloning with a BC term.

    After each rollout, ``steps`` gradient steps of ``coef`` x the BC loss (eq. 8) on the
    rollout's observations, labelled by the expert (``info["expert_action"]``). Each batch
    holds ``positive_share`` expert triggers, as behaviour cloning balanced its samples: the
    rollout itself has ~1 trigger in 100 steps, and a BC term on it would teach only silence.
    A rollout without any trigger is skipped for the same reason. ``coef=0`` disables it.
    """

    def __init__(self, coef: float, library: ActionLibrary | None = None, steps: int = 2,
                 batch_size: int = 64, positive_share: float = 0.5):
        super().__init__()
        if not 0.0 < positive_share < 1.0:
            raise ValueError(f"positive_share: expected a share in (0, 1), got {positive_share}")
        self.coef, self.steps, self.batch_size = coef, steps, batch_size
        self.positive_share = positive_share
        self.library = library
        self._labels: list[np.ndarray] = []

    def _on_training_start(self) -> None:
        from policies.train.bc import action_choices

        # The same action targets as behaviour cloning's default (the expert's choice among
        # equivalent actions of the run's library).
        self._choices = action_choices(self.model.policy.tfvt, "expert", self.library)

    def _on_rollout_start(self) -> None:
        self._labels = []

    def _on_step(self) -> bool:
        self._labels.append(np.stack([i["expert_action"] for i in self.locals["infos"]]))
        return True

    def _on_rollout_end(self) -> None:
        if self.coef <= 0 or not self._labels:
            return
        buf = self.model.rollout_buffer
        labels = np.stack(self._labels)  # (T, E, 1 + M): the label of the obs *after* step t
        # The rollout buffer holds the obs *before* each step: pair obs t+1 with label t.
        t_max = labels.shape[0] - 1
        if t_max < 1:
            return
        policy: TFVTActorCriticPolicy = self.model.policy
        rng = np.random.default_rng(self.num_timesteps)
        # After an auto-reset the next stored obs is a new episode's first: not this label's.
        t_idx, e_idx = np.nonzero(buf.episode_starts[1:t_max + 1] < 0.5)
        positive = labels[t_idx, e_idx, 0] > 0
        if not positive.any() or positive.all():
            return
        for _ in range(self.steps):
            pick = balanced_pick(positive, self.batch_size, self.positive_share, rng)
            idx, env = t_idx[pick], e_idx[pick]
            obs = {k: torch.as_tensor(v[idx + 1, env]) for k, v in buf.observations.items()}
            lab = torch.as_tensor(labels[idx, env])
            out = policy.tfvt(policy._obs(obs), trim=policy.trim)
            target = {"trigger": (lab[:, 0] > 0).float(), "action": lab[:, 0].long(),
                      "targets": lab[:, 1:].float()}
            loss, _ = tfvt_loss(out, target, action_choices=self._choices)
            policy.optimizer.zero_grad()
            (self.coef * loss).backward()
            policy.optimizer.step()


def adapted_kl_coef(coef: float, kl: float, target: float, floor: float = 0.0) -> float:
    """PPO's adaptive-KL rule: x2 above 1.5 x ``target`` nats, /2 below ``target`` / 1.5.

    The halving stops at ``floor``. PPO's rule has none, and a policy that stays far below the
    target for a long run halves the coefficient to nothing (0.1 became 2e-135 over 489
    rollouts in docs/user_study.md): should the policy then move, ~440 doublings, one per
    rollout, would pass before the penalty held it again. From a floor, a few do.
    """
    if kl > 1.5 * target:
        return coef * 2.0
    if kl < target / 1.5:
        return max(coef / 2.0, floor)
    return coef


class KLAnchor(BaseCallback):
    """Keeps PPO near the behaviour-cloned policy with a KL penalty to it.

    After each rollout, ``steps`` gradient steps of ``coef`` x KL(π || π_BC) (nats,
    :func:`policies.train.ppo_policy.kl_divergence`) on batches of the rollout's observations,
    where π_BC is the policy on the BC checkpoint's weights at the same threshold and
    temperature. Unlike the BC term it needs no expert label and weighs every step as the
    rollout visits it, so it holds the trigger rate where BC put it on the states the policy
    now reaches (a policy drifting to silence pays for it on every step it stays silent).

    With ``target`` (nats) the coefficient adapts as in PPO's adaptive-KL variant (Schulman et
    al. 2017, eq. 8): measured KL above 1.5 x target doubles it, below target / 1.5 halves it.
    ``min_coef`` is a floor for the halving (:func:`adapted_kl_coef`; 0: PPO's rule, none).
    Logs ``train/kl_to_bc`` (the rollout's mean KL before the steps) and ``train/kl_coef``.
    ``coef=0`` disables it.

    With ``state`` (a JSON path) an adaptive coefficient survives a resume: after each
    adaptation ``[env-steps, coefficient]`` is appended there, and a run resumed from a
    checkpoint of S env-steps starts from the coefficient in effect while that checkpoint's
    rollout was collected (the last entry before S; SB3's checkpoints hold no callback state).
    """

    def __init__(self, coef: float, reference: str | os.PathLike[str], target: float | None = None,
                 steps: int = 2, batch_size: int = 64,
                 state: str | os.PathLike[str] | None = None, min_coef: float = 0.0):
        super().__init__()
        if coef < 0:
            raise ValueError(f"kl_coef: expected >= 0, got {coef}")
        if target is not None and target <= 0:
            raise ValueError(f"kl_target: expected > 0 nats (or none), got {target}")
        if not 0 <= min_coef <= coef:
            raise ValueError(f"kl_coef_min: expected between 0 and kl_coef ({coef}), got "
                             f"{min_coef}")
        self.min_coef = float(min_coef)
        self.coef, self.target, self.steps, self.batch_size = float(coef), target, steps, batch_size
        self.reference_path = reference
        self.last_kl: float | None = None
        self.state_path = None if state is None else Path(state)
        self.history: list[list[float]] = []  # [env-steps, coefficient after adapting there]

    def _on_training_start(self) -> None:
        from policies.model.tfvt import TFVT

        self.reference = TFVT.from_checkpoint(self.reference_path).eval()
        self.reference.requires_grad_(False)
        if self.target is not None and self.state_path is not None \
                and self.state_path.is_file():
            try:
                saved = json.loads(self.state_path.read_text())
                history = [[int(t), float(c)] for t, c in saved["history"]]
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(f"{self.state_path}: expected {{\"history\": [[env-steps, "
                                 f"kl coefficient], ...]}} ({e})") from None
            # Entries at or after the checkpoint belong to rollouts this run collects again.
            self.history = [h for h in history if h[0] < self.num_timesteps]
            if self.history:  # a floor given on resume lifts a coefficient halved below it
                self.coef = max(self.history[-1][1], self.min_coef)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.coef <= 0:
            return
        buf = self.model.rollout_buffer
        policy: TFVTActorCriticPolicy = self.model.policy
        rows = buf.buffer_size * buf.n_envs
        rng = np.random.default_rng(self.num_timesteps)
        kls = []
        for _ in range(self.steps):
            flat = rng.choice(rows, min(self.batch_size, rows), replace=False)
            t, env = np.divmod(flat, buf.n_envs)
            obs = {k: torch.as_tensor(v[t, env]) for k, v in buf.observations.items()}
            kl = policy.kl_to(self.reference, obs).mean()
            kls.append(float(kl.detach()))
            policy.optimizer.zero_grad()
            (self.coef * kl).backward()
            policy.optimizer.step()
        self.last_kl = kls[0]
        self.logger.record("train/kl_to_bc", self.last_kl)
        self.logger.record("train/kl_coef", self.coef)
        if self.target is not None:
            self.coef = adapted_kl_coef(self.coef, self.last_kl, self.target, self.min_coef)
            self.history.append([int(self.num_timesteps), self.coef])
            if self.state_path is not None:
                save_json(self.state_path, {"history": self.history})


class RolloutMix(BaseCallback):
    """Log what each rollout's actions were: the signals of a policy collapsing.

    Per rollout, to SB3's logger: ``rollout/trigger_rate`` (chosen non-NULL actions per env-step;
    while the robot is busy the env ignores them, so this is the policy's will, not its acts)
    and ``rollout/category_<name>`` (each category's share of the chosen actions). A policy
    drifting to never greeting shows as a trigger rate falling to 0; one that learned a single
    reply shows as one category's share going to 1. (SB3 logs the value loss and explained
    variance itself, under ``train/``.)
    """

    def __init__(self, library: ActionLibrary):
        super().__init__()
        self.category_ids = np.asarray(library.category_ids)
        self._ids: list[np.ndarray] = []

    def _on_rollout_start(self) -> None:
        self._ids = []

    def _on_step(self) -> bool:
        self._ids.append(np.asarray(self.locals["actions"])[:, 0].copy())
        return True

    def _on_rollout_end(self) -> None:
        if not self._ids:
            return
        ids = np.concatenate(self._ids)
        chosen = ids[ids != 0]
        self.logger.record("rollout/trigger_rate", chosen.size / ids.size)
        cats = np.bincount(self.category_ids[chosen], minlength=len(CATEGORIES))
        for name, count in zip(CATEGORIES, cats):
            self.logger.record(f"rollout/category_{name}",
                               count / chosen.size if chosen.size else 0.0)


CHECKPOINT_PATTERN = "ppo_{steps}_steps.zip"
"""A checkpoint's name in the run's ``checkpoints/`` folder (SB3's ``CheckpointCallback``'s)."""


def checkpoint_steps(path: Path) -> int:
    """The env-steps in a checkpoint's name (``ppo_2048_steps.zip`` -> 2048)."""
    return int(path.stem.split("_")[-2])


def checkpoints(folder: Path) -> list[Path]:
    """The checkpoints in ``folder``, oldest first.

    Temporary names of unfinished saves are left out: they start with a dot.
    """
    return sorted(folder.glob(CHECKPOINT_PATTERN.format(steps="*")), key=checkpoint_steps)


class RollingCheckpoint(BaseCallback):
    """Saves the model every ``every`` env-steps and keeps only the newest ``keep`` saves.

    SB3's ``CheckpointCallback`` keeps every save: a 10^6-step run checkpointed every 2048
    steps would leave ~490 files of ~19 MB. Each save here is written under a temporary name
    and renamed (a crash never leaves a truncated newest checkpoint for ``--resume``), then
    the older ones beyond ``keep`` are deleted. The names are SB3's, so runs made before
    still resume.

    Args:
        every: env-steps between saves (rounded to whole vector steps of ``n_envs``).
        folder: the run's ``checkpoints/`` folder.
        keep: how many of the newest checkpoints stay (0: all).
    """

    def __init__(self, every: int, folder: str | os.PathLike[str], keep: int = 2):
        super().__init__()
        if keep < 0:
            raise ValueError(f"keep: expected >= 0 checkpoints (0: all), got {keep}")
        self.every, self.folder, self.keep = every, Path(folder), keep

    def _on_step(self) -> bool:
        if self.n_calls % max(self.every // self.training_env.num_envs, 1) == 0:
            path = self.folder / CHECKPOINT_PATTERN.format(steps=self.num_timesteps)
            with atomic_path(path) as tmp:
                self.model.save(tmp)
            if self.keep:
                for old in checkpoints(self.folder)[:-self.keep]:
                    old.unlink()
        return True


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over environment steps."""

    def __init__(self, total: int, enabled: bool = True):
        super().__init__()
        self.total, self.enabled = total, enabled

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, desc="finetune", unit="step",
                        disable=not self.enabled, initial=self.model.num_timesteps)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()
