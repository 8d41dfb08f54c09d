"""TFVT as an SB3 policy: BC equivalence, the distribution, a PPO smoke run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lobby_sim.actions import EXPRESSIONS, MOTIONS, default_library
from policies.inference import decide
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


def test_greedy_actions_equal_the_bc_model(checkpoint):
    from stable_baselines3 import PPO

    from policies.rl import TFVTActorCriticPolicy

    path, bc = checkpoint
    env = make_env()
    model = PPO(TFVTActorCriticPolicy, env, n_steps=16, batch_size=16, seed=0,
                policy_kwargs={"bc_checkpoint": str(path)})
    obs = env.reset()
    triggered = 0
    for _ in range(30):
        a_pol, _ = model.predict(obs, deterministic=True)
        a_bc = decide(bc, obs, mode="trigger_only", threshold=0.5, target_threshold=0.5,
                      greedy=True)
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


def test_ppo_learns_a_few_hundred_steps_and_reloads(checkpoint, tmp_path):
    from stable_baselines3 import PPO

    from policies.rl import BCAnchor, TFVTActorCriticPolicy

    path, _ = checkpoint
    env = make_env()
    model = PPO(TFVTActorCriticPolicy, env, n_steps=32, batch_size=32, n_epochs=2, seed=0,
                learning_rate=1e-3, policy_kwargs={"bc_checkpoint": str(path)})
    before = [p.detach().clone() for p in model.policy.tfvt.parameters()]
    model.learn(256, callback=BCAnchor(0.5, steps=1, batch_size=16))
    changed = any(not torch.equal(a, b) for a, b in zip(before, model.policy.tfvt.parameters()))
    assert changed and model.num_timesteps >= 256
    model.save(tmp_path / "p.zip")
    again = PPO.load(tmp_path / "p.zip", env=env)
    obs = env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0],
                                  again.predict(obs, deterministic=True)[0])
    env.close()
