"""TFVT as an SB3 policy: BC equivalence, the distribution, a PPO smoke run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lobby_sim.actions import EXPRESSIONS, MOTIONS, default_library
from policies.model.action_groups import action_groups
from policies.model.inference import decide
from policies.model.tfvt import TFVT, TFVTConfig

SMALL = {"sensor.feature_dim": 16, "episode.seconds": 10.0}
GROUPS = action_groups(default_library())  # the checkpoint's actions are the shipped library's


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


def random_obs(b: int, persons: int, seed: int, empty_last: tuple[int, ...] = ()):
    """(b, 10, 20) windows of random D-16 tokens: ``persons`` person slots per frame."""
    rng = np.random.default_rng(seed)
    n, m, d = 10, 20, 16
    mask = np.zeros((b, n, m), bool)
    mask[:, :, :persons] = True
    for i in empty_last:
        mask[i, -1] = False
    return {"features": torch.tensor(rng.standard_normal((b, n, m, d)), dtype=torch.float32),
            "boxes": torch.tensor(rng.uniform(0, 1, (b, n, m, 4)), dtype=torch.float32),
            "classes": torch.tensor(np.where(mask, 1, 0)), "mask": torch.tensor(mask)}


def bc_output(bc, b: int, persons: int, seed: int):
    """The BC model's heads on ``random_obs(b, persons, seed)``, without gradients."""
    with torch.no_grad():
        return bc(random_obs(b, persons=persons, seed=seed))


def make_env(n=2):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env("envs:LobbyGreeting-v0", n_envs=n, seed=0, env_kwargs={"overrides": SMALL})


@pytest.mark.parametrize("threshold,temperature", [(0.5, 1.0), (0.45, 0.5)])
def test_greedy_actions_equal_the_bc_model(checkpoint, threshold, temperature):
    from stable_baselines3 import PPO

    from policies.train.ppo_policy import TFVTActorCriticPolicy

    path, bc = checkpoint
    env = make_env()
    model = PPO(TFVTActorCriticPolicy, env, n_steps=16, batch_size=16, seed=0,
                policy_kwargs={"bc_checkpoint": str(path), "trigger_threshold": threshold,
                               "trigger_temperature": temperature, "groups": GROUPS})
    obs = env.reset()
    triggered = 0
    for _ in range(30):
        a_pol, _ = model.predict(obs, deterministic=True)
        a_bc = decide(bc, obs, mode="trigger_only", threshold=threshold, target_threshold=0.5,
                      greedy=True, groups=GROUPS)
        np.testing.assert_array_equal(a_pol, a_bc)
        triggered += int((a_pol[:, 0] > 0).sum())
        obs, *_ = env.step(a_pol)
    assert triggered > 0
    env.close()


def test_distribution_log_prob_and_entropy(checkpoint):
    from policies.train.ppo_policy import TFVTDistribution

    _, bc = checkpoint
    b = 4
    obs = random_obs(b, persons=3, seed=0, empty_last=(3,))  # 3: nobody, so NULL is certain
    with torch.no_grad():
        dist = TFVTDistribution(bc(obs))
    probs = dist.choice_logp.exp()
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
    go = 1.0 - sharp.choice_logp.exp()[:, 0]
    want = torch.sigmoid((out.trigger_logit - np.log(0.7 / 0.3)) / 0.25)
    torch.testing.assert_close(go[:3], want[:3])
    assert go[3] == pytest.approx(0.0)
    # Greedy action sampling: once triggered, only the greedy decoding's action is possible.
    groups = GROUPS
    with torch.no_grad():
        greedy = TFVTDistribution(out, groups=groups, action_sampling="greedy")
    best = greedy.mode()[:, 0]
    torch.manual_seed(0)
    for _ in range(5):
        a0 = greedy.sample()[:3, 0]
        assert ((a0 == 0) | (a0 == greedy._greedy_action()[:3])).all()
    probs = greedy.choice_logp.exp()
    torch.testing.assert_close(probs.sum(1), torch.ones(b))
    torch.testing.assert_close(probs[:3, 0], dist.choice_logp.exp()[:3, 0])  # same trigger
    assert (best[best != 0] == greedy._greedy_action()[best != 0]).all()


def test_category_sampling_is_a_distribution_over_categories(checkpoint):
    from policies.model.action_groups import category_mass, greedy_in_category
    from policies.train.ppo_policy import TFVTDistribution

    _, bc = checkpoint
    b = 3
    out = bc_output(bc, b, persons=2, seed=1)
    groups = GROUPS
    with torch.no_grad():
        dist = TFVTDistribution(out, threshold=0.4, groups=groups, action_sampling="category")
        soft = TFVTDistribution(out, threshold=0.4)
    probs = dist.choice_logp.exp()  # (B, 1 + 9): NULL, then the 9 categories
    assert probs.shape == (b, 10)
    torch.testing.assert_close(probs.sum(1), torch.ones(b))
    torch.testing.assert_close(probs[:, 0], soft.choice_logp.exp()[:, 0])  # same trigger
    # A category's probability is ŷ times its softmax mass, i.e. the sum of the softmax
    # policy's probabilities over the category's actions.
    cats = groups.category[1:]
    by_cat = torch.zeros(b, 9).index_add_(1, cats, soft.choice_logp.exp()[:, 1:])
    torch.testing.assert_close(probs[:, 1:], by_cat, rtol=1e-4, atol=1e-6)
    # Samples are NULL or the greedy action of their category, and log_prob reads the category.
    torch.manual_seed(0)
    no_null = out.action_logits.clone()
    no_null[:, 0] = -torch.inf
    for _ in range(10):
        a = dist.sample()
        a0 = a[:, 0]
        cat = groups.category[a0]
        want = greedy_in_category(no_null, groups, cat)
        assert ((a0 == 0) | (a0 == want)).all()
        lp = dist.log_prob(a) - dist.log_prob(torch.cat([a[:, :1], 0 * a[:, 1:]], 1))
        choice = torch.where(a0 == 0, 0, cat + 1)
        want_lp = dist.choice_logp.gather(1, choice[:, None]).squeeze(1)
        got = dist.log_prob(torch.cat([a[:, :1], 0 * a[:, 1:]], 1))
        bits0 = -torch.nn.functional.softplus(out.target_logits) * out.target_mask
        torch.testing.assert_close(got, want_lp + (a0 != 0) * bits0.sum(1))
        assert torch.isfinite(lp).all()
    # The mode is the greedy decoding: the category with the most mass.
    mode = dist.mode()[:, 0]
    best_cat = category_mass(no_null, groups)[:, :-1].argmax(1)
    triggered = mode != 0
    assert (groups.category[mode[triggered]] == best_cat[triggered]).all()
    assert torch.isfinite(dist.entropy()).all()


def test_action_temperature_sharpens_sampling_around_an_unchanged_mode(checkpoint):
    from policies.train.ppo_policy import TFVTDistribution

    _, bc = checkpoint
    b = 4
    out = bc_output(bc, b, persons=3, seed=2)
    args = (0.4, 1.0, GROUPS, "category")
    plain, sharp = (TFVTDistribution(out, *args, action_temperature=t) for t in (1.0, 0.3))
    torch.testing.assert_close(sharp.mode(), plain.mode())  # the deployed policy is the same
    p, q = plain.choice_logp.exp(), sharp.choice_logp.exp()
    torch.testing.assert_close(q.sum(1), torch.ones(b))
    torch.testing.assert_close(q[:, 0], p[:, 0])  # the trigger is the trigger temperature's
    # Once triggered, category c has probability mass_c^(1/T) / sum_k mass_k^(1/T).
    go = p[:, 1:] / p[:, 1:].sum(1, keepdim=True)
    want = go ** (1 / 0.3) / (go ** (1 / 0.3)).sum(1, keepdim=True)
    torch.testing.assert_close(q[:, 1:] / q[:, 1:].sum(1, keepdim=True), want,
                               rtol=1e-4, atol=1e-6)
    best = go.argmax(1)
    assert (want.gather(1, best[:, None]) > go.gather(1, best[:, None])).all()
    # Each target bit keeps its mode and samples closer to it.
    pb, qb = torch.sigmoid(plain.target_logits), torch.sigmoid(sharp.target_logits)
    valid = out.target_mask
    assert ((pb[valid] >= 0.5) == (qb[valid] >= 0.5)).all()
    assert ((qb[valid] - 0.5).abs() >= (pb[valid] - 0.5).abs()).all()
    assert (sharp.entropy() < plain.entropy()).all()
    with pytest.raises(ValueError, match="action_temperature"):
        TFVTDistribution(out, *args, action_temperature=0.0)


def test_heads_only_policy_keeps_the_transformer_and_critic_off_the_trunk(checkpoint):
    from stable_baselines3 import PPO

    from policies.train.ppo_policy import SAMPLE_KEY, IndexedRolloutBuffer, TFVTActorCriticPolicy

    path, bc = checkpoint
    env = make_env(1)
    model = PPO(TFVTActorCriticPolicy, env, n_steps=64, batch_size=32, n_epochs=2, seed=0,
                learning_rate=1e-3, device="cpu", rollout_buffer_class=IndexedRolloutBuffer,
                policy_kwargs={"bc_checkpoint": str(path), "trainable": "heads",
                               "action_sampling": "category", "trigger_threshold": 0.45,
                               "groups": GROUPS})
    before = {k: v.clone() for k, v in model.policy.tfvt.state_dict().items()}
    model.learn(128)
    after = model.policy.tfvt.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved, "the heads should learn"
    assert all(k.split(".")[0] in ("trigger_head", "target_head", "action_ffn",
                                   "expression_emb", "motion_emb", "null_action")
               for k in moved), moved
    # The update's encodings come from the per-row cache (computed once per rollout): the same
    # values, log-probs and entropies as encoding the minibatch afresh.
    policy = model.policy
    batch = next(model.rollout_buffer.get(16))
    assert SAMPLE_KEY in batch.observations
    plain = {k: v for k, v in batch.observations.items() if k != SAMPLE_KEY}
    with torch.no_grad():
        fresh = policy.evaluate_actions(plain, batch.actions)
        for _ in range(2):  # the second call reads the cache only
            cached = policy.evaluate_actions(batch.observations, batch.actions)
            for a, b in zip(fresh, cached):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    # The critic's gradient stops at o: a value loss moves no TFVT weight.
    policy.optimizer.zero_grad()
    # After an update the buffer is flattened to (steps x envs, ...).
    obs = {k: torch.as_tensor(v[:8]) for k, v in model.rollout_buffer.observations.items()}
    policy.predict_values(obs).pow(2).sum().backward()
    assert all(p.grad is None or not p.grad.any() for p in policy.tfvt.parameters())
    assert any(p.grad is not None and p.grad.any() for p in policy.value_head.parameters())
    env.close()


def _heads_ppo(path, env, attach: bool):
    from stable_baselines3 import PPO

    from policies.train.ppo_policy import (
        IndexedRolloutBuffer,
        TFVTActorCriticPolicy,
        attach_encoder,
    )

    model = PPO(TFVTActorCriticPolicy, env, n_steps=32, batch_size=16, n_epochs=2, seed=0,
                learning_rate=1e-3, device="cpu", rollout_buffer_class=IndexedRolloutBuffer,
                policy_kwargs={"bc_checkpoint": str(path), "trainable": "heads",
                               "action_sampling": "category", "trigger_threshold": 0.45,
                               "groups": GROUPS})
    if attach:
        attach_encoder(model)
    return model


def test_heads_only_update_reuses_the_encodings_collected_with_the_rollout(checkpoint):
    from policies.train.ppo_policy import ENCODING_KEYS, SAMPLE_KEY

    path, _ = checkpoint
    models = {}
    for attach in (True, False):  # each made (seeded) and run in turn
        models[attach] = _heads_ppo(path, make_env(2), attach)
        models[attach].learn(64)
    kept, fresh = models[True], models[False]
    assert kept.rollout_buffer.encoder is kept.policy and fresh.rollout_buffer.encoder is None
    buf = kept.rollout_buffer
    assert buf._encoded()
    # The minibatches carry the rows' encodings instead of their observations, and the policy
    # scores them as it scores the observations themselves.
    batch = next(buf.get(16))
    assert set(batch.observations) == {*ENCODING_KEYS, SAMPLE_KEY}
    steps = buf.buffer_size
    rows = batch.observations[SAMPLE_KEY][:, 1].numpy()
    raw = {k: torch.as_tensor(v[rows % steps, rows // steps])  # (steps, envs) layout kept
           for k, v in buf.observations.items()}
    with torch.no_grad():
        for a, b in zip(kept.policy.evaluate_actions(raw, batch.actions),
                        kept.policy.evaluate_actions(batch.observations, batch.actions)):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    # The same algorithm: the same rollouts and updates as encoding each row in the update.
    for (name, a), (_, b) in zip(kept.policy.state_dict().items(),
                                 fresh.policy.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=name)
    np.testing.assert_array_equal(kept.rollout_buffer.actions, fresh.rollout_buffer.actions)


def test_only_a_fixed_transformer_links_the_buffer_to_the_policy(checkpoint):
    from stable_baselines3 import PPO

    from policies.train.ppo_policy import (
        IndexedRolloutBuffer,
        TFVTActorCriticPolicy,
        attach_encoder,
    )

    path, _ = checkpoint
    model = PPO(TFVTActorCriticPolicy, make_env(1), n_steps=16, batch_size=16, seed=0,
                device="cpu", rollout_buffer_class=IndexedRolloutBuffer,
                policy_kwargs={"bc_checkpoint": str(path), "trainable": "all"})
    attach_encoder(model)
    assert model.rollout_buffer.encoder is None
    model.learn(16)  # every weight learns: the update encodes the observations itself
    assert not model.rollout_buffer._encoded()


def test_bc_anchor_batches_hold_the_positive_share():
    from policies.train.ppo_callbacks import balanced_pick

    positive = np.zeros(500, bool)
    positive[[7, 90, 300]] = True  # a rollout holds ~1 expert trigger in 100 steps
    pick = balanced_pick(positive, 64, 0.5, np.random.default_rng(0))
    assert len(pick) == 64 and positive[pick].sum() == 32
    assert set(pick[positive[pick]]) <= {7, 90, 300}


def test_ppo_learns_a_few_hundred_steps_and_reloads(checkpoint, tmp_path):
    from stable_baselines3 import PPO

    from policies.train.ppo_callbacks import BCAnchor
    from policies.train.ppo_policy import TFVTActorCriticPolicy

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


def test_finetune_writes_a_run_and_resumes(tiny_bc_run, tmp_path):
    import json

    from policies.train.finetune import finetune
    from policies.train.validation import operating_threshold

    out = tmp_path / "ft"
    m = finetune(tiny_bc_run, "a_lobby", 64, 1, out, overrides=SMALL, n_steps=32, batch_size=32,
                 checkpoint_every=32, keep_checkpoints=1, progress=False)
    assert m["steps"] == 64 and m["ppo"]["trainable"] == "heads"
    # Saved at 32 and 64 steps; only the newest stays, and no temporary file is left.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["ppo_64_steps.zip"]
    assert m["ppo"]["action_sampling"] == "category"
    assert m["trigger_threshold"] == operating_threshold(tiny_bc_run, "a_lobby")
    assert m["action_library"]["sha256"] == default_library().sha256
    for name in ("policy.zip", "tfvt_finetuned.pt", "progress.csv", "manifest.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "manifest.json").read_text())["steps"] == 64
    # Only the heads moved.
    before = TFVT.from_checkpoint(tiny_bc_run / "best.pt").state_dict()
    after = TFVT.from_checkpoint(out / "tfvt_finetuned.pt").state_dict()
    assert torch.equal(before["blocks.0.qkv.weight"], after["blocks.0.qkv.weight"])
    assert not torch.equal(before["trigger_head.weight"], after["trigger_head.weight"])
    # --resume continues from the latest checkpoint up to the new total.
    m2 = finetune(tiny_bc_run, "a_lobby", 96, 1, out, overrides=SMALL, n_steps=32, batch_size=32,
                  checkpoint_every=32, progress=False, resume=True)
    assert m2["steps"] == 96
    # The default keeps the two newest.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "ppo_64_steps.zip", "ppo_96_steps.zip"]


def test_finetune_refuses_a_checkpoint_without_its_run(checkpoint, tmp_path):
    from policies.train.finetune import finetune
    from policies.train.run_manifest import RunError

    path, _ = checkpoint
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "best.pt").write_bytes(path.read_bytes())
    # No manifest: no validation threshold and no action library to act with (not 0.5).
    with pytest.raises(RunError, match=r"bare/manifest.json: not found"):
        finetune(bare, "a_lobby", 32, 1, tmp_path / "ft", overrides=SMALL, progress=False)


def test_policy_zip_loads_after_the_bc_run_and_the_run_moved(tiny_bc_run, tmp_path, monkeypatch):
    import shutil

    from stable_baselines3 import PPO

    from policies.train.finetune import finetune, make_vec

    bc = tmp_path / "bc"
    shutil.copytree(tiny_bc_run, bc)
    out = tmp_path / "ft"
    m = finetune(bc, "a_lobby", 32, 1, out, overrides=SMALL, n_steps=32, batch_size=32,
                 checkpoint_every=32, progress=False, action_temperature=0.5)
    assert m["ppo"]["action_temperature"] == 0.5
    vec = make_vec("a_lobby", 1, 0, SMALL)
    obs = vec.reset()
    want = PPO.load(out / "policy.zip", device="cpu").predict(obs, deterministic=True)[0]
    shutil.rmtree(bc)
    moved = tmp_path / "elsewhere" / "ft"
    shutil.move(out, moved)
    (moved / "bc_init.pt").unlink()
    monkeypatch.chdir(tmp_path / "elsewhere")
    for zip_path in (moved / "policy.zip", next((moved / "checkpoints").glob("*.zip"))):
        again = PPO.load(zip_path, device="cpu")
        assert again.policy.groups is not None  # its categories travel with it
        assert again.policy.action_temperature == 0.5  # and how it samples
    again = PPO.load(moved / "policy.zip", env=vec, device="cpu")
    np.testing.assert_array_equal(again.predict(obs, deterministic=True)[0], want)
    vec.close()


def test_finetune_logs_to_tensorboard_as_well_as_csv(tiny_bc_run, tmp_path):
    import csv

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from policies.train.finetune import finetune

    out = tmp_path / "ft_tb"
    m = finetune(tiny_bc_run, "a_lobby", 64, 1, out, overrides=SMALL, n_steps=32, batch_size=32,
                 checkpoint_every=64, progress=False, tensorboard=True)
    assert m["tensorboard"] == "tensorboard"
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    # The same keys reach both loggers, once per update (two rollouts of 32 steps).
    assert {"train/value_loss", "train/approx_kl", "train/explained_variance"} <= tags
    assert tags <= set(rows[0])  # nothing TensorBoard has that the CSV lacks
    steps = [e.step for e in events.Scalars("train/value_loss")]
    assert steps == [int(r["time/total_timesteps"]) for r in rows
                     if r.get("train/value_loss", "") != ""]


def test_online_validation_keeps_the_best_policy_and_logs_what_rollouts_did(tiny_bc_run,
                                                                            tmp_path, capsys):
    import csv
    import json
    import re

    from stable_baselines3 import PPO

    from envs.vector import LobbyVectorEnv
    from policies.train.finetune import finetune
    from policies.train.online_validation import VALIDATION_SEED, late_drop, score_episodes

    out = tmp_path / "ft_val"
    m = finetune(tiny_bc_run, "a_lobby", 96, 1, out, overrides=SMALL, n_steps=32,
                 batch_size=32, checkpoint_every=96, progress=True, val_every=32,
                 val_episodes=2)
    saved = json.loads((out / "validation.json").read_text())
    history, refs = saved["evaluations"], saved["references"]
    assert set(refs) == {"expert", "reactive"} and (out / "validation.png").is_file()
    # At the start (the BC policy), after each of the 3 updates (the last at the end).
    assert [h["steps"] for h in history] == [0, 32, 64, 96]
    # Each evaluation is also one line on stderr, beside the progress bar.
    said = re.findall(r"validation at (\d+) env-steps: reward (-?\d+\.\d\d)",
                      capsys.readouterr().err)
    assert said == [(str(h["steps"]), f"{h['reward']:.2f}") for h in history]
    best = max(history, key=lambda h: h["reward"])
    assert m["validation"]["best_reward"] == best["reward"]
    assert m["validation"]["best_steps"] == best["steps"]
    assert m["validation"]["first_seed"] == VALIDATION_SEED
    assert m["validation"]["late_drop"] == late_drop(history)
    assert all(h["reward_ci95"] > 0 for h in history)  # 2 episodes: a spread is known
    # The run's model is the selected one; the last is kept beside it.
    best_tfvt = TFVT.from_checkpoint(out / "tfvt_finetuned.pt").state_dict()
    best_ppo = PPO.load(out / "best_val.zip", device="cpu").policy.tfvt.state_dict()
    assert all(torch.equal(best_tfvt[k], best_ppo[k]) for k in best_tfvt)
    assert (out / "tfvt_last.pt").is_file()
    # best_val.zip is the policy that scored best: scoring it again gives its reward.
    model = PPO.load(out / "best_val.zip", device="cpu")
    vec = LobbyVectorEnv(2, copy=False, overrides=SMALL)
    again = score_episodes(vec, lambda o, i: model.predict(o, deterministic=True)[0],
                           VALIDATION_SEED)
    assert again["reward"] == pytest.approx(best["reward"])
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    keys = set(rows[0])
    assert {"val/reward", "val/success", "val/annoyance", "rollout/trigger_rate",
            "rollout/category_greet", "val_ref/expert_reward"} <= keys
    rates = [float(r["rollout/trigger_rate"]) for r in rows if r["rollout/trigger_rate"]]
    assert rates and all(0.0 <= x <= 1.0 for x in rates)


def test_late_drop_compares_the_late_lowest_with_the_best_within_its_noise():
    from policies.train.online_validation import late_drop

    def ev(steps, reward, ci=0.3, **extra):
        return {"steps": steps, "reward": reward, "reward_ci95": ci, **extra}

    history = [ev(0, 1.0), ev(100, 1.5, ci=0.4), ev(200, 1.2), ev(300, 1.0), ev(400, 1.3)]
    d = late_drop(history)
    # The last half is steps >= 200; the best (1.5 at 100) lies before it and still counts.
    assert (d["best_steps"], d["lowest_late_steps"]) == (100, 300)
    assert d["drop"] == pytest.approx(0.5) and d["half_width"] == 0.4 and not d["held"]
    assert late_drop(history, half_width=0.6)["held"]
    # An evaluation a resume abandoned is not part of the run's curve.
    assert late_drop([*history[:3], ev(300, 1.0, abandoned=True), ev(400, 1.3)])["held"]
    with pytest.raises(ValueError, match="late_drop"):
        late_drop([])


def test_the_reference_policies_score_as_expected_on_validation_episodes():
    from envs.vector import LobbyVectorEnv
    from policies.train.online_validation import (
        VALIDATION_SEED,
        reference_policies,
        score_episodes,
    )

    vec = LobbyVectorEnv(2, copy=False, overrides={**SMALL, "episode.seconds": 30.0})
    scores = {name: score_episodes(vec, act, VALIDATION_SEED)
              for name, act in reference_policies(vec, VALIDATION_SEED).items()}
    # The expert greets receptive visitors; the reactive policy only answers a wake word.
    assert scores["expert"]["success"] > scores["reactive"]["success"]
    assert scores["expert"]["trigger_rate"] > 0
    assert scores["expert"]["reward"] > scores["reactive"]["reward"]
    again = score_episodes(vec, reference_policies(vec, VALIDATION_SEED)["expert"],
                           VALIDATION_SEED)
    assert again == scores["expert"]  # seeded: the same episodes, the same scores


def test_kl_to_the_bc_policy_is_zero_at_the_start_and_its_gradient_pulls_back(checkpoint):
    from stable_baselines3 import PPO

    from policies.train.ppo_policy import (
        TRAINABLE,
        TFVTActorCriticPolicy,
        TFVTDistribution,
        kl_divergence,
    )

    path, bc = checkpoint
    env = make_env(1)
    kwargs = {"bc_checkpoint": str(path), "trainable": "heads", "action_sampling": "category",
              "trigger_threshold": 0.45, "groups": GROUPS}
    policy = PPO(TFVTActorCriticPolicy, env, n_steps=32, batch_size=32, seed=0, device="cpu",
                 policy_kwargs=kwargs).policy
    env.close()
    reference = TFVT.from_checkpoint(path).eval()
    obs = random_obs(6, persons=3, seed=1, empty_last=(5,))
    with torch.no_grad():
        assert policy.kl_to(reference, obs).abs().max() < 1e-5
        # The choice part is the categorical KL of the choice distributions.
        out, ref = bc(obs), reference(obs)
        out.trigger_logit.add_(1.5)
        p, q = (TFVTDistribution(o, 0.45, 1.0, GROUPS, "category") for o in (out, ref))
        want = torch.distributions.kl_divergence(
            torch.distributions.Categorical(logits=p.choice_logp),
            torch.distributions.Categorical(logits=q.choice_logp))
        kl = kl_divergence(p, q)
        assert (kl >= want - 1e-6).all() and kl[5] == pytest.approx(0.0, abs=1e-6)
        same_bits = TFVTDistribution(ref._replace(trigger_logit=out.trigger_logit), 0.45, 1.0,
                                     GROUPS, "category")
        torch.testing.assert_close(kl_divergence(same_bits, q), want)
        # A policy drifted to silence: its trigger head's bias pushed far down.
        policy.tfvt.trigger_head.bias.sub_(4.0)
        drifted = float(policy.kl_to(reference, obs).mean())
    assert drifted > 0.05
    opt = torch.optim.Adam([q for q in policy.parameters() if q.requires_grad], lr=0.05)
    for _ in range(40):
        opt.zero_grad()
        policy.kl_to(reference, obs).mean().backward()
        opt.step()
    with torch.no_grad():
        assert float(policy.kl_to(reference, obs).mean()) < 0.2 * drifted
    heads, ref_state = TRAINABLE["heads"], reference.state_dict()
    trunk = {k: v for k, v in policy.tfvt.state_dict().items() if k.split(".")[0] not in heads}
    assert trunk and all(torch.equal(v, ref_state[k]) for k, v in trunk.items())  # never moved


def test_adaptive_kl_coefficient_follows_ppos_rule():
    from policies.train.ppo_callbacks import KLAnchor, adapted_kl_coef

    assert adapted_kl_coef(0.1, 0.031, 0.02) == pytest.approx(0.2)
    assert adapted_kl_coef(0.1, 0.012, 0.02) == pytest.approx(0.05)
    assert adapted_kl_coef(0.1, 0.02, 0.02) == pytest.approx(0.1)
    # The floor stops the halving, not the doubling.
    assert adapted_kl_coef(0.01, 0.0, 0.02, floor=0.008) == pytest.approx(0.008)
    assert adapted_kl_coef(0.008, 0.0, 0.02, floor=0.008) == pytest.approx(0.008)
    assert adapted_kl_coef(0.008, 0.05, 0.02, floor=0.008) == pytest.approx(0.016)
    with pytest.raises(ValueError, match="kl_coef_min"):
        KLAnchor(0.1, "bc.pt", target=0.02, min_coef=0.2)
    with pytest.raises(ValueError, match="kl_target"):
        KLAnchor(0.1, "bc.pt", target=0.0)
    with pytest.raises(ValueError, match="kl_coef"):
        KLAnchor(-1.0, "bc.pt")


def test_finetune_with_a_kl_penalty_logs_it_and_records_the_coefficient(tiny_bc_run, tmp_path):
    import csv

    from policies.train.finetune import finetune

    out = tmp_path / "ft_kl"
    m = finetune(tiny_bc_run, "a_lobby", 64, 1, out, overrides=SMALL, n_steps=32,
                 batch_size=32, checkpoint_every=64, progress=False, bc_coef=0.0,
                 kl_coef=0.5, kl_target=1e-9)
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    kls = [float(r["train/kl_to_bc"]) for r in rows if r.get("train/kl_to_bc")]
    coefs = [float(r["train/kl_coef"]) for r in rows if r.get("train/kl_coef")]
    assert len(kls) == 2 and kls[0] == pytest.approx(0.0, abs=1e-6)  # rollout 1: still BC
    assert kls[1] > 0.0  # after a PPO update the policy has moved
    # KL 0 < target / 1.5 halves the coefficient; then KL > 1.5 x target doubles it.
    assert coefs == [pytest.approx(0.5), pytest.approx(0.25)]
    assert m["ppo"]["kl_coef"] == 0.5 and m["ppo"]["kl_coef_final"] == pytest.approx(0.5)


def test_a_resumed_finetune_continues_its_progress_log_and_kl_coefficient(tiny_bc_run, tmp_path):
    import csv
    import json

    from policies.train.finetune import finetune

    out = tmp_path / "ft_resume"
    kwargs = dict(overrides=SMALL, n_steps=32, batch_size=32, checkpoint_every=32,
                  progress=False, bc_coef=0.0, kl_coef=0.5, kl_target=1e-9)
    finetune(tiny_bc_run, "a_lobby", 64, 1, out, **kwargs)
    # Rollout 1: KL 0 halves 0.5; rollout 2: KL > 1.5 x target doubles it back.
    assert json.loads((out / "kl_coef.json").read_text())["history"] == [[32, 0.25], [64, 0.5]]
    m = finetune(tiny_bc_run, "a_lobby", 128, 1, out, resume=True, **kwargs)
    with open(out / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    # The rows before the resume are kept, in order, with the new ones after them.
    assert [int(r["time/total_timesteps"]) for r in rows] == [32, 64, 96, 128]
    coefs = [float(r["train/kl_coef"]) for r in rows]
    # Resumed from the 64-step checkpoint (saved before rollout 2's update and adaptation):
    # rollout 3 runs at the coefficient rollout 2 ran at, not at --kl-coef's 0.5.
    assert coefs[:2] == [pytest.approx(0.5), pytest.approx(0.25)]
    assert coefs[2] == pytest.approx(0.25)
    assert m["steps"] == 128


def test_a_kl_floor_given_on_resume_lifts_a_coefficient_halved_below_it(tiny_bc_run, tmp_path):
    import json

    from policies.train.ppo_callbacks import KLAnchor

    state = tmp_path / "kl_coef.json"
    state.write_text(json.dumps({"history": [[32, 0.05], [64, 1e-9], [96, 5e-10]]}))
    for floor, expected in ((0.0, 1e-9), (0.01, 0.01)):
        anchor = KLAnchor(0.1, tiny_bc_run / "best.pt", target=0.05, state=state,
                          min_coef=floor)
        anchor.num_timesteps = 96  # resumed from the 96-step checkpoint: its entry is redone
        anchor._on_training_start()
        assert anchor.coef == pytest.approx(expected)
        assert anchor.history == [[32, 0.05], [64, 1e-9]]


def test_continued_csv_keeps_rows_up_to_the_checkpoint_and_refuses_a_foreign_file(tmp_path):
    from policies.train.progress_csv import ContinuedCSV, rows_until

    text = 'a,time/total_timesteps,b\n1,32,"x,y"\n2,64,\n3,96,z\n'
    assert rows_until(text, 64) == (["a", "time/total_timesteps", "b"],
                                    ['1,32,"x,y"', "2,64,"])
    assert rows_until("", 64) == ([], [])
    with pytest.raises(ValueError, match="progress.csv: expected a 'time/total_timesteps'"):
        rows_until("a,b\n1,2\n", 64)
    path = tmp_path / "progress.csv"
    path.write_text(text)
    log = ContinuedCSV(path, 64)
    # A new key widens the kept rows, as SB3's own writer does.
    log.write({"a": 4, "time/total_timesteps": 128, "b": "w", "c": 0.5}, {}, 128)
    log.close()
    lines = path.read_text().splitlines()
    assert lines[0] == "a,time/total_timesteps,b,c"
    assert lines[1:] == ['1,32,"x,y",', "2,64,,", '4,128,"w",0.5']
    ContinuedCSV(path, 0).close()  # a fresh run starts the log afresh
    assert path.read_text() == ""


def test_a_validation_line_says_the_scores_the_best_and_the_expert():
    from policies.train.online_validation import report_line

    line = report_line({"steps": 65536, "reward": 0.984, "success": 0.541, "annoyance": 0.0641},
                       {"steps": 0, "reward": 1.131}, {"reward": 2.302})
    assert line == ("validation at 65,536 env-steps: reward 0.98, success 54%, annoyance 6.4% "
                    "(best 1.13 at 0; expert 2.30)")


def test_online_validation_resumed_from_an_earlier_checkpoint_abandons_the_later_evaluations(
        tmp_path):
    import json

    from policies.train.online_validation import HISTORY_FILE, OnlineValidation, lineage_of

    refs = {"expert": {"reward": 2.0, "success": 0.8, "annoyance": 0.0},
            "reactive": {"reward": 0.1, "success": 0.3, "annoyance": 0.0}}
    evaluations = [{"steps": s, "reward": r, "success": 0.5, "annoyance": 0.05,
                    "trigger_rate": 0.01} for s, r in ((0, 1.0), (32, 1.5), (64, 1.2), (96, 2.0))]
    (tmp_path / HISTORY_FILE).write_text(json.dumps(
        {"first_seed": 600_000, "episodes": 2, "references": refs, "evaluations": evaluations}))
    val = OnlineValidation(tmp_path, every=32, episodes=2, env_kwargs={})
    val.num_timesteps = 64  # what SB3 sets from the checkpoint the run resumes from
    val._on_training_start()
    # SB3 saved the 64-step checkpoint before that rollout's update, and the 64-step evaluation
    # scored the updated policy: it and the 96-step one are candidates, not the lineage.
    assert [h["steps"] for h in lineage_of(val.history)] == [0, 32]
    assert val.history[2:] == [{**e, "abandoned": True} for e in evaluations[2:]]
    assert val.best == 2.0  # best_val.zip may be that policy: still the best validated one
    assert val._next == 64  # the checkpoint's own policy is scored first
    # A run resumed from its last checkpoint abandons nothing.
    fresh = OnlineValidation(tmp_path / "other", every=32, episodes=2, env_kwargs={})
    fresh.num_timesteps = 0
    fresh._on_training_start()
    assert fresh.history == [] and fresh._next == 0
