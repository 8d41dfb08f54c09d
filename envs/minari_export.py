"""Export a lobby-sim dataset to Minari, the Farama format that offline-RL libraries read.

Each shard (one episode) becomes one Minari episode:

* ``observations``: the env's observation at every step, rebuilt from the sparse frames (the
  same windows :meth:`envs.dataset.EpisodeDataset.window` gives): ``features (N, M, D)
  float32``, ``boxes (N, M, 4) float32``, ``classes (N, M) int64``, ``mask (N, M) int8``, one
  per frame of the episode (T frames: T - 1 transitions and the final observation); a
  self-memory dataset (env v1) adds ``addressed (N, M, 2) float32`` and ``robot (N, 2)
  float32``, and its env spec makes the v1 env (``self_memory=True``);
* ``actions``: what the generating policy did (``acted``), ``MultiDiscrete([K + 1] + [2] * M)``;
* ``rewards``, ``terminations`` (never: the lobby does not terminate) and ``truncations`` (the
  last transition, when the episode's time ran out);
* ``infos`` (one row per frame, as Minari keeps them): ``expert_action`` (1 + M) the expert's
  label, ``token_person_ids`` / ``token_owner_ids`` (M,) (-1 = none), ``token_false_positive``
  (M,), ``token_intention_ids`` (M,) (index into :data:`lobby_sim.config.INTENTIONS`, -1 =
  none), ``robot_busy`` and ``time`` [s].

The dataset carries the env spec (entry point :func:`env_from_config`, with the dataset's whole
resolved scenario config and N as JSON kwargs), so ``minari.load_dataset(id)
.recover_environment()`` makes the env that produced it, on any machine with lobby-sim.

Minari is an optional extra (``pip install 'lobby-sim[minari]'``; reading and this export need
only its core, pyarrow and pillow, not the jax of its ``DataCollector``).
"""

from __future__ import annotations

import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from envs.dataset import DatasetError, EpisodeDataset
from envs.executors import MINARI_EXTRA, MissingExtra
from lobby_sim.atomic_write import temporary_name
from lobby_sim.config import INTENTIONS

ENV_ID = "LobbyGreeting-v0"
"""The id the exported env spec carries (its entry point is :func:`env_from_config`)."""

ENV_ID_SELF_MEMORY = "LobbyGreeting-v1"
"""The id of the exported env spec of a self-memory dataset."""

ENTRY_POINT = "envs.minari_export:env_from_config"


class ExportError(ValueError):
    """An export that cannot be done as asked (a bad id, an existing dataset): one line."""


def import_minari():
    """The ``minari`` module, or :class:`envs.executors.MissingExtra` naming the extra."""
    try:
        import minari
    except ImportError:
        raise MissingExtra(f"Minari is not installed: {MINARI_EXTRA}") from None
    return minari


def env_from_config(config: dict[str, Any], history: int = 10, **kwargs):
    """A ``LobbyGreetingEnv`` from a whole scenario config as plain data (``to_dict``'s form).

    The entry point of exported env specs: their kwargs must be JSON, which a
    ``ScenarioConfig`` is not.

    Args:
        config: the resolved scenario (a dataset manifest's ``config``).
        history: N frames per observation.
        **kwargs: other ``LobbyGreetingEnv`` arguments (``render_mode``, ``warmup``).
    """
    from envs.lobby_env import LobbyGreetingEnv
    from lobby_sim.config import ScenarioConfig, from_dict

    return LobbyGreetingEnv(scenario=from_dict(ScenarioConfig, config), history=history,
                            **kwargs)


def env_spec(config: dict[str, Any], history: int, self_memory: bool = False):
    """The Gymnasium ``EnvSpec`` of the env a dataset came from (JSON-serialisable)."""
    from gymnasium.envs.registration import EnvSpec

    kwargs: dict[str, Any] = {"config": config, "history": int(history)}
    if self_memory:
        kwargs["self_memory"] = True
    return EnvSpec(id=ENV_ID_SELF_MEMORY if self_memory else ENV_ID, entry_point=ENTRY_POINT,
                   kwargs=kwargs)


def episode_arrays(ds: EpisodeDataset, shard: int, history: int) -> dict[str, Any]:
    """One shard as Minari's episode fields (see the module docstring).

    Args:
        ds: the dataset.
        shard: shard index.
        history: N frames per rebuilt observation.

    Returns:
        ``observations`` (dict of (T, ...) arrays), ``actions`` (T - 1, 1 + M) int64,
        ``rewards`` (T - 1,) float64, ``terminations`` / ``truncations`` (T - 1,) bool and
        ``infos`` (dict of (T, ...) arrays), T = the shard's frames.
    """
    sh = ds.shards[shard]
    m, d, t = ds.max_tokens, ds.feature_dim, sh.steps
    off = np.asarray(sh["frame_offsets"])
    frame_of = np.repeat(np.arange(t), np.diff(off))
    slots = np.asarray(sh["slots"], np.intp)
    pad = history - 1  # frames before the episode start are padding, as in the env

    def dense(name: str, shape: tuple, dtype, fill=0) -> np.ndarray:
        out = np.full((pad + t, m, *shape), fill, dtype)
        out[pad + frame_of, slots] = np.asarray(sh[name]).reshape(len(slots), *shape)
        return out

    def windows(frames: np.ndarray) -> np.ndarray:
        view = np.lib.stride_tricks.sliding_window_view(frames, history, axis=0)
        return np.ascontiguousarray(np.moveaxis(view, -1, 1))  # (T, N, M, ...)

    mask = np.zeros((pad + t, m), np.int8)
    mask[pad + frame_of, slots] = 1
    observations = {"features": windows(dense("features", (d,), np.float32)),
                    "boxes": windows(dense("boxes", (4,), np.float32)),
                    "classes": windows(dense("classes", (), np.int64)),
                    "mask": windows(mask)}
    if ds.self_memory:
        observations["addressed"] = windows(dense("addressed", (2,), np.float32))
        robot = np.zeros((pad + t, 2), np.float32)
        robot[pad:] = sh["robot"]
        observations["robot"] = windows(robot)

    def per_slot(name: str, dtype, fill) -> np.ndarray:
        return dense(name, (), dtype, fill)[pad:]

    steps = t - 1  # the last frame's action was recorded but never executed
    truncations = np.zeros(steps, bool)
    truncations[-1:] = True
    infos = {
        "expert_action": np.asarray(sh["expert"], np.int64),
        "token_person_ids": per_slot("person_ids", np.int64, -1),
        "token_owner_ids": per_slot("owner_ids", np.int64, -1),
        "token_false_positive": per_slot("false_pos", bool, False),
        "token_intention_ids": per_slot("intentions", np.int64, -1),
        # One value per step: lists, as Minari 0.5.4 cannot read back 1-D arrays in infos.
        "robot_busy": np.asarray(sh["busy"], bool).tolist(),
        "time": np.asarray(sh["time"], np.float64).tolist(),
    }
    return {"observations": observations,
            "actions": np.asarray(sh["acted"][:steps], np.int64),
            "rewards": np.asarray(sh["reward"][:steps], np.float64),
            "terminations": np.zeros(steps, bool), "truncations": truncations,
            "infos": infos}


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def export_minari(data: str | os.PathLike[str], dataset_id: str, history: int | None = None,
                  author: str | None = None, author_email: str | None = None,
                  code_permalink: str | None = None, datasets_path: str | None = None,
                  progress: bool = True) -> dict[str, Any]:
    """Write every episode of a lobby-sim dataset as a Minari dataset ``dataset_id``.

    Args:
        data: the lobby-sim dataset directory.
        dataset_id: Minari id, ``(namespace/)name-vN``, e.g. ``lobby/a-expert-v1``.
        history: N frames per observation (default: the dataset's); the env spec gets the same
            N, so its observation space matches. Each observation holds N frames, so the
            export is about N times the sparse dataset's size (see docs/cluster.md).
        author: Minari's provenance field (who made the dataset).
        author_email: the same, a contact address.
        code_permalink: the same, a link to the code that made it.
        datasets_path: where Minari keeps datasets (default: ``MINARI_DATASETS_PATH`` or
            ``~/.minari/datasets``).
        progress: show a progress bar over episodes.

    Returns:
        A summary: ``dataset_id``, ``path``, ``episodes``, ``steps``, ``size_bytes`` and
        ``wall_seconds``.

    Raises:
        MissingExtra: Minari is not installed.
        DatasetError: the dataset is missing or corrupt, or was made with another action
            library than this lobby-sim's (its env could not be recovered).
        ValueError: a malformed or already used dataset id (one line from Minari).
    """
    import gymnasium as gym
    from tqdm import tqdm

    from lobby_sim import __version__
    from lobby_sim.actions import default_library

    if datasets_path is not None:
        os.environ["MINARI_DATASETS_PATH"] = os.fspath(datasets_path)
    minari = import_minari()
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import create_namespace, list_local_namespaces
    from minari.storage import get_dataset_path

    try:
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise ExportError(f"--dataset-id {dataset_id}: {str(exc).splitlines()[0]}") from None

    t0 = time.perf_counter()
    ds = EpisodeDataset(data)
    man = ds.manifest
    history = int(man.get("history", 10)) if history is None else int(history)
    if history < 1:
        raise ExportError(f"history: expected a positive number of frames, got {history}")
    lib = default_library()
    recorded = man.get("action_library", {}).get("sha256")
    if recorded is not None and recorded != lib.sha256:
        raise DatasetError(f"{data}: made with another action library ({recorded[:12]}) than "
                           f"this lobby-sim's ({lib.sha256[:12]}): its env cannot be "
                           "recovered here")
    spec = env_spec(man["config"], history, ds.self_memory)
    env = gym.make(spec)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()

    def buffers():  # one episode in memory at a time: Minari writes each as it comes
        for i in tqdm(range(len(ds.shards)), desc="export", disable=not progress, unit="ep"):
            yield EpisodeBuffer(id=i, seed=ds.shards[i].seed,
                                **episode_arrays(ds, i, history))

    description = (
        f"lobby-sim {man.get('lobby_sim_version')} dataset: scenario "
        f"{man.get('scenario')} ({man['config'].get('name')}), policy {man.get('policy')}, "
        f"{len(ds.shards)} episodes (seeds {ds.seeds[0]}..{ds.seeds[-1]}), observations of "
        f"N={history} frames x M={ds.max_tokens} tokens x D={ds.feature_dim}; infos hold the "
        "scripted expert's label (expert_action) and the ground truth per token slot "
        f"(intention ids index {list(INTENTIONS)}). Job key "
        f"{(man.get('job') or {}).get('key')}.")
    # Minari writes in place; it writes into a staging root beside the real one here, and the
    # finished dataset is renamed into place, so a crash never leaves a half dataset behind.
    root = Path(get_dataset_path())
    final = Path(get_dataset_path(dataset_id))
    if final.exists():
        raise ExportError(f"{dataset_id}: a Minari dataset with this id exists in {root} "
                         "(delete it with `minari delete ID`, or export as another version)")
    staging = temporary_name(root / ".export")
    saved = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(staging)
        with warnings.catch_warnings():
            # Provenance fields a user may leave empty: Minari warns about each one.
            warnings.filterwarnings("ignore", message=r"`(author|author_email|code_permalink)`"
                                    r" is set to None", category=UserWarning)
            out = minari.create_dataset_from_buffers(
                dataset_id, buffers(), env=spec, eval_env=spec,
                algorithm_name=f"lobby-sim {man.get('policy')} policy", author=author,
                author_email=author_email, code_permalink=code_permalink,
                observation_space=obs_space, action_space=act_space, description=description,
                data_format="arrow", requirements=[f"lobby-sim=={__version__}"])
        episodes, steps = int(out.total_episodes), int(out.total_steps)
        os.environ["MINARI_DATASETS_PATH"] = str(root)
        namespace = parse_dataset_id(dataset_id)[0]
        if namespace is not None and namespace not in list_local_namespaces():
            create_namespace(namespace)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging / dataset_id, final)
    except ValueError as exc:  # a malformed id, or one Minari refuses: one line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ExportError(f"{dataset_id}: {first}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if saved is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved
    return {"dataset_id": dataset_id, "path": str(final), "episodes": episodes,
            "steps": steps, "size_bytes": _size(final),
            "wall_seconds": time.perf_counter() - t0}
