"""TFVT as an SB3 policy: BC equivalence, the distribution, a PPO smoke run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lobby_sim.actions import EXPRESSIONS, MOTIONS, default_library
from policies.inference import action_groups, decide
from policies.tfvt import TFVT, TFVTConfig

SMALL = {"sensor.feature_dim": 16, "episode.seconds": 10.0}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    lib = default_library()
    cfg = TFVTConfig(feature_dim=16, d_model=32, n_heads=2, ffn_dim=64, n_blocks=2)
    model = TFVT(cfg, lib.text_embeddings, lib.expression_ids, lib.motion_ids,
                 len(EXPRESSIONS), len(MOTIONS))
    with torch.no_grad():  # make it trigger sometimes, so both branches are exercised
        model.trigger_head.bias.fill_(0.3)
    path = tmp_path_factory.mktemp("ck") / "bc.pt"
    model.save_checkpoint(path)
    return path, model


def make_env(n=2):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env("envs:LobbyGreeting-v0", n_envs=n, seed=0, env_kwargs={"overrides": SMALL})


@pytest.mark.parametrize("threshold,temperature", [(0.5, 1.0), (0.45, 0.5)])
def test_greedy_actions_equal_the_bc_model(checkpoint, threshold, temperature):
    from stable_baselines3 import PPO

    from policies.rl import TFVTActorCriticPolicy

    path, bc = checkpoint
    env = make_env()
    model = PPO(TFVTActorCriticPolicy, env, n_steps=16, batch_size=16, seed=0,
                policy_kwargs={"bc_checkpoint": str(path), "trigger_threshold": threshold,
                               "trigger_temperature": temperature})
    obs = env.reset()
    triggered = 0
    for _ in range(30):
        a_pol, _ = model.predict(obs, deterministic=True)
        a_bc = decide(bc, obs, mode="trigger_only", threshold=threshold, target_threshold=0.5,
                      greedy=True, groups=action_groups(len(default_library())))
        np.testing.assert_array_equal(a_pol, a_bc)
        triggered += int((a_pol[:, 0] > 0).sum())
        obs, *_ = env.step(a_pol)
    assert triggered > 0
    env.close()


def test_distribution_log_prob_and_entropy(checkpoint):
    from policies.rl import TFVTDistribution

    _, bc = checkpoint
    rng = np.random.default_rng(0)
    b, n, m, d = 4, 10, 20, 16
    mask = np.zeros((b, n, m), bool)
    mask[:, :, :3] = True
    mask[3, -1] = False  # nobody in the latest frame: NULL is certain
    classes = np.where(mask, 1, 0)
    obs = {"features": torch.tensor(rng.standard_normal((b, n, m, d)), dtype=torch.float32),
           "boxes": torch.tensor(rng.uniform(0, 1, (b, n, m, 4)), dtype=torch.float32),
           "classes": torch.tensor(classes), "mask": torch.tensor(mask)}
    with torch.no_grad():
        dist = TFVTDistribution(bc(obs))
    probs = dist.id_logp.exp()
    torch.testing.assert_close(probs.sum(1), torch.ones(b))
    assert probs[3, 0] == pytest.approx(1.0)
    a = dist.sample()
    assert (a[3] == 0).all()
    assert torch.isfinite(dist.log_prob(a)).all() and torch.isfinite(dist.entropy()).all()
    # Target bits count only when an action is started, and only on valid person slots.
    null = torch.zeros_like(a)
    null_bits = null.clone()
    null_bits[:, 1:4] = 1
    torch.testing.assert_close(dist.log_prob(null), dist.log_prob(null_bits))
    act = a.clone()
    act[:, 0] = 5
    act_pad = act.clone()
    act_pad[:, 10] = 1  # a padding slot
    torch.testing.assert_close(dist.log_prob(act)[:3], dist.log_prob(act_pad)[:3])
    # At operating point H and temperature τ: P(act) = σ((y - logit H) / τ).
    with torch.no_grad():
        out = bc(obs)
        sharp = TFVTDistribution(out, threshold=0.7, temperature=0.25)
    go = 1.0 - sharp.id_logp.exp()[:, 0]
    want = torch.sigmoid((out.trigger_logit - np.log(0.7 / 0.3)) / 0.25)
    torch.testing.assert_close(go[:3], want[:3])
    assert go[3] == pytest.approx(0.0)
    # Greedy action sampling: once triggered, only the greedy decoding's action is possible.
    groups = action_groups(out.action_logits.shape[1])
    with torch.no_grad():
        greedy = TFVTDistribution(out, groups=groups, greedy_action=True)
    best = greedy.mode()[:, 0]
    torch.manual_seed(0)
    for _ in range(5):
        a0 = greedy.sample()[:3, 0]
        assert ((a0 == 0) | (a0 == greedy._greedy_action()[:3])).all()
    probs = greedy.id_logp.exp()
    torch.testing.assert_close(probs.sum(1), torch.ones(b))
    torch.testing.assert_close(probs[:3, 0], dist.id_logp.exp()[:3, 0])  # same trigger
    assert (best[best != 0] == greedy._greedy_action()[best != 0]).all()


def test_bc_anchor_batches_hold_the_positive_share():
    from policies.rl import balanced_pick

    positive = np.zeros(500, bool)
    positive[[7, 90, 300]] = True  # a rollout holds ~1 expert trigger in 100 steps
    pick = balanced_pick(positive, 64, 0.5, np.random.default_rng(0))
    assert len(pick) == 64 and positive[pick].sum() == 32
    assert set(pick[positive[pick]]) <= {7, 90, 300}


def test_ppo_learns_a_few_hundred_steps_and_reloads(checkpoint, tmp_path):
    from stable_baselines3 import PPO

    from policies.rl import BCAnchor, TFVTActorCriticPolicy

    path, _ = checkpoint
    env = make_env()
    model = PPO(TFVTActorCriticPolicy, env, n_steps=32, batch_size=32, n_epochs=2, seed=0,
                learning_rate=1e-3, policy_kwargs={"bc_checkpoint": str(path)})
    before = [p.detach().clone() for p in model.policy.tfvt.parameters()]
    model.learn(256, callback=BCAnchor(0.5, steps=1, batch_size=16))
    assert not model.policy.tfvt.training  # no dropout in PPO's ratios
    changed = any(not torch.equal(a, b) for a, b in zip(before, model.policy.tfvt.parameters()))
    assert changed and model.num_timesteps >= 256
    model.save(tmp_path / "p.zip")
    again = PPO.load(tmp_path / "p.zip", env=env)
    obs = env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0],
                                  again.predict(obs, deterministic=True)[0])
    env.close()
