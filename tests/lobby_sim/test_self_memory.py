"""The robot's memory of whom it addressed, without an env: matching, recency, forgetting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lobby_sim.config import ConfigError, SelfMemoryConfig, load_scenario
from lobby_sim.self_memory import SelfMemory, greedy_match
from lobby_sim.snapshot import CLASS_BACKPACK, CLASS_PERSON

M, D = 6, 64
CFG = SelfMemoryConfig(tau=10.0, match_threshold=0.6, ema=0.3, forget_after=5.0)


def _looks(n: int, seed: int = 0) -> np.ndarray:
    """(n, D) appearances of n different people (random directions: cosine near 0)."""
    return np.random.default_rng(seed).standard_normal((n, D)).astype(np.float32) * 3.0


def _noisy(f: np.ndarray, rng: np.random.Generator, noise: float = 0.3) -> np.ndarray:
    """``f`` seen again: the same direction plus noise (cosine about 0.95)."""
    return f + noise * np.linalg.norm(f) / math.sqrt(D) * rng.standard_normal(D).astype(
        np.float32)


def _frame(people: dict[int, np.ndarray], classes: dict[int, int] | None = None,
           padding: dict[int, np.ndarray] | None = None):
    """(features, classes, mask) of M slots: ``people`` by slot, the rest padding.

    ``padding`` puts a feature into a padding slot (mask 0), as a corrupt buffer might.
    """
    feats = np.zeros((M, D), np.float32)
    cls = np.zeros(M, np.int64)
    mask = np.zeros(M, np.int8)
    for slot, f in people.items():
        feats[slot], cls[slot], mask[slot] = f, CLASS_PERSON, 1
    for slot, c in (classes or {}).items():
        cls[slot] = c
    for slot, f in (padding or {}).items():
        feats[slot] = f
    return feats, cls, mask


def test_an_addressed_person_is_recognised_with_a_decaying_recency():
    rng = np.random.default_rng(1)
    a, b = _looks(2)
    mem = SelfMemory(CFG, M)
    mem.start_action(a[None], now=0.0)
    recency = []
    for k in range(1, 13):
        now = 0.25 * k
        # A moves between slots; B, never addressed, is always beside them.
        out, _ = mem.observe(*_frame({k % 3: _noisy(a, rng), 4: _noisy(b, rng)}), now, False)
        assert out[k % 3, 0] >= CFG.match_threshold and out[k % 3, 0] <= 1.0
        assert out[k % 3, 1] == pytest.approx(math.exp(-now / CFG.tau), rel=1e-6)
        assert (out[4] == 0).all(), "an unaddressed person is not recognised"
        others = [s for s in range(M) if s not in (k % 3, 4)]
        assert (out[others] == 0).all(), "padding gives zeros"
        recency.append(out[k % 3, 1])
    assert recency[0] > 0.97 and np.all(np.diff(recency) < 0)


def test_padding_and_non_person_tokens_are_never_matched():
    a = _looks(1)[0]
    mem = SelfMemory(CFG, M)
    mem.start_action(a[None], now=0.0)
    # The addressed person's very feature, but in a padding slot and on a backpack token.
    out, _ = mem.observe(*_frame({1: a}, classes={1: CLASS_BACKPACK}, padding={3: a}), 0.25,
                         False)
    assert (out == 0).all()
    out, _ = mem.observe(*_frame({5: a}), 0.5, False)
    assert out[5, 1] > 0 and (np.delete(out, 5, axis=0) == 0).all()


def test_an_entry_unseen_for_forget_after_is_forgotten():
    rng = np.random.default_rng(2)
    a = _looks(1)[0]
    mem = SelfMemory(CFG, M)
    mem.start_action(a[None], now=0.0)
    empty = _frame({})
    for now in np.arange(0.25, 4.0, 0.25):  # out of view for less than forget_after
        mem.observe(*empty, float(now), False)
    out, _ = mem.observe(*_frame({0: _noisy(a, rng)}), 4.0, False)
    assert out[0, 1] == pytest.approx(math.exp(-0.4)), "seen again within forget_after"
    for now in np.arange(4.25, 9.5, 0.25):  # now away for longer than forget_after (5 s)
        mem.observe(*empty, float(now), False)
    assert not mem.entries
    out, _ = mem.observe(*_frame({0: _noisy(a, rng)}), 9.5, False)
    assert (out == 0).all()


def test_robot_state_busy_and_recency_of_the_last_start():
    a = _looks(1)[0]
    mem = SelfMemory(CFG, M)
    _, robot = mem.observe(*_frame({}), 0.0, False)
    np.testing.assert_array_equal(robot, [0.0, 0.0])  # never started an action
    mem.start_action(np.zeros((0, D), np.float32), now=1.0)  # an action without targets
    assert not mem.entries
    _, robot = mem.observe(*_frame({0: a}), 3.0, True)
    assert robot.dtype == np.float32
    np.testing.assert_allclose(robot, [1.0, math.exp(-0.2)], rtol=1e-6)
    _, robot = mem.observe(*_frame({}), 11.0, False)
    np.testing.assert_allclose(robot, [0.0, math.exp(-1.0)], rtol=1e-6)


def test_addressing_someone_again_renews_their_entry():
    rng = np.random.default_rng(3)
    a = _looks(1)[0]
    mem = SelfMemory(CFG, M)
    mem.start_action(a[None], now=0.0)
    mem.observe(*_frame({0: _noisy(a, rng)}), 5.0, False)
    mem.start_action(_noisy(a, rng)[None], now=5.0)
    assert len(mem.entries) == 1
    out, _ = mem.observe(*_frame({2: _noisy(a, rng)}), 5.25, False)
    assert out[2, 1] == pytest.approx(math.exp(-0.025))


def test_matching_is_one_to_one_best_pairs_first():
    rng = np.random.default_rng(4)
    a = _looks(1)[0]
    mem = SelfMemory(CFG, M)
    mem.start_action(a[None], now=0.0)
    close, closer = _noisy(a, rng, 0.5), _noisy(a, rng, 0.1)
    out, _ = mem.observe(*_frame({0: close, 1: closer}), 0.25, False)
    assert out[1, 1] > 0 and out[0, 1] == 0
    sim = np.array([[0.9, 0.8], [0.95, 0.1], [0.7, 0.65]])
    assert greedy_match(sim, 0.6) == [(1, 0), (0, 1)]
    assert greedy_match(sim, 0.99) == []


def test_the_moving_average_follows_a_slowly_changing_look():
    """A person turning round changes their features; the refreshed entry keeps up."""
    a, b = _looks(2, seed=5)
    b *= np.linalg.norm(a) / np.linalg.norm(b)
    found = {}
    for ema in (0.0, 0.3):
        mem = SelfMemory(SelfMemoryConfig(match_threshold=0.6, ema=ema), M)
        mem.start_action(a[None], now=0.0)
        for k in range(1, 41):  # from a's look to b's, over 10 s
            w = k / 40
            out, _ = mem.observe(*_frame({0: (1 - w) * a + w * b}), 0.25 * k, False)
        found[ema] = out[0, 1] > 0
    assert found == {0.0: False, 0.3: True}


def test_observe_refuses_frames_of_another_size():
    mem = SelfMemory(CFG, M)
    with pytest.raises(ValueError, match="expected 6 token slots"):
        mem.observe(np.zeros((4, D)), np.zeros(4), np.zeros(4), 0.0, False)


@pytest.mark.parametrize("field, value, message", [
    ("tau", 0.0, r"self_memory.tau: expected a positive time \[s\], got 0.0"),
    ("match_threshold", 1.5, r"self_memory.match_threshold: expected a cosine similarity"),
    ("ema", -0.1, r"self_memory.ema: expected a weight in \[0, 1\]"),
    ("forget_after", -1.0, r"self_memory.forget_after: expected a positive time"),
])
def test_bad_parameters_are_one_line_errors_naming_the_field(field, value, message):
    with pytest.raises(ConfigError, match=message) as exc:
        load_scenario("a_lobby", {f"self_memory.{field}": value})
    assert "\n" not in str(exc.value)


def test_the_section_loads_from_yaml(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("base: b_lobby\nself_memory: {match_threshold: 0.7, tau: 5}\n")
    cfg = load_scenario(path)
    assert cfg.self_memory == SelfMemoryConfig(tau=5.0, match_threshold=0.7)
    path.write_text("base: a_lobby\nself_memory: {threshold: 0.7}\n")
    with pytest.raises(ConfigError, match="did you mean self_memory.match_threshold"):
        load_scenario(path)
