"""Synthetic tokenised episodes on disk: generation, validation and N-frame windows.

Layout of a dataset directory::

    DIR/job.json                the job: what must match to resume it (written first)
    DIR/manifest.json           schema, config, seeds, library version, row counts, checksums
    DIR/shards/ep_00000042/     one shard per episode seed, written to a temp name then renamed
        frame_offsets.npy (T+1,) int64   valid tokens of step t are rows [off[t], off[t+1])
        features.npy      (V, D) float16 the valid tokens only (ragged): frames stored once;
                                 with ``features="privileged"`` each token's ground-truth state
                                 instead (D = 19, :mod:`lobby_sim.privileged`)
        boxes.npy         (V, 4) float32
        classes.npy       (V,)   int8
        slots.npy         (V,)   int8    slot index of each token within its frame
        person_ids.npy    (V,)   int32   ground truth (-1 none)
        owner_ids.npy     (V,)   int32
        false_pos.npy     (V,)   bool
        intentions.npy    (V,)   int8    index into INTENTIONS of the person shown (-1 none)
        expert.npy        (T, 1+M) int16 the expert's label at each step
        acted.npy         (T, 1+M) int16 what the generating policy did
        busy.npy          (T,)   bool    robot executing an action (in-interaction)
        reward.npy        (T,)   float32
        time.npy          (T,)   float32 [s]
        video.npy         (T, H, W, 3) uint8  optional (``video=True``): a low-resolution
                                 rendering of the camera view, for the clip-level video baseline
        addressed.npy     (V, 2) float16 optional (``self_memory=True``, env v1): the robot's
                                 [match score, recency] of each token (aligned with features)
        robot.npy         (T, 2) float16 optional (the same): [busy, recency of the last action
                                 start] at each step
        meta.json                seed, steps, tokens, job key, sha256 of every file

The job key is the sha256 of a canonical JSON of what decides the shards' content (see
:func:`job_record`): ``generate(resume=True)`` refuses a different job, naming the first
difference, and :class:`EpisodeDataset` refuses a shard whose key is not the manifest's (a mixed
dataset). Datasets from before job keys (no key in the manifest nor in any shard) still load;
they cannot be resumed.

Windows of N frames are built at load time from memory-mapped arrays; frames before the
episode start are padding, as in the env.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from envs.recording import (  # noqa: F401  (re-exported: the dataset's own API)
    FEATURE_KINDS,
    VIDEO_SIZE,
    record_episode,
    record_episodes,
    stored_feature_dim,
)
from lobby_sim.atomic_write import atomic_dir, save_json, save_npy
from lobby_sim.config import to_dict

SCHEMA_VERSION = 1
"""Version of the on-disk layout; bumped on any incompatible change."""

SHARD_FILES = ("frame_offsets", "features", "boxes", "classes", "slots", "person_ids",
               "owner_ids", "false_pos", "intentions", "expert", "acted", "busy", "reward", "time")

_TOKEN_FILES = ("features", "boxes", "classes", "slots", "person_ids", "owner_ids", "false_pos",
                "intentions")
"""Shard files with one row per valid token (V rows); the others but offsets have T rows."""

JOB_FILE = "job.json"
"""The job record in a dataset directory, written before the first shard."""

JOB_FIELDS = ("schema_version", "lobby_sim_version", "self_memory", "features", "config",
              "policy", "action_library", "first_seed", "history", "video")
"""What a job key covers, in the order a resume names the first difference (``self_memory``
before ``config``, whose ``self_memory`` section only a self-memory job records)."""

MEMORY_FILES = ("addressed", "robot")
"""Optional shard files of a ``self_memory`` dataset (both or neither)."""

OPTIONAL_FILES = ("video", *MEMORY_FILES)
"""Shard files a dataset may lack (old datasets still load)."""

DEFAULT_LOBBIES = 8
"""Episodes a generation task runs side by side as the lobbies of one vector env."""

NEGATIVE_MARGIN = 1.0
"""Negatives are steps at least this far from every expert trigger [s]."""

NEAR_NEGATIVE_SPAN = (0.5, 3.0)
"""Near negatives (:func:`sample_index`'s ``near``) lie more than the first and at most the
second this many seconds before an expert trigger [s]: just outside the event-level metric's
+-0.5 s match window (:func:`policies.common.metrics.event_scores`), where a greeting is early."""


class DatasetError(ValueError):
    """A dataset directory or shard is missing, truncated or corrupt (the message names it)."""


# ------------------------------------------------------------------------------------------
# writing


def shard_name(seed: int) -> str:
    """Directory name of the shard of episode ``seed``."""
    return f"ep_{seed:08d}"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(root: Path, seed: int, arrays: dict[str, np.ndarray], job: str | None = None
                ) -> dict[str, Any]:
    """Write one shard atomically (temp directory, then rename); return its meta.

    ``job`` is the key of the job it belongs to (:func:`job_key`), recorded in its meta.
    """
    shards = root / "shards"
    shards.mkdir(parents=True, exist_ok=True)
    with atomic_dir(shards / shard_name(seed)) as tmp:
        sums = {}
        for k in SHARD_FILES + tuple(k for k in OPTIONAL_FILES if k in arrays):
            save_npy(tmp / f"{k}.npy", arrays[k])
            sums[k] = _sha256(tmp / f"{k}.npy")
        meta = {"seed": int(seed), "steps": int(arrays["expert"].shape[0]),
                "tokens": int(arrays["features"].shape[0]),
                "positives": int((arrays["expert"][:, 0] > 0).sum()), "sha256": sums}
        if job is not None:
            meta["job"] = job
        save_json(tmp / "meta.json", meta, sort_keys=True)
    return meta


def _generate_some(args: tuple) -> list[tuple[int, dict[str, np.ndarray]]]:
    """One generation task: ``(seed, shard arrays)`` of each of its episodes.

    The caller writes them. Several seeds run as the lobbies of one vector env
    (:func:`envs.recording.record_episodes`, one batched sensor call per step), one seed in a
    single env; the arrays are the same either way. Runs wherever the executor puts it (this
    process, a pool worker, a Ray worker); it writes nothing, so a killed task leaves nothing
    behind and a retry makes the same arrays.
    """
    seeds, policy, env_kwargs, video, features = args
    kwargs = dict(env_kwargs)
    own_env = kwargs.pop("_env", None)
    if len(seeds) > 1:
        from envs.vector import LobbyVectorEnv

        vec = LobbyVectorEnv(len(seeds), **kwargs)
        try:
            return list(zip(seeds, record_episodes(vec, seeds, policy, video, features)))
        finally:
            vec.close()
    if own_env is not None:  # in-process: reuse the caller's env
        return [(seeds[0], record_episode(own_env, seeds[0], policy, video, features))]
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids in a worker process)

    env = gym.make(env_id(kwargs.pop("self_memory", False)), **kwargs).unwrapped
    return [(seeds[0], record_episode(env, seeds[0], policy, video, features))]


def _chunks(seeds: list[int], lobbies: int, workers: int) -> list[list[int]]:
    """``seeds`` in consecutive chunks of at most ``lobbies`` each.

    At least one chunk per worker while there are seeds enough, so that no worker idles for
    want of a task.
    """
    size = max(1, min(lobbies, -(-len(seeds) // max(workers, 1))))
    return [seeds[i:i + size] for i in range(0, len(seeds), size)]


def env_id(self_memory: bool) -> str:
    """The env id a dataset is generated with: v1 with the robot's self-memory, else v0."""
    return "LobbyGreeting-v1" if self_memory else "LobbyGreeting-v0"


# ------------------------------------------------------------------------------------------
# the job: what a resume must match


def _canonical(data: Any) -> Any:
    """``data`` as JSON reads it back (tuples become lists), so records compare equal."""
    return json.loads(json.dumps(data, allow_nan=False))


def job_record(cfg, library, policy: str, first_seed: int, history: int, video: bool,
               self_memory: bool = False, features: str = "tokens") -> dict[str, Any]:
    """Everything that decides what the shards of a job hold (:data:`JOB_FIELDS`).

    The scenario enters as its resolved config (the preset or YAML with the overrides applied),
    so two spellings of one scenario are one job and one name with other content is not. The
    episode count is not part of it: a resume may extend a job with more episodes.

    Without ``self_memory`` the record leaves the config's ``self_memory`` section and the
    ``self_memory`` field out (the memory then shapes nothing), so a job keeps the key it had
    before the robot had a memory, and its datasets still resume. Likewise ``features`` is
    recorded only when it is not "tokens".
    """
    from lobby_sim import __version__

    config = to_dict(cfg)
    if not self_memory:
        config.pop("self_memory", None)
    record = {
        "schema_version": SCHEMA_VERSION,
        "lobby_sim_version": __version__,
        "config": config,
        "policy": policy,
        "action_library": {"version": library.version, "size": len(library),
                           "sha256": library.sha256},
        "first_seed": int(first_seed),
        "history": int(history),
        "video": bool(video),
    }
    if self_memory:
        record["self_memory"] = True
    if features != "tokens":
        record["features"] = features
    return _canonical(record)


def job_key(record: dict[str, Any]) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces) of a job record's fields.

    ``self_memory`` and ``features`` count only when set, so jobs without them keep their
    earlier keys.
    """
    fields = {k: record.get(k) for k in JOB_FIELDS
              if k not in ("self_memory", "features") or record.get(k)}
    text = json.dumps(fields, sort_keys=True,
                      separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


_ABSENT = object()
"""A field one of two job records lacks."""


def _short(value: Any, width: int = 60) -> str:
    """A JSON value for a one-line message, cut to ``width`` characters."""
    text = json.dumps(value, sort_keys=True) if value is not _ABSENT else "absent"
    return text if len(text) <= width else text[: width - 3] + "..."


def _first_difference(old: Any, new: Any, path: str) -> tuple[str, Any, Any] | None:
    """The first (dotted path, old, new) where two JSON values differ (in ``new``'s order)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(new) + [k for k in old if k not in new]:
            diff = _first_difference(old.get(k, _ABSENT), new.get(k, _ABSENT),
                                     f"{path}.{k}" if path else k)
            if diff:
                return diff
        return None
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new)):
            diff = _first_difference(a, b, f"{path}[{i}]")
            if diff:
                return diff
        return None
    return None if old == new else (path, old, new)


def _read_json(path: Path, what: str) -> Any:
    """Read a JSON file, or raise a one-line DatasetError naming it."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read {what} ({exc.strerror})") from None
    if not raw:
        raise DatasetError(f"{path}: empty {what} (0 bytes: truncated)")
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise DatasetError(f"{path}: corrupt {what} (not JSON)") from None


def _read_job(root: Path) -> dict[str, Any] | None:
    """The recorded job of a dataset directory: its job file, else its manifest's; or None."""
    path = root / JOB_FILE
    if path.exists():
        job = _read_json(path, "job record")
    elif (root / "manifest.json").exists():
        path = root / "manifest.json"
        manifest = _read_json(path, "manifest")
        job = manifest.get("job") if isinstance(manifest, dict) else None
        if job is None:
            return None
    else:
        return None
    if not isinstance(job, dict) or not isinstance(job.get("key"), str) or not all(
            isinstance(job.get(k), int) for k in ("episodes", "first_seed")):
        raise DatasetError(f"{path}: corrupt job record (expected an object with 'key', "
                           "'episodes' and 'first_seed')")
    return job


def _check_same_job(root: Path, old: dict[str, Any], new: dict[str, Any], episodes: int
                    ) -> None:
    """Refuse to resume ``old`` as ``new`` (one line naming the first difference)."""
    hint = ("resume with the same scenario, overrides, seed, policy, history, video, "
            "self_memory and features, or choose another output directory")
    # A record without self_memory (features) is a job without it (made before, or without).
    unset = {"self_memory": False, "features": "tokens"}
    if old["key"] != new["key"]:
        diff = _first_difference(
            {k: old.get(k, unset.get(k, _ABSENT)) for k in JOB_FIELDS},
            {k: new.get(k, unset[k]) if k in unset else new[k] for k in JOB_FIELDS}, "")
        if diff is None:
            raise DatasetError(f"{root}: cannot resume: its job key {old['key'][:12]} differs "
                               f"from this job's {new['key'][:12]} ({hint})")
        where, a, b = diff
        if where == "first_seed":
            where = "seed (the first episode seed)"
        raise DatasetError(f"{root}: cannot resume a different job: {where} is {_short(a)} "
                           f"there, {_short(b)} here ({hint})")
    if episodes < old["episodes"]:
        first = old["first_seed"]
        raise DatasetError(f"{root}: cannot resume with episodes={episodes}: the job has "
                           f"{old['episodes']} (seeds {first}..{first + old['episodes'] - 1});"
                           f" resume with episodes >= {old['episodes']}")


def _finished_shards(root: Path) -> list[str]:
    """Names of the shard directories in ``root`` (temporary ones left by a crash aside)."""
    shards = root / "shards"
    if not shards.is_dir():
        return []
    return sorted(p.name for p in shards.iterdir()
                  if p.name.startswith("ep_") and ".tmp" not in p.name)


def generate(out: str | os.PathLike[str], scenario: str, episodes: int, seed: int,
             policy: str = "expert", workers: int = 1, resume: bool = False,
             history: int = 10, overrides: dict[str, Any] | None = None,
             progress: bool = True, command: str = "", video: bool = False,
             ray: str | None = None, executor=None, self_memory: bool = False,
             features: str = "tokens", lobbies: int = DEFAULT_LOBBIES) -> dict[str, Any]:
    """Generate a dataset of ``episodes`` episodes with seeds ``seed .. seed+episodes-1``.

    Shards are independent and keyed by seed, so the work splits across processes (and
    machines); ``resume`` keeps every valid finished shard and makes only the missing ones
    (and the corrupt ones again). The job (:func:`job_record`) is written to ``job.json``
    before the first shard; a resume must be the same job, with as many episodes or more.

    Up to ``lobbies`` episodes are one task of an executor (:mod:`envs.executors`): this
    process, ``workers`` processes, or Ray tasks (``ray``). A task runs its episodes as the
    lobbies of one vector env in lockstep (one batched sensor call per step; the shards are
    identical to one episode at a time, ``lobbies=1``). Tasks return their arrays and this
    process writes every shard, so the shards (and their checksums) do not depend on where the
    episodes ran, and a resume may use another executor than the run it finishes. ``ray`` is
    a Ray address (``"local"`` starts a local cluster, ``"auto"`` joins this machine's,
    ``HOST:PORT``) and overrides ``workers``; ``executor`` (an :mod:`envs.executors` executor,
    left open) overrides both.

    ``self_memory`` records with ``LobbyGreeting-v1`` (:func:`env_id`) and stores the robot's
    own interaction state per token and per step (``addressed``, ``robot``); the policy that
    acts is the robot, so with the expert the memory holds the expert's own acts. It is part
    of the job: a resume into a dataset of the other kind is refused.

    ``features`` (:data:`FEATURE_KINDS`): "privileged" stores each token's ground-truth state
    instead of its appearance features (the same episodes and labels; the manifest's
    ``feature_dim`` is then :data:`lobby_sim.privileged.PRIVILEGED_DIM`); also part of the job.

    Raises:
        DatasetError: the directory is not empty (without ``resume``), or holds another job
            (the message names the first difference), or a shard of another job.

    Returns:
        The manifest.
    """
    import gymnasium as gym

    import envs  # noqa: F401
    from lobby_sim import __version__

    root = Path(out)
    if root.exists() and not resume and any(root.iterdir()):
        raise DatasetError(f"{root}: output directory exists and is not empty "
                           "(use --resume to finish it, or choose another --out)")
    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    if not isinstance(lobbies, int) or isinstance(lobbies, bool) or lobbies < 1:
        raise ValueError(f"lobbies: expected a positive number of episodes per task, got "
                         f"{lobbies!r}")
    own = executor is None
    if own:  # before anything is written: a missing extra or a bad address fails here
        from envs.executors import make_executor

        executor = make_executor(workers, ray)
    if not isinstance(self_memory, bool):
        raise ValueError(f"self_memory: expected True or False, got {self_memory!r}")
    if features not in FEATURE_KINDS:
        raise ValueError(f"features: expected one of {list(FEATURE_KINDS)}, got {features!r}")
    env_kwargs = {"scenario": scenario, "history": history, "overrides": dict(overrides or {})}
    env = gym.make(env_id(self_memory), **env_kwargs).unwrapped
    # Every shard is made from the config resolved once here (the one the job key covers),
    # even if the scenario file changes while workers run.
    env_kwargs = {"scenario": env.cfg, "history": history, "overrides": {},
                  "self_memory": self_memory}
    policy_name = policy if isinstance(policy, str) else getattr(policy, "name", "callable")
    job = job_record(env.cfg, env.library, policy_name, seed, history, video, self_memory,
                     features)
    key = job["key"] = job_key(job)
    job["episodes"] = episodes
    if resume:
        old = _read_job(root)
        if old is not None:
            _check_same_job(root, old, job, episodes)
        elif _finished_shards(root):
            raise DatasetError(
                f"{root}: cannot resume: no job record ({JOB_FILE}; made before resume checks), "
                "so it cannot be told apart from another job; generate into a new directory")
    scenario_name = (os.fspath(scenario) if isinstance(scenario, (str, os.PathLike))
                     else str(getattr(scenario, "name", scenario)))
    root.mkdir(parents=True, exist_ok=True)
    save_json(root / JOB_FILE, {**job, "scenario": scenario_name,
                                "overrides": dict(overrides or {})}, sort_keys=True)
    seeds = list(range(seed, seed + episodes))
    done: dict[int, dict[str, Any]] = {}
    remade: dict[str, str] = {}
    if resume:
        for s in seeds:
            path = root / "shards" / shard_name(s)
            if not path.exists():
                continue
            try:
                meta = _check_shard(path, deep=True)
            except DatasetError as exc:  # corrupt or unfinished: made again
                remade[shard_name(s)] = str(exc)
                if progress:
                    print(f"{exc}; making it again", file=sys.stderr)
                continue
            if meta.get("job") != key:
                raise DatasetError(
                    f"{path / 'meta.json'}: shard of another job (job key "
                    f"{str(meta.get('job'))[:12]}, this job's {key[:12]}); move it away or "
                    "choose another output directory")
            done[s] = meta
    todo = [s for s in seeds if s not in done]
    t0 = time.perf_counter()
    # A local Ray cluster starts (and tells its CPUs) on first use: count this machine's.
    parallel = executor.workers or os.cpu_count() or 1
    jobs = [(chunk, policy, env_kwargs, video, features)
            for chunk in _chunks(todo, lobbies, parallel)]
    if callable(policy) and executor.name == "processes" and executor.workers > 1:
        raise ValueError("workers: a callable policy runs in this process or on Ray only "
                         "(workers=1, or ray)")
    bar = _progress(len(seeds), "generate", progress, initial=len(done))
    if callable(policy) and executor.name == "serial":
        jobs = [(s, p, {**kw, "_env": env}, v, f) for s, p, kw, v, f in jobs]
    try:
        for results in executor.imap_unordered(_generate_some, jobs):
            for s, arrays in results:
                done[s] = write_shard(root, s, arrays, key)
                bar.update(1)
        workers = executor.workers
        how = executor.name
    finally:
        if own:
            executor.close()
    bar.close()
    wall = time.perf_counter() - t0
    steps_made = sum(done[s]["steps"] for s in todo)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "command": command,
        "lobby_sim_version": __version__,
        "scenario": scenario_name,
        "config": to_dict(env.cfg),
        "history": history,
        "policy": policy_name,
        "video": video,
        "self_memory": self_memory,
        "env_id": env_id(self_memory),
        "seeds": seeds,
        "max_tokens": env.cfg.sensor.max_tokens,
        "features": features,
        "feature_dim": stored_feature_dim(env.cfg, features),
        "action_library": {"version": env.library.version, "size": len(env.library),
                           "sha256": job["action_library"]["sha256"]},
        "job": job,
        "rows": {"steps": sum(m["steps"] for m in done.values()),
                 "tokens": sum(m["tokens"] for m in done.values()),
                 "positives": sum(m["positives"] for m in done.values())},
        "shards": {shard_name(s): done[s] for s in seeds},
        "generation": {"wall_seconds": wall, "steps": steps_made, "workers": workers,
                       "executor": how,
                       "steps_per_second": steps_made / wall if wall > 0 else None,
                       "remade": remade},
    }
    save_json(root / "manifest.json", manifest, sort_keys=True)
    return manifest


def _progress(total: int, desc: str, enabled: bool, initial: int = 0):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, initial=initial, unit="ep")


# ------------------------------------------------------------------------------------------
# reading


def _meta_field(meta_path: Path, meta: dict[str, Any], name: str, kind: type) -> Any:
    value = meta.get(name)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise DatasetError(f"{meta_path}: corrupt shard metadata (expected {name!r}: "
                           f"{'an integer' if kind is int else 'an object'}, got {value!r})")
    return value


def _check_shard(path: Path, deep: bool) -> dict[str, Any]:
    """Validate a shard directory; return its meta. ``deep`` also verifies checksums.

    Raises:
        DatasetError: one line naming the missing, empty, truncated or corrupt file.
    """
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise DatasetError(f"{path}: shard is incomplete (no meta.json)")
    meta = _read_json(meta_path, "shard metadata")
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_path}: corrupt shard metadata (expected a JSON object)")
    steps = _meta_field(meta_path, meta, "steps", int)
    tokens = _meta_field(meta_path, meta, "tokens", int)
    _meta_field(meta_path, meta, "seed", int)
    sums = _meta_field(meta_path, meta, "sha256", dict)
    for k in sums:
        if k not in SHARD_FILES and k not in OPTIONAL_FILES:
            raise DatasetError(f"{meta_path}: unknown shard file {k!r}")
    for k in SHARD_FILES:
        if k not in sums:
            raise DatasetError(f"{meta_path}: corrupt shard metadata (no checksum of {k}.npy)")
    if sum(k in sums for k in MEMORY_FILES) == 1:
        have, lack = sorted(MEMORY_FILES, key=lambda k: k not in sums)
        raise DatasetError(f"{meta_path}: corrupt shard metadata (a checksum of {have}.npy "
                           f"but none of {lack}.npy: self-memory files come in pairs)")
    for k in SHARD_FILES + tuple(k for k in OPTIONAL_FILES if k in sums):
        f = path / f"{k}.npy"
        if not f.is_file():
            raise DatasetError(f"{f}: missing shard file")
        if f.stat().st_size == 0:
            raise DatasetError(f"{f}: empty shard file (0 bytes: truncated)")
        try:
            arr = np.load(f, mmap_mode="r")
        except (ValueError, EOFError, OSError) as exc:
            raise DatasetError(f"{f}: truncated or corrupt shard file ({exc})") from None
        if k == "frame_offsets":
            rows, what = steps + 1, "steps + 1"
        elif k in _TOKEN_FILES or k == "addressed":
            rows, what = tokens, "tokens"
        else:
            rows, what = steps, "steps"
        if arr.ndim == 0 or arr.shape[0] != rows:
            got = arr.shape[0] if arr.ndim else "a scalar"
            raise DatasetError(f"{f}: expected {rows} rows ({what} of meta.json), got {got}")
        if k == "frame_offsets" and int(arr[-1]) != tokens:
            raise DatasetError(f"{f}: last offset {int(arr[-1])}, expected the {tokens} tokens "
                               "of meta.json")
        if deep and _sha256(f) != sums[k]:
            raise DatasetError(f"{f}: checksum mismatch (corrupt shard)")
    return meta


MAPPED_FILES = ("features", "video")
"""Shard files kept memory-mapped (the bulk of a shard); the others are small and read into
memory, because each mapping holds a file descriptor: 16 per shard would exhaust the usual
limit of open files (1024-20000) at a few hundred to a thousand episodes."""


def _load_array(path: Path, mapped: bool) -> np.ndarray:
    if mapped:
        return np.load(path, mmap_mode="r")
    arr = np.load(path)
    arr.flags.writeable = False  # read-only like the mapped ones: a shard is never changed
    return arr


class Shard:
    """One episode: its bulky arrays memory-mapped, the others in memory (read-only)."""

    def __init__(self, path: Path, deep: bool = True):
        self.path = path
        self.meta = _check_shard(path, deep)
        names = SHARD_FILES + tuple(k for k in OPTIONAL_FILES if k in self.meta["sha256"])
        self.arrays = {k: _load_array(path / f"{k}.npy", k in MAPPED_FILES) for k in names}
        self.seed = int(self.meta["seed"])
        self.steps = int(self.meta["steps"])

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]


class EpisodeDataset:
    """A dataset directory: its manifest and memory-mapped shards.

    Args:
        root: the dataset directory.
        verify: check every shard's checksums on load (detects corrupt shards).

    Attributes:
        self_memory: whether the shards hold the robot's self-memory arrays (``addressed``,
            ``robot``: generated with ``self_memory=True``); false for older datasets.

    Raises:
        DatasetError: naming the file that is missing, truncated or corrupt.
    """

    def __init__(self, root: str | os.PathLike[str], verify: bool = True):
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        if not mpath.is_file():
            raise DatasetError(f"{mpath}: no manifest (not a lobby-sim dataset, or unfinished)")
        self.manifest = _read_json(mpath, "manifest")
        if not isinstance(self.manifest, dict):
            raise DatasetError(f"{mpath}: corrupt manifest (expected a JSON object)")
        if self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(f"{mpath}: schema_version {self.manifest.get('schema_version')}"
                               f", expected {SCHEMA_VERSION}")
        for name in ("max_tokens", "feature_dim"):
            if not isinstance(self.manifest.get(name), int):
                raise DatasetError(f"{mpath}: corrupt manifest (expected {name!r}: an integer,"
                                   f" got {self.manifest.get(name)!r})")
        records = self.manifest.get("shards")
        if not isinstance(records, dict) or not all(
                isinstance(r, dict) and "sha256" in r for r in records.values()):
            raise DatasetError(f"{mpath}: corrupt manifest (expected 'shards': an object of "
                               "shard records)")
        job = self.manifest.get("job")
        key = job.get("key") if isinstance(job, dict) else None
        self.max_tokens = int(self.manifest["max_tokens"])
        self.feature_dim = int(self.manifest["feature_dim"])
        self.features_kind = self.manifest.get("features", "tokens")
        """What the features hold (:data:`FEATURE_KINDS`; datasets before it: "tokens")."""
        self.self_memory = self.manifest.get("self_memory", False)
        if not isinstance(self.self_memory, bool):
            raise DatasetError(f"{mpath}: corrupt manifest (expected 'self_memory': true or "
                               f"false, got {self.self_memory!r})")
        self.shards = [Shard(self.root / "shards" / name, deep=verify) for name in records]
        for name, sh in zip(records, self.shards):
            has = "addressed" in sh.arrays
            if has != self.self_memory:
                raise DatasetError(
                    f"{sh.path / 'meta.json'}: shard {'with' if has else 'without'} self-memory"
                    f" arrays, but the manifest's self_memory is {str(self.self_memory).lower()}")
            if sh.meta["sha256"] != records[name]["sha256"]:
                raise DatasetError(f"{sh.path}: shard differs from the manifest's record")
            if sh.meta.get("job") != key:
                raise DatasetError(
                    f"{sh.path / 'meta.json'}: shard of another job (job key "
                    f"{str(sh.meta.get('job'))[:12]}, the manifest's {str(key)[:12]}): "
                    "a mixed dataset")
            feats, expert = sh["features"], sh["expert"]
            if feats.ndim != 2 or feats.shape[1] != self.feature_dim:
                raise DatasetError(f"{sh.path / 'features.npy'}: features of shape "
                                   f"{feats.shape}, expected (tokens, {self.feature_dim}) "
                                   "(the manifest's feature_dim)")
            if expert.ndim != 2 or expert.shape[1] != 1 + self.max_tokens:
                raise DatasetError(f"{sh.path / 'expert.npy'}: labels of shape {expert.shape}"
                                   f", expected (steps, {1 + self.max_tokens}) (1 + the "
                                   "manifest's max_tokens)")

    def __reduce__(self):
        # Pickles as its path (for worker processes): the memory-mapped arrays would pickle as
        # copies of the whole dataset. The shards were verified when this copy was opened.
        return (type(self), (os.fspath(self.root), False))

    @property
    def seeds(self) -> list[int]:
        """Episode seeds, in manifest order."""
        return [s.seed for s in self.shards]

    def frame(self, shard: int, step: int) -> dict[str, np.ndarray]:
        """The dense frame (M slots) of one step: features float32, boxes, classes, mask.

        A :attr:`self_memory` dataset adds ``addressed (M, 2)`` and ``robot (2,)`` float32.
        """
        sh = self.shards[shard]
        m, d = self.max_tokens, self.feature_dim
        lo, hi = int(sh["frame_offsets"][step]), int(sh["frame_offsets"][step + 1])
        slots = np.asarray(sh["slots"][lo:hi], np.intp)
        out = {"features": np.zeros((m, d), np.float32), "boxes": np.zeros((m, 4), np.float32),
               "classes": np.zeros(m, np.int64), "mask": np.zeros(m, np.int8)}
        out["features"][slots] = sh["features"][lo:hi]
        out["boxes"][slots] = sh["boxes"][lo:hi]
        out["classes"][slots] = sh["classes"][lo:hi]
        out["mask"][slots] = 1
        if self.self_memory:
            out["addressed"] = np.zeros((m, 2), np.float32)
            out["addressed"][slots] = sh["addressed"][lo:hi]
            out["robot"] = np.asarray(sh["robot"][step], np.float32)
        return out

    def window(self, shard: int, step: int, history: int, packed_features: bool = False
               ) -> dict[str, np.ndarray]:
        """The N-frame observation ending at ``step`` (oldest first, padding before start).

        The env's keys and dtypes; a :attr:`self_memory` dataset adds ``addressed (N, M, 2)``
        and ``robot (N, 2)`` float32 (zeros before the start, as in the env).

        ``packed_features``: ``features`` holds only the V valid tokens, ``(V, D)`` as stored
        (float16), in the row-major order of ``mask`` (frame, then slot), which is the order
        the shard stores them in. Training reads windows so: a dense window is 91% padding
        (~1.8 of 20 slots valid per frame): loading and batching 64 dense windows costs
        ~2.5x more (:class:`policies.model.tfvt.TFVT` takes both).
        """
        sh = self.shards[shard]
        m, d = self.max_tokens, self.feature_dim
        off = sh["frame_offsets"]
        first = max(0, step - history + 1)
        lo, hi = int(off[first]), int(off[step + 1])
        # Frame index of each token within the window, from the offsets.
        counts = np.diff(np.asarray(off[first:step + 2]))
        frame_idx = np.repeat(np.arange(first, step + 1) - (step - history + 1), counts)
        slots = np.asarray(sh["slots"][lo:hi], np.intp)
        out = {"features": (np.array(sh["features"][lo:hi]) if packed_features
                            else np.zeros((history, m, d), np.float32)),
               "boxes": np.zeros((history, m, 4), np.float32),
               "classes": np.zeros((history, m), np.int64),
               "mask": np.zeros((history, m), np.int8)}
        if not packed_features:
            out["features"][frame_idx, slots] = sh["features"][lo:hi]
        out["boxes"][frame_idx, slots] = sh["boxes"][lo:hi]
        out["classes"][frame_idx, slots] = sh["classes"][lo:hi]
        out["mask"][frame_idx, slots] = 1
        if self.self_memory:
            out["addressed"] = np.zeros((history, m, 2), np.float32)
            out["addressed"][frame_idx, slots] = sh["addressed"][lo:hi]
            out["robot"] = np.zeros((history, 2), np.float32)
            out["robot"][history - (step - first + 1):] = sh["robot"][first:step + 1]
        return out

    @property
    def has_video(self) -> bool:
        """Whether the shards carry camera renderings (generated with ``video=True``)."""
        return all("video" in sh.arrays for sh in self.shards)

    def video(self, shard: int, step: int, history: int) -> np.ndarray:
        """(N, H, W, 3) uint8 camera renderings ending at ``step`` (black before the start)."""
        v = self.shards[shard]["video"]
        out = np.zeros((history, *v.shape[1:]), np.uint8)
        first = max(0, step - history + 1)
        out[history - (step - first + 1):] = v[first:step + 1]
        return out

    def labels(self, shard: int, step: int) -> dict[str, Any]:
        """The expert's label at a step: trigger, action id, target bits (M,)."""
        e = np.asarray(self.shards[shard]["expert"][step], np.int64)
        return {"trigger": np.float32(e[0] > 0), "action": np.int64(e[0]),
                "targets": e[1:].astype(np.float32)}

    def slot_truth(self, shard: int, step: int) -> dict[str, np.ndarray]:
        """Ground truth per slot of a step's frame: person id and intention index (-1 none)."""
        sh = self.shards[shard]
        lo, hi = int(sh["frame_offsets"][step]), int(sh["frame_offsets"][step + 1])
        slots = np.asarray(sh["slots"][lo:hi], np.intp)
        pid = np.full(self.max_tokens, -1, np.int64)
        intent = np.full(self.max_tokens, -1, np.int64)
        pid[slots] = sh["person_ids"][lo:hi]
        intent[slots] = sh["intentions"][lo:hi]
        return {"person_ids": pid, "intentions": intent}


# ------------------------------------------------------------------------------------------
# sampling as the paper did


@dataclass(frozen=True)
class SampleIndex:
    """Which (shard, step) pairs are positives and which may serve as negatives.

    ``lead_ins`` (L, 3): (shard, step, trigger step) of the steps shortly before an expert
    trigger (:func:`sample_index`'s ``lead_in``), each paired with the trigger it leads to.
    ``near`` (M, 2): idle steps shortly before a trigger, too early to greet
    (:data:`NEAR_NEGATIVE_SPAN`; :func:`sample_index`'s ``near``).
    """

    positives: np.ndarray  # (P, 2) int64
    negatives: np.ndarray  # (Q, 2) int64
    lead_ins: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    near: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))


def sample_index(ds: EpisodeDataset, shards: Iterable[int] | None = None,
                 margin: float = NEGATIVE_MARGIN, lead_in: float = 0.0, near: bool = False
                 ) -> SampleIndex:
    """Positives at expert trigger steps; negatives far from every trigger; lead-in steps.

    Negatives are steps at least ``margin`` seconds away from every trigger and outside
    interactions (the robot not busy), as the paper filtered out in-interaction segments.
    Lead-in steps are the steps at most ``lead_in`` seconds before a trigger (robot not busy,
    no trigger of their own), each paired with the next trigger: the expert greeted that
    visitor a moment later, in the way the trigger's label says (none when ``lead_in`` is 0).
    With ``near``, the idle steps :data:`NEAR_NEGATIVE_SPAN` before a trigger are listed too
    (the expert waited there; a robot greeting then is early): hard negatives.
    """
    pos, neg, lead, close = [], [], [], []
    for i in (range(len(ds.shards)) if shards is None else shards):
        sh = ds.shards[i]
        trig = np.asarray(sh["expert"][:, 0]) > 0
        t = np.asarray(sh["time"])
        busy = np.asarray(sh["busy"])
        trig_times = t[trig]
        if trig_times.size:
            within_margin = np.abs(t[:, None] - trig_times[None, :]).min(1) < margin
        else:
            within_margin = np.zeros_like(trig)
        steps = np.arange(sh.steps)
        pos.extend((i, s) for s in steps[trig])
        neg.extend((i, s) for s in steps[~within_margin & ~busy & ~trig])
        if lead_in > 0 and trig_times.size:
            trig_steps = steps[trig]
            # The next trigger at or after each step (times are sorted within an episode).
            nxt = np.searchsorted(trig_steps, steps)
            ok = (nxt < len(trig_steps)) & ~busy & ~trig
            later = trig_steps[np.minimum(nxt, len(trig_steps) - 1)]
            ok &= (t[later] - t) <= lead_in + 1e-9  # on the step grid: "1.0 s" includes 1.0
            lead.extend((i, s, int(later[s])) for s in steps[ok])
        if near and trig_times.size:
            nxt = np.searchsorted(trig_times, t, side="right")  # the next trigger after t
            has = nxt < trig_times.size
            ahead = np.where(has, trig_times[np.minimum(nxt, trig_times.size - 1)] - t, np.inf)
            lo, hi = NEAR_NEGATIVE_SPAN
            ok = has & ~busy & ~trig & (ahead > lo + 1e-9) & (ahead <= hi + 1e-9)
            close.extend((i, s) for s in steps[ok])
    return SampleIndex(np.asarray(pos, np.int64).reshape(-1, 2),
                       np.asarray(neg, np.int64).reshape(-1, 2),
                       np.asarray(lead, np.int64).reshape(-1, 3),
                       np.asarray(close, np.int64).reshape(-1, 2))


def split_by_seed(ds: EpisodeDataset, val_fraction: float, seed: int = 0
                  ) -> tuple[list[int], list[int]]:
    """Shard indices for (train, validation), split by episode seed, never by step."""
    order = np.random.default_rng(seed).permutation(len(ds.shards))
    n_val = max(1, int(round(val_fraction * len(order)))) if len(order) > 1 else 0
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


class WindowSamples:
    """Samples for training or testing: N-frame windows with the expert's labels.

    For training (``balanced=True``) each epoch holds every positive and
    ``negatives_per_positive`` times as many negatives, drawn afresh per epoch (call
    :meth:`set_epoch`); for testing all negatives are kept.

    Args:
        ds: the dataset.
        shards: shard indices to draw from (a split).
        history: N frames per window.
        balanced: positives with a fixed share of fresh negatives (training) or all negatives
            (testing).
        seed: seed of the negative draws.
        negatives_per_positive: negatives drawn per positive in balanced mode (1 = the paper's
            1:1; more shows the model more of the rare hard negatives per epoch).
        packed_features: each sample's ``features`` is ``(V, D)``, its valid tokens only
            (:meth:`EpisodeDataset.window`); ``policies.train.bc.collate`` concatenates them.
        lead_in: seconds; every epoch also holds each step at most this long before an expert
            trigger (:func:`sample_index`), labelled with that trigger's action (no target:
            its slots are another frame's) and ``lead_in = 1``: the loss trains only *how* to
            greet on them, never *when* (:func:`policies.model.losses.tfvt_loss`). 0: none
            (the paper).
        near_negatives_per_positive: in balanced mode, each epoch also holds this many
            negatives per positive drawn from the steps just before an expert trigger
            (:data:`NEAR_NEGATIVE_SPAN`), beside the ``negatives_per_positive`` drawn from
            all negatives, where those steps are rare: they teach that a greeting a second
            early is wrong. 0: none (the paper's random negatives).
    """

    def __init__(self, ds: EpisodeDataset, shards: Sequence[int] | None, history: int,
                 balanced: bool, seed: int = 0, negatives_per_positive: float = 1.0,
                 packed_features: bool = False, lead_in: float = 0.0,
                 near_negatives_per_positive: float = 0.0):
        if negatives_per_positive <= 0:
            raise ValueError(f"negatives_per_positive must be > 0, got {negatives_per_positive}")
        if not lead_in >= 0:
            raise ValueError(f"lead_in must be >= 0 seconds, got {lead_in}")
        if not near_negatives_per_positive >= 0:
            raise ValueError(f"near_negatives_per_positive must be >= 0, got "
                             f"{near_negatives_per_positive}")
        if lead_in > 0 and near_negatives_per_positive > 0:
            # A step just before a greeting would be labelled both "greet this way" and "wait".
            raise ValueError("lead_in and near_negatives_per_positive label the same steps "
                             "two ways: use one of them")
        self.ds = ds
        self.packed_features = packed_features
        self.history = history
        self.balanced = balanced
        self.seed = seed
        self.negatives_per_positive = negatives_per_positive
        self.lead_in = float(lead_in)
        self.near_negatives_per_positive = float(near_negatives_per_positive)
        self.index = sample_index(ds, shards, lead_in=self.lead_in,
                                  near=self.balanced and self.near_negatives_per_positive > 0)
        self.set_epoch(0)

    def set_epoch(self, epoch: int) -> None:
        """Draw this epoch's negatives (balanced mode); all negatives otherwise."""
        idx = self.index
        want = int(round(self.negatives_per_positive * len(idx.positives)))
        if self.balanced and len(idx.negatives) > want > 0:
            rng = np.random.default_rng([self.seed, epoch])
            pick = rng.choice(len(idx.negatives), size=want, replace=False)
            negs = idx.negatives[np.sort(pick)]
        else:
            negs = idx.negatives
        want_near = int(round(self.near_negatives_per_positive * len(idx.positives)))
        if self.balanced and want_near > 0 and len(idx.near):
            rng = np.random.default_rng([self.seed, epoch, 1])
            pick = rng.choice(len(idx.near), size=min(want_near, len(idx.near)), replace=False)
            negs = np.concatenate([negs, idx.near[np.sort(pick)]])
        self.items = np.concatenate([idx.positives, negs, idx.lead_ins[:, :2]])
        # The step whose expert label a sample carries: its own, or a lead-in's trigger.
        self.label_steps = np.concatenate([idx.positives[:, 1], negs[:, 1],
                                           idx.lead_ins[:, 2]])

    def __len__(self) -> int:
        return len(self.items)

    def token_counts(self) -> np.ndarray:
        """(len,) valid tokens in each sample's window (this epoch's samples), int64."""
        counts = np.empty(len(self.items), np.int64)
        for shard in np.unique(self.items[:, 0]) if len(self.items) else ():
            rows = np.flatnonzero(self.items[:, 0] == shard)
            off = np.asarray(self.ds.shards[int(shard)]["frame_offsets"], np.int64)
            step = self.items[rows, 1].astype(np.int64)
            counts[rows] = off[step + 1] - off[np.maximum(0, step - self.history + 1)]
        return counts

    def __getitem__(self, i: int) -> dict[str, Any]:
        shard, step = (int(x) for x in self.items[i])
        label_step = int(self.label_steps[i])
        out = self.ds.window(shard, step, self.history, packed_features=self.packed_features)
        out.update(self.ds.labels(shard, label_step))
        if self.lead_in > 0:
            lead = label_step != step
            out["lead_in"] = np.float32(lead)
            if lead:
                out["trigger"] = np.float32(0.0)
                out["targets"] = np.zeros_like(out["targets"])
        out["time"] = np.float32(self.ds.shards[shard]["time"][step])
        out["shard"] = np.int64(shard)
        out["step"] = np.int64(step)
        return out
