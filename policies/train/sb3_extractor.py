"""A token features extractor for stock Stable-Baselines3 policies on the lobby's observation.

SB3's default ``MultiInputPolicy`` extractor (``CombinedExtractor``) flattens every key, so on
``LobbyGreeting-v0``/``-v1`` at D 512 its first layer sees 10 x 20 x 512 = 102,400 feature
values and the policy has about 13.4M weights, mostly spent on padding. This extractor reads the
observation as what it is, a set of tokens per frame: a small MLP per token, pooled over the
valid tokens of each frame, then the frames combined: about 60k weights at the defaults
(0.23M with SB3's default heads, 58x fewer than the default policy's).

Measured with ``lobby-sim bench rl --suite stock`` (2 cores, 1 torch thread): at equal
lobbies PPO's update is about 5-6x faster and ``learn`` 3-4.5x, but collection only 1.4-1.8x,
because collecting is dominated by the env and by SB3's per-step work for this action space (21
Categoricals: the action id and 20 target bits), not by the extractor. Many lobbies in one
``VecEnv`` (:func:`policies.train.sb3_vec_env.make_lobby_vec_env`) share that per-step work:
with 16 lobbies it collects about 7x faster than the default policy on one env. With several
torch threads on a busy machine its many small ops stall on spinning threads:
``torch.set_num_threads(1)``.

It is a baseline for stock algorithms (PPO, A2C), not the TFVT model: its summary is
permutation-invariant, so SB3's action head sees *who is there*, not *which slot is whom*; the
target bits can only follow the frame's summary (for per-token targets, use the TFVT policy of
:mod:`policies.train.ppo_policy`).

Example (stock PPO collects and updates with it):
    >>> import gymnasium as gym, envs
    >>> from stable_baselines3 import PPO
    >>> from policies.train.sb3_extractor import TokenFeaturesExtractor
    >>> env = gym.make("LobbyGreeting-v1", overrides={"sensor.feature_dim": 16})
    >>> model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0,
    ...             device="cpu", policy_kwargs=dict(
    ...                 features_extractor_class=TokenFeaturesExtractor,
    ...                 features_extractor_kwargs=dict(token_dim=64, frames="last_mean")))
    >>> model = model.learn(32)
    >>> sum(p.numel() for p in model.policy.parameters()) < 1_000_000
    True
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

FRAME_MODES = ("last_mean", "gru")
"""How :class:`TokenFeaturesExtractor` combines the per-frame summaries."""

TOKEN_KEYS = ("features", "boxes", "classes", "mask")
"""The keys every LobbyGreeting observation has (v0); v1 adds ``addressed`` and ``robot``."""


def _check_space(observation_space: spaces.Space) -> tuple[int, int, int, bool]:
    """(N frames, M tokens, D features, has the v1 keys) of a LobbyGreeting observation space.

    Raises:
        ValueError: one line naming the key that does not fit.
    """
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError("observation_space: expected a LobbyGreeting Dict space (keys "
                         f"{', '.join(TOKEN_KEYS)}), got {type(observation_space).__name__}")
    missing = [k for k in TOKEN_KEYS if k not in observation_space.spaces]
    if missing:
        raise ValueError(f"observation_space: missing key(s) {missing}; expected "
                         f"{', '.join(TOKEN_KEYS)} (and addressed, robot in v1)")
    feats = observation_space["features"].shape
    if len(feats) != 3:
        raise ValueError(f"observation_space['features']: expected shape (N, M, D), got {feats}")
    n, m, d = feats
    want = {"boxes": (n, m, 4), "classes": (n, m), "mask": (n, m)}
    v1 = "addressed" in observation_space.spaces or "robot" in observation_space.spaces
    if v1:
        want |= {"addressed": (n, m, 2), "robot": (n, 2)}
    for key, shape in want.items():
        got = observation_space[key].shape if key in observation_space.spaces else None
        if got != shape:
            raise ValueError(f"observation_space[{key!r}]: expected shape {shape} (features are "
                             f"{feats}), got {got}")
    return n, m, d, v1


def _positive(name: str, value: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return value


class TokenFeaturesExtractor(BaseFeaturesExtractor):
    """Deep sets over the visual tokens: per-token MLP, masked mean+max per frame, frames combined.

    Per token: the appearance vector projected from D down to ``appearance_dim`` (linear), the
    box (x1, y1, x2, y2, normalised image coordinates), a learned class embedding and, in v1,
    ``addressed`` ([match score, recency]); then a two-layer ReLU MLP to ``token_dim``. Per
    frame: the mean and the max of the token vectors over the valid tokens (``mask == 1``; a
    frame with none, e.g. before the episode start, gives zeros), the share of valid slots, and
    in v1 the frame's ``robot`` ([busy, recency]). Only the valid tokens are gathered and run
    through the MLP, so padded tokens cost nothing and never reach the output, whatever their
    features, boxes or classes hold.
    Permuting the tokens of a frame does not change the output (up to float rounding of the mean).

    Frames (``frames``): ``"last_mean"`` concatenates the latest frame's summary with the mean
    over the N frames; ``"gru"`` runs a GRU (hidden ``token_dim``) over the frames, oldest first,
    and concatenates its last state with the latest frame's summary.

    Works on the observation of every LobbyGreeting id (v0 keys, and v1's ``addressed`` and
    ``robot`` when present), any N, M and D. SB3 hands the keys in as float tensors (its
    ``preprocess_obs`` casts Box observations), so ``classes`` and ``mask`` are read back as
    integers here.

    Usage with a stock algorithm::

        PPO("MultiInputPolicy", env, policy_kwargs=dict(
            features_extractor_class=TokenFeaturesExtractor,
            features_extractor_kwargs=dict(appearance_dim=64, token_dim=128)))

    Args:
        observation_space: a LobbyGreeting ``Dict`` space (v0 or v1).
        appearance_dim: size the D-dimensional appearance vector is projected to.
        class_dim: size of the class embedding.
        token_dim: width of the per-token MLP (and of the GRU state).
        frames: ``"last_mean"`` or ``"gru"`` (see above).

    Raises:
        ValueError: one line naming the argument, or the observation key, that does not fit.
    """

    def __init__(self, observation_space: spaces.Dict, appearance_dim: int = 64,
                 class_dim: int = 8, token_dim: int = 128, frames: str = "last_mean"):
        n, m, d, v1 = _check_space(observation_space)
        _positive("appearance_dim", appearance_dim)
        _positive("class_dim", class_dim)
        _positive("token_dim", token_dim)
        if frames not in FRAME_MODES:
            raise ValueError(f"frames: expected one of {FRAME_MODES}, got {frames!r}")
        frame_dim = 2 * token_dim + 1 + (2 if v1 else 0)
        out_dim = (token_dim if frames == "gru" else frame_dim) + frame_dim
        super().__init__(observation_space, features_dim=out_dim)
        self.v1, self.frames = v1, frames
        # Class ids run 0 (padding) .. high; the space says how many there are.
        self.n_classes = int(observation_space["classes"].high.max()) + 1
        self.appearance = nn.Linear(d, appearance_dim)
        self.class_emb = nn.Embedding(self.n_classes, class_dim)
        token_in = appearance_dim + 4 + class_dim + (2 if v1 else 0)
        self.token_mlp = nn.Sequential(nn.Linear(token_in, token_dim), nn.ReLU(),
                                       nn.Linear(token_dim, token_dim), nn.ReLU())
        self.gru = nn.GRU(frame_dim, token_dim, batch_first=True) if frames == "gru" else None

    def frame_summaries(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, N, frame_dim) summaries of the frames of a batch of observations (see class)."""
        valid = obs["mask"] > 0.5  # (B, N, M)
        b, n, m = valid.shape
        # Only the valid tokens are gathered and computed: padding (most slots, and every slot
        # of the frames before an episode's start) costs nothing and cannot reach the output.
        slot = valid.reshape(-1).nonzero().squeeze(1)  # (V,) flat (b, n, m) index
        frame = slot // m  # (V,) flat (b, n) index of each valid token's frame

        def pick(key: str) -> torch.Tensor:
            x = obs[key]
            return x.reshape(b * n * m, *x.shape[3:])[slot]

        classes = pick("classes").long().clamp(0, self.n_classes - 1)
        parts = [self.appearance(pick("features")), pick("boxes"), self.class_emb(classes)]
        if self.v1:
            parts.append(pick("addressed"))
        h = self.token_mlp(torch.cat(parts, dim=-1))  # (V, T)
        t = h.shape[-1]
        total = h.new_zeros(b * n, t).index_add(0, frame, h)
        # ReLU outputs are >= 0, so 0 is a neutral start for the max and the value of a frame
        # without tokens.
        peak = h.new_zeros(b * n, t).scatter_reduce(0, frame[:, None].expand(-1, t), h, "amax")
        count = valid.sum(-1).reshape(b * n, 1).to(h.dtype)
        summary = [total / count.clamp(min=1.0), peak, count / m]
        out = torch.cat(summary, dim=-1).reshape(b, n, -1)
        if self.v1:
            out = torch.cat([out, obs["robot"]], dim=-1)
        return out

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, features_dim) features of a batch of (SB3-preprocessed) observations."""
        frames = self.frame_summaries(observations)
        last = frames[:, -1]
        if self.gru is not None:
            _, state = self.gru(frames)
            return torch.cat([state[-1], last], dim=-1)
        return torch.cat([last, frames.mean(1)], dim=-1)
