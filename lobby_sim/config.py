"""Scenario configuration: frozen dataclasses, named presets, YAML load/save with clear errors.

A scenario is everything that defines one lobby experiment: the geometry, the robot, who arrives
and how often, how pedestrians walk, what the camera sees, how responses are rewarded, and the
episode clock. Every field has a unit in its comment. Bad input fails with one line that names the
field and what was expected (:class:`ConfigError`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from lobby_sim.atomic_write import save_text

INTENTIONS: tuple[str, ...] = ("passing", "photo", "lost", "group", "approaching", "waiting")
"""Pedestrian intentions, in a fixed order (index = intention id)."""

RECEPTIVE_INTENTIONS: frozenset[str] = frozenset({"photo", "lost", "approaching"})
"""Intentions of visitors who want the robot (the success-rate base); groups may welcome it too."""


class ConfigError(ValueError):
    """A scenario file or override is invalid; the message names the field and what was expected."""


Vec2 = tuple[float, float]


@dataclass(frozen=True)
class Portal:
    """A way in and out of the lobby: a door, an elevator or a corridor in a wall.

    Attributes:
        name: unique name, e.g. "main_door".
        kind: "door", "elevator" or "corridor".
        center: centre of the opening on the wall [m].
        width: width of the opening [m].
        arrival_weight: relative share of arrivals entering here (>= 0).
        exit_weight: relative share of leavers choosing it as their exit (>= 0).
    """

    name: str
    kind: str
    center: Vec2
    width: float = 1.6
    arrival_weight: float = 1.0
    exit_weight: float = 1.0


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle that blocks walking and (if ``blocks_sight``) the camera's view.

    Attributes:
        name: unique name, e.g. "pillar_w".
        kind: "desk", "pillar", "plant", "sofa", "board" or "wall".
        shape: "box" (axis-aligned, ``size`` = width, depth) or "circle" (``size[0]`` = radius).
        center: centre position [m].
        size: (width, depth) [m] for boxes, (radius, unused) for circles.
        height: height [m]; objects lower than a person's head only hide what is below it.
        blocks_sight: whether it occludes the camera.
    """

    name: str
    kind: str
    shape: str
    center: Vec2
    size: Vec2
    height: float = 2.5
    blocks_sight: bool = True


@dataclass(frozen=True)
class PointOfInterest:
    """A place visitors walk to (elevator, info board, waiting area).

    Attributes:
        name: unique name.
        position: where a visitor stands to use it [m].
    """

    name: str
    position: Vec2


@dataclass(frozen=True)
class LobbyConfig:
    """Lobby geometry: an axis-aligned rectangle with openings, obstacles and points of interest.

    Attributes:
        width: extent along x [m].
        depth: extent along y [m].
        portals: openings in the outer walls (each centre must lie on a wall).
        obstacles: static obstacles inside.
        points_of_interest: places lost visitors wander between.
        waiting_area: (x1, y1, x2, y2) rectangle where waiting visitors sit or stand [m].
        photo_spot_distance: (min, max) distance in front of the robot where photos are taken [m].
    """

    width: float
    depth: float
    portals: tuple[Portal, ...]
    obstacles: tuple[Obstacle, ...] = ()
    points_of_interest: tuple[PointOfInterest, ...] = ()
    waiting_area: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    photo_spot_distance: Vec2 = (1.5, 4.0)


@dataclass(frozen=True)
class RobotConfig:
    """The receptionist robot: a fixed base with a turning head that carries the camera.

    Attributes:
        position: base position [m].
        yaw: direction the base faces [rad], 0 = +x, pi/2 = +y.
        radius: body radius [m].
        head_yaw_limit: largest head angle either side of the base direction [rad].
        head_turn_rate: largest head turning speed [rad/s].
        camera_height: camera height above the floor [m].
    """

    position: Vec2
    yaw: float = math.pi / 2
    radius: float = 0.35
    head_yaw_limit: float = math.radians(75.0)
    head_turn_rate: float = math.radians(90.0)
    camera_height: float = 1.3


@dataclass(frozen=True)
class ArrivalConfig:
    """Who arrives and how often: a Poisson process split over the portals.

    Attributes:
        rate_per_minute: mean arrivals of parties (a group counts once) per minute [1/min].
        intention_mix: share of each intention among parties; must sum to 1.
        group_size: (min, max) people in a group party.
        hurried_fraction: share of passers who are in a hurry (faster, unreceptive).
        initial_parties: parties already present at the start of an episode (mean, Poisson).
    """

    rate_per_minute: float = 6.0
    intention_mix: Mapping[str, float] = field(
        default_factory=lambda: {
            "passing": 0.40,
            "photo": 0.12,
            "lost": 0.14,
            "group": 0.14,
            "approaching": 0.10,
            "waiting": 0.10,
        }
    )
    group_size: tuple[int, int] = (2, 4)
    hurried_fraction: float = 0.35
    initial_parties: float = 2.0


@dataclass(frozen=True)
class PedestrianConfig:
    """Walking and social-force parameters (Helbing & Molnar 1995; Moussaid et al. 2010).

    Attributes:
        radius: body radius [m].
        preferred_speed: (mean, std) of the desired walking speed [m/s]; a little above the
            published free speed (about 1.34 m/s) since avoidance and doorways slow people down.
        hurried_speed_factor: speed multiplier of hurried passers.
        lost_speed_factor: speed multiplier of lost visitors.
        max_speed: hard speed cap [m/s].
        relaxation_time: time to reach the preferred velocity [s].
        social_strength: person-person repulsion strength A [m/s^2].
        social_range: person-person repulsion range B [m].
        wall_strength: wall repulsion strength [m/s^2].
        wall_range: wall repulsion range [m].
        head_turn_rate: largest head turning speed [rad/s].
        body_turn_rate: largest body turning speed [rad/s].
        max_stay: a visitor heads for an exit after this long whatever its intention [s].
    """

    radius: float = 0.25
    preferred_speed: Vec2 = (1.42, 0.12)
    hurried_speed_factor: float = 1.2
    lost_speed_factor: float = 0.55
    max_speed: float = 2.2
    relaxation_time: float = 0.5
    social_strength: float = 2.1
    social_range: float = 0.3
    wall_strength: float = 5.0
    wall_range: float = 0.15
    head_turn_rate: float = math.radians(180.0)
    body_turn_rate: float = math.radians(270.0)
    max_stay: float = 150.0


@dataclass(frozen=True)
class SensorConfig:
    """The synthetic camera and its token extractor (the paper's YOLOv4 + RoIAlign, eq. 1).

    Attributes:
        image_width: image width [px].
        image_height: image height [px].
        hfov_deg: horizontal field of view [deg].
        max_range: detections beyond this distance are dropped [m].
        feature_dim: appearance-feature size D.
        max_tokens: tokens kept per frame M (top-M).
        light: scene brightness in (0, 1]; 1 = bright, lower = darker.
        backlit: whether visitors are seen against bright windows (the B-lobby).
        miss_rate: base detection miss probability of a large, unoccluded, well-lit person.
        false_positives_per_frame: mean clutter detections per frame (Poisson).
        box_jitter: box corner noise as a share of the box size.
        class_confusion: probability that an object is labelled as a similar class.
        feature_noise: base feature noise standard deviation (relative to a unit-norm signal).
        backbone_seed: seed of the frozen random "backbone" (the same seed gives the same map).
    """

    image_width: int = 1280
    image_height: int = 720
    hfov_deg: float = 90.0
    max_range: float = 10.0
    feature_dim: int = 512
    max_tokens: int = 20
    light: float = 1.0
    backlit: bool = False
    miss_rate: float = 0.03
    false_positives_per_frame: float = 0.15
    box_jitter: float = 0.03
    class_confusion: float = 0.03
    feature_noise: float = 0.15
    backbone_seed: int = 2021


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms (see ``lobby_sim.responses``).

    Attributes:
        engage: an addressed person engages with the robot.
        acknowledge: an addressed person acknowledges (nods, smiles) and walks on.
        ignore: an addressed person ignores the robot.
        annoyed: an addressed person is annoyed.
        missed: a receptive visitor left without being greeted (paid when they leave).
        action_cost: paid once per started action (not NULL).
        no_target: paid when an action is started without a person in front of it.
    """

    engage: float = 1.0
    acknowledge: float = 0.3
    ignore: float = -0.2
    annoyed: float = -1.0
    missed: float = -0.5
    action_cost: float = -0.05
    no_target: float = -0.3


RANDOM_STREAMS = ("shared", "per_person")
"""Layouts of an episode's random streams (:attr:`EpisodeConfig.random_streams`)."""


@dataclass(frozen=True)
class EpisodeConfig:
    """Clocks of an episode.

    Attributes:
        seconds: episode length before truncation [s].
        sim_hz: physics rate [Hz].
        policy_hz: decision rate [Hz] (the paper's frames are 250 ms apart).
        start_hour: (min, max) hour of day at the start, sampled per episode [h].
        random_streams: how an episode's randomness is laid out (:data:`RANDOM_STREAMS`).
            ``"shared"``: one stream for the world (arrivals, attributes, every behaviour's
            choices), one for all responses, one for the sensor, each drawn in order, so a
            robot decision that changes one draw shifts all later ones. ``"per_person"``
            (common random numbers): arrivals have their own stream, each party and each
            person theirs (behaviour and responses), and each frame's sensor noise is keyed
            by the frame's index. Two policies run on one seed then meet the same visitors,
            who do and answer the same wherever the policies' decisions agree; a paired
            comparison sees the decisions' effect, not a re-drawn episode. The episodes'
            distribution is the same either way; the seed-to-episode map is not.
    """

    seconds: float = 60.0
    sim_hz: int = 20
    policy_hz: int = 4
    start_hour: Vec2 = (8.0, 19.0)
    random_streams: str = "shared"


@dataclass(frozen=True)
class SelfMemoryConfig:
    """The robot's memory of whom it addressed (``lobby_sim.self_memory``; env v1 only).

    Defaults calibrated on the sensor's features of a_lobby and b_lobby (numbers in the
    ``lobby_sim.self_memory`` docstring).

    Attributes:
        tau: time constant of the recency ``exp(-(now - t) / tau)`` [s].
        match_threshold: least cosine similarity of a token and a memory entry that
            re-identifies the person, in (0, 1).
        ema: weight of the new token's feature when a matched entry is refreshed, in [0, 1]
            (0 = keep the feature seen when addressed).
        forget_after: an entry no token matched for this long is dropped [s].
    """

    tau: float = 10.0
    match_threshold: float = 0.6
    ema: float = 0.3
    forget_after: float = 30.0


@dataclass(frozen=True)
class ScenarioConfig:
    """A whole scenario.

    Attributes:
        name: scenario name.
        description: one line for people.
        lobby: geometry.
        robot: the robot.
        arrivals: arrival process.
        pedestrians: walking parameters.
        sensor: camera and tokens.
        rewards: reward weights.
        episode: clocks.
        self_memory: the robot's memory of whom it addressed (used by env v1).
    """

    name: str
    description: str
    lobby: LobbyConfig
    robot: RobotConfig
    arrivals: ArrivalConfig = field(default_factory=ArrivalConfig)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    self_memory: SelfMemoryConfig = field(default_factory=SelfMemoryConfig)

    def __post_init__(self) -> None:
        validate(self)

    def replace(self, **overrides: Any) -> ScenarioConfig:
        """Return a copy with dotted-path overrides, e.g. ``replace(**{"sensor.light": 0.5})``."""
        return apply_overrides(self, overrides)


# --------------------------------------------------------------------------------------------
# Validation


def _fail(path: str, expected: str, got: Any) -> None:
    raise ConfigError(f"{path}: expected {expected}, got {_fmt(got)}")


def _fmt(value: Any) -> str:
    """``value`` as a person writes it: ``0.9``, not ``0.8999999999999999`` (6 digits)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        inner = ", ".join(f"{f.name}={_fmt(getattr(value, f.name))}"
                          for f in dataclasses.fields(value))
        return f"{type(value).__name__}({inner})"
    if isinstance(value, float):
        if not math.isfinite(value) or (value.is_integer() and abs(value) < 1e15):
            return repr(float(value))
        return repr(float(f"{value:.6g}"))
    if isinstance(value, tuple):
        return "(" + ", ".join(map(_fmt, value)) + ("," if len(value) == 1 else "") + ")"
    if isinstance(value, list):
        return "[" + ", ".join(map(_fmt, value)) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_fmt(k)}: {_fmt(v)}" for k, v in value.items()) + "}"
    return repr(value)


def _unknown(prefix: str, name: Any, choices: typing.Iterable[Any], what: str = "field"
             ) -> typing.NoReturn:
    """Raise ``unknown field a.b; did you mean a.c?`` (the nearest name, else the choices)."""
    names = [str(c) for c in choices]
    close = difflib.get_close_matches(str(name), names, n=1, cutoff=0.6)
    if close:
        hint = f"; did you mean {_join(prefix, close[0])}?"
    else:
        hint = f" (expected one of: {', '.join(sorted(names))})"
    raise ConfigError(f"unknown {what} {_join(prefix, str(name))}{hint}")


def validate(cfg: ScenarioConfig) -> None:
    """Check the values that types alone cannot; raise :class:`ConfigError` naming the field."""
    lob, rob = cfg.lobby, cfg.robot
    if cfg.episode.random_streams not in RANDOM_STREAMS:
        _fail("episode.random_streams", " or ".join(RANDOM_STREAMS), cfg.episode.random_streams)
    for name in ("width", "depth"):
        if not getattr(lob, name) > 2.0:
            _fail(f"lobby.{name}", "a size > 2 m", getattr(lob, name))
    if not lob.portals:
        _fail("lobby.portals", "at least one portal", lob.portals)
    names = [p.name for p in lob.portals] + [o.name for o in lob.obstacles]
    if len(set(names)) != len(names):
        _fail("lobby", "unique portal and obstacle names", names)
    for i, p in enumerate(lob.portals):
        x, y = p.center
        on_wall = min(abs(x), abs(x - lob.width), abs(y), abs(y - lob.depth)) < 1e-6
        if not on_wall or not (0 <= x <= lob.width and 0 <= y <= lob.depth):
            _fail(f"lobby.portals[{i}].center", "a point on an outer wall", p.center)
        if p.kind not in ("door", "elevator", "corridor"):
            _fail(f"lobby.portals[{i}].kind", "door, elevator or corridor", p.kind)
        if p.width <= 0.6:
            _fail(f"lobby.portals[{i}].width", "an opening wider than 0.6 m", p.width)
        if p.arrival_weight < 0 or p.exit_weight < 0:
            _fail(f"lobby.portals[{i}]", "non-negative arrival_weight and exit_weight", p)
    if sum(p.arrival_weight for p in lob.portals) <= 0:
        _fail("lobby.portals", "some portal with arrival_weight > 0", lob.portals)
    if sum(p.exit_weight for p in lob.portals) <= 0:
        _fail("lobby.portals", "some portal with exit_weight > 0", lob.portals)
    for i, o in enumerate(lob.obstacles):
        if o.shape not in ("box", "circle"):
            _fail(f"lobby.obstacles[{i}].shape", "box or circle", o.shape)
        if min(o.size[0], o.size[1] if o.shape == "box" else 1.0) <= 0:
            _fail(f"lobby.obstacles[{i}].size", "positive sizes", o.size)
    for i, poi in enumerate(lob.points_of_interest):
        if not _inside_room(lob, poi.position, 0.2):
            _fail(f"lobby.points_of_interest[{i}].position", "a point inside the lobby",
                  poi.position)
    x1, y1, x2, y2 = lob.waiting_area
    if not (x1 < x2 and y1 < y2) or not _inside_room(lob, (x1, y1), 0) or not _inside_room(
        lob, (x2, y2), 0
    ):
        _fail("lobby.waiting_area", "(x1, y1, x2, y2) with x1<x2, y1<y2 inside the lobby",
              (x1, y1, x2, y2))
    lo, hi = lob.photo_spot_distance
    if not 0.5 <= lo < hi:
        _fail("lobby.photo_spot_distance", "(min, max) with 0.5 <= min < max [m]", (lo, hi))

    if not _inside_room(lob, rob.position, rob.radius):
        _fail("robot.position", f"a point at least {_fmt(rob.radius)} m inside the walls",
              rob.position)
    for o in lob.obstacles:
        if _distance_to_obstacle(o, rob.position) < rob.radius:
            _fail("robot.position", f"a point outside obstacle {o.name!r}", rob.position)
    if not 0 < rob.head_yaw_limit <= math.pi:
        _fail("robot.head_yaw_limit", "an angle in (0, pi] [rad]", rob.head_yaw_limit)
    if rob.head_turn_rate <= 0:
        _fail("robot.head_turn_rate", "a positive rate [rad/s]", rob.head_turn_rate)

    arr = cfg.arrivals
    if arr.rate_per_minute < 0:
        _fail("arrivals.rate_per_minute", "a non-negative rate [1/min]", arr.rate_per_minute)
    if arr.initial_parties < 0:
        _fail("arrivals.initial_parties", "a non-negative mean", arr.initial_parties)
    unknown = set(arr.intention_mix) - set(INTENTIONS)
    if unknown:
        _unknown("arrivals.intention_mix", sorted(unknown)[0], INTENTIONS, "intention")
    if any(v < 0 for v in arr.intention_mix.values()):
        _fail("arrivals.intention_mix", "non-negative shares", dict(arr.intention_mix))
    if abs(sum(arr.intention_mix.values()) - 1.0) > 1e-6:
        _fail("arrivals.intention_mix", "shares summing to 1", sum(arr.intention_mix.values()))
    g0, g1 = arr.group_size
    if not 2 <= g0 <= g1 <= 6:
        _fail("arrivals.group_size", "(min, max) with 2 <= min <= max <= 6", arr.group_size)
    if not 0 <= arr.hurried_fraction <= 1:
        _fail("arrivals.hurried_fraction", "a share in [0, 1]", arr.hurried_fraction)

    ped = cfg.pedestrians
    for name in ("radius", "max_speed", "relaxation_time", "max_stay", "head_turn_rate"):
        if getattr(ped, name) <= 0:
            _fail(f"pedestrians.{name}", "a positive value", getattr(ped, name))
    if not 0.3 < ped.preferred_speed[0] < ped.max_speed or ped.preferred_speed[1] < 0:
        _fail("pedestrians.preferred_speed", "(mean, std) with 0.3 < mean < max_speed",
              ped.preferred_speed)

    sen = cfg.sensor
    for name in ("image_width", "image_height", "feature_dim", "max_tokens"):
        if getattr(sen, name) < 1:
            _fail(f"sensor.{name}", "a positive integer", getattr(sen, name))
    if not 10 <= sen.hfov_deg < 180:
        _fail("sensor.hfov_deg", "an angle in [10, 180) [deg]", sen.hfov_deg)
    if not 0 < sen.light <= 1:
        _fail("sensor.light", "a brightness in (0, 1]", sen.light)
    for name in ("miss_rate", "class_confusion"):
        if not 0 <= getattr(sen, name) < 1:
            _fail(f"sensor.{name}", "a probability in [0, 1)", getattr(sen, name))
    for name in ("max_range", "false_positives_per_frame", "box_jitter", "feature_noise"):
        if getattr(sen, name) < 0:
            _fail(f"sensor.{name}", "a non-negative value", getattr(sen, name))

    ep = cfg.episode
    if ep.seconds <= 0:
        _fail("episode.seconds", "a positive length [s]", ep.seconds)
    if ep.sim_hz <= 0 or ep.policy_hz <= 0 or ep.sim_hz % ep.policy_hz:
        _fail("episode", "positive sim_hz divisible by policy_hz", (ep.sim_hz, ep.policy_hz))
    if not 0 <= ep.start_hour[0] <= ep.start_hour[1] < 24:
        _fail("episode.start_hour", "(min, max) hours within [0, 24)", ep.start_hour)

    mem = cfg.self_memory
    for name in ("tau", "forget_after"):
        if getattr(mem, name) <= 0:
            _fail(f"self_memory.{name}", "a positive time [s]", getattr(mem, name))
    if not 0 < mem.match_threshold < 1:
        _fail("self_memory.match_threshold", "a cosine similarity in (0, 1)",
              mem.match_threshold)
    if not 0 <= mem.ema <= 1:
        _fail("self_memory.ema", "a weight in [0, 1]", mem.ema)


def _inside_room(lob: LobbyConfig, p: Vec2, margin: float) -> bool:
    return margin <= p[0] <= lob.width - margin and margin <= p[1] <= lob.depth - margin


def _distance_to_obstacle(o: Obstacle, p: Vec2) -> float:
    """Distance from point ``p`` to obstacle ``o`` (0 inside) [m]."""
    dx, dy = p[0] - o.center[0], p[1] - o.center[1]
    if o.shape == "circle":
        return max(0.0, math.hypot(dx, dy) - o.size[0])
    qx, qy = abs(dx) - o.size[0] / 2, abs(dy) - o.size[1] / 2
    return math.hypot(max(qx, 0.0), max(qy, 0.0))


# --------------------------------------------------------------------------------------------
# dict <-> dataclass


def to_dict(obj: Any) -> Any:
    """Convert a config (or any nested dataclass) to plain YAML-friendly Python data."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: type, data: Any, path: str = "") -> Any:
    """Build dataclass ``cls`` from nested plain data, checking keys and types.

    Raises:
        ConfigError: naming the dotted field path on an unknown key, a missing required field or
            a value of the wrong type.
    """
    if not isinstance(data, Mapping):
        _fail(path or cls.__name__, f"a mapping for {cls.__name__}", data)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        _unknown(path, unknown[0], fields)
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, _join(path, name))
    missing = [
        n
        for n, f in fields.items()
        if n not in kwargs
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        _fail(_join(path, missing[0]), "a value (required field)", "missing")
    return cls(**kwargs)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            _fail(path, "a list", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(path, f"a list of {len(args)} values", value)
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (Mapping, dict) or tp is Mapping:
        if not isinstance(value, Mapping):
            _fail(path, "a mapping", value)
        key_t, val_t = args if args else (str, Any)
        return {
            _convert(key_t, k, f"{path}.{k}"): _convert(val_t, v, f"{path}.{k}")
            for k, v in value.items()
        }
    if origin in (typing.Union, types.UnionType):
        for a in args:
            try:
                return _convert(a, value, path)
            except ConfigError:
                continue
        _fail(path, " or ".join(getattr(a, "__name__", str(a)) for a in args), value)
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(path, "a number", value)
        if not math.isfinite(value):
            _fail(path, "a finite number", value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(path, "an integer", value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            _fail(path, "true or false", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(path, "a string", value)
        return value
    if tp is type(None):
        if value is not None:
            _fail(path, "null", value)
        return None
    raise TypeError(f"{path}: unsupported config type {tp!r}")  # a bug in this module


def apply_overrides(cfg: ScenarioConfig, overrides: Mapping[str, Any]) -> ScenarioConfig:
    """Return ``cfg`` with dotted-path overrides applied and the result validated.

    Example: ``apply_overrides(cfg, {"sensor.feature_dim": 64, "episode.seconds": 30})``.
    """
    if not overrides:
        return cfg
    data = to_dict(cfg)
    for key, value in overrides.items():
        parts = str(key).split(".")
        node = data
        for i, part in enumerate(parts):
            here = ".".join(parts[:i])
            if not isinstance(node, dict):
                raise ConfigError(f"{key}: {here} is a value, not a section (expected "
                                  f"{here}=VALUE)")
            if part not in node:
                _unknown(here, part, node, "field" if i == len(parts) - 1 else "section")
            if i < len(parts) - 1:
                node = node[part]
        node[parts[-1]] = to_dict(value)
    return from_dict(ScenarioConfig, data)


# --------------------------------------------------------------------------------------------
# Presets


def _a_lobby() -> ScenarioConfig:
    """The bright A-lobby: one main entrance, a bank of elevators, a corridor."""
    return ScenarioConfig(
        name="a_lobby",
        description="Bright office lobby: main entrance west, three elevators north, corridor east",
        lobby=LobbyConfig(
            width=16.0,
            depth=12.0,
            portals=(
                Portal("main_door", "door", (0.0, 5.0), 2.0, arrival_weight=3.0, exit_weight=2.0),
                Portal("elevator_1", "elevator", (5.0, 12.0), 1.4, 1.0, 1.0),
                Portal("elevator_2", "elevator", (8.0, 12.0), 1.4, 1.0, 1.0),
                Portal("elevator_3", "elevator", (11.0, 12.0), 1.4, 1.0, 1.0),
                Portal("corridor_e", "corridor", (16.0, 7.0), 2.0, 1.5, 1.5),
            ),
            obstacles=(
                Obstacle("desk", "desk", "box", (8.0, 2.1), (3.0, 0.8), height=1.1),
                Obstacle("pillar_w", "pillar", "circle", (4.0, 7.5), (0.4, 0.0)),
                Obstacle("pillar_e", "pillar", "circle", (12.0, 7.5), (0.4, 0.0)),
                Obstacle("plant", "plant", "circle", (14.8, 1.2), (0.45, 0.0), height=1.4),
                Obstacle("sofa", "sofa", "box", (13.8, 10.8), (2.4, 0.7), height=0.8,
                         blocks_sight=False),
                Obstacle("info_board", "board", "box", (1.0, 10.0), (0.3, 1.6), height=2.0),
            ),
            points_of_interest=(
                PointOfInterest("info_board", (1.8, 10.0)),
                PointOfInterest("elevators", (8.0, 10.8)),
                PointOfInterest("waiting_area", (13.8, 9.8)),
                PointOfInterest("corridor", (14.8, 7.0)),
                PointOfInterest("entrance", (1.5, 5.0)),
            ),
            waiting_area=(12.4, 9.0, 15.2, 10.4),
        ),
        robot=RobotConfig(position=(8.0, 3.0)),
        sensor=SensorConfig(light=1.0, backlit=False),
    )


def _b_lobby() -> ScenarioConfig:
    """The backlit B-lobby: glass front north, side door, corridor, three pillars."""
    return ScenarioConfig(
        name="b_lobby",
        description="Backlit lobby: glass entrance facing the robot, side door, corridor",
        lobby=LobbyConfig(
            width=14.0,
            depth=14.0,
            portals=(
                Portal("glass_door", "door", (7.0, 14.0), 3.0, arrival_weight=3.0, exit_weight=3.0),
                Portal("side_door", "door", (0.0, 4.0), 1.6, 1.5, 1.5),
                Portal("corridor_e", "corridor", (14.0, 9.0), 2.0, 1.5, 1.5),
            ),
            obstacles=(
                Obstacle("desk", "desk", "box", (7.0, 1.6), (2.6, 0.8), height=1.1),
                Obstacle("pillar_w", "pillar", "circle", (3.5, 7.5), (0.45, 0.0)),
                Obstacle("pillar_e", "pillar", "circle", (10.5, 7.5), (0.45, 0.0)),
                Obstacle("pillar_n", "pillar", "circle", (7.0, 10.5), (0.45, 0.0)),
                Obstacle("bench", "sofa", "box", (1.2, 11.0), (0.7, 2.4), height=0.5,
                         blocks_sight=False),
            ),
            points_of_interest=(
                PointOfInterest("info_screen", (12.5, 3.0)),
                PointOfInterest("waiting_area", (2.0, 11.0)),
                PointOfInterest("corridor", (12.8, 9.0)),
                PointOfInterest("side_door", (1.2, 4.0)),
                PointOfInterest("glass_door", (7.0, 12.8)),
            ),
            waiting_area=(1.6, 9.6, 3.0, 12.4),
        ),
        robot=RobotConfig(position=(7.0, 2.5)),
        sensor=SensorConfig(
            light=0.45,
            backlit=True,
            miss_rate=0.08,
            false_positives_per_frame=0.4,
            box_jitter=0.06,
            class_confusion=0.08,
            # 1.7x the A-lobby's, on top of half the face contrast: a linear probe then reads
            # facing at 0.79 and a raised phone at 0.76 (A: 0.89 / 0.94). At 0.35 facing fell
            # to 0.74 against a chance of 0.67, so v carried almost nothing, where the paper's
            # B-lobby still gained from it (F1 0.551 without v, 0.667 with).
            feature_noise=0.25,
        ),
    )


SCENARIOS: dict[str, typing.Callable[[], ScenarioConfig]] = {
    "a_lobby": _a_lobby,
    "b_lobby": _b_lobby,
}
"""Named scenario presets (each registered as its own env id)."""


def load_scenario(
    name_or_path: str | os.PathLike[str] | ScenarioConfig,
    overrides: Mapping[str, Any] | None = None,
) -> ScenarioConfig:
    """Load a preset by name, or a scenario YAML file, then apply dotted-path overrides.

    A YAML file may hold a whole scenario, or ``base: a_lobby`` plus only the fields it changes.

    Raises:
        ConfigError: unknown preset, unreadable file, or an invalid field (named in the message).
    """
    if isinstance(name_or_path, ScenarioConfig):
        cfg = name_or_path
    elif str(name_or_path) in SCENARIOS:
        cfg = SCENARIOS[str(name_or_path)]()
    else:
        path = Path(name_or_path)
        if path.suffix not in (".yaml", ".yml"):
            close = difflib.get_close_matches(str(name_or_path), list(SCENARIOS), n=1)
            raise ConfigError(
                f"scenario {str(name_or_path)!r}: expected a preset ({', '.join(SCENARIOS)}) "
                "or a .yaml file" + (f"; did you mean {close[0]}?" if close else "")
            )
        cfg = _load_yaml(path)
    return apply_overrides(cfg, overrides or {})


def _load_yaml(path: Path) -> ScenarioConfig:
    """A scenario YAML file: ``base: <preset>`` and the fields it changes, or a whole scenario."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read scenario file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (expected UTF-8 YAML)") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: {_yaml_problem(exc)}") from None
    presets = " or ".join(SCENARIOS)
    needs = (f"expected 'base: <preset>' ({presets}) and the fields it changes, or a whole "
             "scenario as save_scenario writes it")
    if data is None:
        raise ConfigError(f"{path}: empty scenario file ({needs})")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of scenario fields at the top level, "
                          f"got {type(data).__name__}")
    try:
        base = data.pop("base", None)
        if base is not None:
            if not isinstance(base, str):
                _fail("base", f"a preset name ({presets})", base)
            if base not in SCENARIOS:
                close = difflib.get_close_matches(base, list(SCENARIOS), n=1)
                raise ConfigError(f"base: unknown preset {base!r}; "
                                  + (f"did you mean {close[0]}?" if close
                                     else f"expected {presets}"))
            return apply_overrides(SCENARIOS[base](), _flatten(data))
        required = [f.name for f in dataclasses.fields(ScenarioConfig)
                    if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING]
        missing = [n for n in required if n not in data]
        if missing:
            raise ConfigError(f"no 'base:' and not a whole scenario (no {', '.join(missing)}):"
                              f" {needs}")
        return from_dict(ScenarioConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """``line L, column C: not valid YAML (problem)`` from a YAML error (1-based)."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    context = getattr(exc, "context", None)
    what = f"{context}: {problem}" if context else problem
    if mark is None:
        return f"not valid YAML ({what})"
    return f"line {mark.line + 1}, column {mark.column + 1}: not valid YAML ({what})"


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested sections to dotted keys; lists and intention_mix stay whole values."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = _join(prefix, str(k))
        if isinstance(v, Mapping) and k != "intention_mix":
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def save_scenario(cfg: ScenarioConfig, path: str | os.PathLike[str]) -> Path:
    """Write ``cfg`` as YAML atomically (temp file, then rename). Returns the path."""
    return save_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
