"""Offline metrics: the run's own library's categories, the event level at the acting threshold."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from envs.dataset import EpisodeDataset, generate
from lobby_sim.actions import ActionLibrary, default_library
from policies.common.metrics import combine_event_scores, event_scores
from policies.eval.offline import offline_metrics


def _rotated(lib: ActionLibrary) -> ActionLibrary:
    """The shipped actions rotated by K/2: the same K, other categories at most ids."""
    order = [0] + [(i - 1 + lib.size // 2) % lib.size + 1 for i in range(1, len(lib))]
    actions = [lib.actions[0]] + [dataclasses.replace(lib.actions[j], id=i)
                                  for i, j in enumerate(order[1:], 1)]
    return ActionLibrary(actions, lib.text_embeddings[order], version="rotated")


def test_category_agreement_uses_the_given_librarys_categories(tmp_path):
    generate(tmp_path / "d", "a_lobby", 2, 0,
             overrides={"sensor.feature_dim": 16, "episode.seconds": 60.0}, progress=False)
    ds = EpisodeDataset(tmp_path / "d")
    items = np.array([(i, k) for i in range(len(ds.shards)) for k in range(ds.shards[i].steps)])
    rng = np.random.default_rng(0)
    expert = np.concatenate([np.asarray(sh["expert"][:, 0]) for sh in ds.shards])
    assert (expert > 0).sum() >= 3
    # The "model" always proposes the action id of the expert's first trigger.
    proposal = np.full(len(items), expert[expert > 0][0])
    scores = {"items": items, "trigger": rng.random(len(items)),
              "actor_pick": np.zeros(len(items), np.int64), "argmax_action": proposal}
    shipped, custom = default_library(), _rotated(default_library())
    assert len(custom) == len(shipped)

    def by_hand(lib):
        fired = expert > 0
        return np.mean([lib.actions[int(p)].category == lib.actions[int(e)].category
                        for p, e in zip(proposal[fired], expert[fired])])

    assert by_hand(custom) != by_hand(shipped)
    for lib in (custom, shipped):
        res = offline_metrics(scores, ds, 0.5, lib)
        assert res["category_agreement"] == pytest.approx(by_hand(lib))
    with pytest.raises(ValueError, match="threshold: expected a finite number"):
        offline_metrics(scores, ds, float("nan"), shipped)


def test_the_event_level_at_the_acting_threshold_fires_where_the_robot_acts(tmp_path):
    generate(tmp_path / "d", "a_lobby", 2, 0,
             overrides={"sensor.feature_dim": 16, "episode.seconds": 60.0}, progress=False)
    ds = EpisodeDataset(tmp_path / "d")
    lib = default_library()
    items = np.array([(i, k) for i in range(len(ds.shards)) for k in range(ds.shards[i].steps)])
    expert = np.concatenate([np.asarray(sh["expert"][:, 0]) for sh in ds.shards])
    # Trigger scores in (0.6, 1) at the expert's triggers, (0, 0.8) elsewhere: a higher
    # threshold fires less, so the two operating points give different events.
    rng = np.random.default_rng(1)
    trigger = np.where(expert > 0, 0.6 + 0.4 * rng.random(len(items)),
                       0.8 * rng.random(len(items)))
    actions = np.full(len(items), 1)
    scores = {"items": items, "trigger": trigger, "actor_pick": np.zeros(len(items), np.int64),
              "argmax_action": actions}
    without = offline_metrics(scores, ds, 0.5, lib)
    assert "event_busy_acting" not in without and "acting_threshold" not in without
    same = offline_metrics(scores, ds, 0.5, lib, acting_threshold=0.5)
    assert same["event_busy_acting"] == same["event_busy"]
    res = offline_metrics(scores, ds, 0.5, lib, acting_threshold=0.75)
    assert res["acting_threshold"] == 0.75
    # The per-step metrics stay at the operating point.
    assert res["trigger_only"] == without["trigger_only"]
    assert res["event_busy"] == without["event_busy"]
    by_hand = []
    for i, sh in enumerate(ds.shards):
        sel = items[:, 0] == i
        t = np.asarray(sh["time"], float)
        ids = np.asarray(sh["expert"][:, 0])
        by_hand.append(event_scores(t, trigger[sel] >= 0.75, t[ids > 0], tolerance=0.5,
                                    refractory=np.full(sel.sum(), lib.duration(1))))
    assert res["event_busy_acting"] == combine_event_scores(by_hand)
    assert res["event_busy_acting"]["n_pred"] < res["event_busy"]["n_pred"]
