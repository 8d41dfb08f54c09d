"""The simulated user study: its statistics, the reactive control, the built-in policies."""

from __future__ import annotations

import numpy as np
import pytest

from policies.eval.online import markdown_table, run_episodes, summarise


def episodes(engaged, receptive, rewards):
    return [{"seed": i, "reward": r, "receptive": n, "engaged": e, "greetings": n,
             "false_greetings": 0, "responses": n, "annoyed": 0, "latencies": [1.0]}
            for i, (e, n, r) in enumerate(zip(engaged, receptive, rewards))]


def test_summary_rates_and_intervals():
    s = summarise(episodes([1, 2, 3, 4], [2, 2, 4, 4], [1.0, 2.0, 3.0, 4.0]))
    m, lo, hi = s["success"]
    assert m == pytest.approx(10 / 12) and lo <= m <= hi
    m, lo, hi = s["reward"]
    assert m == pytest.approx(2.5) and lo < 2.5 < hi
    assert "| policy | success rate |" in markdown_table({"x": s})


def _greetings(policy_name, seeds, over):
    """Each executed greeting's targets with what they were doing when it was chosen."""
    import gymnasium as gym

    import envs  # noqa: F401
    from policies.eval.agents import make_policy

    env = gym.make("LobbyGreeting-v0", scenario="a_lobby", overrides=over).unwrapped
    policy, reset_hook = make_policy(policy_name, env, seeds[0])
    out = []
    for seed in seeds:
        _, info = env.reset(seed=seed)
        reset_hook()
        truncated = False
        while not truncated:
            action = policy(env, info)
            snap = env.last_snapshot  # what the policy saw
            _, _, _, truncated, info = env.step(action)
            ex = info["executed_action"]
            if ex["id"]:
                rows = [snap.index_of(pid) for pid in ex["targets"]]
                dist = snap.distances_to_robot()
                out.append([{"pid": pid, "row": r, "phase": str(snap.phase[r]) if r >= 0 else "",
                             "waving": bool(snap.waving[r]) if r >= 0 else False,
                             "distance": float(dist[r]) if r >= 0 else np.inf}
                            for pid, r in zip(ex["targets"], rows)])
    return out


def _addressed_the_robot(target):
    from lobby_sim.reactive import WAKE_DISTANCE

    return (target["row"] >= 0 and target["phase"] == "wait_service" and target["waving"]
            and target["distance"] < WAKE_DISTANCE)


def test_reactive_serves_only_those_who_address_it_and_expert_beats_it():
    over = {"sensor.feature_dim": 16}
    seeds = list(range(701, 706))  # episodes where visitors come up and address the robot
    greetings = _greetings("reactive", seeds, over)
    assert len(greetings) >= 3
    for targets in greetings:  # one person each, and that person was calling the robot
        assert len(targets) == 1 and _addressed_the_robot(targets[0]), targets
    # The check can fail: the proactive expert greets people who never addressed it.
    expert_greetings = _greetings("expert", seeds[:2], over)
    assert any(not _addressed_the_robot(t) for ts in expert_greetings for t in ts)
    reactive = summarise(run_episodes("reactive", "a_lobby", len(seeds), seeds[0], over))
    expert = summarise(run_episodes("expert", "a_lobby", len(seeds), seeds[0], over))
    assert reactive["greetings"][0] == len(greetings)
    assert reactive["false_greeting"][0] == 0.0  # finite: there were greetings
    assert expert["success"][0] > reactive["success"][0]


def test_episode_reward_terms_sum_to_the_reward_and_fill_their_table():
    from policies.eval.online import reward_terms_table

    over = {"sensor.feature_dim": 16, "episode.seconds": 20.0}
    raw = {name: run_episodes(name, "a_lobby", 2, 321, overrides=over, progress=False)
           for name in ("expert", "random")}
    for eps in raw.values():
        for e in eps:
            assert set(e["reward_terms"]) == {"engage", "acknowledge", "ignore", "annoyed",
                                              "missed", "action_cost", "no_target"}
            assert sum(e["reward_terms"].values()) == pytest.approx(e["reward"])
    # The random policy starts actions all the time: it pays their cost; the expert engages.
    assert np.mean([e["reward_terms"]["action_cost"] for e in raw["random"]]) < \
        np.mean([e["reward_terms"]["action_cost"] for e in raw["expert"]])
    table = reward_terms_table(raw).splitlines()
    assert len(table) == 4 and table[2].startswith("| expert |")
    cells = table[3].strip("|").split("|")
    assert float(cells[-1]) == pytest.approx(np.mean([e["reward"] for e in raw["random"]]),
                                              abs=1e-3)


def test_the_silent_policy_never_acts_and_pays_only_for_the_visitors_it_missed():
    eps = run_episodes("silent", "a_lobby", 2, 321,
                       overrides={"sensor.feature_dim": 16, "episode.seconds": 90.0})
    for e in eps:
        assert e["greetings"] == 0 and e["responses"] == 0
        paid = {k for k, v in e["reward_terms"].items() if v != 0.0}
        assert paid <= {"missed"}
    assert sum(e["reward_terms"]["missed"] for e in eps) < 0  # someone receptive left unserved


def test_visitor_outcomes_and_categories_tell_how_from_when():
    from policies.eval.online import OUTCOMES, category_table, outcomes_table

    over = {"sensor.feature_dim": 16, "episode.seconds": 40.0}
    raw = {name: run_episodes(name, "a_lobby", 3, 331, overrides=over, progress=False)
           for name in ("expert", "silent")}
    for eps in raw.values():
        for e in eps:  # every receptive visitor has exactly one outcome
            assert sum(sum(row.values()) for row in e["outcomes"].values()) == e["receptive"]
            assert sum(row["engaged"] for row in e["outcomes"].values()) == e["engaged"]
    # The expert acts on its label: read at the step the action was chosen (not the next, where
    # the robot is busy and the label NULL), the two categories agree.
    expert_pairs = [k.split("|") for e in raw["expert"] for k in e["categories"]]
    assert expert_pairs and all(exp == chosen for _, exp, chosen in expert_pairs)
    assert all(not e["categories"] for e in raw["silent"])
    assert all(row["never greeted"] == sum(row.values())
               for e in raw["silent"] for row in e["outcomes"].values())
    table = outcomes_table(raw).splitlines()
    assert table[0].endswith(" | ".join(OUTCOMES) + " |")
    assert any(line.startswith("| silent |") and line.endswith("| 0 (0%) | 0 (0%) | "
                                                               + line.split("|")[3].strip()
                                                               + " (100%) |")
               for line in table)
    assert "| expert |" in category_table(raw)


def test_paired_table_compares_each_policy_with_the_first_on_the_same_seeds():
    from policies.eval.online import paired_table

    def eps(rewards, engaged, seeds=(1, 2, 3, 4, 5, 6)):
        return [{"seed": s, "reward": r, "engaged": g, "annoyed": 0}
                for s, r, g in zip(seeds, rewards, engaged)]

    base = eps([1.0, 2.0, 0.5, 1.5, 1.0, 2.0], [2, 3, 1, 2, 2, 3])
    better = eps([2.0, 3.0, 1.5, 2.5, 2.0, 3.0], [3, 4, 2, 3, 3, 4])  # +1 on every episode
    same = eps([1.0, 2.0, 0.5, 1.5, 1.0, 2.0], [2, 3, 1, 2, 2, 3])
    lines = paired_table({"bc": base, "ppo": better, "copy": same}).splitlines()
    assert lines[0].startswith("| policy − bc |")
    ppo = lines[2].split("|")
    assert ppo[1].strip() == "ppo" and ppo[2].strip() == "6"
    # Six same-signed differences: the two-sided sign-flip p is 2 / 2^6 (estimated by flips).
    for cell in (ppo[3], ppo[4]):
        diff, p = cell.strip().rstrip(")").split(" (p = ")
        assert diff == "+1.00" and float(p) == pytest.approx(2 / 64, abs=0.005)
    assert lines[3].split("|")[3].strip() == "+0.00 (p = 1.000)"
    with pytest.raises(ValueError, match="'ppo' and 'bc' ran on different episode seeds"):
        paired_table({"bc": base, "ppo": eps([1.0] * 6, [1] * 6, seeds=(7, 8, 9, 10, 11, 12))})


def test_evaluate_online_over_two_processes_equals_one(tiny_bc_run, tmp_path):
    import json

    from policies.cli.main import main

    small = ["--set", "sensor.feature_dim=16", "--set", "episode.seconds=10"]
    common = ["evaluate-online", "--policy", "random", str(tiny_bc_run), "--episodes", "3",
              "--seed", "900", *small]
    assert main([*common, "--out", str(tmp_path / "one")]) == 0
    assert main([*common, "--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    one, two = (json.loads((tmp_path / d / "online.json").read_text()) for d in ("one", "two"))
    assert one == two and [e["seed"] for e in two["episodes"]["random"]] == [900, 901, 902]
    # The policies acted differently, so the equality is not two copies of one episode.
    assert two["episodes"]["random"] != two["episodes"][str(tiny_bc_run)]
    # The manifest says what the run acted at: its own threshold in that lobby.
    from policies.eval.agents import run_threshold

    manifest = json.loads((tmp_path / "one" / "manifest.json").read_text())
    assert manifest["thresholds"] == {str(tiny_bc_run): run_threshold(tiny_bc_run, "a_lobby")}


def test_checkpoint_stamp_changes_when_a_run_or_an_exported_file_is_rewritten(tmp_path):
    import os

    from policies.eval.online import checkpoint_stamp

    assert checkpoint_stamp("reactive") == []
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_bytes(b"1")
    exported = tmp_path / "m.pt"
    exported.write_bytes(b"1")
    for policy, f in ((str(run), run / "best.pt"), (str(exported), exported)):
        before = checkpoint_stamp(policy)
        assert [name for name, _ in before] == [str(f)]
        os.utime(f, ns=(before[0][1] + 10**9, before[0][1] + 10**9))  # rewritten a second later
        assert checkpoint_stamp(policy) != before
