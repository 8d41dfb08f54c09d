"""docs/reference.md stays true: its key tables list exactly what the env returns.

The page's tables are parsed by their headings; a key's name is the first backticked word of
its row's first column. Adding an observation key, an ``info`` key, an ``executed_action`` field
or a reward term without documenting it (or documenting one that is gone) fails here.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import registry

import envs
from envs import ENV_IDS, SELF_MEMORY_IDS
from envs.lobby_env import LobbyGreetingEnv
from lobby_sim.config import RewardConfig
from lobby_sim.snapshot import CLASS_NAMES

# pytest turns DeprecationWarnings back on in every test, over the filter `import envs` sets
# for gymnasium's "v0 is out of date" notice on our own v0 ids.
pytestmark = pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")

DOC = Path(__file__).resolve().parents[2] / "docs" / "reference.md"

# Sizes unlike the defaults, so a documented shape has to follow N, M and D to pass.
HISTORY, MAX_TOKENS, FEATURE_DIM = 3, 7, 16
OVERRIDES = {"sensor.feature_dim": FEATURE_DIM, "sensor.max_tokens": MAX_TOKENS}


def table(heading: str) -> list[list[str]]:
    """The cells of the body rows of the first table after the line ``heading``."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    assert heading in lines, f"{DOC.name}: no heading {heading!r}"
    rows: list[list[str]] = []
    for line in lines[lines.index(heading) + 1:]:
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break
        elif line.startswith("#"):
            break
    assert len(rows) > 2, f"{DOC.name}: no table under {heading!r}"
    assert set(rows[1][0]) <= set("-: "), f"{DOC.name}: {heading!r}: row 2 is no separator"
    return rows[2:]


def code(cell: str) -> str:
    """The first backticked word of a cell."""
    m = re.search(r"`([^`]+)`", cell)
    assert m, f"{DOC.name}: no `name` in table cell {cell!r}"
    return m.group(1)


def names(heading: str) -> list[str]:
    return [code(row[0]) for row in table(heading)]


def rollout(env_id: str):
    """(observations, infos) after reset and after steps that start an action and idle."""
    env = gym.make(env_id, history=HISTORY, overrides=OVERRIDES)
    obs, info = env.reset(seed=0)
    seen = [(obs, info)]
    start = np.ones(1 + MAX_TOKENS, np.int64)  # action 1, every target bit set
    for action in (start, None, None):
        obs, _, _, _, info = env.step(info["expert_action"] if action is None else action)
        seen.append((obs, info))
    assert seen[1][1]["executed_action"]["id"] == 1, "the first step should start an action"
    env.close()
    return env, seen


@pytest.fixture(scope="module", params=ENV_IDS)
def run(request):
    return request.param, *rollout(request.param)


def test_documented_observation_keys_are_the_envs(run):
    env_id, env, seen = run
    rows = table("### Observation keys")
    documented = {code(r[0]) for r in rows if env_id in SELF_MEMORY_IDS or "v0" in r[1]}
    assert set(env.observation_space.spaces) == documented
    for obs, _ in seen:
        assert set(obs) == documented


def test_documented_observation_shapes_and_dtypes_hold(run):
    env_id, env, seen = run
    sizes = {"N": HISTORY, "M": MAX_TOKENS, "D": FEATURE_DIM}
    for row in table("### Observation keys"):
        key = code(row[0])
        if key not in env.observation_space.spaces:
            continue
        shape = tuple(sizes[s] if s in sizes else int(s) for s in re.findall(r"\w+", row[2]))
        dtype = np.dtype(row[3])
        space = env.observation_space[key]
        assert (space.shape, space.dtype) == (shape, dtype), key
        for obs, _ in seen:
            assert (obs[key].shape, obs[key].dtype) == (shape, dtype), key


def test_documented_info_keys_are_the_envs(run):
    _, _, seen = run
    documented = set(names("## `info` keys"))
    fields = set(names("### `executed_action` fields"))
    for _, info in seen:
        assert set(info) == documented
        assert set(info["executed_action"]) == fields


def test_documented_reward_terms_are_info_rewards(run):
    _, _, seen = run
    rows = table("## Reward terms")
    terms = [code(r[0]) for r in rows]
    for _, info in seen:
        assert list(info["rewards"]) == terms
    defaults = {f.name: f.default for f in dataclasses.fields(RewardConfig)}
    assert set(defaults) == set(terms)
    for row in rows:
        term = code(row[0])
        assert code(row[1]) == f"rewards.{term}"
        assert float(row[2]) == defaults[term], term


def test_documented_ids_and_registered_kwargs():
    rows = table("## Registered ids")
    assert [code(r[0]) for r in rows] == list(ENV_IDS)
    for row in rows:
        kwargs = {k: ast.literal_eval(v) for k, v in
                  (c.split("=", 1) for c in re.findall(r"`([^`]+)`", row[1]))}
        assert kwargs == registry[code(row[0])].kwargs, row[0]


def test_documented_make_kwargs_and_defaults():
    params = inspect.signature(LobbyGreetingEnv.__init__).parameters
    expected = {n: p.default for n, p in params.items() if n != "self"}
    rows = table("### `gym.make` arguments")
    documented = {code(r[0]): ast.literal_eval(code(r[1])) for r in rows}
    assert documented == expected


def test_documented_class_ids():
    rows = table("### Class ids")
    assert [(int(r[0]), code(r[1]) if "`" in r[1] else r[1].split()[0]) for r in rows] == list(
        enumerate(CLASS_NAMES))


def test_documented_render_modes():
    assert LobbyGreetingEnv.metadata == {"render_modes": ["rgb_array"], "render_fps": 4}
    documented = names("## Rendering")
    assert documented[:3] == ["None", '"rgb_array"', '"rgb_array_list"']
    assert envs.ENV_IDS  # the ids are registered by the import above
