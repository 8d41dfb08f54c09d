"""The attention-free ``token_gru`` encoder: padding, token order, frames, training, checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from policies.model.losses import tfvt_loss
from policies.model.tfvt import NEG_LOGIT, TFVT, TFVTConfig, load_checkpoint

N, M, D, K = 4, 6, 16, 10
GRU = TFVTConfig(feature_dim=D, d_model=16, n_heads=2, ffn_dim=32, n_blocks=2, history=N,
                 max_tokens=M, class_emb_dim=4, text_dim=8, action_emb_dim=4,
                 encoder="token_gru")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_model(seed: int = 0) -> TFVT:
    g = np.random.default_rng(0)
    text = g.standard_normal((K + 1, GRU.text_dim)).astype(np.float32)
    torch.manual_seed(seed)
    return TFVT(GRU, text, g.integers(0, 3, K + 1), g.integers(0, 2, K + 1), 3, 2).eval()


def make_obs(b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random windows with random valid slots, empty frames and garbage in the padding."""
    g = np.random.default_rng(seed)
    mask = np.zeros((b, N, M), dtype=bool)
    for i in range(b):
        for t in range(g.integers(0, N), N):
            mask[i, t, g.choice(M, g.integers(0, M + 1), replace=False)] = True
    x1, y1 = g.uniform(0, 0.7, (b, N, M)), g.uniform(0, 0.5, (b, N, M))
    return {"features": torch.from_numpy(g.standard_normal((b, N, M, D)).astype(np.float32)),
            "boxes": torch.from_numpy(np.stack([x1, y1, x1 + 0.2, y1 + 0.4], -1)
                                      .astype(np.float32)),
            "classes": torch.from_numpy(g.integers(1, 3, (b, N, M))),
            "mask": torch.from_numpy(mask.astype(np.int8))}


def run(model, obs, **kw):
    with torch.no_grad():
        return model(obs, **kw)


def close(a, b, atol=1e-5):
    for name in ("trigger_logit", "target_logits", "action_logits", "pooled"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=atol, rtol=0), name


def test_no_attention_blocks_and_the_same_heads():
    model = make_model()
    assert len(model.blocks) == 0 and isinstance(model.frame_gru, torch.nn.GRU)
    out = run(model, make_obs())
    assert out.trigger_logit.shape == (4,) and out.target_logits.shape == (4, M)
    assert out.action_logits.shape == (4, K + 1)
    with pytest.raises(ValueError, match="encoder"):
        TFVTConfig(encoder="lstm")


@pytest.mark.parametrize("trim", ["none", "slots", "pack"])
def test_padding_contents_and_trimming_change_nothing(trim):
    model = make_model()
    obs = make_obs(5, seed=1)
    pad = ~obs["mask"].bool()
    other = {k: v.clone() for k, v in obs.items()}
    other["features"][pad] = float("nan")
    other["boxes"][pad] = 7.0
    other["classes"][pad] = 99
    a = run(model, obs, trim=trim)
    close(a, run(model, other, trim=trim), atol=0.0)
    close(a, run(model, obs, trim="none"))
    valid_latest = obs["mask"][:, -1].bool()
    assert torch.all(a.target_logits[~valid_latest] == NEG_LOGIT)
    assert torch.isfinite(a.target_logits[valid_latest]).all()


def test_token_order_within_a_frame_does_not_matter():
    model = make_model()
    obs = make_obs(3, seed=2)
    perm = torch.randperm(M, generator=torch.Generator().manual_seed(0))
    shuffled = {k: v[:, :, perm] for k, v in obs.items()}
    a, b = run(model, obs), run(model, shuffled)
    for name in ("trigger_logit", "action_logits", "pooled"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-5), name
    assert torch.allclose(a.target_logits[:, perm], b.target_logits, atol=1e-5)


def test_every_frame_reaches_the_decision_in_order():
    model = make_model()
    obs = make_obs(3, seed=3)
    obs["mask"][:] = 1
    base = run(model, obs)
    for t in range(N):
        changed = {k: v.clone() for k, v in obs.items()}
        changed["features"][:, t] += 3.0
        out = run(model, changed)
        assert (out.trigger_logit - base.trigger_logit).abs().max() > 1e-4, t
    # Frames are not a set: swapping two frames changes the scene vector.
    swapped = {k: v[:, [1, 0, 2, 3]] for k, v in obs.items()}
    assert (run(model, swapped).pooled - base.pooled).abs().max() > 1e-4


def test_it_learns_and_round_trips(tmp_path):
    model = make_model().train()
    obs = make_obs(8, seed=4)
    obs["mask"][:, -1, 0] = 1
    obs["classes"][:, -1, 0] = 1
    labels = {"trigger": torch.tensor([1.0, 0.0] * 4), "action": torch.tensor([2, 0] * 4),
              "targets": torch.zeros(8, M)}
    labels["targets"][::2, 0] = 1
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss, _ = tfvt_loss(model(obs), labels)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert math.isfinite(float(loss.detach())) and float(loss.detach()) < 0.2 * first
    model.eval()
    model.save_checkpoint(tmp_path / "m.pt")
    again, _ = load_checkpoint(tmp_path / "m.pt")
    assert again.config.encoder == "token_gru"
    close(run(model, obs), run(again, obs), atol=0.0)
