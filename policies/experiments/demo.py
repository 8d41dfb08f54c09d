"""``make demo`` / ``lobby-sim demo``: the main job end to end on a small default.

1. how a model is made: generate A- and B-lobby datasets, behaviour-clone TFVT (and the
   ablations and the video baseline), evaluate offline: a small Table I (``table1/``);
2. the simulated user study on held-out A-lobby episodes: the pretrained TFVT shipped with the
   package (:mod:`policies.train.pretrained`; trained at a scale this demo cannot afford), the
   TFVT just trained, the reactive (wake-word) policy and the scripted expert (``online/``);
3. a rerun recording of the pretrained TFVT acting in the A-lobby (``demo.rrd``) and a
   top-down picture (``lobby.png``);
4. ``report.md``, which says what is compared, what each figure means and what to expect at
   this scale (:mod:`policies.experiments.demo_report`); last, ``manifest.json`` (command,
   scale, seeds, the files, wall times, versions).

Progress is one line, ``stage k/n: <what>``, over the whole job.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any

from lobby_sim.atomic_write import save_json, save_text
from policies.common.provenance import provenance

DEMO_EPISODES = {"micro": 2, "tiny": 40, "small": 60}
"""User-study episodes per policy at each demo scale (40: the intervals of the pretrained TFVT
and the reactive policy separate; docs/pretrained.md has 100)."""

RECORD_SECONDS = {"micro": 5.0, "tiny": 60.0, "small": 60.0}
"""Simulated seconds of the rerun recording at each demo scale."""

ONLINE_SEED = 90_000
"""First seed of the user study's episodes and the seed of the recording (held out from the
demo's training data and the pretrained model's)."""

WORKERS = 2
"""Processes of the user study (its episodes depend on their seeds alone)."""

PRETRAINED_ROW = "TFVT (pretrained)"
TINY_ROW = "TFVT (trained by this demo)"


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


class Stages:
    """One progress line over the demo's stages: ``stage k/n: <what> [elapsed]``."""

    def __init__(self, total: int, enabled: bool) -> None:
        from tqdm import tqdm

        self.k, self.total = 0, total
        self.bar = tqdm(total=total, disable=not enabled, bar_format="{desc} [{elapsed}]",
                        dynamic_ncols=True)

    def __call__(self, name: str) -> None:
        """Stage ``name`` starts (the previous one is done)."""
        self.k += 1
        self.bar.n = self.k - 1
        self.bar.set_description_str(f"stage {self.k}/{self.total}: {name}")

    def close(self) -> None:
        """The whole job is done (or stopped)."""
        self.bar.n = self.total
        self.bar.set_description_str(f"stage {self.total}/{self.total}: done", refresh=False)
        self.bar.close()  # draws the final state once


def _pretrained_available() -> bool:
    from policies.train.pretrained import weights_path
    from policies.train.run_manifest import RunError

    try:
        weights_path()
    except RunError:
        return False
    return True


def run_demo(out: str | os.PathLike[str], scale: str = "tiny", progress: bool = True,
             command: str = "") -> Path:
    """Run the demo into ``out``; returns the path of the report."""
    from policies.eval.online import evaluate_online, markdown_table
    from policies.experiments.demo_report import demo_report
    from policies.experiments.table1 import METHODS, run_table1, stage_count
    from policies.experiments.visualize import visualize
    from policies.train.pretrained import PRETRAINED

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stamps: dict[str, float] = {}
    # The rows on the camera's tokens: the privileged-state ceiling would add its own four
    # datasets and a run to the front door (``lobby-sim table1`` has it).
    methods = [m for m, spec in METHODS.items() if spec.get("features", "tokens") == "tokens"]
    stages = Stages(stage_count(methods) + 3, progress)
    try:
        table = run_table1(out / "table1", scale, on_stage=stages, methods=methods)
        stamps["Table I (data, training, evaluation)"] = time.perf_counter() - t0
        run = out / "table1" / "runs" / "TFVT-HRI"
        pretrained = _pretrained_available()
        names = {PRETRAINED: PRETRAINED_ROW} if pretrained else {}
        names.update({str(run): TINY_ROW, "reactive": "reactive (wake word)",
                      "expert": "expert (scripted)"})
        stages(f"user study ({DEMO_EPISODES[scale]} episodes x {len(names)} policies)")
        t = time.perf_counter()
        results, _ = evaluate_online(list(names), "a_lobby", DEMO_EPISODES[scale], ONLINE_SEED,
                                     out_dir=out / "online", progress=False, command=command,
                                     workers=WORKERS)
        by_row = {names[n]: results[Path(n).name] for n in names}
        stamps["user study"] = time.perf_counter() - t
        stages("rerun recording of " + ("the pretrained TFVT" if pretrained else "TFVT"))
        t = time.perf_counter()
        recorded = PRETRAINED if pretrained else str(run)
        rec = visualize("a_lobby", recorded, RECORD_SECONDS[scale], ONLINE_SEED,
                        out / "demo.rrd", command=command)
        stamps["rerun recording"] = time.perf_counter() - t
        stages("report")
        save_lobby_picture(out / "lobby.png")
        for name in ("loss_curve.png",):
            if (run / name).is_file():
                shutil.copyfile(run / name, out / name)
        pr = run / "pr_a_lobby_test.png"
        if pr.is_file():
            shutil.copyfile(pr, out / "pr_a_lobby.png")
        total = time.perf_counter() - t0
        facts: dict[str, Any] = {
            "scale": scale, "wall_seconds": total, "stage_seconds": stamps,
            "episodes": DEMO_EPISODES[scale], "seed": ONLINE_SEED,
            "record_seconds": RECORD_SECONDS[scale], "recorded": recorded,
            "greetings": rec["greetings"], "recording": str(out / "demo.rrd"),
            "pretrained": pretrained}
        save_text(out / "report.md", demo_report(table, by_row, markdown_table(by_row), facts,
                                                 out))
        save_json(out / "manifest.json", provenance(
            "demo", command, scale=scale, scenario="a_lobby", table1_seed=0,
            online={"episodes": DEMO_EPISODES[scale],
                    "seeds": list(range(ONLINE_SEED, ONLINE_SEED + DEMO_EPISODES[scale])),
                    "policies": list(names)},
            recording={"seed": ONLINE_SEED, "seconds": RECORD_SECONDS[scale],
                       "policy": recorded},
            picture=PICTURE,
            outputs=sorted(p.name for p in out.iterdir() if p.name != "manifest.json"),
            wall_seconds=total, stage_seconds=stamps))
    finally:
        stages.close()
    return out / "report.md"
