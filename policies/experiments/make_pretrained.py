"""``lobby-sim make-pretrained`` (``make pretrained``): re-make the shipped TFVT from nothing.

Seeded end to end: A- and B-lobby expert datasets with the robot's self-memory (env v1), one
TFVT behaviour-cloned on both (cpu preset, D 512, :data:`EPOCHS` epochs at a learning rate
falling from :data:`LR` to 0 by a cosine, :data:`NEAR_NEGATIVES` near negatives per positive,
:func:`policies.train.runs.train_run`'s defaults otherwise), exported as float16 files with
thresholds chosen on its validation episodes (:func:`policies.train.pretrained.export_pretrained`),
given the thresholds the robot acts at, chosen online on validation seeds
(:func:`policies.eval.acting.choose_acting_threshold`, about 30 minutes), then scored offline
on held-out test episodes of each lobby and in the simulated user study beside the reactive
(wake-word) policy and the expert. ``--install`` copies the files into the
package (``policies/weights/``) and the report to ``docs/pretrained.md``.

Layout of ``OUT``::

    data/<lobby>_train/, data/<lobby>_test/   the datasets (seeds in :data:`SEEDS`)
    run/                                      the BC run
    export/tfvt_cpu_v1.pt, .json              the pretrained files
    online_<lobby>/                           the user study (evaluate-online's outputs)
    pretrained.md                             the report
    manifest.json                             what made them (written last)

Resumable: a finished dataset, run, export or study is reused (an unfinished run continues).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from envs.dataset import generate
from envs.executors import make_executor
from lobby_sim.atomic_write import save_json, save_text
from policies.common.metrics import EVENT_COUNTS
from policies.common.provenance import provenance
from policies.eval.acting import CANDIDATES, choose_acting_threshold, record_choice
from policies.eval.offline import evaluate_run, event_losses
from policies.eval.online import evaluate_online, markdown_table
from policies.experiments.reuse import check_dataset, check_run, check_study
from policies.train.pretrained import (
    WEIGHTS_DIR,
    WEIGHTS_NAME,
    export_pretrained,
    pretrained_record,
    pretrained_run,
)
from policies.train.runs import train_run
from policies.train.validation import ACTING, acting_threshold

LOBBIES = ("a_lobby", "b_lobby")

SEEDS = {"a_lobby": {"train": 200_000, "test": 250_000, "online": 270_000},
         "b_lobby": {"train": 300_000, "test": 350_000, "online": 370_000}}
"""First episode seed of each split: disjoint from Table I's, the learning curve's and the
demo's (0-170 000 and 90 000), so the demo's user study is held out from this model too."""

EPISODES = 2560
"""Training episodes per lobby (a fifth of them validate): with :data:`EPOCHS` epochs and
:data:`NEAR_NEGATIVES`, about 100 minutes on 2 idle cores in all. Chosen on validation seeds over
640 and 960 (docs/pretrained_notes.md, "How the recipe was chosen"); the learning curve had not
levelled off at 320 (docs/learning_curve.md)."""

EPOCHS = 12
"""Behaviour-cloning epochs of the shipped recipe (about 2.3 min each at :data:`EPISODES`)."""

LEAD_IN = 0.0
"""Seconds before each expert greeting whose steps also train how to greet
(:func:`policies.train.runs.train_run`'s ``lead_in``). None in the shipped recipe: a model
re-made with 1.0 s scored better offline but not online (docs/pretrained_notes.md, "Tried:
lead-in samples")."""

NEAR_NEGATIVES = 1.0
"""Negatives per positive drawn, in each epoch, from the idle steps 0.5-3 s before an expert
greeting (:func:`policies.train.runs.train_run`'s ``near_negatives``), beside the
``negatives_per_positive`` random ones. Chosen on validation over none (docs/pretrained_notes.md,
"Near negatives"): event F1 (busy) on the validation episodes 0.741 -> 0.773 (A), 0.651 -> 0.685
(B), user-study success on validation seeds 63% -> 65% (A), 55% -> 62% (B)."""

ACTING_EPISODES = 100
"""Validation episodes per candidate threshold when the acting thresholds are chosen
(:func:`policies.eval.acting.choose_acting_threshold`; about 15 minutes per lobby)."""

LR = 6e-4
"""Adam's peak learning rate of the shipped recipe (Table I ``small``'s, chosen there on
validation)."""

LR_SCHEDULE = "cosine"
""":attr:`policies.train.bc.BCConfig.lr_schedule` of the shipped recipe."""


_EVENT_KEYS = ("precision", "recall", "f1", *EVENT_COUNTS)
_ACTING_KEYS = ("acting_threshold", "event_busy_acting")
"""The offline row's keys that depend on the acting threshold."""


def _offline_row(res: dict[str, Any]) -> dict[str, Any]:
    keep = ("precision", "recall", "ap", "ar", "f1")
    row = {"threshold": res["threshold"], "positives": res["positives"],
           "trigger_only": {k: res["trigger_only"][k] for k in keep},
           "actor_only": {k: res["actor_only"].get(k) for k in keep},
           "event_busy": {k: res.get("event_busy", {}).get(k) for k in _EVENT_KEYS},
           "category_agreement": res.get("category_agreement")}
    if "event_busy_acting" in res:  # the event level at the threshold the robot acts at
        row["acting_threshold"] = res["acting_threshold"]
        row["event_busy_acting"] = {k: res["event_busy_acting"].get(k) for k in _EVENT_KEYS}
    return row


def _acting_events_text(record: dict[str, Any]) -> str:
    """The event level at each lobby's acting threshold, in words.

    "" where a lobby's offline results lack it (a record from before it was kept), or were
    scored at another threshold than the one the record now acts at (one chosen since, e.g. by
    ``lobby-sim choose-threshold --policy pretrained``).
    """
    offline = record["results"]["offline"]
    rows = {lob: offline[lob] for lob in LOBBIES}
    if not all("event_busy_acting" in o and o.get("acting_threshold") == record[
            "thresholds"].get(ACTING + lob) for lob, o in rows.items()):
        return ""
    return ("At the thresholds the robot acts at, event F1 (busy): " + "; ".join(
        f"{lob} {_f(o['event_busy_acting']['f1'])} at H {o['acting_threshold']:.3f} (P "
        f"{_f(o['event_busy_acting']['precision'])}, R {_f(o['event_busy_acting']['recall'])})"
        for lob, o in rows.items()) + ".")


def make_pretrained(out: str | os.PathLike[str], episodes: int = EPISODES,
                    test_episodes: int = 60, online_episodes: int = 100, epochs: int = EPOCHS,
                    seed: int = 0, install: bool = False, progress: bool = True,
                    command: str = "", lead_in: float = LEAD_IN, lr: float = LR,
                    lr_schedule: str = LR_SCHEDULE, train_only: bool = False,
                    near_negatives: float = NEAR_NEGATIVES,
                    acting_episodes: int = ACTING_EPISODES,
                    acting_candidates: tuple[float, ...] = CANDIDATES) -> dict[str, Any]:
    """Make the pretrained TFVT in ``out`` (see the module docstring); returns its record.

    ``lr`` and ``lr_schedule`` are the behaviour-cloning run's Adam (peak) learning rate and
    :attr:`policies.train.bc.BCConfig.lr_schedule`; ``lead_in`` and ``near_negatives`` are
    :func:`policies.train.runs.train_run`'s. ``train_only``: stop after the export,
    before anything is scored on a test episode or user-study seed (the test episodes are
    generated, unread), so that a candidate recipe can be compared with the shipped one on
    validation seeds first; a later call without it resumes from there. ``acting_episodes``
    and ``acting_candidates``: the validation episodes per candidate and the candidates of the
    acting thresholds' choice (:func:`policies.eval.acting.choose_acting_threshold`).
    """
    out = Path(out)
    # A rerun reuses finished datasets and the run: refuse ones made with other settings.
    for lob in LOBBIES:
        for split, n in (("train", episodes), ("test", test_episodes)):
            check_dataset(out, out / "data" / f"{lob}_{split}", n, SEEDS[lob][split])
    check_run(out, out / "run", epochs, seed, lr_schedule=lr_schedule, lr=lr, lead_in=lead_in,
              near_negatives=near_negatives)
    for lob in LOBBIES:
        check_study(out, out / f"online_{lob}", online_episodes, SEEDS[lob]["online"])
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stamps: dict[str, float] = {}
    data: dict[str, dict[str, Path]] = {}
    for lob in LOBBIES:
        data[lob] = {}
        for split, n in (("train", episodes), ("test", test_episodes)):
            t = time.perf_counter()
            data[lob][split] = _dataset(out, lob, split, n, SEEDS[lob][split], progress,
                                        command)
            stamps[f"generate {lob} {split}"] = time.perf_counter() - t
    run = out / "run"
    t = time.perf_counter()
    if not (run / "manifest.json").is_file():
        train_run([data[lob]["train"] for lob in LOBBIES], run, epochs=epochs, seed=seed,
                  progress=progress, resume=run.exists(), command=command, lead_in=lead_in,
                  lr=lr, lr_schedule=lr_schedule, near_negatives=near_negatives)
    stamps["train"] = time.perf_counter() - t
    export = out / "export"
    pt = export / f"{WEIGHTS_NAME}.pt"
    if not pt.is_file() or pt.stat().st_mtime < (run / "best.pt").stat().st_mtime:
        export_pretrained(run, export)
    if train_only:
        return pretrained_record(pt)
    t = time.perf_counter()
    _choose_acting(pt, acting_episodes, acting_candidates, progress)
    stamps["acting thresholds"] = time.perf_counter() - t
    shipped = pretrained_run(pt)  # the exported (float16) model as a run: what users get
    t = time.perf_counter()
    offline = {lob: _offline_row(evaluate_run(shipped, data[lob]["test"], write=False,
                                              progress=progress)) for lob in LOBBIES}
    stamps["evaluate offline"] = time.perf_counter() - t
    t = time.perf_counter()
    online, tables, _ = _user_study(out, shipped, online_episodes, progress, command)
    stamps["user study"] = time.perf_counter() - t
    results = {"offline": offline, "online": online,
               "seeds": {lob: {"test": [SEEDS[lob]["test"], SEEDS[lob]["test"] + test_episodes
                                        - 1],
                               "online": [SEEDS[lob]["online"],
                                          SEEDS[lob]["online"] + online_episodes - 1]}
                         for lob in LOBBIES},
               "made_by": command,
               "wall_seconds": time.perf_counter() - t0, "stage_seconds": stamps,
               # What the whole job took, over the calls that made it (a rerun resumes):
               "generate_seconds": sum(json.loads((d / "manifest.json").read_text())[
                   "generation"]["wall_seconds"] for lob in LOBBIES for d in data[lob].values())}
    record = {**pretrained_record(pt), "results": results}  # the weights file stays as it is
    _write(out, pt, record, tables, command, install)
    save_json(out / "manifest.json", provenance(
        "make-pretrained", command, episodes=episodes, test_episodes=test_episodes,
        online_episodes=online_episodes, epochs=epochs, seed=seed, lead_in=lead_in, lr=lr,
        lr_schedule=lr_schedule, near_negatives=near_negatives, seeds=SEEDS,
        installed=install, wall_seconds=time.perf_counter() - t0, stage_seconds=stamps))
    return pretrained_record(pt)


def _choose_acting(pt: Path, episodes: int, candidates: tuple[float, ...], progress: bool
                   ) -> list[str]:
    """Choose and record each lobby's acting threshold the record of ``pt`` lacks.

    Returns:
        the lobbies chosen now (none: every lobby had one).
    """
    # On validation seeds; kept in the record (a rerun resumes here). One pool of worker
    # processes for every lobby still to choose, none when all are chosen.
    chosen = pretrained_record(pt)["thresholds"]
    missing = [lob for lob in LOBBIES if f"{ACTING}{lob}" not in chosen]
    if not missing:
        return []
    with make_executor(2, None) as executor:
        for lob in missing:
            record_choice(str(pt), choose_acting_threshold(
                str(pt), lob, candidates, episodes, executor=executor, progress=progress))
    return missing


def _user_study(out: Path, shipped: Path, episodes: int, progress: bool, command: str
                ) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """The user study of ``shipped`` beside reactive and expert per lobby.

    Returns:
        (results, tables, the lobbies whose study ran now: the others' finished ones were
        reused).
    """
    online: dict[str, Any] = {}
    tables: dict[str, str] = {}
    ran: list[str] = []
    for lob in LOBBIES:
        study = out / f"online_{lob}"
        if _finished_study(study, shipped, lob):
            results = json.loads((study / "online.json").read_text())["summary"]
            tables[lob] = markdown_table(results)
        else:
            results, tables[lob] = evaluate_online(
                [str(shipped), "reactive", "expert"], lob, episodes, SEEDS[lob]["online"],
                out_dir=study, progress=progress, command=command, workers=2)
            ran.append(lob)
        online[lob] = {("TFVT (pretrained)" if k == shipped.name else k): v
                       for k, v in results.items()}
        tables[lob] = tables[lob].replace(f"| {shipped.name} |", "| TFVT (pretrained) |")
    return online, tables, ran


def _finished_study(study: Path, shipped: Path, lobby: str) -> bool:
    """Whether ``study`` is a finished user study of ``shipped`` acting as it acts now.

    A study's manifest comes last, so one without it is unfinished. One made at another
    threshold (before the acting threshold was chosen, or by another model) is stale: it is
    run again, not reused.
    """
    manifest = study / "manifest.json"
    if not manifest.is_file():
        return False
    made_at = json.loads(manifest.read_text()).get("thresholds", {}).get(str(shipped))
    acting = acting_threshold(shipped, lobby)
    if made_at is not None and float(made_at) == acting:
        return True
    print(f"{study}: not a study of the model acting at {acting:.3f} (its manifest records "
          f"{made_at}); running it again", flush=True)
    return False


def _write(out: Path, pt: Path, record: dict[str, Any], tables: dict[str, str], command: str,
           install: bool) -> None:
    """The record beside ``pt`` and OUT/pretrained.md; with ``install``, into the package."""
    save_json(pt.with_suffix(".json"), record)
    save_text(out / "pretrained.md", report(record, tables, command))
    if install:
        WEIGHTS_DIR.mkdir(exist_ok=True)
        for suffix in (".pt", ".json"):
            shutil.copyfile(pt.with_suffix(suffix), WEIGHTS_DIR / f"{WEIGHTS_NAME}{suffix}")
        docs = WEIGHTS_DIR.parents[1] / "docs"
        if docs.is_dir():
            shutil.copyfile(out / "pretrained.md", docs / "pretrained.md")


def restudy(out: str | os.PathLike[str], online_episodes: int = 100,
            acting_episodes: int = ACTING_EPISODES,
            acting_candidates: tuple[float, ...] = CANDIDATES, install: bool = False,
            progress: bool = True, command: str = "") -> dict[str, Any]:
    """The installed model's acting thresholds, test scores and user study made again.

    For when what the robot does changed (the simulated responses, the acting rule) but its
    weights did not: copies the installed files (``policies/weights/``) to ``OUT/export``,
    chooses the acting thresholds on validation seeds where the record has none, scores the
    recorded test episodes again (made again in ``OUT/data/<lobby>_test``, seeded as
    recorded: the event level at the acting thresholds depends on them; every other offline
    figure comes out as recorded, and a line says so where one does not), runs the user study
    on the recipe's held-out seeds into ``OUT/online_<lobby>`` and writes the record's
    offline and online results and ``OUT/pretrained.md`` (training as recorded). ``install``
    copies them back. Resumable like :func:`make_pretrained`.

    Raises:
        ValueError: the installed record holds no results to keep (not made by
            make-pretrained), or ``OUT`` holds a user study of other episodes or seeds.
    """
    out = Path(out)
    for lob in LOBBIES:
        check_study(out, out / f"online_{lob}", online_episodes, SEEDS[lob]["online"])
    installed = WEIGHTS_DIR / f"{WEIGHTS_NAME}.json"
    results = pretrained_record(installed.with_suffix(".pt")).get("results")
    if results is None:
        raise ValueError(f"{installed}: no results to keep (expected a record made by "
                         "make-pretrained)")
    for lob in LOBBIES:  # before any work, as the user studies above
        first, last = results["seeds"][lob]["test"]
        check_dataset(out, out / "data" / f"{lob}_test", last - first + 1, first)
    export = out / "export"
    pt = export / f"{WEIGHTS_NAME}.pt"
    if not pt.is_file():  # the .json last: a copy interrupted in between is made again
        export.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(installed.with_suffix(".pt"), pt)
        shutil.copyfile(installed, pt.with_suffix(".json"))
    t0 = time.perf_counter()
    # A stage's time is kept only where it did work: a resumed call that reuses a stage keeps
    # the record's earlier time for it.
    stamps: dict[str, float] = {}
    if _choose_acting(pt, acting_episodes, acting_candidates, progress):
        stamps["acting thresholds"] = time.perf_counter() - t0
    shipped = pretrained_run(pt)
    t = time.perf_counter()
    offline = _rescore(out, shipped, pretrained_record(pt)["results"], progress, command)
    stamps["evaluate offline"] = time.perf_counter() - t
    t = time.perf_counter()
    online, tables, ran = _user_study(out, shipped, online_episodes, progress, command)
    if ran:
        stamps["user study"] = time.perf_counter() - t
    record = pretrained_record(pt)
    res = record["results"]
    res["offline"] = offline
    res["online"] = online
    for lob in LOBBIES:
        res["seeds"][lob]["online"] = [SEEDS[lob]["online"],
                                       SEEDS[lob]["online"] + online_episodes - 1]
    res["stage_seconds"] = {**res.get("stage_seconds", {}), **stamps}
    res.setdefault("made_by", None)  # records from before it was kept do not say
    res["restudied_by"] = command
    _write(out, pt, record, tables, command, install)
    save_json(out / "manifest.json", provenance(
        "make-pretrained --restudy", command, online_episodes=online_episodes,
        acting_episodes=acting_episodes, seeds=SEEDS, installed=install,
        wall_seconds=time.perf_counter() - t0, stage_seconds=stamps))
    return record


def _dataset(out: Path, lobby: str, split: str, episodes: int, first_seed: int, progress: bool,
             command: str) -> Path:
    """OUT/data/<lobby>_<split>, ``episodes`` expert episodes from ``first_seed``.

    Made (an interrupted one finished) unless already there; the caller checks its settings.
    """
    d = out / "data" / f"{lobby}_{split}"
    if not (d / "manifest.json").is_file():
        generate(d, lobby, episodes, first_seed, workers=2, resume=d.exists(),
                 progress=progress, self_memory=True, command=command)
    return d


def _rescore(out: Path, shipped: Path, results: dict[str, Any], progress: bool, command: str
             ) -> dict[str, Any]:
    """The offline rows of ``shipped`` on its recorded test episodes, made again in OUT/data.

    The caller has checked that OUT/data holds no other episodes.
    """
    offline = {}
    for lob in LOBBIES:
        first, last = results["seeds"][lob]["test"]
        d = _dataset(out, lob, "test", last - first + 1, first, progress, command)
        offline[lob] = _offline_row(evaluate_run(shipped, d, write=False, progress=progress))
        recorded = results["offline"][lob]
        # The figures that do not depend on the acting threshold (which may be chosen anew).
        changed = [k for k in recorded if k not in _ACTING_KEYS and k in offline[lob]
                   and offline[lob][k] != recorded[k]]
        if changed:
            print(f"{lob}: the test scores differ from the record's in {', '.join(changed)}"
                  " (the same weights and seeds; what else changed?)", flush=True)
    return offline


def _f(x: Any) -> str:
    return "-" if x is None else f"{x:.3f}"


def _resumed_text(trained_by: str | None, command: str) -> str:
    """Names the earlier call that made the data and the run when ``command`` resumed it."""
    if not trained_by or not command or trained_by == command:
        return ""
    return f", resuming the data and the training run of `{trained_by}`"


def _lr_text(bc_config: dict[str, Any]) -> str:
    """The learning rate of a BC run's config, e.g. "at 3e-04" or "from 6e-04 to 0 by a cosine"."""
    if bc_config.get("lr_schedule", "constant") == "cosine":
        return f"from {bc_config['lr']:.0e} to 0 by a cosine"
    return f"at {bc_config['lr']:.0e}"


def _acting_text(record: dict[str, Any]) -> str:
    """The acting thresholds in words ("" for a record without them)."""
    chosen = {lob: record["acting_choice"][f"{ACTING}{lob}"] for lob in LOBBIES
              if f"{ACTING}{lob}" in record.get("acting_choice", {})}
    if len(chosen) < len(LOBBIES):
        return ""
    first = chosen[LOBBIES[0]]
    seeds, max_f1 = first["seeds"], round(first["max_f1_threshold"], 4)
    candidates = [r["threshold"] for r in first["candidates"] if r["threshold"] != max_f1]
    return (" The robot acts (the user study below) at the threshold of highest "
            f"{first['criterion']} among " + ", ".join(f"{h:.2f}" for h in candidates)
            + " and the lobby's max-F1 point, on validation seeds "
            f"{seeds[0]}-{seeds[1]} (`lobby-sim choose-threshold`): "
            + ", ".join(f"{lob} {record['thresholds'][ACTING + lob]:.3f}" for lob in LOBBIES)
            + "; the offline metrics keep the max-F1 point.")


def report(record: dict[str, Any], tables: dict[str, str], command: str) -> str:
    """docs/pretrained.md: what the shipped model is, how it was made, how well it does."""
    tr = record["training"]
    res = record["results"]
    n_train = {s["scenario"]: len(s["train_seeds"]) for s in tr["splits"]}
    n_val = {s["scenario"]: len(s["val_seeds"]) for s in tr["splits"]}
    restudied = "restudied_by" in res  # made_by: the call that scored it first
    made_by = res.get("made_by") if restudied else command
    lines = [
        "# The pretrained TFVT (`policies/weights/tfvt_cpu_v1.pt`)", "",
        f"Made by `{made_by or 'lobby-sim make-pretrained'}` ({tr['created']}, lobby-sim "
        f"{tr['lobby_sim_version']}, torch {tr['torch_version']}) on this machine's 2 CPU "
        "cores" + _resumed_text(tr.get("command"), made_by)
        + f": generating the data {res['generate_seconds'] / 60:.0f}"
        f" min, training {tr['wall_seconds'] / 60:.0f} min, then the scoring below."
        + (f" Its acting thresholds, test scores and user study were made again by "
           f"`{res['restudied_by']}` (the same weights and test episodes)." if restudied else "")
        + " `make pretrained` re-makes it from nothing with the same seeds.", "",
        f"- **Model**: TFVT, cpu preset (d {record['model_config']['d_model']}, "
        f"{record['model_config']['n_blocks']} blocks), D 512 appearance features, N = "
        f"{tr['history']} frames, the robot's self-memory in each token (`LobbyGreeting-v1`); "
        f"{record['n_parameters'] / 1e6:.2f} M learned parameters stored as float16 "
        "(the action table is the shipped library's).",
        "- **Data**: expert episodes of 60 s; training / validation episodes per lobby: "
        + ", ".join(f"{lob} {n_train.get(lob)} / {n_val.get(lob)}" for lob in LOBBIES)
        + " (first seeds: " + ", ".join(f"{lob} {SEEDS[lob]['train']}" for lob in LOBBIES)
        + ").",
        f"- **Training**: behaviour cloning (eq. 8), {tr['bc_config']['epochs']} epochs, Adam "
        + _lr_text(tr["bc_config"]) + f", {tr['negatives_per_positive']:g} negatives per "
        "positive, "
        + (f"the steps up to {tr['lead_in_s']:g} s before each expert greeting as lead-in "
           "samples (how to greet only; `train-bc --lead-in`), " if tr.get("lead_in_s") else "")
        + (f"{tr['near_negatives_per_positive']:g} more per positive from the idle steps "
           "0.5-3 s before an expert greeting (`train-bc --near-negatives`), "
           if tr.get("near_negatives_per_positive") else "")
        + f"{tr['processes']} processes; {tr['train_samples_per_epoch']} samples per epoch, "
        f"{tr['wall_seconds'] / 60:.0f} min ({tr['samples_per_second']:.0f} samples/s); best "
        f"epoch {tr['best_epoch']} by validation trigger AP ({tr['best_val_trigger_ap']:.3f}).",
        "- **Operating point**: the trigger threshold H of each lobby is the max-F1 threshold on "
        "that lobby's validation episodes, chosen for the float16 model: "
        + ", ".join(f"{lob} {record['thresholds'][lob]:.3f}" for lob in LOBBIES) + "."
        + _acting_text(record), "",
        "## Offline (held-out test episodes)", "",
        "Per-step trigger-only and actor-only precision / recall / AP / AR / F1 as in Table I "
        "(:mod:`policies.common.metrics`), at the validation threshold; event F1 counts one "
        "greeting per expert trigger window, with the robot busy for its action's duration.", "",
        "| lobby | test episodes (positives) | trigger P | R | AP | AR | F1 | actor F1 | "
        "event F1 (busy) | category agreement |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lob in LOBBIES:
        o = res["offline"][lob]
        t = o["trigger_only"]
        s = res["seeds"][lob]["test"]
        lines.append(f"| {lob} | {s[1] - s[0] + 1} ({o['positives']}) | {_f(t['precision'])} | "
                     f"{_f(t['recall'])} | {_f(t['ap'])} | {_f(t['ar'])} | {_f(t['f1'])} | "
                     f"{_f(o['actor_only']['f1'])} | {_f(o['event_busy']['f1'])} | "
                     f"{_f(o['category_agreement'])} |")
    losses = [event_losses(res["offline"][lob]["event_busy"]) for lob in LOBBIES]
    if all(losses):
        lines += ["", "Where the event level loses greetings (busy): "
                  + "; ".join(f"{lob}: {text}" for lob, text in zip(LOBBIES, losses)) + "."]
    acting_events = _acting_events_text(record)
    if acting_events:
        lines += ["", acting_events]
    lines += ["", "## Simulated user study (held-out seeds)", "",
              "Each policy on the same seeded episodes; value [95% bootstrap interval]. Success: "
              "receptive visitors the robot engaged; annoyance: responses that were annoyed; "
              "false greeting: greetings of nobody receptive; latency: seconds from a visitor "
              "becoming receptive to being greeted.", ""]
    for lob in LOBBIES:
        s = res["seeds"][lob]["online"]
        lines += [f"### {lob} (seeds {s[0]}-{s[1]})", "", tables[lob], ""]
    lines += ["How this recipe was chosen (on validation seeds), where the model fails, and the "
              "recipes and options tried: [pretrained_notes.md](pretrained_notes.md).", ""]
    return "\n".join(lines)
