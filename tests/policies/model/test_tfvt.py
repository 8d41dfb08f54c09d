from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
from torch import nn

from policies.model.inference import decide, run_model, to_batch
from policies.model.losses import label_counts, loss_counts, tfvt_loss
from policies.model.packing import attention_masks, build_layout
from policies.model.tfvt import (
    NEG_LOGIT,
    PRESETS,
    TFVT,
    TFVTConfig,
    TFVTOutput,
    box_sin_embedding,
    load_checkpoint,
)

N, M, D, K = 4, 6, 16, 10
TINY = TFVTConfig(feature_dim=D, d_model=16, n_heads=2, ffn_dim=32, n_blocks=2, history=N,
                  max_tokens=M, class_emb_dim=4, text_dim=8, action_emb_dim=4)
MODES = ("none", "slots", "pack")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def action_table(k: int = K, seed: int = 0):
    g = np.random.default_rng(seed)
    text = g.standard_normal((k + 1, TINY.text_dim)).astype(np.float32)
    text[0] = 0
    return text, g.integers(0, 3, k + 1), g.integers(0, 2, k + 1), 3, 2


def make_model(cfg: TFVTConfig = TINY, seed: int = 0) -> TFVT:
    torch.manual_seed(seed)
    return TFVT(cfg, *action_table()).eval()


def make_obs(b: int = 3, seed: int = 0, garbage: bool = True, lowest: bool = False):
    """Random windows; valid tokens in random slots (or the lowest ones), some empty frames."""
    g = np.random.default_rng(seed)
    mask = np.zeros((b, N, M), dtype=bool)
    for i in range(b):
        start = g.integers(0, N)  # frames before `start` are before the episode: all padding
        for t in range(start, N):
            c = g.integers(0, M + 1)
            slots = np.arange(c) if lowest else g.choice(M, c, replace=False)
            mask[i, t, slots] = True
    feats = g.standard_normal((b, N, M, D)).astype(np.float32)
    x1, y1 = g.uniform(0, 0.7, (b, N, M)), g.uniform(0, 0.5, (b, N, M))
    boxes = np.stack([x1, y1, x1 + 0.2, y1 + 0.4], -1).astype(np.float32)
    classes = g.integers(1, 7, (b, N, M))
    if not garbage:
        feats[~mask], boxes[~mask], classes[~mask] = 0, 0, 0
    return {"features": torch.from_numpy(feats), "boxes": torch.from_numpy(boxes),
            "classes": torch.from_numpy(classes), "mask": torch.from_numpy(mask.astype(np.int8))}


def run(model, obs, **kw) -> TFVTOutput:
    with torch.no_grad():
        return model(obs, **kw)


def assert_outputs_close(a: TFVTOutput, b: TFVTOutput, atol: float = 1e-5) -> None:
    for name in ("trigger_logit", "target_logits", "action_logits", "pooled"):
        x, y = getattr(a, name), getattr(b, name)
        assert torch.allclose(x, y, atol=atol, rtol=0), (name, (x - y).abs().max())
    assert torch.equal(a.target_mask, b.target_mask)


# ---------------------------------------------------------------- shapes and basic contract
def test_output_shapes_and_padding_logits():
    model = make_model()
    obs = make_obs(3)
    out = run(model, obs)
    assert out.trigger_logit.shape == (3,)
    assert out.target_logits.shape == (3, M)
    assert out.action_logits.shape == (3, K + 1)
    assert out.pooled.shape == (3, TINY.d_model)
    assert out.tokens is None
    latest = obs["mask"][:, -1].bool()
    assert torch.all(out.target_logits[~latest] == NEG_LOGIT)
    assert torch.all(out.target_logits[latest] > NEG_LOGIT / 2)
    assert torch.equal(out.target_mask, latest & (obs["classes"][:, -1] == 1))
    tok = run(model, obs, return_tokens=True).tokens
    assert tok.shape == (3, N, M, TINY.d_model)
    assert torch.all(tok[~obs["mask"].bool()] == 0)


def test_presets_keep_the_structure():
    paper, cpu = PRESETS["paper"], PRESETS["cpu"]
    assert (paper.d_model, paper.n_heads, paper.ffn_dim, paper.n_blocks) == (512, 8, 2048, 6)
    assert paper.box_emb_dim == 50 and paper.history == 10 and paper.max_tokens == 20
    assert cpu.n_blocks == 6 and cpu.d_model < paper.d_model
    assert TFVTConfig.preset("cpu", use_visual=False).use_visual is False
    with pytest.raises(ValueError):
        TFVTConfig(d_model=30, n_heads=8)
    with pytest.raises(ValueError):
        TFVTConfig(box_emb_dim=49)
    with pytest.raises(ValueError):
        TFVTConfig(use_visual=False, use_position=False, use_class=False)


def test_box_embedding_matches_public_formula():
    # Public code (perception/common/utils.py::get_bbox_pos_emb) in pixel coordinates.
    def reference(bbox, im_h, im_w, g=5):
        xmin, ymin, xmax, ymax = bbox
        xmin, xmax = [(v - im_w / 2.0) / (im_w / 2.0) * np.pi / 2 for v in (xmin, xmax)]
        ymin, ymax = [(v - im_h / 2.0) / (im_h / 2.0) * np.pi / 2 for v in (ymin, ymax)]
        x_pos, y_pos = np.sin(np.linspace(xmin, xmax, g)), np.sin(np.linspace(ymin, ymax, g))
        y_emb, x_emb = np.meshgrid(y_pos, x_pos, indexing="ij")
        return np.concatenate([x_emb[None], y_emb[None]], 0).reshape(-1)

    bbox_px = np.array([100.0, 40.0, 300.0, 330.0])
    h, w = 360.0, 640.0
    norm = bbox_px / np.array([w, h, w, h])
    got = box_sin_embedding(torch.tensor(norm, dtype=torch.float64)).numpy()
    assert got.shape == (50,)
    np.testing.assert_allclose(got, reference(bbox_px, h, w), atol=1e-12)


# ---------------------------------------------------------------- masking properties
@pytest.mark.parametrize("trim", MODES)
def test_padding_contents_change_nothing(trim):
    model = make_model()
    obs = make_obs(4, seed=1)
    pad = ~obs["mask"].bool()
    other = {k: v.clone() for k, v in obs.items()}
    other["features"][pad] = float("nan")  # NaN * 0 would leak: padding must be replaced
    other["boxes"][pad] = torch.rand(int(pad.sum()), 4) * 5 - 2
    other["classes"][pad] = 99  # out of the embedding's range
    a, b = run(model, obs, trim=trim), run(model, other, trim=trim)
    assert_outputs_close(a, b, atol=0.0)
    ta = run(model, obs, trim=trim, return_tokens=True).tokens
    tb = run(model, other, trim=trim, return_tokens=True).tokens
    assert torch.equal(ta, tb)
    # More padding slots (zeroed inputs or not) must not change anything either: padding is
    # never attended to, whatever its hidden state.
    extra = {k: torch.cat([v, v[:, :, :2].clone()], dim=2) for k, v in other.items()}
    extra["mask"][:, :, M:] = 0
    c = run(model, extra, trim=trim)
    assert torch.allclose(c.target_logits[:, :M], a.target_logits, atol=1e-5, rtol=0)
    assert torch.all(c.target_logits[:, M:] == NEG_LOGIT)
    for name in ("trigger_logit", "action_logits", "pooled"):
        assert torch.allclose(getattr(c, name), getattr(a, name), atol=1e-5, rtol=0), name


@pytest.mark.parametrize("trim", ["none", "pack"])
def test_block_causality(trim):
    model = make_model()
    obs = make_obs(3, seed=2, garbage=False)
    obs["mask"][:] = 1  # every frame populated, so every frame's outputs are observable
    base = run(model, obs, trim=trim, return_tokens=True).tokens
    for t in range(N):
        changed = {k: v.clone() for k, v in obs.items()}
        changed["features"][:, t] += 3.0
        changed["boxes"][:, t] = changed["boxes"][:, t].flip(-1)
        tok = run(model, changed, trim=trim, return_tokens=True).tokens
        assert torch.allclose(tok[:, :t], base[:, :t], atol=1e-6), t
        assert (tok[:, t:] - base[:, t:]).abs().max() > 1e-3, t  # the change is seen from t on


@pytest.mark.parametrize("trim", ["slots", "pack", True])
def test_trimmed_equals_untrimmed(trim):
    model = make_model()
    for seed, lowest in ((3, False), (4, True)):
        obs = make_obs(5, seed=seed, lowest=lowest)
        assert_outputs_close(run(model, obs, trim=trim), run(model, obs, trim=False), atol=1e-5)
        a = run(model, obs, trim=trim, return_tokens=True)
        b = run(model, obs, trim=False, return_tokens=True)
        assert torch.allclose(a.tokens, b.tokens, atol=1e-5)
        assert_outputs_close(a, b, atol=1e-5)


def packed(obs: dict) -> dict:
    """The same windows with features packed: the valid tokens' rows, mask's row-major order."""
    return {**obs, "features": obs["features"][obs["mask"].bool()].clone()}


@pytest.mark.parametrize("trim", MODES)
def test_packed_features_give_the_same_outputs(trim):
    model = make_model()
    obs = make_obs(5, seed=9)
    obs["mask"][1] = 0  # a sample with no valid token at all
    a, b = run(model, obs, trim=trim), run(model, packed(obs), trim=trim)
    assert_outputs_close(a, b, atol=0.0)
    assert torch.equal(run(model, obs, trim=trim, return_tokens=True).tokens,
                       run(model, packed(obs), trim=trim, return_tokens=True).tokens)
    empty = {**obs, "mask": torch.zeros_like(obs["mask"])}
    assert_outputs_close(run(model, empty, trim=trim), run(model, packed(empty), trim=trim),
                         atol=0.0)


def test_label_counts_equal_the_counts_of_the_output():
    model = make_model()
    obs = make_obs(6, seed=11)
    obs["mask"][2, -1] = 0  # nobody in sample 2's latest frame
    obs["classes"][3, -1, :2] = 2  # not persons
    obs["trigger"] = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0, 1.0])
    counts = label_counts(obs)
    assert torch.equal(counts, loss_counts(run(model, obs), obs))
    assert counts[0] == 6 and counts[1] == 4


def test_packed_features_of_the_wrong_count_are_refused():
    model = make_model()
    obs = packed(make_obs(2, seed=10))
    with pytest.raises(ValueError, match=r"packed features must be \(valid tokens, D\)"):
        run(model, {**obs, "features": obs["features"][1:]})


def test_trimming_shrinks_the_sequence():
    mask = torch.zeros(2, N, M, dtype=torch.bool)
    mask[:, 1:, :3] = True  # frame 0 empty, slots 3.. empty everywhere
    mask[1, 2, 1:] = False  # sample 1 has fewer tokens
    assert build_layout(mask, "none").src.numel() == 2 * N * M
    assert build_layout(mask, "slots").length == (N - 1) * 3
    pack = build_layout(mask, "pack")
    assert pack.src.numel() == int(mask.sum()) and pack.length == (N - 1) * 3


@pytest.mark.parametrize("trim", MODES)
def test_empty_latest_frame_is_finite(trim):
    model = make_model()
    obs = make_obs(3, seed=6)
    obs["mask"][0, -1] = 0  # sample 0: nothing in the latest frame
    obs["mask"][1] = 0  # sample 1: nothing at all
    out = run(model, obs, trim=trim)
    for x in out[:4]:
        assert torch.isfinite(x).all()
    assert torch.all(out.target_logits[:2] == NEG_LOGIT)
    assert torch.allclose(out.pooled[0], model.empty_pool) and not out.target_mask[:2].any()
    # Also the gradients: a padding query's empty softmax row would give NaN in backward.
    model.train()
    labels = {"trigger": torch.tensor([1.0, 0.0, 1.0]), "action": torch.tensor([2, 0, 1]),
              "targets": torch.ones(3, M)}
    loss, _ = tfvt_loss(model(obs, trim=trim), labels)
    loss.backward()
    assert math.isfinite(float(loss.detach()))
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_all_padding_batch():
    model = make_model()
    obs = make_obs(2, seed=7)
    obs["mask"][:] = 0
    for trim in MODES:
        out = run(model, obs, trim=trim)
        assert all(torch.isfinite(x).all() for x in out[:4])
        assert torch.all(out.target_logits == NEG_LOGIT)


def test_shorter_window_uses_latest_frame_embeddings():
    model = make_model()
    obs = make_obs(2, seed=8)
    short = {k: v[:, 2:] for k, v in obs.items()}
    padded = {k: v.clone() for k, v in obs.items()}
    padded["mask"][:, :2] = 0  # the same content, with the first two frames as padding
    assert_outputs_close(run(model, short), run(model, padded), atol=1e-5)
    with pytest.raises(ValueError):
        model({k: torch.cat([v, v], 1) for k, v in obs.items()})


# ---------------------------------------------------------------- ablations
@pytest.mark.parametrize("flag,key", [("use_visual", "features"), ("use_position", "boxes"),
                                      ("use_class", "classes")])
def test_ablation_removes_the_input(flag, key):
    obs = make_obs(3, seed=9, garbage=False)
    changed = {k: v.clone() for k, v in obs.items()}
    valid = obs["mask"].bool()
    if key == "features":
        changed[key][valid] += torch.randn(int(valid.sum()), D)
    elif key == "boxes":
        changed[key][valid] = changed[key][valid].flip(-1) * 0.5
    else:
        changed[key][valid] = (changed[key][valid] % 6) + 1  # other valid classes, never 0
    full, ablated = make_model(TINY), make_model(TINY.replace(**{flag: False}))
    assert ablated.token_proj.in_features < full.token_proj.in_features
    a, b = run(ablated, obs), run(ablated, changed)
    for name in ("trigger_logit", "action_logits", "pooled"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-6), name
    fa, fb = run(full, obs), run(full, changed)
    assert (fa.pooled - fb.pooled).abs().max() > 1e-4  # the full model does see the input


def test_visual_scale_is_a_reparametrisation_and_visual_dropout_only_trains():
    obs = make_obs(3, seed=4)
    base = make_model(TINY)
    scaled = make_model(TINY.replace(visual_scale=0.1, visual_dropout=0.5))
    # Same function once the projection's v-columns are scaled back up by 1 / 0.1.
    with torch.no_grad():
        scaled.token_proj.weight[:, :D] *= 10.0
    assert_outputs_close(run(base, obs), run(scaled, obs), atol=1e-4)  # eval: no dropout
    scaled.train()
    torch.manual_seed(0)
    with torch.no_grad():
        noisy = scaled(obs)
    assert (noisy.pooled - run(base, obs).pooled).abs().max() > 1e-3
    with pytest.raises(ValueError):
        TFVTConfig(visual_scale=0.0)
    with pytest.raises(ValueError):
        TFVTConfig(visual_dropout=1.0)


# ---------------------------------------------------------------- block and checkpoints
def test_block_equals_torch_encoder_layer_with_float_mask():
    torch.manual_seed(0)
    d, h, b, n, m = 16, 2, 3, N, 5
    model = make_model()
    block = model.blocks[0]
    ref = nn.TransformerEncoderLayer(d, h, dim_feedforward=32, dropout=0.0, activation="gelu",
                                     layer_norm_eps=1e-6, batch_first=True, norm_first=False)
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(block.qkv.weight)
        ref.self_attn.in_proj_bias.copy_(block.qkv.bias)
        ref.self_attn.out_proj.weight.copy_(block.proj.weight)
        ref.self_attn.out_proj.bias.copy_(block.proj.bias)
        for mine, theirs in ((block.fc1, ref.linear1), (block.fc2, ref.linear2),
                             (block.norm1, ref.norm1), (block.norm2, ref.norm2)):
            theirs.weight.copy_(mine.weight)
            theirs.bias.copy_(mine.bias)
    ref.eval()
    mask = torch.rand(b, n, m) > 0.3
    lay = build_layout(mask, "none")
    full, _ = attention_masks(lay)  # (B, 1, L, L) additive float
    x = torch.randn(b * n * m, d)
    with torch.no_grad():
        mine = block(x, lay, full).view(b, n * m, d)
        theirs = ref(x.view(b, n * m, d), src_mask=full.expand(b, h, -1, -1).reshape(b * h,
                                                                                  n * m, n * m))
    assert torch.allclose(mine, theirs, atol=1e-5)


def test_checkpoint_round_trip(tmp_path):
    model = make_model(TINY.replace(use_class=False))
    path = tmp_path / "sub" / "m.pt"
    model.save_checkpoint(path, extra={"epoch": 3, "note": "x"})
    assert os.listdir(path.parent) == ["m.pt"]  # no temporary file left behind
    loaded, extra = load_checkpoint(path)
    assert extra == {"epoch": 3, "note": "x"}
    assert loaded.config == model.config and not loaded.training
    assert torch.equal(loaded.text_emb, model.text_emb)
    assert torch.equal(loaded.motion_ids, model.motion_ids)
    obs = make_obs(2, seed=10)
    assert_outputs_close(run(model, obs), run(TFVT.from_checkpoint(path), obs), atol=0.0)


def test_action_embedding_cache_follows_parameter_updates():
    model = make_model()
    obs = make_obs(2, seed=11)
    a = run(model, obs).action_logits
    assert torch.equal(a, run(model, obs).action_logits)
    with torch.no_grad():
        model.action_ffn[2].weight.mul_(2.0)  # in place, as an optimizer step
    b = run(model, obs).action_logits
    assert (a - b)[:, 1:].abs().max() > 1e-4
    model.train()
    out = model(obs)  # grad mode: not cached, gradients reach the action encoder
    out.action_logits.sum().backward()
    assert model.action_ffn[0].weight.grad is not None


# ---------------------------------------------------------------- loss
def test_loss_matches_hand_computation():
    b = 2
    out = TFVTOutput(
        trigger_logit=torch.tensor([0.5, -1.0]),
        target_logits=torch.tensor([[2.0, -1.0, NEG_LOGIT], [0.3, 0.1, 0.2]]),
        action_logits=torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0]]),
        pooled=torch.zeros(b, 4),
        target_mask=torch.tensor([[True, True, False], [True, False, True]]))
    labels = {"trigger": torch.tensor([1.0, 0.0]), "action": torch.tensor([2, 0]),
              "targets": torch.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])}

    def sig(x):
        return 1 / (1 + math.exp(-x))

    def bce(x, y):
        return -(y * math.log(sig(x)) + (1 - y) * math.log(1 - sig(x)))

    def ce(row, k):
        return -(row[k] - math.log(sum(math.exp(v) for v in row)))

    trig = (bce(0.5, 1) + bce(-1.0, 0)) / 2
    act = (ce([0.0, 1.0, 2.0], 2) + ce([1.0, 0.0, 0.0], 0)) / 2  # NULL learned on the negative
    tgt = (bce(2.0, 1) + bce(-1.0, 0)) / 2  # sample 0's valid persons only (sample 1: y = 0)
    total, parts = tfvt_loss(out, labels)
    assert float(parts["trigger"]) == pytest.approx(trig, rel=1e-5)
    assert float(parts["action"]) == pytest.approx(act, rel=1e-5)
    assert float(parts["target"]) == pytest.approx(tgt, rel=1e-5)
    assert float(total) == pytest.approx(5 * trig + act + tgt, rel=1e-5)
    _, p2 = tfvt_loss(out, labels, mask_action_with_trigger=True)
    assert float(p2["action"]) == pytest.approx(ce([0.0, 1.0, 2.0], 2), rel=1e-5)
    t3, _ = tfvt_loss(out, labels, trigger_weight=1.0)
    assert float(t3) == pytest.approx(trig + act + tgt, rel=1e-5)


def test_soft_action_targets_are_the_expected_label_loss():
    out = TFVTOutput(
        trigger_logit=torch.tensor([0.5, -1.0]),
        target_logits=torch.zeros(2, 3), pooled=torch.zeros(2, 4),
        action_logits=torch.tensor([[0.0, 1.0, 2.0, -1.0], [1.0, 0.0, 0.0, 0.5]]),
        target_mask=torch.ones(2, 3, dtype=torch.bool))
    # Actions 1 and 2 are equivalent (the expert draws 1 a quarter and 2 three quarters of the
    # time); action 3 stands alone.
    choices = torch.tensor([[1.0, 0, 0, 0], [0, 0.25, 0.75, 0], [0, 0.25, 0.75, 0],
                            [0, 0, 0, 1.0]])
    labels = {"trigger": torch.tensor([1.0, 0.0]), "action": torch.tensor([1, 0]),
              "targets": torch.zeros(2, 3)}
    _, soft = tfvt_loss(out, labels, action_choices=choices)
    # The expert's draw was 1 or 2: the soft loss is the label loss averaged over that draw.
    per_label = []
    for a, w in ((1, 0.25), (2, 0.75)):
        _, p = tfvt_loss(out, {**labels, "action": torch.tensor([a, 0])})
        per_label.append(w * float(p["action"]))
    assert float(soft["action"]) == pytest.approx(sum(per_label), rel=1e-6)
    # Identity rows are the one-hot labels.
    _, hard = tfvt_loss(out, labels)
    _, eye = tfvt_loss(out, labels, action_choices=torch.eye(4))
    assert float(eye["action"]) == pytest.approx(float(hard["action"]), rel=1e-6)
    # An excluded action (-inf logit) with soft target 0 costs nothing, not NaN.
    out_inf = out._replace(action_logits=out.action_logits.clone().index_fill_(1,
                                                                            torch.tensor([3]),
                                                                            -torch.inf))
    _, p_inf = tfvt_loss(out_inf, labels, action_choices=choices)
    assert math.isfinite(float(p_inf["action"]))


def test_lead_in_samples_train_only_how_to_greet():
    """A lead-in row adds the given-a-greeting CE of its label and nothing else."""
    out = TFVTOutput(
        trigger_logit=torch.tensor([0.5, -1.0, 3.0]),
        target_logits=torch.tensor([[2.0, -1.0], [0.3, 0.1], [4.0, 4.0]]),
        action_logits=torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0], [5.0, 0.5, -0.5]],
                                   requires_grad=True),
        pooled=torch.zeros(3, 4), target_mask=torch.ones(3, 2, dtype=torch.bool))
    plain = {"trigger": torch.tensor([1.0, 0.0]), "action": torch.tensor([2, 0]),
             "targets": torch.tensor([[1.0, 0.0], [0.0, 0.0]])}
    first_two = out._replace(**{k: getattr(out, k)[:2] for k in
                                ("trigger_logit", "target_logits", "action_logits", "pooled",
                                 "target_mask")})
    _, base = tfvt_loss(first_two, plain)
    # Row 2 leads in to a greeting of action 1: its trigger and target logits are ignored.
    labels = {"trigger": torch.tensor([1.0, 0.0, 0.0]), "action": torch.tensor([2, 0, 1]),
              "targets": torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]),
              "lead_in": torch.tensor([0.0, 0.0, 1.0])}
    total, parts = tfvt_loss(out, labels)
    assert float(parts["trigger"]) == pytest.approx(float(base["trigger"]), rel=1e-6)
    assert float(parts["target"]) == pytest.approx(float(base["target"]), rel=1e-6)
    given_greeting = -(0.5 - math.log(math.exp(0.5) + math.exp(-0.5)))  # NULL left out
    assert float(parts["action"]) == pytest.approx(float(base["action"]) + given_greeting / 2,
                                                   rel=1e-6)
    total.backward()
    assert float(out.action_logits.grad[2, 0]) == 0.0  # the NULL logit: when, not how
    assert out.action_logits.grad[2, 1:].abs().sum() > 0
    # The same with soft targets: the label's row over the non-NULL actions.
    choices = torch.tensor([[1.0, 0, 0], [0, 0.5, 0.5], [0, 0.5, 0.5]])
    _, soft = tfvt_loss(out, labels, action_choices=choices)
    _, soft_base = tfvt_loss(first_two, plain, action_choices=choices)
    lse = math.log(math.exp(0.5) + math.exp(-0.5))
    want = float(soft_base["action"]) + (0.5 * (lse - 0.5) + 0.5 * (lse + 0.5)) / 2
    assert float(soft["action"]) == pytest.approx(want, rel=1e-6)
    # What data-parallel parts divide by: the lead-in is not a sample.
    assert loss_counts(out, labels).tolist() == [2.0, 1.0, 2.0]


def test_take_rows_gradient_equals_index_select():
    from policies.model.packing import take_rows

    x = torch.randn(7, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([5, 0, 3, 6])  # distinct, as token positions are
    assert torch.autograd.gradcheck(lambda t: take_rows(t, idx), (x,))
    w = torch.randn(4, 3, dtype=torch.float64)
    (g_take,) = torch.autograd.grad((take_rows(x, idx) * w).sum(), x)
    (g_stock,) = torch.autograd.grad((x.index_select(0, idx) * w).sum(), x)
    torch.testing.assert_close(g_take, g_stock)


def test_attention_dropout_is_separate_from_block_dropout():
    cfg = TINY.replace(dropout=0.2)
    assert make_model(cfg).blocks[0].attention_dropout == 0.2  # None: the block dropout
    assert make_model(cfg.replace(attention_dropout=0.0)).blocks[0].attention_dropout == 0.0
    assert TFVTConfig.preset("cpu").attention_dropout == 0.0
    with pytest.raises(ValueError, match="attention_dropout"):
        cfg.replace(attention_dropout=1.0)
    # Old checkpoints, without the field, keep attention dropout = dropout.
    old = {k: v for k, v in cfg.to_dict().items() if k != "attention_dropout"}
    assert TFVTConfig.from_dict(old).attention_dropout is None


# ---------------------------------------------------------------- inference
class Forced(nn.Module):
    """Wraps a TFVT and overrides its trigger and/or action logits."""

    def __init__(self, model, trigger=None, null=None):
        super().__init__()
        self.model, self.trigger, self.null = model, trigger, null

    def forward(self, obs, trim=True):
        out = self.model(obs, trim=trim)
        trig, act = out.trigger_logit, out.action_logits
        if self.trigger is not None:
            trig = torch.full_like(trig, self.trigger)
        if self.null is not None:
            act = act.clone()
            act[:, 0] = self.null
        return out._replace(trigger_logit=trig, action_logits=act)


def person_obs(b=16, seed=12):
    obs = make_obs(b, seed=seed)
    obs["mask"][:, -1, 0] = 1
    obs["classes"][:, -1, 0] = 1  # at least one valid person in every latest frame
    return obs


def test_actor_only_never_triggers_when_null_is_certain():
    model = Forced(make_model(), null=1e4)
    for seed in range(5):
        act = decide(model, person_obs(seed=seed), mode="actor_only", generator=seed, top_k=5)
        assert np.all(act == 0)
    assert np.all(decide(model, person_obs(), mode="trigger_actor", greedy=True) == 0)


def test_trigger_only_never_outputs_null_when_triggered():
    model = Forced(make_model(), trigger=10.0, null=1e4)
    obs = person_obs()
    for seed in range(5):
        act = decide(model, obs, mode="trigger_only", generator=seed)
        assert np.all(act[:, 0] != 0) and np.all(act[:, 0] <= K)
    quiet = Forced(make_model(), trigger=-10.0, null=-1e4)
    assert np.all(decide(quiet, obs, mode="trigger_only") == 0)
    assert np.all(decide(quiet, obs, mode="trigger_actor") == 0)
    loud = Forced(make_model(), trigger=10.0, null=-1e4)
    assert np.all(decide(loud, obs, mode="trigger_actor", generator=1)[:, 0] != 0)
    assert np.all(decide(loud, obs, mode="actor_only", generator=1)[:, 0] != 0)


def test_targets_only_on_valid_persons():
    base = make_model()
    obs = person_obs(b=32, seed=13)
    persons = (obs["mask"][:, -1].bool() & (obs["classes"][:, -1] == 1)).numpy()
    for tt in (0.0, 0.5, 1.0):
        act = decide(Forced(base, trigger=10.0), obs, mode="trigger_only", target_threshold=tt)
        tgt = act[:, 1:].astype(bool)
        assert act.shape == (32, 1 + M) and act.dtype == np.int64
        assert not np.any(tgt & ~persons)
        assert np.all(tgt.sum(1) >= 1)  # the argmax person when nobody passes H_t
    with torch.no_grad():
        h = torch.sigmoid(base(obs).target_logits).numpy()
    act = decide(Forced(base, trigger=10.0), obs, mode="trigger_only", target_threshold=1.0)
    best = np.where(persons, h, -1).argmax(1)
    assert np.array_equal(act[:, 1:].argmax(1), best)
    # No valid person in the latest frame: no trigger at all.
    none = {k: v.clone() for k, v in obs.items()}
    none["classes"][:, -1] = 2
    assert np.all(decide(Forced(base, trigger=10.0), none, mode="trigger_only") == 0)


def test_decide_numpy_single_and_repeatable():
    model = make_model()
    obs = person_obs(b=4, seed=14)
    np_obs = {k: v.numpy() for k, v in obs.items()}
    single = decide(model, {k: v[0] for k, v in np_obs.items()}, mode="actor_only", greedy=True)
    batched = decide(model, np_obs, mode="actor_only", greedy=True)
    assert single.shape == (1 + M,) and np.array_equal(single, batched[0])
    a = decide(model, np_obs, mode="actor_only", generator=np.random.default_rng(3))
    b = decide(model, np_obs, mode="actor_only", generator=np.random.default_rng(3))
    assert np.array_equal(a, b)
    forced = Forced(model, trigger=10.0)
    k1 = decide(forced, np_obs, mode="trigger_only", top_k=1, generator=0)
    with torch.no_grad():
        logits = model(obs).action_logits
    assert np.array_equal(k1[:, 0], logits[:, 1:].argmax(1).numpy() + 1)
    model.train()
    decide(model, np_obs)
    assert model.training  # mode restored


def test_run_model_on_numpy_equals_forward():
    model = make_model()
    obs = make_obs(5, seed=15)
    model.train()
    out = run_model(model, {k: v.numpy() for k, v in obs.items()})
    assert model.training  # mode restored
    model.eval()
    with torch.no_grad():
        ref = model(obs)
    np.testing.assert_allclose(out.trigger_logit.numpy(), ref.trigger_logit.numpy(), rtol=1e-5,
                               atol=1e-6)
    np.testing.assert_allclose(out.action_logits.numpy(), ref.action_logits.numpy(), rtol=1e-5,
                               atol=1e-5)
    batch, batched = to_batch({k: v[0].numpy() for k, v in obs.items()})
    assert not batched and batch["features"].shape == (1, N, M, D)


def test_greedy_by_category_takes_the_category_with_most_mass():
    from policies.model.action_groups import ActionGroups, greedy_by_category

    # Actions 1-2 category 0, 3-5 category 1, 6 category 2; NULL its own (3).
    cats = torch.tensor([3, 0, 0, 1, 1, 1, 2])
    sure = ActionGroups(cats, torch.zeros(7, dtype=torch.long))  # no salutations at all
    p = torch.tensor([[0.05, 0.30, 0.05, 0.175, 0.175, 0.25, 0.0],  # best single: cat 0
                      [0.05, 0.50, 0.05, 0.1, 0.1, 0.2, 0.0]])  # cat 0 has most mass too
    logits = p.clamp_min(1e-9).log()
    assert greedy_by_category(logits, sure).tolist() == [5, 1]
    logits[0, 5] = float("-inf")  # an excluded action never wins, even in the best category
    assert greedy_by_category(logits, sure)[0].item() in (3, 4)
    # Salutations in category 1: action 3 "none", 4 "sir" (1), 5 "miss" (2).
    sals = torch.tensor([0, 0, 0, 0, 1, 2, 0])
    unsure = torch.tensor([[0.0, 0.0, 0.0, 0.1, 0.5, 0.4, 0.0]]).clamp_min(1e-9).log()
    assert greedy_by_category(unsure, ActionGroups(cats, sals)).item() == 3  # says neither
    certain = torch.tensor([[0.0, 0.0, 0.0, 0.05, 0.85, 0.1, 0.0]]).clamp_min(1e-9).log()
    assert greedy_by_category(certain, ActionGroups(cats, sals)).item() == 4
    # decide(greedy=True) uses it when given the groups.
    model = make_model()
    obs = make_obs(3, seed=2)
    groups = ActionGroups(torch.arange(K + 1) % 3, torch.arange(K + 1) % 2)
    by_cat = decide(model, obs, mode="actor_only", greedy=True, groups=groups)
    with torch.no_grad():
        want = greedy_by_category(model(obs).action_logits, groups).numpy()
    fired = by_cat[:, 0] != 0
    assert np.array_equal(by_cat[fired, 0], want[fired])


def test_category_confidence_holds_a_trigger_until_one_category_dominates():
    from policies.model.action_groups import ActionGroups, category_mass
    from policies.model.inference import without_null

    model = make_model()
    obs = make_obs(8, seed=5)
    groups = ActionGroups(torch.arange(K + 1) % 3, torch.zeros(K + 1, dtype=torch.long))
    with torch.no_grad():
        logits = model(obs).action_logits
    share = category_mass(without_null(logits), groups).max(dim=1).values.numpy()
    always = decide(model, obs, mode="trigger_only", threshold=0.0, greedy=True, groups=groups)
    cut = float(np.median(share))
    held = decide(model, obs, mode="trigger_only", threshold=0.0, greedy=True, groups=groups,
                  category_confidence=cut)
    # Rows whose top category holds less than the cut wait (all zeros); the others act as before.
    sure = share >= cut
    assert 0 < sure.sum() < len(share)
    assert np.array_equal(held[sure], always[sure])
    assert np.all(held[~sure] == 0) and np.any(always[~sure, 0] != 0)
    with pytest.raises(ValueError, match="category_confidence: needs groups"):
        decide(model, obs, greedy=True, category_confidence=0.5)
    with pytest.raises(ValueError, match=r"category_confidence: expected a share in \[0, 1\]"):
        decide(model, obs, greedy=True, groups=groups, category_confidence=1.5)


def test_top_k_sampling_never_picks_an_excluded_action():
    from policies.model.inference import argmax_action, sample_top_k

    logits = torch.tensor([[float("-inf"), 0.0, 0.0, 1.0]]).expand(4, -1)
    u = torch.tensor([0.0, 0.5, 0.9999999, 1.0])  # the last two would overrun a float32 cdf
    assert torch.all(sample_top_k(logits, 10, u) != 0)
    assert torch.equal(sample_top_k(logits, 1, u), torch.full((4,), 3))
    assert torch.equal(argmax_action(logits), torch.full((4,), 3))


# ---------------------------------------------------------------- length groups, dropout
def test_length_groups_change_neither_outputs_nor_gradients():
    # 40 samples of very different token counts: 2 length groups of 20 against one padded
    # length; attention never mixes samples, so only the work differs.
    obs = make_obs(b=40, seed=5)
    outs, grads = [], []
    for groups in (1, 4):
        model = make_model()  # the same seeded weights both times, eval mode (no dropout)
        model.attention_groups = groups
        out = model(obs)
        (out.trigger_logit.sum() + out.target_logits.clamp_min(-50).sum()
         + out.action_logits.sum()).backward()
        outs.append(out)
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()
                      if p.grad is not None})
    assert_outputs_close(*outs)
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[0].items():  # float rounding only, relative to the gradient's scale
        assert torch.allclose(g, grads[1][name], rtol=0, atol=1e-6 * float(g.abs().max())), name


def test_length_groups_sort_samples_by_token_count():
    from policies.model.packing import build_grouped_layout

    mask = torch.zeros(32, N, M, dtype=torch.bool)
    for i in range(32):
        mask[i, -1, : i % 7] = True
    lay = build_grouped_layout(mask, "pack", max_groups=2)
    assert len(lay.groups) == 2
    counts = mask.flatten(1).sum(1)
    assert counts[lay.samples[0]].max() <= counts[lay.samples[1]].min()
    assert lay.groups[0].length < lay.groups[1].length
    assert sorted(torch.cat(lay.samples).tolist()) == list(range(32))


def test_dropout_keeps_the_expectation_and_the_rate():
    from policies.model.tfvt import dropout

    torch.manual_seed(0)
    x = torch.ones(200_000)
    y = dropout(x, 0.3, training=True)
    assert abs(float((y == 0).float().mean()) - 0.3) < 0.005
    assert abs(float(y.mean()) - 1.0) < 0.01
    assert torch.equal(dropout(x, 0.3, training=False), x)
    # Each of the four elements that share a 64-bit draw drops at the rate, independently of
    # its neighbours; odd sizes and shapes work.
    kept = dropout(torch.ones(400_001), 0.1, training=True).ne(0)[:400_000].view(-1, 4).float()
    assert torch.allclose(kept.mean(0), torch.full((4,), 0.9), atol=0.004)
    both = (kept[:, 0] * kept[:, 1]).mean()
    assert abs(float(both) - float(kept[:, 0].mean() * kept[:, 1].mean())) < 0.004
    assert dropout(torch.ones(3, 5, 7), 0.5, training=True).shape == (3, 5, 7)


# ---------------------------------------------------------------- self-memory (env v1)
def with_memory(obs, seed: int = 1):
    g = np.random.default_rng(seed)
    b = obs["mask"].shape[0]
    out = dict(obs)
    out["addressed"] = torch.from_numpy(g.random((b, N, M, 2)).astype(np.float32))
    out["robot"] = torch.from_numpy(g.random((b, N, 2)).astype(np.float32))
    return out


def test_self_memory_inputs_reach_the_model_only_when_switched_on():
    obs = with_memory(make_obs(seed=2))
    other = dict(obs, addressed=obs["addressed"].flip(-1), robot=1 - obs["robot"])
    on = make_model(TINY.replace(use_self_memory=True))
    assert on.token_proj.in_features == TINY.token_in_dim + 4
    diff = (run(on, obs).trigger_logit - run(on, other).trigger_logit).abs().max()
    assert diff > 1e-4
    off = make_model()
    assert_outputs_close(run(off, obs), run(off, other), atol=0)


def test_self_memory_of_padding_tokens_is_ignored():
    model = make_model(TINY.replace(use_self_memory=True))
    obs = with_memory(make_obs(seed=3))
    pad = ~obs["mask"].bool()
    noisy = dict(obs, addressed=torch.where(pad[..., None], torch.full_like(obs["addressed"],
                                                                             float("nan")),
                                            obs["addressed"]))
    assert_outputs_close(run(model, obs), run(model, noisy))


def test_a_self_memory_model_names_the_missing_keys():
    model = make_model(TINY.replace(use_self_memory=True))
    with pytest.raises(KeyError, match="addressed"):
        run(model, make_obs())
