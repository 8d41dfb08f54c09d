"""DAgger: behaviour cloning, then rounds of learner rollouts, expert relabelling, retraining."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from lobby_sim.actions import ActionLibrary
from lobby_sim.atomic_write import save_json
from policies.model.tfvt import TFVT
from policies.train.run_dir import check_run_folder, claim_run_folder, release_run_folder
from policies.train.run_manifest import run_library
from policies.train.runs import train_run
from policies.train.validation import operating_threshold


def learner_rollouts(model: TFVT, threshold: float, library: ActionLibrary,
                     out: str | os.PathLike[str], scenario: str, episodes: int, seed: int,
                     feature_dim: int, name: str, progress: bool = True, command: str = ""
                     ) -> Path:
    """Roll the learner out and record the expert's labels of its visits: one DAgger round's data.

    The learner acts (greedy trigger-only decisions at ``threshold``); the dataset's labels are
    ``info["expert_action"]``, the expert's choice at every step whoever acts, so a visitor the
    learner leaves waiting is labelled again at each step until an action reaches them.

    Args:
        model: the learner.
        threshold: its trigger threshold H.
        library: the action library the model was trained with (its categories decode).
        out: the round's dataset folder (replaced if present).
        scenario: the lobby.
        episodes: episodes to roll out.
        seed: the first episode seed.
        feature_dim: the sensor's feature size D (that of the training data).
        name: the policy name recorded in the dataset's manifest.
        progress: show a progress bar.
        command: the command line, for the manifest.

    Returns:
        The dataset folder.
    """
    from envs.dataset import generate
    from policies.model.action_groups import action_groups
    from policies.model.inference import decide

    groups = action_groups(library)

    def learner(obs, info):
        return decide(model, obs, mode="trigger_only", threshold=threshold, greedy=True,
                      groups=groups)

    learner.name = name
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    generate(out, scenario, episodes, seed, policy=learner,
             overrides={"sensor.feature_dim": feature_dim}, progress=progress, command=command,
             self_memory=model.config.use_self_memory)
    return out


def dagger(data: list[str], out: str | os.PathLike[str], rounds: int, scenario: str,
           episodes_per_round: int = 10, seed: int = 10_000, epochs: int = 5,
           progress: bool = True, command: str = "", overwrite: bool = False,
           **train_kwargs: Any) -> dict[str, Any]:
    """DAgger: train BC, then repeat: roll out, relabel with the expert, aggregate, retrain.

    ``rounds`` rounds; each round's data lands in ``OUT/dagger_<r>`` (a normal dataset, made by
    :func:`learner_rollouts`). ``out`` is one run folder (:mod:`policies.train.run_dir`):
    refused when it is not empty unless ``overwrite``, and marked ``INCOMPLETE`` until the last
    round's manifest is written.
    """
    from envs.dataset import EpisodeDataset

    out = Path(out)
    check_run_folder(out, overwrite=overwrite)
    for d in data:  # the datasets first, so that a bad --data clears nothing
        EpisodeDataset(d, verify=False)
    claim_run_folder(out, overwrite=overwrite, command=command)
    manifest = train_run(data, out, epochs=epochs, progress=progress, command=command,
                         in_progress=True, **train_kwargs)
    all_data = list(data)
    dim = EpisodeDataset(data[0], verify=False).feature_dim
    for r in range(rounds):
        model = TFVT.from_checkpoint(out / "best.pt").eval()
        # The learner acts as the run would online: at its validation operating point (an
        # error, not 0.5, when there is none) with its own library's categories.
        threshold = operating_threshold(out, scenario, model)
        rdir = learner_rollouts(model, threshold, run_library(out), out / f"dagger_{r}",
                                scenario, episodes_per_round, seed + r * episodes_per_round,
                                dim, f"dagger_round_{r}", progress, command)
        all_data.append(str(rdir))
        manifest = train_run(all_data, out, epochs=epochs, progress=progress, command=command,
                             in_progress=True, **train_kwargs)
    manifest["dagger"] = {"rounds": rounds, "episodes_per_round": episodes_per_round,
                          "data": all_data}
    save_json(out / "manifest.json", manifest)
    release_run_folder(out)
    return manifest
