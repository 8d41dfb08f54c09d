from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from envs.dataset import EpisodeDataset, WindowSamples, generate, sample_index
from policies.video.model import R2Plus1D, VideoBaselineConfig, load_video_baseline
from policies.video.train import VideoSamples, collate_video, train_video_baseline, video_scores

H, W = 36, 64
K1 = 7  # K+1 classes of the standalone model tests
# Tiny sizes so that the whole file runs in seconds on 2 shared cores.
TINY = dict(width=8, blocks=3, history=4, dropout=0.0)
OVERRIDES = {"sensor.feature_dim": 16, "episode.seconds": 20.0}
TRAIN, VAL = [0, 1], [2]


def clips(b: int, n: int = 4, seed: int = 0) -> torch.Tensor:
    g = np.random.default_rng(seed)
    return torch.from_numpy(g.integers(0, 256, (b, n, H, W, 3), dtype=np.uint8))


def tiny_model(num_actions: int = K1, seed: int = 0) -> R2Plus1D:
    torch.manual_seed(seed)
    return R2Plus1D(VideoBaselineConfig(num_actions=num_actions, **TINY))


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> EpisodeDataset:
    root = tmp_path_factory.mktemp("video_ds") / "ds"
    generate(root, "a_lobby", 3, 0, overrides=OVERRIDES, progress=False, video=True)
    d = EpisodeDataset(root)
    assert d.has_video
    return d


def num_actions(d: EpisodeDataset) -> int:
    return int(d.manifest["action_library"]["size"])


def train(d: EpisodeDataset, out, seed: int = 0, epochs: int = 4):
    cfg = VideoBaselineConfig(num_actions=num_actions(d), **TINY)
    return train_video_baseline(d, TRAIN, VAL, out, cfg, epochs=epochs, batch_size=4, lr=1e-2,
                                seed=seed, progress=False, num_threads=1)


@pytest.fixture(scope="module")
def run(ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("video_run")
    return out, train(ds, out)


# ------------------------------------------------------------------------------------------
# model


def test_output_shape_and_logits_depend_on_the_clip():
    m = tiny_model().eval()
    x = clips(3)
    with torch.no_grad():
        y = m(x)
        assert y.shape == (3, K1) and y.dtype == torch.float32 and torch.isfinite(y).all()
        for t in (0, 3):  # the oldest and the latest frame both matter
            x2 = x.clone()
            x2[0, t] = 255 - x2[0, t]
            y2 = m(x2)
            assert not torch.allclose(y2[0], y[0], atol=1e-6), f"frame {t} ignored"
            # Eval-mode BN: the other samples of the batch are unaffected.
            torch.testing.assert_close(y2[1:], y[1:], rtol=0, atol=1e-6)


def test_rejects_wrong_layout_and_config():
    m = tiny_model()
    with pytest.raises(ValueError, match=r"\(B, N, H, W, 3\)"):
        m(torch.zeros(1, 4, 3, H, W, dtype=torch.uint8))
    with pytest.raises(ValueError):
        VideoBaselineConfig(num_actions=1)
    with pytest.raises(ValueError):
        VideoBaselineConfig(num_actions=5, dropout=1.0)


def test_batchnorm_in_eval_is_deterministic_and_batch_independent():
    m = tiny_model()
    m.train()
    with torch.no_grad():
        for s in range(3):  # move the running statistics away from their initial values
            m(clips(4, seed=s))
    m.eval()
    stats = {k: v.clone() for k, v in m.state_dict().items() if "running" in k}
    x = clips(5, seed=9)
    with torch.no_grad():
        a, b = m(x), m(x)
        alone = torch.cat([m(x[i:i + 1]) for i in range(5)])
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(alone, a, rtol=1e-5, atol=1e-5)
    for k, v in m.state_dict().items():
        if "running" in k:
            torch.testing.assert_close(v, stats[k], rtol=0, atol=0)  # eval never updates them


def test_trigger_score_is_one_minus_p_null():
    logits = torch.tensor([[0.0, 0.0, 0.0], [10.0, -5.0, -5.0], [-30.0, 2.0, 1.0]])
    s = R2Plus1D.trigger_score(logits)
    torch.testing.assert_close(s, 1 - F.softmax(logits, -1)[:, 0])
    assert ((s >= 0) & (s <= 1)).all() and s[1] < 1e-3 and s[2] > 0.999


def test_checkpoint_roundtrip(tmp_path):
    m = tiny_model().eval()
    m.save_checkpoint(tmp_path / "m.pt", extra={"epoch": 3})
    m2 = load_video_baseline(tmp_path / "m.pt")
    assert not m2.training and m2.config == m.config
    x = clips(2)
    with torch.no_grad():
        torch.testing.assert_close(m2(x), m(x), rtol=0, atol=0)
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a lobby-sim video-baseline"):
        load_video_baseline(tmp_path / "bad.pt")


# ------------------------------------------------------------------------------------------
# data, training, scoring


def test_video_samples_follow_window_samples(ds):
    vs = VideoSamples(ds, TRAIN, 4, balanced=True, seed=3)
    ws = WindowSamples(ds, TRAIN, 4, balanced=True, seed=3)
    for e in (0, 1):
        vs.set_epoch(e)
        ws.set_epoch(e)
        np.testing.assert_array_equal(vs.items, ws.items)
    idx = sample_index(ds, TRAIN)
    assert len(vs) == 2 * len(idx.positives)
    batch = collate_video([vs[i] for i in range(len(vs))])
    assert batch["video"].shape == (len(vs), 4, H, W, 3) and batch["video"].dtype == torch.uint8
    assert (batch["action"] > 0).sum() == len(idx.positives)
    np.testing.assert_array_equal(batch["trigger"].numpy() > 0.5, batch["action"].numpy() > 0)
    shard, step = (int(v) for v in vs.items[0])
    np.testing.assert_array_equal(batch["video"][0].numpy(), ds.video(shard, step, 4))


def test_a_run_is_finished_only_when_its_history_holds_every_epoch(run, tmp_path):
    import shutil

    from policies.video.train import finished_video_run

    out, _ = run
    assert finished_video_run(out)["epochs"] == 4
    assert finished_video_run(tmp_path / "absent") is None
    stopped = tmp_path / "stopped"
    shutil.copytree(out, stopped)
    hist = json.loads((stopped / "history.json").read_text())
    (stopped / "history.json").write_text(json.dumps(hist[:3]))
    assert (stopped / "best.pt").is_file() and finished_video_run(stopped) is None


def test_training_writes_outputs_and_loss_falls(ds, run):
    out, res = run
    for name in ("best.pt", "last.pt", "history.json", "video_baseline_config.json"):
        assert os.path.isfile(out / name), name
    assert not [f for f in os.listdir(out) if ".tmp" in f]  # atomic writes left nothing behind
    hist = json.loads((out / "history.json").read_text())
    assert hist == res["history"] and len(hist) == 4
    for h in hist:
        assert h["train_samples"] == 2 * len(sample_index(ds, TRAIN).positives)
        assert h["train_samples_per_s"] > 0
        # Validation: every positive and as many fixed negatives (balanced).
        n_pos = len(sample_index(ds, VAL).positives)
        assert h["val_n"] == min(2 * n_pos, n_pos + len(sample_index(ds, VAL).negatives))
        assert 0.0 <= h["val_trigger_ap"] <= 1.0
    # The head starts at p(NULL) = 1/2 and the rest uniform over K = 1440 actions, so the loss
    # starts near (ln 2 + ln 2K) / 2 ≈ 4.3 and falls as the expert's few actions gain mass.
    losses = [h["train_loss"] for h in hist]
    assert 4.0 < losses[0] < 4.6 and losses[-1] < losses[0] - 0.4, losses
    best = load_video_baseline(res["best_path"])
    assert best.config.to_dict() == res["config"]
    aps = [h["val_trigger_ap"] for h in hist]
    assert res["best_val_trigger_ap"] == max(aps)
    assert hist[res["best_epoch"]]["val_trigger_ap"] == max(aps)


def test_seeded_runs_repeat(ds, run, tmp_path):
    out, res = run
    res2 = train(ds, tmp_path / "again")
    assert [h["train_loss"] for h in res2["history"]] == [h["train_loss"] for h in res["history"]]
    a = torch.load(res["last_path"], weights_only=True)["state_dict"]
    b = torch.load(res2["last_path"], weights_only=True)["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    res3 = train(ds, tmp_path / "other", seed=1, epochs=1)
    assert res3["history"][0]["train_loss"] != res["history"][0]["train_loss"]


def test_video_scores_cover_all_samples(ds, run):
    _, res = run
    model = load_video_baseline(res["best_path"])
    out = video_scores(model, ds, VAL, history=4, batch_size=16)
    ref = WindowSamples(ds, VAL, 4, balanced=False)
    s = len(ref.items)
    assert s == len(sample_index(ds, VAL).positives) + len(sample_index(ds, VAL).negatives)
    for key in ("scores", "labels", "actions_pred", "actions_true"):
        assert out[key].shape == (s,), key
    np.testing.assert_array_equal(out["items"], ref.items)
    assert np.all((out["scores"] >= 0) & (out["scores"] <= 1)) and np.isfinite(out["scores"]).all()
    truth = np.array([ds.labels(int(a), int(b))["action"] for a, b in ref.items])
    np.testing.assert_array_equal(out["actions_true"], truth)
    np.testing.assert_array_equal(out["labels"], truth > 0)
    assert np.all(out["actions_pred"] >= 1)  # the best non-NULL action
    assert not model.training
    # The default history is the model's own.
    np.testing.assert_allclose(video_scores(model, ds, VAL)["scores"], out["scores"], atol=1e-6)


def test_training_rejects_bad_inputs(ds, tmp_path):
    with pytest.raises(ValueError, match="num_actions"):
        train_video_baseline(ds, TRAIN, VAL, tmp_path, VideoBaselineConfig(num_actions=K1, **TINY),
                             epochs=1, progress=False)


def test_downsampling_pools_the_normalised_input():
    torch.manual_seed(0)
    half = R2Plus1D(VideoBaselineConfig(num_actions=K1, **TINY, downsample=2))
    full = R2Plus1D(VideoBaselineConfig(num_actions=K1, **TINY))
    full.load_state_dict(half.state_dict())
    half.eval(), full.eval()
    x = clips(2)
    # Normalising is affine per channel, so pooling after it equals pooling the pixels first.
    pooled = F.avg_pool3d(x.permute(0, 4, 1, 2, 3).float(), (1, 2, 2)).permute(0, 2, 3, 4, 1)
    with torch.no_grad():
        torch.testing.assert_close(half(x), full(pooled), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="downsample"):
        VideoBaselineConfig(num_actions=K1, downsample=0)


def test_the_clip_is_chosen_on_validation_f1_and_reused(ds, tmp_path):
    from policies.experiments.video_rows import CLIP_CANDIDATES, choose_clip, format_clip_choice

    assert choose_clip(ds, TRAIN, VAL, tmp_path / "none", 0, 0, False) == (CLIP_CANDIDATES[0], [])
    # Without a sweep, the clip chosen earlier is kept and nothing is trained.
    assert choose_clip(ds, TRAIN, VAL, tmp_path / "none", 0, 0, False, default=(5, 1)) == (
        (5, 1), [])
    assert not (tmp_path / "none").exists()
    clip, records = choose_clip(ds, TRAIN, VAL, tmp_path / "clips", 1, 0, False)
    assert [(r["frames"], r["downsample"]) for r in records] == list(CLIP_CANDIDATES)
    f1 = [r["val_f1"] if r["val_f1"] == r["val_f1"] else -1.0 for r in records]
    best = max(range(len(records)), key=lambda i: (f1[i], records[i]["val_ap"]))
    assert clip == CLIP_CANDIDATES[best]
    for h, d in CLIP_CANDIDATES:
        cfg = json.loads((tmp_path / "clips" / f"h{h}_d{d}" / "video_baseline_config.json")
                         .read_text())["model"]
        assert (cfg["history"], cfg["downsample"]) == (h, d)
    stamp = os.path.getmtime(tmp_path / "clips" / "h5_d1" / "best.pt")
    assert choose_clip(ds, TRAIN, VAL, tmp_path / "clips", 1, 0, False) == (clip, records)
    assert os.path.getmtime(tmp_path / "clips" / "h5_d1" / "best.pt") == stamp  # not retrained
    table = format_clip_choice({"a_lobby": {"clip": list(clip), "clip_candidates": records}})
    assert table.count("| a_lobby |") == len(CLIP_CANDIDATES) and table.count("| yes |") == 1
