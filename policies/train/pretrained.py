"""The pretrained TFVT that ships with the package: its files, loading it, and using it as a run.

The package holds one behaviour-cloned TFVT (cpu preset, D 512, the robot's self-memory in its
input; trained on A- and B-lobby expert episodes by ``lobby-sim make-pretrained``, see
docs/pretrained.md) in ``policies/weights/``:

* ``tfvt_cpu_v1.pt``: the config and weights, float16 (2.7 MB), without the action table's
  tensors (the utterance embeddings and expression/motion ids), which are the shipped action
  library's and are taken from it on load;
* ``tfvt_cpu_v1.json``: its record: the action library's sha256, the operating thresholds
  chosen on its validation episodes (per lobby, trigger and calibrated actor-only), how it was
  made (command, seeds, training settings) and its measured results.

``load_pretrained()`` gives the model; everywhere a run directory is accepted (``--policy``,
``--run``) the name ``pretrained`` stands for it: :func:`resolve_run` makes a run directory of
it once per machine (a cache folder, :func:`cache_root`), with its thresholds in place, so the
code that serves runs (online study, recordings, ``evaluate``, ``finetune``) needs no other path.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from lobby_sim.actions import EXPRESSIONS, MOTIONS, default_library
from lobby_sim.atomic_write import save_json, save_torch
from policies.train.run_manifest import RunError, library_record, read_manifest

# torch and the model are imported where they are used: `resolve_run` is called by code that
# serves the model-free policies too (the online study's workers), which need no torch.

PRETRAINED = "pretrained"
"""The name that stands for the shipped model wherever a run directory is accepted."""

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
"""Where the package keeps the shipped model's files."""

WEIGHTS_NAME = "tfvt_cpu_v1"
"""Stem of the shipped model's files (``.pt`` weights, ``.json`` record)."""

LIBRARY_TENSORS = ("text_emb", "expression_ids", "motion_ids")
"""State-dict entries that are the action library's, not learned: left out of the file."""

WEIGHTS_FORMAT = "lobby-sim/tfvt-weights"
"""``format`` of the weights file."""

SCENARIOS = ("a_lobby", "b_lobby")
"""The lobbies the shipped model was trained and calibrated on."""


def weights_path(path: str | os.PathLike[str] | None = None) -> Path:
    """The weights file: ``path``, or the shipped one (an error naming how to make it)."""
    p = Path(path) if path is not None else WEIGHTS_DIR / f"{WEIGHTS_NAME}.pt"
    if not p.is_file():
        raise RunError(f"{p}: no pretrained TFVT there (make one with `make pretrained`, i.e. "
                       "`lobby-sim make-pretrained --out pretrained_out --install`)")
    if not p.with_suffix(".json").is_file():
        raise RunError(f"{p.with_suffix('.json')}: the pretrained model's record is missing "
                       "(expected beside its weights)")
    return p


def pretrained_record(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The record beside the weights: thresholds, provenance, results (see module docstring)."""
    return json.loads(weights_path(path).with_suffix(".json").read_text())


def load_pretrained(map_location: Any = "cpu", path: str | os.PathLike[str] | None = None
                    ) -> Any:
    """The shipped pretrained TFVT (or the one at ``path``), float32, in eval mode.

    Raises:
        RunError: the files are missing, or the model was trained with another action library
            than the one shipped now (its action ids would index the wrong actions).
    """
    import torch

    p = weights_path(path)
    record = pretrained_record(p)
    library = default_library()
    if record["action_library"]["sha256"] != library.sha256:
        raise RunError(f"{p.with_suffix('.json')}: trained with action library sha256 "
                       f"{record['action_library']['sha256'][:12]}..., the shipped one is "
                       f"{library.sha256[:12]}... (re-make the pretrained model)")
    state = torch.load(os.fspath(p), map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != WEIGHTS_FORMAT:
        raise RunError(f"{p}: not a lobby-sim pretrained weights file")
    model = _model_from(state["config"], state["state_dict"])
    return model.to(map_location).eval()


def _model_from(config: dict[str, Any], weights: dict[str, Any]) -> Any:
    """A TFVT of ``config`` with the shipped library's action table and ``weights`` (float32)."""
    from policies.model.tfvt import TFVT, TFVTConfig

    library = default_library()
    model = TFVT(TFVTConfig.from_dict(config), library.text_embeddings, library.expression_ids,
                 library.motion_ids, len(EXPRESSIONS), len(MOTIONS))
    full = model.state_dict()
    for k, v in weights.items():
        full[k] = v.to(full[k].dtype)
    model.load_state_dict(full)
    return model.eval()


def threshold_keys(scenarios: tuple[str, ...] = SCENARIOS) -> list[tuple[str, str | None, str]]:
    """(cache key, scenario, score) of every threshold the record keeps.

    The keys are those of :func:`policies.train.validation.operating_threshold`'s cache: the
    scenario (``*`` for all lobbies pooled), ``actor:`` before it for the actor-only score.
    """
    out = []
    for scenario in (*scenarios, None):
        key = scenario or "*"
        out += [(key, scenario, "trigger"), (f"actor:{key}", scenario, "actor")]
    return out


def export_pretrained(run: str | os.PathLike[str], dest: str | os.PathLike[str],
                      name: str = WEIGHTS_NAME, extra: dict[str, Any] | None = None
                      ) -> Path:
    """Write a BC run's model as pretrained files ``dest/name.pt`` and ``dest/name.json``.

    The weights are rounded to float16 first, and the thresholds are chosen for the rounded
    model on the run's validation episodes (so they are the shipped model's own). ``extra``
    goes into the record (e.g. results). Returns the weights file's path.

    Raises:
        RunError: ``run`` is no finished BC run, or its validation data cannot be found.
    """
    from policies.model.tfvt import TFVT
    from policies.train.validation import validation_thresholds

    run = Path(run)
    manifest = read_manifest(run)
    if manifest.get("kind") != "bc":
        raise RunError(f"{run / 'manifest.json'}: kind {manifest.get('kind')!r}, expected a "
                       "behaviour-cloning run (train-bc)")
    trained = TFVT.from_checkpoint(run / "best.pt")
    weights = {k: (v.half() if v.is_floating_point() else v.clone())
               for k, v in trained.state_dict().items() if k not in LIBRARY_TENSORS}
    model = _model_from(trained.config.to_dict(), weights)
    keys = threshold_keys()
    chosen = validation_thresholds(model, run, [(sc, score) for _, sc, score in keys], manifest)
    thresholds = {key: t for (key, _, _), t in zip(keys, chosen)}
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    pt = dest / f"{name}.pt"
    save_torch({"format": WEIGHTS_FORMAT, "config": trained.config.to_dict(),
                "state_dict": weights}, pt)
    training = {k: manifest.get(k) for k in (
        "command", "created", "preset", "history", "bc_config", "best_epoch",
        "best_val_trigger_ap", "train_samples_per_epoch", "val_samples", "wall_seconds",
        "processes", "samples_per_second", "negatives_per_positive", "lead_in_s",
        "near_negatives_per_positive", "lobby_sim_version", "torch_version")}
    training["splits"] = [{"scenario": s["data"]["scenario"], "train_seeds": s["train_seeds"],
                           "val_seeds": s["val_seeds"]} for s in manifest["splits"]]
    record = {"name": name, "format": 1, "model_config": trained.config.to_dict(),
              "n_parameters": sum(v.numel() for v in weights.values()),
              "weights_sha256": hashlib.sha256(pt.read_bytes()).hexdigest(),
              "action_library": library_record(default_library(), dest),
              "thresholds": thresholds, "training": training, **(extra or {})}
    save_json(pt.with_suffix(".json"), record)
    return pt


def record_pretrained_acting(path: str | os.PathLike[str] | None, scenario: str | None,
                             threshold: float, choice: dict[str, Any]) -> Path:
    """Keep an acting threshold in a pretrained model's record (the shipped one for None).

    The key is ``acting:<scenario>`` beside the max-F1 ones, ``choice`` says how it was chosen
    (:func:`policies.eval.acting.choose_acting_threshold`); the weights are untouched. Returns
    the record's path.
    """
    from policies.train.validation import put_acting

    p = weights_path(path).with_suffix(".json")
    record = json.loads(p.read_text())
    put_acting(record, scenario, threshold, choice)
    save_json(p, record)
    return p


def cache_root() -> Path:
    """Where :func:`resolve_run` keeps run directories of pretrained models.

    ``$LOBBY_SIM_CACHE``, else ``$XDG_CACHE_HOME/lobby-sim``, else ``~/.cache/lobby-sim``.
    """
    if os.environ.get("LOBBY_SIM_CACHE"):
        return Path(os.environ["LOBBY_SIM_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "lobby-sim"


def pretrained_run(path: str | os.PathLike[str] | None = None) -> Path:
    """A finished run directory of the pretrained model (the shipped one, or ``path``'s).

    Made once per weights file (named by its content) under :func:`cache_root`: ``best.pt``
    (the float32 checkpoint), ``manifest.json`` (a BC run's, marked ``pretrained``) and the
    thresholds cache ``val_threshold.json`` that :func:`operating_threshold` reads, so no
    validation data is needed. Made in a temporary folder and renamed, so processes that
    make it at once do not see a half-made one.
    """
    from policies.train.validation import ACTING, CACHE_FORMAT

    p = weights_path(path)
    record = pretrained_record(p)
    # Named by the weights and the thresholds: a record given acting thresholds later
    # (`lobby-sim choose-threshold`) gets a fresh folder, not the stale one.
    digest = hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    chosen = {k: v for k, v in record["thresholds"].items() if k.startswith(ACTING)}
    if chosen:
        digest += "-" + hashlib.sha256(json.dumps(chosen, sort_keys=True).encode()).hexdigest()[:8]
    final = cache_root() / f"{record['name']}-{digest}"
    if (final / "manifest.json").is_file():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}-", dir=final.parent))
    try:
        model = load_pretrained(path=p)
        model.save_checkpoint(tmp / "best.pt")
        save_json(tmp / "val_threshold.json", {
            "format": CACHE_FORMAT, "best_mtime": (tmp / "best.pt").stat().st_mtime,
            "thresholds": record["thresholds"],
            "acting_choice": record.get("acting_choice", {})})
        save_json(tmp / "manifest.json", {
            "kind": "bc", "pretrained": str(p), "command": record["training"].get("command"),
            "action_library": record["action_library"], "model_config": record["model_config"],
            "history": record["model_config"]["history"], "preset": "cpu", "ablate": [],
            "splits": [], "threshold_source": "the pretrained model's validation episodes "
            "(its record's thresholds)", "note": "made from the pretrained model's files by "
                                                "policies.train.pretrained.pretrained_run"})
        try:
            tmp.rename(final)
        except OSError:  # another process made it first: theirs is the same
            if not (final / "manifest.json").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def resolve_run(run: str | os.PathLike[str]) -> Path:
    """``run`` as a run directory.

    The name ``pretrained`` is the shipped model's, and a ``.pt`` file is an exported
    pretrained model (:func:`export_pretrained`, its ``.json`` record beside it), e.g. a
    ``make-pretrained --train-only`` candidate or an earlier shipped model; anything else is a
    run directory.
    """
    if str(run) == PRETRAINED:
        return pretrained_run()
    if str(run).endswith(".pt"):
        return pretrained_run(run)
    return Path(run)
