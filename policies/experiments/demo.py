"""``make demo`` / ``lobby-sim demo``: the main job end to end on a small default.

1. generate A- and B-lobby datasets, behaviour-clone TFVT (and the ablations and baselines),
   evaluate offline: a small Table I;
2. the simulated user study: the behaviour-cloned TFVT beside the reactive (wake-word) policy
   and the scripted expert on the same held-out episodes;
3. a rerun recording of TFVT acting in the A-lobby, and a top-down picture;
4. ``OUT/report.md`` with the tables, the plots and the command to open the recording;
   last, ``OUT/manifest.json`` (command, scale, seeds, the files, wall times, versions).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from lobby_sim.atomic_write import save_json, save_text
from policies.common.provenance import provenance

DEMO_EPISODES = {"micro": 2, "tiny": 6, "small": 20}
"""User-study episodes per policy at each demo scale."""

RECORD_SECONDS = {"micro": 5.0, "tiny": 45.0, "small": 60.0}
"""Simulated seconds of the rerun recording at each demo scale."""


ONLINE_SEED = 90_000
"""First seed of the user study's episodes and the seed of the recording (held out)."""

PICTURE = {"env": "LobbyGreeting-v1", "overrides": {"arrivals.rate_per_minute": 12.0},
           "seed": 3, "expert_steps": 40, "size": (640, 480)}
"""What the lobby picture shows: the env, its overrides, the reset seed, how many steps the
expert acts first (40 steps = 10 s), and the image's (width, height) [px]."""


def save_lobby_picture(path: str | os.PathLike[str]) -> Path:
    """Write the top-down picture of the A-lobby (:data:`PICTURE`) to ``path``, a PNG.

    The demo's ``lobby.png`` and the README's ``docs/lobby.png`` (``make picture``) are both
    this picture, so the README shows what the demo makes.
    """
    import gymnasium as gym

    import envs  # noqa: F401
    from lobby_sim.viz.topdown import render_topdown, save_png

    env = gym.make(PICTURE["env"], overrides=dict(PICTURE["overrides"]))
    _, info = env.reset(seed=PICTURE["seed"])
    for _ in range(PICTURE["expert_steps"]):
        _, _, _, _, info = env.step(info["expert_action"])
    base = env.unwrapped
    snap = base.last_snapshot
    save_png(path, render_topdown(base.cfg, snap, size=PICTURE["size"],
                                  targets=snap.robot_targets))
    env.close()
    return Path(path)


def run_demo(out: str | os.PathLike[str], scale: str = "tiny", progress: bool = True,
             command: str = "") -> Path:
    """Run the demo into ``out``; returns the path of the report."""
    from policies.eval.online import evaluate_online
    from policies.experiments.table1 import run_table1
    from policies.experiments.visualize import visualize

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stamps = {}
    table = run_table1(out / "table1", scale, progress=progress)
    stamps["Table I (data, training, evaluation)"] = time.perf_counter() - t0
    run = out / "table1" / "runs" / "TFVT-HRI"
    t = time.perf_counter()
    _, online = evaluate_online([str(run), "reactive", "expert"], "a_lobby",
                                DEMO_EPISODES[scale], ONLINE_SEED, out_dir=out / "online",
                                progress=progress, command=command)
    stamps["user study"] = time.perf_counter() - t
    t = time.perf_counter()
    rec = visualize("a_lobby", str(run), RECORD_SECONDS[scale], ONLINE_SEED, out / "demo.rrd",
                    command=command)
    stamps["rerun recording"] = time.perf_counter() - t
    save_lobby_picture(out / "lobby.png")
    for name in ("loss_curve.png",):
        if (run / name).is_file():
            shutil.copyfile(run / name, out / name)
    pr = run / "pr_a_lobby_test.png"
    if pr.is_file():
        shutil.copyfile(pr, out / "pr_a_lobby.png")
    total = time.perf_counter() - t0
    report = out / "report.md"
    lines = [
        "# lobby-sim demo report", "",
        f"Scale `{scale}`; wall time {total / 60:.1f} min "
        + "(" + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stamps.items()) + ").", "",
        "![the A-lobby from above](lobby.png)", "",
        "## Offline evaluation (a small Table I)", "",
        table["text"].split("\n", 2)[2].split("## The paper's Table I")[0].strip(), "",
        "![TFVT BC loss curve](loss_curve.png) ![precision-recall, A-lobby](pr_a_lobby.png)", "",
        "## Simulated user study (A-lobby, held-out seeds)", "", online, "",
        "![rates](online/online.png)", "",
        "## Recording", "",
        f"TFVT acting in the A-lobby for {RECORD_SECONDS[scale]:.0f} s ({rec['greetings']} "
        "actions): open it with", "",
        f"    rerun {out / 'demo.rrd'}", "",
        "The paper's Table I for reference is in `table1/table1.md`.",
    ]
    save_text(report, "\n".join(lines) + "\n")
    save_json(out / "manifest.json", provenance(
        "demo", command, scale=scale, scenario="a_lobby", table1_seed=0,
        online={"episodes": DEMO_EPISODES[scale],
                "seeds": list(range(ONLINE_SEED, ONLINE_SEED + DEMO_EPISODES[scale])),
                "policies": [str(run), "reactive", "expert"]},
        recording={"seed": ONLINE_SEED, "seconds": RECORD_SECONDS[scale]},
        picture=PICTURE,
        outputs=sorted(p.name for p in out.iterdir() if p.name != "manifest.json"),
        wall_seconds=total, stage_seconds=stamps))
    return report
