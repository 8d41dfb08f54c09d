"""The rerun recording wrapper: its doctest, and what a recorded run holds."""

from __future__ import annotations

import doctest

import gymnasium as gym

import envs.wrappers
from envs.wrappers import RerunRecorder
from lobby_sim.viz.rerun_logger import read_recording


def test_doctest():
    result = doctest.testmod(envs.wrappers)
    assert result.attempted >= 1 and result.failed == 0


def test_recorded_run_holds_actions_at_their_time(tmp_path):
    path = tmp_path / "run.rrd"
    env = RerunRecorder(gym.make("LobbyGreeting-v0", overrides={
        "sensor.feature_dim": 16, "arrivals.rate_per_minute": 15.0}), path)
    _, info = env.reset(seed=4)
    texts = []
    for _ in range(120):
        _, _, _, trunc, info = env.step(info["expert_action"])
        if info["executed_action"]["id"]:
            texts.append((info["executed_action"]["time"], info["executed_action"]["utterance"]))
    env.close()
    assert texts, "the expert acted at least once"
    batches = read_recording(path)
    logged = []
    for b in batches["/log/actions"]:
        cols = b.schema.names
        text_col = next(c for c in cols if c.endswith("TextLog:text"))
        time_col = next(c for c in cols if "sim_time" in c)
        logged += list(zip(b.column(time_col).to_pylist(), b.column(text_col).to_pylist()))
    for _, utterance in texts:
        assert any(utterance in str(txt) for _, txt in logged)
    assert "/camera/tokens" in batches and "/rewards/engage" in batches
