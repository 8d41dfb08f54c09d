"""When the reward's ``missed`` term is paid, measured: the check behind docs/reward_design.md.

``missed`` (-0.5, :class:`lobby_sim.config.RewardConfig`) is the only term that pays for
*not* acting, and it is paid when a receptive visitor leaves the lobby unserved, not when the
moment to greet them passes. This module measures how long after that moment (the visitor's
first step into the robot's social zone) it comes, and how many such visitors are still in the
lobby when the episode is truncated (they never pay it). Run it as
``python -m policies.experiments.reward_design [--scenario S] [--episodes E] [--seed N]``.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np


def missed_delays(scenario: str = "a_lobby", episodes: int = 20, seed: int = 70_000,
                  overrides: dict | None = None) -> dict[str, Any]:
    """Under the silent policy (never acts), when each receptive visitor's ``missed`` is paid.

    Returns:
        ``receptive`` (visitors with a receptive intention who entered the social zone),
        ``left`` (of them, how many left within the episode: those pay ``missed``),
        ``delays_s`` (per leaver, seconds from entering the zone to leaving), ``policy_hz``,
        and ``discount_at_median`` (γ = 0.98 per decision raised to the median delay in
        decisions: the weight PPO's return gives that penalty at the moment to greet).
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)
    from lobby_sim.responses import is_receptive

    env = gym.make("LobbyGreeting-v0", scenario=scenario, overrides=overrides).unwrapped
    null = np.zeros(env.action_space.shape, np.int64)
    receptive, delays = 0, []
    for s in range(seed, seed + episodes):
        env.reset(seed=s)
        truncated = False
        while not truncated:
            _, _, _, truncated, _ = env.step(null)
        for v in env.visitors.values():
            if is_receptive(v["intention"]) and v["zone_time"] is not None:
                receptive += 1
                if v["left"] is not None:
                    delays.append(v["left"] - v["zone_time"])
    env.close()
    hz = env.cfg.episode.policy_hz
    d = np.asarray(delays, float)
    median = float(np.median(d)) if d.size else float("nan")
    return {"receptive": receptive, "left": int(d.size), "delays_s": d.tolist(),
            "policy_hz": hz, "median_s": median,
            "discount_at_median": float(0.98 ** (median * hz)) if d.size else float("nan")}


def main(argv: list[str] | None = None) -> int:
    """Print the measurement as one markdown table row."""
    p = argparse.ArgumentParser(prog="python -m policies.experiments.reward_design",
                                description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="a_lobby")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=70_000)
    args = p.parse_args(argv)
    r = missed_delays(args.scenario, args.episodes, args.seed)
    d = np.asarray(r["delays_s"])
    if not d.size:
        print(f"{args.scenario}: no receptive visitor left within {args.episodes} episodes")
        return 0
    print("| scenario | receptive visitors | left unserved within the episode | delay median "
          "[p25, p75] s | share > 12 s | γ^delay at the median |")
    print("|---|---:|---:|---|---:|---:|")
    print(f"| {args.scenario} | {r['receptive']} | {r['left']} | {r['median_s']:.1f} "
          f"[{np.percentile(d, 25):.1f}, {np.percentile(d, 75):.1f}] | "
          f"{(d > 12).mean():.2f} | {r['discount_at_median']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
