"""TFVT as a stable-baselines3 policy: its action distribution, critic and rollout buffer.

The action distribution comes from TFVT's own heads (STYLE.md §2), not from SB3's linear head:

* action id: p(NULL) = 1 - ŷ, p(a_k) = ŷ · softmax_k(φ(a_k)·o) for k >= 1; when the latest frame
  shows no person there is nobody to greet and p(NULL) = 1;
* ŷ is the trigger probability at the BC run's operating point: ŷ = σ((y - logit H) / τ), with
  y TFVT's trigger logit, H the run's threshold and τ a temperature. With H = 0.5, τ = 1 this is
  the paper's σ(y). The BC policy acts when σ(y) >= H; a PPO policy that sampled σ(y) itself
  would fire, 4 times a second, at every step whose score lies below H but above zero, annoy
  everyone and learn only to stay silent. τ < 1 sharpens ŷ around H so that sampling explores
  near the BC policy's own decisions;
* targets: one Bernoulli per token slot from ĥ_i, only on valid person slots, and only counted
  when an action is started (a NULL step has no targets).

With ``action_sampling="category"`` the 1440-way action choice becomes a 9-way choice of
category (the softmax's mass per category) followed by that category's greedy action: with a
few hundred greetings per run, PPO can tell that photo_pose pays for a photo-taker, not which of
160 photo_pose wordings does (:class:`TFVTDistribution`).

A small MLP on o, behind a stop-gradient, is the critic. With ``trainable="heads"`` only the
trigger, target and action heads learn; the transformer's encoding of each rollout row is then
the one computed while collecting it (:class:`IndexedRolloutBuffer` keeps it, once
:func:`attach_encoder` has linked the buffer to the policy), or else once per PPO update.
A behaviour-cloning checkpoint loads unchanged; given the categories of its action library
(``groups``), the deterministic action is then exactly ``decide(..., mode="trigger_only",
threshold=H, target_threshold=0.5, greedy=True, groups=groups)`` of the BC model. A saved
PPO model holds all it needs (the TFVT's config and the categories in its parameters, weights
and action table in its state dict): :meth:`TFVTActorCriticPolicy.portable_kwargs`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.buffers import DictRolloutBuffer
from stable_baselines3.common.distributions import Distribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import DictRolloutBufferSamples
from torch import Tensor, nn

from policies.model.action_groups import (
    ActionGroups,
    category_mass,
    greedy_by_category,
    greedy_in_category,
)
from policies.model.tfvt import TFVT, SceneEncoding, TFVTConfig, TFVTOutput

LOG_ZERO = -1e9
"""Log-probability used for impossible choices (finite, so entropies stay finite)."""


ACTION_SAMPLING = ("softmax", "category", "greedy")
"""How a triggered policy picks its action (:class:`TFVTDistribution`)."""


class TFVTDistribution(Distribution):
    """The joint distribution of (action id, target bits) built from TFVT's heads.

    ``action_sampling`` says how a triggered step picks its action:

    * ``"softmax"``: p(a_k) = ŷ · softmax_k(φ(a_k)·o), the module docstring's;
    * ``"category"``: a category c (greet, offer_help, photo_pose, ...) with p(c) = ŷ · (mass of
      c under that softmax), then the greedy decoding's action within c
      (:func:`policies.model.action_groups.greedy_in_category`). PPO then learns when, whom and
      which
      kind of action over 9 choices instead of 1440; the wording within a kind stays
      behaviour cloning's. ``log_prob`` reads an action's category (the policy is one over
      categories);
    * ``"greedy"``: the greedy decoding's action, certain once triggered (PPO learns only when
      and whom).

    ``action_temperature`` T divides the log-probabilities of the choice once triggered (the
    category masses' logs, or the action logits) and the target logits: T < 1 samples closer to
    the greedy decoding (:meth:`mode`, which T does not change), so that what PPO improves is
    the policy that is deployed, with exploration around it; T = 1 samples the heads as they are.
    """

    def __init__(self, out: TFVTOutput, threshold: float = 0.5, temperature: float = 1.0,
                 groups: ActionGroups | None = None, action_sampling: str = "softmax",
                 action_temperature: float = 1.0):
        super().__init__()
        if action_temperature <= 0:
            raise ValueError(f"action_temperature: expected > 0, got {action_temperature}")
        if action_sampling not in ACTION_SAMPLING:
            raise ValueError(f"action_sampling: expected one of {ACTION_SAMPLING}, got "
                             f"{action_sampling!r}")
        if action_sampling == "category" and groups is None:
            raise ValueError("action_sampling='category': expected groups (the categories of "
                             "the model's action library)")
        self.groups = groups
        self.sampling = action_sampling
        self.action_logits = out.action_logits
        present = out.target_mask.any(1)
        y = (out.trigger_logit - _logit(threshold)) / temperature
        log_go = torch.where(present, F.logsigmoid(y), torch.full_like(y, LOG_ZERO))
        log_stay = torch.where(present, F.logsigmoid(-y), torch.zeros_like(y))
        self._greedy: Tensor | None = None
        if action_sampling == "category":
            # Choices: 0 = NULL, 1 + c = category c (NULL's own category id is the last).
            mass = category_mass(self._no_null(), groups)[:, :-1]
            log_act = torch.log(mass.clamp_min(1e-30)).clamp_min(LOG_ZERO)
            if action_temperature != 1.0:
                log_act = F.log_softmax(log_act / action_temperature, dim=-1).clamp_min(LOG_ZERO)
        elif action_sampling == "greedy":
            best = self._greedy_action() - 1
            log_act = torch.full_like(out.action_logits[:, 1:], LOG_ZERO).scatter(
                1, best[:, None], 0.0)
        else:
            log_act = F.log_softmax(out.action_logits[:, 1:] / action_temperature, dim=-1)
        self.choice_logp = torch.cat([log_stay[:, None], log_go[:, None] + log_act], dim=1)
        # A positive scale keeps each bit's mode (the sign) and sharpens or flattens its sampling.
        self.target_logits = out.target_logits / action_temperature
        self.target_mask = out.target_mask
        self.trigger_prob = torch.sigmoid(y) * present

    def _no_null(self) -> Tensor:
        no_null = self.action_logits.clone()
        no_null[:, 0] = -torch.inf
        return no_null

    def _greedy_action(self) -> Tensor:
        """(B,) the greedy decoding's action (never NULL), as ``decide(greedy=True)``; cached."""
        if self._greedy is None:
            with torch.no_grad():
                no_null = self._no_null()
                self._greedy = (greedy_by_category(no_null, self.groups)
                                if self.groups is not None else no_null.argmax(1))
        return self._greedy

    def _choice_of(self, a0: Tensor) -> Tensor:
        """(B,) the choice index (0 = NULL) of action ids."""
        if self.sampling != "category":
            return a0
        cat = self.groups.category.to(a0.device)[a0]
        return torch.where(a0 == 0, torch.zeros_like(a0), cat + 1)

    def _action_of(self, choice: Tensor) -> Tensor:
        """(B,) action ids of choice indices (0 = NULL)."""
        if self.sampling != "category":
            return choice
        with torch.no_grad():
            act = greedy_in_category(self._no_null(), self.groups, (choice - 1).clamp_min(0))
        return torch.where(choice == 0, torch.zeros_like(choice), act)

    # SB3's Distribution interface -----------------------------------------------------
    def proba_distribution_net(self, *args: Any, **kwargs: Any) -> nn.Module:  # noqa: D102
        raise NotImplementedError("built from TFVT's heads")

    def proba_distribution(self, *args: Any, **kwargs: Any) -> TFVTDistribution:  # noqa: D102
        return self

    def log_prob(self, actions: Tensor) -> Tensor:
        """(B,) log-probability of (B, 1 + M) actions."""
        a0 = actions[:, 0].long()
        bits = actions[:, 1:].float()
        lp = self.choice_logp.gather(1, self._choice_of(a0)[:, None]).squeeze(1)
        bern = -F.binary_cross_entropy_with_logits(self.target_logits, bits, reduction="none")
        lp_bits = (bern * self.target_mask).sum(1)
        return lp + (a0 != 0).float() * lp_bits

    def entropy(self) -> Tensor:
        """(B,) entropy of the choice (id or category) plus the expected entropy of the targets."""
        p = self.choice_logp.exp()
        h_id = -(p * self.choice_logp).sum(1)
        q = torch.sigmoid(self.target_logits)
        h_bits = F.binary_cross_entropy_with_logits(self.target_logits, q, reduction="none")
        return h_id + (1.0 - p[:, 0]) * (h_bits * self.target_mask).sum(1)

    def _targets(self, bits: Tensor, a0: Tensor) -> Tensor:
        bits = bits & self.target_mask
        return bits & (a0 != 0)[:, None]

    def sample(self) -> Tensor:
        """(B, 1 + M) sampled actions."""
        a0 = self._action_of(torch.distributions.Categorical(logits=self.choice_logp).sample())
        bits = torch.rand_like(self.target_logits) < torch.sigmoid(self.target_logits)
        return torch.cat([a0[:, None], self._targets(bits, a0).long()], dim=1)

    def mode(self) -> Tensor:
        """The hierarchical mode: trigger iff σ(y) >= H, then the likeliest action and targets.

        The action is picked by category first, as ``decide(greedy=True)`` does.
        """
        trig = self.trigger_prob >= 0.5
        best = self._greedy_action()
        a0 = torch.where(trig, best, torch.zeros_like(best))
        bits = (torch.sigmoid(self.target_logits) >= 0.5) & self.target_mask
        none = ~bits.any(1)
        best = self.target_logits.masked_fill(~self.target_mask, -torch.inf).argmax(1)
        fallback = F.one_hot(best, bits.shape[1]).bool() & self.target_mask
        bits = torch.where(none[:, None], fallback, bits)
        return torch.cat([a0[:, None], self._targets(bits, a0).long()], dim=1)

    def actions_from_params(self, *args: Any, deterministic: bool = False, **kw: Any) -> Tensor:  # noqa: D102
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, *args: Any, **kwargs: Any):  # noqa: D102
        actions = self.sample()
        return actions, self.log_prob(actions)


def kl_divergence(p: TFVTDistribution, q: TFVTDistribution) -> Tensor:
    """(B,) KL(p || q) of two policies' joint (choice, target bits) distributions, in nats.

    The choice part (NULL, then an action id or a category, as the distributions sample) is
    exact; the target bits count only when an action is chosen, so theirs is weighted by p's
    probability of acting, as :meth:`TFVTDistribution.entropy` weights their entropy.
    """
    prob = p.choice_logp.exp()
    kl_choice = (prob * (p.choice_logp - q.choice_logp)).sum(1)
    pb, qb = torch.sigmoid(p.target_logits), q.target_logits
    # Bernoulli KL(pb || qb) = BCE(q's logits, pb) - H(pb), per bit.
    kl_bits = (F.binary_cross_entropy_with_logits(qb, pb, reduction="none")
               - F.binary_cross_entropy_with_logits(p.target_logits, pb, reduction="none"))
    return kl_choice + (1.0 - prob[:, 0]) * (kl_bits * p.target_mask).sum(1)


TRAINABLE: dict[str, frozenset[str] | None] = {
    "all": None,
    "heads": frozenset({"trigger_head", "target_head", "action_ffn", "expression_emb",
                        "motion_emb", "null_action"}),
    "actions": frozenset({"target_head", "action_ffn", "expression_emb", "motion_emb",
                          "null_action"}),
}
"""Which TFVT modules PPO updates, by ``trainable`` name (None = all)."""


def _logit(p: float) -> float:
    if not 0.0 < p < 1.0:
        raise ValueError(f"trigger_threshold: expected a probability in (0, 1), got {p}")
    return float(np.log(p) - np.log1p(-p))


SAMPLE_KEY = "_sample"
"""Observation key of :class:`IndexedRolloutBuffer` samples: (B, 2) int64 (rollout, row)."""

ENCODING_KEYS = ("_enc_pooled", "_enc_slot_outputs", "_enc_slot_valid", "_enc_target_mask")
"""Observation keys of :class:`IndexedRolloutBuffer` samples that carry the rows' encodings
(the first four :class:`SceneEncoding` fields), when it kept them while collecting."""


class IndexedRolloutBuffer(DictRolloutBuffer):
    """SB3's Dict rollout buffer whose minibatches also say which rollout and row they hold.

    With ``trainable="heads"`` or ``"actions"`` the transformer is fixed during PPO's update,
    so its encoding of a rollout row is the same in every epoch, and the same as when the row
    was collected (TFVT runs without dropout). Linked to the policy (:func:`attach_encoder`),
    the buffer keeps each step's encodings from the policy's collection forward and hands them
    out in the minibatches (:data:`ENCODING_KEYS`); the update then runs the heads only, and
    the observations (400 KB a row) are neither flattened nor copied into minibatches. Without
    the link, or if a step's encodings are missing, :class:`TFVTActorCriticPolicy` computes
    each row's encoding once per update (first epoch) and reuses it in the other epochs.

    Attributes:
        encoder: the policy whose collection encodings to keep, or None (the default).
    """

    encoder: TFVTActorCriticPolicy | None = None

    def reset(self) -> None:  # noqa: D102
        old = getattr(self, "observations", None)
        super().reset()
        if old:
            # The last rollout's arrays again (each row is written before it is read): fresh
            # ones (400 KB a row) would take their page faults again in every rollout.
            for k, a in old.items():
                self.observations[k] = a.reshape(self.observations[k].shape)
        self.generation = getattr(self, "generation", -1) + 1
        self._encodings: list[tuple[Tensor, ...] | None] = [None] * self.buffer_size
        self._flat_encodings: tuple[Tensor, ...] | None = None

    def add(self, obs: dict[str, np.ndarray], *args: Any, **kwargs: Any) -> None:  # noqa: D102
        if self.encoder is not None:
            self._encodings[self.pos] = self.encoder.take_encoding(obs)
        # SB3's add copies each observation twice (np.array of it, then into the buffer); here
        # it goes straight into the buffer, and SB3's add stores the rest.
        kept, self.observations = self.observations, {}
        try:
            super().add(obs, *args, **kwargs)
        finally:
            self.observations = kept
        for k, a in kept.items():
            a[self.pos - 1] = obs[k]

    def _encoded(self) -> bool:
        """Whether every step of the rollout has its encodings."""
        return all(e is not None for e in self._encodings)

    def get(self, batch_size: int | None = None):  # noqa: D102
        if not self._encoded():
            yield from super().get(batch_size)
            return
        assert self.full, ""
        n = self.buffer_size * self.n_envs
        indices = np.random.permutation(n)  # the draw SB3's get makes
        if not self.generator_ready:
            for name in ("actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            # (steps, envs, ...) -> (envs x steps, ...), the order swap_and_flatten gives.
            self._flat_encodings = tuple(
                torch.stack([e[k] for e in self._encodings]).transpose(0, 1).reshape(
                    n, *self._encodings[0][k].shape[1:])
                for k in range(len(ENCODING_KEYS)))
            self.generator_ready = True
        size = n if batch_size is None else batch_size
        for start in range(0, n, size):
            yield self._get_samples(indices[start:start + size])

    def _get_samples(self, batch_inds: np.ndarray, env=None):  # noqa: D102
        if self._flat_encodings is not None:
            pick = torch.as_tensor(batch_inds)
            samples = DictRolloutBufferSamples(
                observations={k: t[pick] for k, t in zip(ENCODING_KEYS, self._flat_encodings)},
                actions=self.to_torch(self.actions[batch_inds].astype(np.float32, copy=False)),
                old_values=self.to_torch(self.values[batch_inds].flatten()),
                old_log_prob=self.to_torch(self.log_probs[batch_inds].flatten()),
                advantages=self.to_torch(self.advantages[batch_inds].flatten()),
                returns=self.to_torch(self.returns[batch_inds].flatten()))
        else:
            samples = super()._get_samples(batch_inds, env)
        rows = np.stack([np.full(len(batch_inds), self.generation), batch_inds], 1)
        samples.observations[SAMPLE_KEY] = torch.as_tensor(rows, dtype=torch.long)
        return samples


def attach_encoder(model) -> None:
    """Let ``model``'s rollout buffer keep its policy's collection encodings.

    For an SB3 PPO model of a :class:`TFVTActorCriticPolicy` whose transformer is fixed
    (``trainable`` heads or actions) and an :class:`IndexedRolloutBuffer`; otherwise nothing
    changes. Call it after making or loading the model (the link is not saved).
    """
    buf, policy = model.rollout_buffer, model.policy
    if (isinstance(buf, IndexedRolloutBuffer) and isinstance(policy, TFVTActorCriticPolicy)
            and TRAINABLE[policy.trainable] is not None):
        buf.encoder = policy


class PassThrough(BaseFeaturesExtractor):
    """SB3 wants a features extractor; TFVT reads the Dict observation itself."""

    def __init__(self, observation_space: gym.spaces.Dict):
        super().__init__(observation_space, features_dim=1)

    def forward(self, observations: dict[str, Tensor]) -> dict[str, Tensor]:  # noqa: D102
        return observations


class TFVTActorCriticPolicy(ActorCriticPolicy):
    """An SB3 actor-critic whose actor is TFVT and whose critic is a head on o.

    Args:
        observation_space: the env's Dict space.
        action_space: the env's MultiDiscrete space.
        lr_schedule: SB3's learning-rate schedule.
        bc_checkpoint: path of a TFVT checkpoint (``TFVT.save_checkpoint``) to start from.
            Read once, here: the policy's saved parameters (``tfvt_config``, ``action_table``,
            ``groups``, :meth:`portable_kwargs`) do not name it, so a saved PPO model loads
            wherever the BC run has gone.
        tfvt_config: instead of ``bc_checkpoint``, the TFVT's :meth:`TFVTConfig.to_dict`; with
            ``action_table`` it builds the model's skeleton (random weights, a zero action
            table), whose weights and action table then come from a state dict: what
            ``PPO.load`` does. To start training, pass ``bc_checkpoint``.
        action_table: with ``tfvt_config``: ``{"n_actions", "n_expressions", "n_motions"}``.
        groups: the actions' categories and salutations (``action_groups`` of the library
            the model was trained with; :class:`ActionGroups` or a dict of two int lists), or
            None: then greedy decoding takes the plain argmax, and ``action_sampling="category"``
            is refused.
        trim: TFVT's padding trimming mode.
        trigger_threshold: H, the BC run's operating point on σ(y) (its deterministic policy).
        trigger_temperature: τ of ŷ = σ((y - logit H) / τ) (module docstring).
        action_temperature: T of the choice once triggered and of the targets
            (:class:`TFVTDistribution`).
        action_sampling: ``"softmax"``, ``"category"`` or ``"greedy"``
            (:class:`TFVTDistribution`).
        trainable: ``"all"`` (every TFVT weight), ``"heads"``: only the trigger, target and
            action heads (φ's embeddings and FFN) learn and the transformer keeps its BC
            features, so that a few thousand noisy policy-gradient steps cannot wash out what
            behaviour cloning learned from ~10^5 labelled frames; or ``"actions"``: the target
            and action heads only, so that *when* stays behaviour cloning's and PPO learns
            whom and how.
        **kwargs: passed to ``ActorCriticPolicy``.

    The critic is a small MLP on o with the gradient stopped at o: a fresh value head's large
    early errors then cannot push TFVT's features around (with a shared trunk they would, and
    the policy would drift before the critic had learned anything).
    """

    def __init__(self, observation_space, action_space, lr_schedule, bc_checkpoint: str = "",
                 tfvt_config: dict[str, Any] | None = None,
                 action_table: dict[str, int] | None = None,
                 groups: ActionGroups | dict[str, list[int]] | None = None,
                 trim: bool | str = True, trigger_threshold: float = 0.5,
                 trigger_temperature: float = 1.0, action_sampling: str = "softmax",
                 trainable: str = "all", action_temperature: float = 1.0, **kwargs: Any):
        if bool(bc_checkpoint) == (tfvt_config is not None):
            raise ValueError("bc_checkpoint / tfvt_config: expected exactly one (the path of a "
                             "TFVT checkpoint, or the config and action_table PPO.load passes)")
        _logit(trigger_threshold)  # validates
        if trigger_temperature <= 0:
            raise ValueError(f"trigger_temperature: expected > 0, got {trigger_temperature}")
        if action_temperature <= 0:
            raise ValueError(f"action_temperature: expected > 0, got {action_temperature}")
        # A tuple keeps nn.Module from registering the model before Module.__init__ has run;
        # _build (called by the base __init__) takes it.
        self._bc_model: tuple[TFVT, ...] = ()
        if bc_checkpoint:
            bc = TFVT.from_checkpoint(bc_checkpoint)
            self._bc_model = (bc,)
            tfvt_config = bc.config.to_dict()
            action_table = {"n_actions": bc.n_actions, "n_expressions": bc.n_expressions,
                            "n_motions": bc.n_motions}
        elif action_table is None or set(action_table) != {"n_actions", "n_expressions",
                                                           "n_motions"}:
            raise ValueError(f"action_table: expected n_actions, n_expressions and n_motions "
                             f"with tfvt_config, got {action_table!r}")
        self.tfvt_config = dict(tfvt_config)
        self.action_table = {k: int(v) for k, v in action_table.items()}
        if groups is not None:
            groups = ActionGroups(torch.as_tensor(groups[0] if isinstance(groups, tuple)
                                                  else groups["category"], dtype=torch.long),
                                  torch.as_tensor(groups[1] if isinstance(groups, tuple)
                                                  else groups["salutation"], dtype=torch.long))
            n = self.action_table["n_actions"]
            if groups.category.shape != (n,) or groups.salutation.shape != (n,):
                raise ValueError(f"groups: expected a category and a salutation per action "
                                 f"({n}), got {tuple(groups.category.shape)} and "
                                 f"{tuple(groups.salutation.shape)}")
        self.groups = groups
        self.trim = trim
        if action_sampling not in ACTION_SAMPLING:
            raise ValueError(f"action_sampling: expected one of {ACTION_SAMPLING}, got "
                             f"{action_sampling!r}")
        if trainable not in TRAINABLE:
            raise ValueError(f"trainable: expected one of {tuple(TRAINABLE)}, got {trainable!r}")
        self.trainable = trainable
        self.trigger_threshold = float(trigger_threshold)
        self.trigger_temperature = float(trigger_temperature)
        self.action_temperature = float(action_temperature)
        self.action_sampling = action_sampling
        kwargs["features_extractor_class"] = PassThrough
        kwargs["ortho_init"] = False  # keep the BC weights as they are
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule) -> None:
        if self._bc_model:
            (self.tfvt,), self._bc_model = self._bc_model, ()
        else:
            # A skeleton of the right shapes: the action table (buffers) and weights are in the
            # policy's state dict, which PPO.load loads next.
            cfg = TFVTConfig.from_dict(self.tfvt_config)
            n = self.action_table["n_actions"]
            self.tfvt = TFVT(cfg, torch.zeros(n, cfg.text_dim),
                             torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long),
                             self.action_table["n_expressions"], self.action_table["n_motions"])
        if self.action_sampling == "category" and self.groups is None:
            raise ValueError("action_sampling='category': expected groups (the categories of "
                             "the model's action library)")
        d = self.tfvt.config.d_model
        self.value_head = nn.Sequential(nn.Linear(d, 64), nn.Tanh(), nn.Linear(64, 1))
        nn.init.zeros_(self.value_head[2].weight)
        nn.init.zeros_(self.value_head[2].bias)
        heads = TRAINABLE[self.trainable]
        for name, param in self.tfvt.named_parameters():
            param.requires_grad_(heads is None or name.split(".")[0] in heads)
        learned = [p for p in self.parameters() if p.requires_grad]
        self.optimizer = self.optimizer_class(learned, lr=lr_schedule(1), **self.optimizer_kwargs)

    def set_training_mode(self, mode: bool) -> None:
        """SB3's train/eval switch; TFVT itself always runs without dropout.

        PPO's ratio π_new(a|s) / π_old(a|s) must compare one function: the rollout's log-probs
        come from eval mode, and dropout in the update would make every ratio noisy (and, with
        attention dropout, the update twice as slow).
        """
        super().set_training_mode(mode)
        self.tfvt.eval()

    def portable_kwargs(self) -> dict[str, Any]:
        """Policy kwargs that rebuild this policy from what a saved model holds, no file named.

        The TFVT's config and action-table sizes replace ``bc_checkpoint``; the weights and the
        table come from the saved state dict. SB3 saves the ``policy_kwargs`` a PPO model was
        made with, so set ``ppo.policy_kwargs.update(ppo.policy.portable_kwargs())`` before
        saving for ``PPO.load`` to work once the BC checkpoint has moved or gone.
        """
        groups = None if self.groups is None else {
            "category": self.groups.category.tolist(),
            "salutation": self.groups.salutation.tolist()}
        return {"bc_checkpoint": "", "tfvt_config": self.tfvt.config.to_dict(),
                "action_table": {"n_actions": self.tfvt.n_actions,
                                 "n_expressions": self.tfvt.n_expressions,
                                 "n_motions": self.tfvt.n_motions},
                "groups": groups, "trim": self.trim, "trigger_threshold": self.trigger_threshold,
                "trigger_temperature": self.trigger_temperature,
                "action_sampling": self.action_sampling, "trainable": self.trainable,
                "action_temperature": self.action_temperature}

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self.portable_kwargs())
        return data

    @staticmethod
    def _obs(obs: dict[str, Tensor]) -> dict[str, Tensor]:
        # SB3 hands Box observations over as float tensors: restore the integer/bool keys.
        out = {"features": obs["features"].float(), "boxes": obs["boxes"].float(),
               "classes": obs["classes"].long(), "mask": obs["mask"] > 0.5}
        for k in ("addressed", "robot"):  # self-memory (LobbyGreeting-v1)
            if k in obs:
                out[k] = obs[k].float()
        return out

    def _encode(self, obs: dict[str, Tensor]) -> SceneEncoding:
        """TFVT's encoding of ``obs``; reused per rollout row when the transformer is frozen."""
        if ENCODING_KEYS[0] in obs:  # kept by the rollout buffer while collecting
            return SceneEncoding(*(obs[k] for k in ENCODING_KEYS))
        if TRAINABLE[self.trainable] is None:
            return self.tfvt.encode(self._obs(obs), trim=self.trim)
        if SAMPLE_KEY not in obs:
            with torch.no_grad():
                return self.tfvt.encode(self._obs(obs), trim=self.trim)
        rows = obs[SAMPLE_KEY]
        generation = int(rows[0, 0])
        if getattr(self, "_cache_generation", None) != generation:
            self._cache_generation, self._cache = generation, {}
        index = rows[:, 1].tolist()
        missing = [j for j, i in enumerate(index) if i not in self._cache]
        if missing:
            pick = torch.as_tensor(missing)
            with torch.no_grad():
                enc = self.tfvt.encode(self._obs({k: v[pick] for k, v in obs.items()
                                                  if k != SAMPLE_KEY}), trim=self.trim)
            for n, j in enumerate(missing):
                self._cache[index[j]] = tuple(t[n] for t in enc[:4])
        parts = zip(*(self._cache[i] for i in index))
        return SceneEncoding(*(torch.stack(p) for p in parts))

    def _run(self, obs: dict[str, Tensor], enc: SceneEncoding | None = None
             ) -> tuple[TFVTDistribution, Tensor]:
        out = self.tfvt.heads(self._encode(obs) if enc is None else enc)
        dist = TFVTDistribution(out, *self._distribution_args())
        return dist, self.value_head(out.pooled.detach())

    def kl_to(self, reference: TFVT, obs: dict[str, Tensor]) -> Tensor:
        """(B,) KL(this policy || the same policy built on ``reference``'s weights), nats.

        ``reference`` is a TFVT of the same shapes (the BC start); it acts at this policy's
        threshold, temperature and sampling. Gradients flow into this policy only. With the
        transformer fixed (``trainable`` heads or actions) both share its encoding.
        """
        x = self._obs({k: v for k, v in obs.items() if k != SAMPLE_KEY})
        if TRAINABLE[self.trainable] is None:
            out = self.tfvt(x, trim=self.trim)
            with torch.no_grad():
                ref = reference(x, trim=self.trim)
        else:
            with torch.no_grad():
                enc = self.tfvt.encode(x, trim=self.trim)
                ref = reference.heads(enc)
            out = self.tfvt.heads(enc)
        args = self._distribution_args()
        return kl_divergence(TFVTDistribution(out, *args), TFVTDistribution(ref, *args))

    def _distribution_args(self) -> tuple:
        """:class:`TFVTDistribution`'s arguments after the heads' output."""
        return (self.trigger_threshold, self.trigger_temperature, self.groups,
                self.action_sampling, self.action_temperature)

    def forward(self, obs, deterministic: bool = False):  # noqa: D102
        # SB3 calls forward() only to collect a step, then hands the same arrays to the
        # rollout buffer's add(): keep the encoding for it (take_encoding).
        enc = self._encode(obs)
        if TRAINABLE[self.trainable] is not None and SAMPLE_KEY not in obs:
            self._collected = (obs["features"].data_ptr(), tuple(t.detach() for t in enc[:4]))
        dist, values = self._run(obs, enc)
        actions = dist.get_actions(deterministic=deterministic)
        return actions, values, dist.log_prob(actions)

    def take_encoding(self, obs: dict[str, np.ndarray]) -> tuple[Tensor, ...] | None:
        """The encoding the last :meth:`forward` computed, if it was of ``obs``, else None.

        "Of ``obs``": of the same arrays (SB3's tensors share their memory). Each encoding is
        handed out once.
        """
        kept, self._collected = getattr(self, "_collected", None), None
        if kept is None or kept[0] != np.asarray(obs["features"]).ctypes.data:
            return None
        return kept[1]

    def evaluate_actions(self, obs, actions):  # noqa: D102
        dist, values = self._run(obs)
        return values, dist.log_prob(actions), dist.entropy()

    def get_distribution(self, obs) -> TFVTDistribution:  # noqa: D102
        return self._run(obs)[0]

    def predict_values(self, obs) -> Tensor:  # noqa: D102
        return self._run(obs)[1]

    def _predict(self, observation, deterministic: bool = False) -> Tensor:
        return self.get_distribution(observation).get_actions(deterministic=deterministic)


