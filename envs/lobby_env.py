"""The Gymnasium environment: a receptionist robot deciding when, whom and how to greet."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from envs.type_aliases import ActionArray, InfoDict, ObsDict, ResetReturn, RewardTerms, StepReturn
from lobby_sim.actions import ActionLibrary, default_library
from lobby_sim.config import ScenarioConfig, load_scenario
from lobby_sim.expert import SOCIAL_ZONE, ScriptedExpert
from lobby_sim.responses import Response, ResponseModel, is_receptive, reward_terms
from lobby_sim.self_memory import SelfMemory
from lobby_sim.snapshot import CLASS_NAMES, CLASS_PERSON, WorldSnapshot
from lobby_sim.tokens import TokenFrame, VisualTokenSensor
from lobby_sim.world import World

FEATURE_DTYPES: tuple[str, ...] = ("float32", "float16")
"""Dtypes the ``features`` observation can have (``features_dtype``; float16 halves its size)."""

WARMUP_SECONDS = 20.0
"""Simulated before the first observation, so the lobby is lived in at the start [s]."""


def _check_render_mode(render_mode: str | None) -> None:
    # No "human" window: a live view is rerun's viewer, which a wrapper spawns (and which
    # cannot be checked headless), so "human" is refused rather than half supported.
    if render_mode not in (None, *LobbyGreetingEnv.metadata["render_modes"]):
        raise ValueError("render_mode: expected None or 'rgb_array' ('rgb_array_list' via"
                         " gym.make; no window: for a live view use envs.wrappers.RerunRecorder"
                         f"(env, path, spawn=True)), got {render_mode!r}")


def episode_steps(cfg: ScenarioConfig) -> int:
    """Steps an episode of ``cfg`` runs before the env truncates it.

    One step is ``sim_hz // policy_hz`` physics substeps of ``1 / sim_hz`` s (0.25 s by
    default), and the env truncates once ``episode.seconds`` are reached (60 s: 240 steps).
    """
    ep = cfg.episode
    step_seconds = (ep.sim_hz // ep.policy_hz) / ep.sim_hz
    # The same tolerance as _is_truncated, so both count the same steps.
    return max(1, math.ceil((ep.seconds - 1e-9) / step_seconds))


def make_env(render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """The registered entry point of the ``LobbyGreeting`` ids: a :class:`LobbyGreetingEnv`.

    A function, not the class, because ``gym.make`` reads an entry point's ``metadata``: for an
    env without a native "human" mode it would wrap it in ``HumanRendering``, which fails with
    pygame's ``DependencyNotInstalled`` (pygame is no dependency here). A function has no
    ``metadata``, so the render mode reaches the env's own check: a one-line ``ValueError``.
    "rgb_array_list" keeps working as ``gym.make`` does it, through ``RenderCollection``.

    Args:
        render_mode: None, "rgb_array" or "rgb_array_list".
        kwargs: :class:`LobbyGreetingEnv`'s arguments.
    """
    if render_mode == "rgb_array_list":
        return gym.wrappers.RenderCollection(LobbyGreetingEnv(render_mode="rgb_array", **kwargs))
    return LobbyGreetingEnv(render_mode=render_mode, **kwargs)


class LobbyGreetingEnv(gym.Env[ObsDict, ActionArray]):
    """A receptionist robot in an office lobby decides when, whom and how to greet.

    ## Description
    A 2D pymunk lobby holds pedestrians with intentions (passing, photo-taking, lost, groups,
    approaching, waiting). The robot's camera turns what it sees into the visual tokens of the
    TFVT-HRI paper (ICRA 2021): per detected object a D-dimensional appearance feature, a box
    and a class, the top M per frame, over the last N frames. Each step (0.25 s) the robot may
    start one multi-modal action (utterance, expression, motion) addressed to some of the people
    it sees; they respond (engage, acknowledge, ignore, annoyed) and change what they do.

    ## Action Space
    ``MultiDiscrete([K + 1] + [2] * M)``: the action id (0 = NULL, do not initiate; 1..K index
    the action library) and one target bit per token slot of the latest frame. Target bits on
    slots that are padding or not a person are ignored. An action chosen while the robot is
    still executing the previous one is ignored (``info["executed_action"]["id"]`` is then 0).
    Wrong shapes, ids out of range and non-integer values raise ``ValueError``.

    ## Observation Space
    A flat ``Dict`` of the latest N frames (oldest first; frames before the episode start are
    padding): ``features (N, M, D) float32``, ``boxes (N, M, 4) float32`` (normalised x1, y1,
    x2, y2), ``classes (N, M) int64`` (0 padding, 1 person, 2 backpack, 3 handbag, 4 suitcase,
    5 tie, 6 cell phone), ``mask (N, M) int8`` (1 = valid token).

    With ``self_memory=True`` (the v1 ids) the robot's own interaction state is added, in the
    same order, as the robot itself knows it (:mod:`lobby_sim.self_memory`: re-identification
    by appearance, no ground-truth ids, so with realistic misses and false matches):
    ``addressed (N, M, 2) float32`` per token ``[match score, recency]`` (the cosine similarity
    of the remembered person it was matched to, and ``exp(-(now - addressed time) / tau)``;
    both 0 where no match, in padding and on non-person tokens) and ``robot (N, 2) float32``
    ``[busy, exp(-(now - last action start) / tau)]`` (0 if it never started one); ``tau`` [s]
    and the match threshold are in the scenario's ``self_memory`` section. Frames before the
    episode start are zeros.

    ## Rewards
    The sum of the response terms (weights in the scenario's ``rewards``): per addressed person
    engage / acknowledge / ignore / annoyed; a missed opportunity when a receptive visitor
    leaves without ever engaging; a small cost per started action, and a penalty for an action
    that addresses nobody. The terms are in ``info["rewards"]``.

    ## Starting State
    The world is simulated for 20 s (``warmup``) from an empty lobby with a few parties
    arriving, then the first observation is taken.

    ## Episode End
    Never terminated; truncated after ``episode.seconds`` of the scenario (default 60 s, 240
    steps at 4 Hz). This truncation is the authority on the episode length: the ids register no
    ``TimeLimit`` (one fixed at 240 would cut a longer scenario short), and ``env.spec.
    max_episode_steps`` reports this env's own length (:attr:`episode_steps`), so tools that
    read it, or ``gym.make(env.spec)``, agree with the env for every scenario.

    ## Arguments
    ``scenario`` (a preset name such as "a_lobby" / "b_lobby", a YAML path or a
    ScenarioConfig), ``history`` N (default 10), ``render_mode`` (None or "rgb_array", and
    "rgb_array_list" through ``gym.make``; there is no "human" window), ``overrides`` (a
    mapping of dotted-path scenario overrides, e.g. ``{"sensor.feature_dim": 64}``, also
    applied to a scenario given in ``reset(options={"config": ...})``),
    ``actions`` (path of an action-library CSV, or an ActionLibrary; default: the shipped one),
    ``warmup`` [s], ``self_memory`` (add the ``addressed`` and ``robot`` keys; default False,
    True in the v1 ids), ``features_dtype`` ("float32", or "float16": half the bytes to copy and
    send, the precision the datasets store anyway).

    ## Vector envs
    ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`` gives
    :class:`envs.vector.LobbyVectorEnv`: B lobbies stepped in one process (``processes=2``
    spreads them over worker processes with shared-memory observations). Lobby i of
    ``reset(seed=s)`` is this env reset with ``seed=s + i``.

    ``info``: ``expert_action`` (the scripted expert's label for this observation, in the
    action format), ``rewards``, ``token_person_ids`` / ``token_owner_ids`` (M,) (-1 = none),
    ``token_false_positive``, ``responses`` (list of (person id, response)),
    ``executed_action`` (id, utterance, expression, motion, category, targets, time; id 0 when
    nothing was started), ``time`` [s], ``intentions`` of the persons in the
    latest frame's slots ("" = none).

    ## Hooks
    As HighwayEnv's ``AbstractEnv`` (STYLE.md section 2): ``reset`` is ``_reset_world``;
    ``step`` is ``_act`` (start the action, draw responses), the physics substeps, then
    ``_reward`` (the sum of ``_rewards``, the dict in ``info["rewards"]``), ``_is_terminated``,
    ``_is_truncated`` and ``_info``. A variant overrides a hook, never ``step``. Types are in
    :mod:`envs.type_aliases`.

    ## Version History
    * v0: initial version. 2026-12-15 (#14), a fix kept under v0 because it restores what
      DESIGN.md always promised: ``info["expert_action"]`` is the expert's label whoever acts;
      its per-person cool-down now starts only when an action reaches the person, so while
      another policy acts the labels repeat at every step the expert would greet. Rollouts
      with the expert acting are unchanged, bit for bit.
    * v1: 2026-12-17, the robot's own interaction state in the observation (``addressed``,
      ``robot``; ``self_memory=True``). The v0 keys equal v0's bit for bit on the same seed and
      actions: the memory draws no random numbers.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    _spec: EnvSpec | None = None

    @property
    def spec(self) -> EnvSpec | None:
        """The spec ``gym.make`` gave this env, with ``max_episode_steps`` = :attr:`episode_steps`.

        ``gym.make`` stores the unwrapped env's spec with ``max_episode_steps=None``; reading it
        back with the env's own length tells tools the truth for whatever scenario it runs.
        (Wrappers cache their copy when first read: after ``reset(options={"config": ...})``
        to a scenario of another length, read ``env.unwrapped.spec``.)
        """
        if self._spec is None:
            return None
        return dataclasses.replace(self._spec, max_episode_steps=self.episode_steps)

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        self._spec = value

    @property
    def episode_steps(self) -> int:
        """Steps an episode of the current scenario runs (:func:`envs.lobby_env.episode_steps`)."""
        return episode_steps(self.cfg)

    def __init__(
        self,
        scenario: str | os.PathLike[str] | ScenarioConfig = "a_lobby",
        history: int = 10,
        render_mode: str | None = None,
        overrides: Mapping[str, Any] | None = None,
        actions: str | os.PathLike[str] | ActionLibrary | None = None,
        warmup: float = WARMUP_SECONDS,
        self_memory: bool = False,
        features_dtype: str = "float32",
    ):
        if not isinstance(history, int) or history < 1:
            raise ValueError(f"history: expected a positive number of frames, got {history!r}")
        _check_render_mode(render_mode)
        if not isinstance(self_memory, bool):
            raise ValueError(f"self_memory: expected True or False, got {self_memory!r}")
        self.self_memory = self_memory
        if features_dtype not in FEATURE_DTYPES:
            raise ValueError(f"features_dtype: expected one of {list(FEATURE_DTYPES)}, got"
                             f" {features_dtype!r}")
        self.features_dtype = np.dtype(features_dtype)
        if overrides is not None and not isinstance(overrides, Mapping):
            raise ValueError("overrides: expected a mapping of dotted field -> value, e.g."
                             f" {{'sensor.feature_dim': 64}}, got a {type(overrides).__name__}")
        self.overrides: dict[str, Any] = dict(overrides or {})
        cfg = load_scenario(scenario, self.overrides)
        if isinstance(actions, ActionLibrary):
            self.library = actions
        else:
            self.library = default_library() if actions is None else ActionLibrary.load(actions)
        self.history = history
        self.render_mode = render_mode
        self.warmup = float(warmup)
        self.observation_space, self.action_space = self._spaces(cfg)
        self._configure(cfg)
        self.world: World | None = None
        self.last_frame: TokenFrame | None = None
        self.last_snapshot: WorldSnapshot | None = None

    # ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> ResetReturn:
        """Start a new episode; ``seed`` is the only way randomness enters.

        Args:
            seed: seeds the env's generator (None: continue its stream).
            options: ``{"config": scenario}`` switches to another scenario (a preset name, a
                YAML path or a ScenarioConfig, with this env's ``overrides`` applied on top)
                for this and later episodes: world, sensor, response model and physics
                substeps are rebuilt from it, so the episode equals a fresh env of that
                scenario on the same seed. It must keep the observation and action spaces
                (``sensor.feature_dim``, ``sensor.max_tokens``), else ``ValueError``.

        Raises:
            ValueError: an unknown option, or a config that would change the spaces.

        Returns:
            ``(observation, info)``; ``info["executed_action"]["id"]`` is 0.
        """
        self._start_episode(seed, options)
        obs = self._obs()
        return obs, self._info(obs)

    def _start_episode(self, seed: int | None, options: Mapping[str, Any] | None) -> None:
        """:meth:`reset` without building the observation and info (see :meth:`_advance`)."""
        super().reset(seed=seed)
        if options:
            self._apply_options(options)
        self._reset_world()

    def step(self, action: ActionArray) -> StepReturn:
        """Start (or not) an action, advance 0.25 s, and observe.

        Args:
            action: ``(1 + M,)`` integers, [action id, target bit per token slot].

        Returns:
            ``(observation, reward, terminated, truncated, info)``.
        """
        reward, terminated, truncated = self._advance(action)
        obs = self._obs()
        return obs, reward, terminated, truncated, self._info(obs, action)

    def _advance(self, action: ActionArray) -> tuple[float, bool, bool]:
        """:meth:`step` without building the observation and info: act, simulate, observe.

        The vector env (:mod:`envs.vector`) calls this and writes the observation straight into
        its batch with :meth:`_write_obs`, so a step copies the frames once, not twice.

        Returns:
            ``(reward, terminated, truncated)`` of the step.
        """
        self._simulate(action)
        self._observe()
        return self._outcome(action)

    def _simulate(self, action: ActionArray) -> None:
        """The first half of :meth:`_advance`: start the action and advance the world 0.25 s.

        The vector env runs this for every lobby (its substeps for all lobbies at once,
        :func:`lobby_sim.world.step_worlds`), observes them all with one batched sensor
        call (:func:`lobby_sim.tokens_batch.observe_many`, then :meth:`_take_frame` each), and
        finishes with :meth:`_outcome`; the same steps as :meth:`_advance`.
        """
        self._start_step(action)
        for _ in range(self._substeps):
            self.world.step(self._dt)
        self._end_simulation()

    def _start_step(self, action: ActionArray) -> None:
        """Check ``action`` and start it; the world is then stepped ``_substeps`` x ``_dt``."""
        if self.world is None:
            raise RuntimeError("step() called before reset()")
        action_id, target_slots = self._validate(action)
        self._act(action_id, target_slots)

    def _end_simulation(self) -> None:
        """After the world's substeps: who left the lobby in them."""
        self._missed = self._departures()

    def _outcome(self, action: ActionArray) -> tuple[float, bool, bool]:
        """The end of :meth:`_advance`: ``(reward, terminated, truncated)`` of the step."""
        return self._reward(action), self._is_terminated(), self._is_truncated()

    # ---------------------------------------------------------------------------------
    def _spaces(self, cfg: ScenarioConfig) -> tuple[spaces.Dict, spaces.MultiDiscrete]:
        """The observation and action spaces of ``cfg`` with this env's history and library."""
        n, m, d = self.history, cfg.sensor.max_tokens, cfg.sensor.feature_dim
        obs = spaces.Dict({
            "features": spaces.Box(-np.inf, np.inf, (n, m, d), self.features_dtype),
            "boxes": spaces.Box(0.0, 1.0, (n, m, 4), np.float32),
            "classes": spaces.Box(0, len(CLASS_NAMES) - 1, (n, m), np.int64),
            "mask": spaces.Box(0, 1, (n, m), np.int8),
        })
        if self.self_memory:
            obs["addressed"] = spaces.Box(0.0, 1.0, (n, m, 2), np.float32)
            obs["robot"] = spaces.Box(0.0, 1.0, (n, 2), np.float32)
        return obs, spaces.MultiDiscrete([len(self.library)] + [2] * m)

    def _configure(self, cfg: ScenarioConfig) -> None:
        """Build everything that depends on the scenario but not on the episode's seed."""
        self.cfg = cfg
        self.sensor = VisualTokenSensor(cfg)
        self.responses = ResponseModel(self.library)
        self._substeps = cfg.episode.sim_hz // cfg.episode.policy_hz
        self._dt = 1.0 / cfg.episode.sim_hz
        self.memory = SelfMemory(cfg.self_memory, cfg.sensor.max_tokens)

    def _apply_options(self, options: Mapping[str, Any]) -> None:
        unknown = sorted(set(options) - {"config"})
        if unknown:
            raise ValueError(f"options: unknown key(s) {unknown}; expected 'config' (a scenario"
                             " name, YAML path or ScenarioConfig)")
        if "config" not in options:
            return
        cfg = load_scenario(options["config"], self.overrides)
        obs_space, act_space = self._spaces(cfg)
        # Spaces are fixed at construction (vector envs, SB3 and policies are built on them):
        # a scenario that changes them needs a new env, not a reset.
        if obs_space != self.observation_space or act_space != self.action_space:
            def shapes(o: spaces.Dict, a: spaces.MultiDiscrete) -> str:
                return (f"features {o['features'].shape}, action ids {int(a.nvec[0])},"
                        f" {a.nvec.size - 1} target bits")

            raise ValueError(
                f"options['config']: scenario {cfg.name!r} has {shapes(obs_space, act_space)}"
                f" but this env has {shapes(self.observation_space, self.action_space)}; make"
                " a new env for it (gym.make(..., scenario=..., overrides=...))")
        self._configure(cfg)

    # ---------------------------------------------------------------------------------
    # HighwayEnv's hooks (STYLE.md section 2): a subclass changes one of them, not step().

    def _reset_world(self) -> None:
        """A fresh world, expert, frame buffer and bookkeeping; the first frame observed."""
        world_rng, self._sensor_rng, self._response_rng, expert_rng = self.np_random.spawn(4)
        # Per-person streams: each frame's sensor noise from its own generator, keyed by the
        # frame's index, so that a frame that sees more or fewer people does not shift the
        # noise of every later one.
        self._frame_key = (int(self._sensor_rng.integers(2**63))
                           if self.cfg.episode.random_streams == "per_person" else None)
        self._frames_seen = 0
        self.world = World(self.cfg, world_rng, warmup=self.warmup)
        self.expert = ScriptedExpert(self.library, expert_rng, self.cfg.sensor.max_tokens)
        sen = self.cfg.sensor
        n, m, d = self.history, sen.max_tokens, sen.feature_dim
        self._features = np.zeros((n, m, d), self.features_dtype)
        self._boxes = np.zeros((n, m, 4), np.float32)
        self._classes = np.zeros((n, m), np.int64)
        self._mask = np.zeros((n, m), np.int8)
        self._addressed = np.zeros((n, m, 2), np.float32)
        self._robot = np.zeros((n, 2), np.float32)
        self.memory.reset()
        self._head = 0
        self.visitors: dict[int, dict[str, Any]] = {}
        self._responses: list[Response] = []
        self._started = self._had_target = False
        self._missed = 0
        self._observe()
        self._executed = self._idle_action(self.last_snapshot.time)

    def _act(self, action_id: int, target_slots: np.ndarray) -> None:
        """Start the action on the targets' persons, unless NULL or the robot is busy.

        Sets what the step's reward and info hooks read: the responses drawn, whether an action
        started, whether it had a target, and ``executed_action``.
        """
        snap = self.last_snapshot
        self._executed = self._idle_action(snap.time)
        self._responses = []
        self._started = self._had_target = False
        if not action_id or snap.robot_busy:
            return
        frame = self.last_frame
        person = (frame.classes == CLASS_PERSON) & (frame.person_ids >= 0)
        targets = [int(p) for p in frame.person_ids[target_slots & person]]
        self._started, self._had_target = True, bool(targets)
        # The robot remembers the person tokens it addressed as it saw them (no ground truth:
        # a false-positive "person" it addressed is remembered too).
        if self.self_memory:
            seen = target_slots & (frame.mask == 1) & (frame.classes == CLASS_PERSON)
            self.memory.start_action(frame.features[seen], snap.time)
        self.world.start_robot_action(action_id, targets, self.library.duration(action_id))
        self._responses = self.responses.respond(snap, action_id, targets, self._response_rng,
                                                 self._own_response_rng)
        for r in self._responses:
            self.world.apply_response(r.ped_id, r.kind)
            self._note_response(r, snap.time)
        act = self.library.actions[action_id]
        self._executed = {
            "id": action_id, "utterance": self.library.utterance_text(action_id,
                                                                      snap.clock_hour),
            "expression": act.expression, "motion": act.motion, "category": act.category,
            "targets": targets, "time": snap.time,
        }

    @staticmethod
    def _idle_action(time: float) -> dict[str, Any]:
        # A fixed schema (id 0 = nothing started), so vector envs can stack infos.
        return {"id": 0, "utterance": "", "expression": "", "motion": "", "category": "",
                "targets": [], "time": time}

    def _rewards(self, action: ActionArray | None = None) -> RewardTerms:
        """The reward terms of the last step by name (what goes into ``info["rewards"]``).

        Args:
            action: the step's action (unused: the terms follow what it started, see _act).
        """
        return reward_terms(self.cfg.rewards, self._responses, self._started,
                            self._had_target, self._missed)

    def _reward(self, action: ActionArray | None = None) -> float:
        """The reward of the last step: the sum of :meth:`_rewards`."""
        return float(sum(self._rewards(action).values()))

    def _is_terminated(self) -> bool:
        """Never: the lobby goes on, there is no terminal state."""
        return False

    def _is_truncated(self) -> bool:
        """Whether the episode's ``episode.seconds`` are over."""
        return self.world.time >= self.cfg.episode.seconds - 1e-9

    def _info(self, obs: ObsDict, action: ActionArray | None = None) -> InfoDict:
        """The step's (or reset's) info; keys in the class docstring.

        Args:
            obs: the observation returned with it (unused; HighwayEnv's signature).
            action: the step's action, None at reset.
        """
        frame, snap = self.last_frame, self.last_snapshot
        ids = frame.person_ids  # -1 where no person; pedestrian ids are unique and >= 0
        slot, row = np.nonzero(ids[:, None] == snap.ped_ids[None, :])
        slot_intent = np.full(ids.shape, "", dtype="<U12")
        slot_intent[slot] = snap.intentions[row]
        return {
            "expert_action": self.expert_action.copy(),
            "rewards": self._rewards(action),
            "token_person_ids": frame.person_ids.copy(),
            "token_owner_ids": frame.owner_ids.copy(),
            "token_false_positive": frame.false_positive.copy(),
            "intentions": slot_intent.tolist(),
            "responses": [(r.ped_id, r.kind) for r in self._responses],
            "executed_action": self._executed,
            "time": snap.time,
        }

    # ---------------------------------------------------------------------------------
    def _validate(self, action: ActionArray) -> tuple[int, np.ndarray]:
        a = np.asarray(action)
        m = self.cfg.sensor.max_tokens
        if a.shape != (1 + m,):
            raise ValueError(f"action: expected shape ({1 + m},) = [action id, {m} target bits],"
                             f" got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            if not np.all(np.isfinite(a)) or not np.all(a == np.round(a)):
                raise ValueError("action: expected integers (got NaN, inf or a fraction)")
            a = a.astype(np.int64)
        if not 0 <= a[0] < len(self.library):
            raise ValueError(f"action[0]: expected an action id in [0, {len(self.library) - 1}],"
                             f" got {int(a[0])}")
        bits = a[1:]
        if np.any((bits != 0) & (bits != 1)):
            raise ValueError("action[1:]: expected target bits of 0 or 1")
        return int(a[0]), bits.astype(bool)

    def _own_response_rng(self, ped_id: int) -> np.random.Generator | None:
        """The person's own response stream (per-person streams), else None."""
        ped = self.world.pedestrian(ped_id)
        return None if ped is None else ped.response_rng

    def frame_rng(self) -> np.random.Generator:
        """The generator of the next frame's sensor noise (the vector env asks it too)."""
        if self._frame_key is None:
            return self._sensor_rng
        return np.random.default_rng([self._frame_key, self._frames_seen])

    def _observe(self) -> None:
        snap = self.world.snapshot()
        self._take_frame(snap, self.sensor.observe(snap, self.frame_rng()))

    def _take_frame(self, snap: WorldSnapshot, frame: TokenFrame) -> None:
        """Take in the frame the sensor made of ``snap`` with :meth:`frame_rng`.

        It goes into the frame rings, self-memory, the visitors' bookkeeping and the expert.
        """
        self.last_snapshot, self.last_frame = snap, frame
        self._frames_seen += 1
        # A ring buffer of frames: writing one frame costs one frame, not a shift of N.
        slot = self._head
        self._features[slot] = frame.features
        self._boxes[slot] = frame.boxes
        self._classes[slot] = frame.classes
        self._mask[slot] = frame.mask
        if self.self_memory:
            self._addressed[slot], self._robot[slot] = self.memory.observe(
                frame.features, frame.classes, frame.mask, snap.time, snap.robot_busy)
        self._head = (slot + 1) % self.history
        self._order = (np.arange(self.history) + self._head) % self.history  # oldest first
        self._track_visitors(snap)
        self.expert_action = self.expert.act(snap, frame.person_ids, frame.classes)

    def _rings(self) -> dict[str, np.ndarray]:
        """The frame ring buffers by observation key (slot ``self._head`` is the oldest)."""
        rings = {"features": self._features, "boxes": self._boxes, "classes": self._classes,
                 "mask": self._mask}
        if self.self_memory:
            rings["addressed"] = self._addressed
            rings["robot"] = self._robot
        return rings

    def _obs(self) -> ObsDict:
        o = self._order  # np.take copies: the caller may keep the observation
        return {k: np.take(ring, o, axis=0) for k, ring in self._rings().items()}

    def _write_obs(self, out: Mapping[str, np.ndarray], row: int) -> None:
        """Write the observation into row ``row`` of the batch arrays ``out`` (oldest first).

        Two slice copies per key (the ring's two halves), no temporary: what
        :meth:`_obs` returns, without allocating it.
        """
        h = self._head
        cut = self.history - h
        for k, ring in self._rings().items():
            dst = out[k][row]
            dst[:cut] = ring[h:]
            dst[cut:] = ring[:h]

    # ---------------------------------------------------------------------------------
    # visitor bookkeeping for the online metrics (success, annoyance, latency)

    def _track_visitors(self, snap: WorldSnapshot) -> None:
        dist = snap.distances_to_robot()
        for row, pid in enumerate(snap.ped_ids.tolist()):
            v = self.visitors.get(pid)
            if v is None:
                v = self.visitors[pid] = {
                    "intention": str(snap.intentions[row]), "entered": float(
                        snap.entered_at[row]), "zone_time": None, "greeted_time": None,
                    "engaged": False, "annoyed": False, "addressed": 0, "left": None,
                    "addressing_robot_time": None,
                }
            if v["zone_time"] is None and dist[row] <= SOCIAL_ZONE[1]:
                v["zone_time"] = snap.time
            if v["addressing_robot_time"] is None and snap.phase[row] == "wait_service" \
                    and snap.waving[row]:
                v["addressing_robot_time"] = snap.time

    def receptive_visitors(self) -> list[dict[str, Any]]:
        """The episode's receptive visitors who reached the social zone: the success-rate base.

        Each is its bookkeeping dict (``intention``, ``zone_time`` and ``greeted_time`` [s],
        ``engaged``, ``annoyed``, ``addressed`` count, ...), as the online metrics read them.
        """
        return [v for v in self.visitors.values()
                if is_receptive(v["intention"]) and v["zone_time"] is not None]

    def _note_response(self, r: Response, now: float) -> None:
        v = self.visitors.get(r.ped_id)
        if v is None:
            return
        v["addressed"] += 1
        if v["greeted_time"] is None:
            v["greeted_time"] = now
        v["engaged"] |= r.kind == "engage"
        v["annoyed"] |= r.kind == "annoyed"

    def _departures(self) -> int:
        missed = 0
        for kind, pid in self.world.drain_events():
            v = self.visitors.get(pid)
            if kind == "left" and v is not None:
                v["left"] = self.world.time
                if is_receptive(v["intention"]) and not v["engaged"]:
                    missed += 1
        return missed

    # ---------------------------------------------------------------------------------
    def render(self):
        """A top-down picture of the lobby (``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array" or self.last_snapshot is None:
            return None
        from lobby_sim.viz.topdown import render_topdown

        return render_topdown(self.cfg, self.last_snapshot,
                              targets=self.last_snapshot.robot_targets)
