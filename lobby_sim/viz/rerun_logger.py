"""Log a lobby episode to rerun (https://rerun.io) on one ``sim_time`` timeline.

The world from above, the camera's tokens, the model's outputs, rewards, actions and responses,
and a blueprint (:func:`lobby_blueprint`) so the viewer opens on the lobby, the camera and the
model's curves side by side.

:class:`RerunLogger` reads :class:`~lobby_sim.snapshot.WorldSnapshot` objects (and optional token
frames, model outputs, actions, responses and rewards) handed to it; it never touches the world,
so recording is a callback or a wrapper around ``step()``, never part of it. Entities:

========================  ==============  ==================================================
``world/walls``           LineStrips2D    outer walls with portal gaps (static)
``world/obstacles``       LineStrips2D    obstacle outlines (static)
``world/poi``             Points2D        points of interest, labelled (static)
``world/waiting_area``    LineStrips2D    waiting-area rectangle (static)
``world/pedestrians``     Points2D        positions, radii, intention colours, "id:intention"
``world/pedestrians/heads``  LineStrips2D  head-direction segments
``world/trails``          LineStrips2D    the last ``trail_seconds`` of each person's path
``world/objects``         Points2D        carried objects in class colours
``world/robot``           Points2D        the robot base
``world/robot/fov``       LineStrips2D    camera cone (head yaw, hfov, max range)
``world/targets``         LineStrips2D    rings around the people the robot addresses
``camera/image``          EncodedImage    rendered camera view (if available)
``camera/tokens``         Boxes2D         valid tokens, pixel XYXY on the sensor's canvas
``model/trigger_prob``    Scalars         model trigger probability
``model/threshold``       Scalars         trigger threshold
``rewards/<term>``        Scalars         each reward term
``log/actions``           TextLog         started actions
``log/responses``         TextLog         pedestrian responses (WARN for "annoyed")
========================  ==============  ==================================================

World entities are in metres in the *picture frame* of the lobby: x to the right as in the lobby,
y downward from the far wall, ``y_logged = lobby.depth - y`` (:func:`to_view`). rerun's 2D view
draws y downward (as image rows go), so it shows the lobby the way
:func:`~lobby_sim.viz.topdown.render_topdown` paints it (the far wall, y = depth, on top) rather
than mirrored top to bottom. Angles are mirrored with it: a head direction logged as a segment
is the world's direction with its y component negated.

The blueprint (:func:`lobby_blueprint`, sent unless ``blueprint=False``) is stored in the
``.rrd`` file as a blueprint store beside the recording: the lobby view on ``world``, the camera
view on ``camera``, time series on ``model`` and ``rewards``, a text log on ``log``.

rerun is imported lazily, inside functions, so ``lobby_sim`` works without it. Reading back
(:func:`read_recording`, :func:`recorded_entities`, :func:`recorded_views`) needs no viewer.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from lobby_sim.atomic_write import temporary_name
from lobby_sim.config import ScenarioConfig
from lobby_sim.pedestrians import Obstacles
from lobby_sim.snapshot import CLASS_NAMES, WorldSnapshot
from lobby_sim.viz.topdown import (
    CLASS_COLOURS,
    INTENTION_COLOURS,
    OBSTACLE_COLOURS,
    UNKNOWN_INTENTION_COLOUR,
    fov_polygon,
)

_MISSING = "rerun-sdk is not installed: pip install rerun-sdk"

TRAIL_SECONDS = 8.0
"""Default length of the logged trails [s]."""

VIEW_MARGIN = 1.0
"""Floor around the lobby the blueprint's lobby view shows beyond the walls [m] (doorways)."""

_HEAD_LENGTH = 0.5  # head-direction segment length [m]
_OBJECT_RADIUS = 0.09  # drawn radius of a carried object [m]
_RING_POINTS = 25


def _rerun() -> Any:
    """Import rerun, or fail with one line saying how to install it."""
    try:
        import rerun as rr
    except ImportError as exc:
        raise ImportError(_MISSING) from exc
    return rr


def _circle(center: np.ndarray, radius: float, n: int = _RING_POINTS) -> np.ndarray:
    """(n, 2) closed polyline of a circle."""
    ang = np.linspace(0.0, 2.0 * math.pi, n)
    return np.asarray(center, np.float64)[None, :] + radius * np.stack(
        [np.cos(ang), np.sin(ang)], axis=1)


def _rect(x1: float, y1: float, x2: float, y2: float) -> np.ndarray:
    """(5, 2) closed polyline of an axis-aligned rectangle."""
    return np.array([(x1, y1), (x2, y1), (x2, y2), (x1, y2), (x1, y1)], np.float64)


def to_view(xy: Any, depth: float) -> np.ndarray:
    """World points (..., 2) [m] (y up) -> the logged picture frame (..., 2) [m] (y down).

    Args:
        xy: points in lobby coordinates [m], x right, y up from the near wall.
        depth: the lobby's extent along y [m].

    Returns:
        float64 array of the same shape: x unchanged, y replaced by ``depth - y``.
    """
    out = np.array(xy, np.float64)
    out[..., 1] = depth - out[..., 1]
    return out


def lobby_blueprint(cfg: ScenarioConfig) -> Any:
    """The viewer's layout: the lobby from above, the camera view and the model's curves.

    Left, ``world`` (a 2D view fitted to the lobby plus :data:`VIEW_MARGIN`); right, top to
    bottom: ``camera`` (the camera image with the token boxes, fitted to the sensor's canvas),
    the curves under ``model`` (trigger probability and threshold, y from 0 to 1) with those of
    ``rewards`` in a second tab, and the ``log`` of actions and responses.

    Args:
        cfg: the scenario (lobby extent, camera canvas size).

    Returns:
        a ``rerun.blueprint.Blueprint``.
    """
    _rerun()
    import rerun.blueprint as rrb

    lob, m = cfg.lobby, VIEW_MARGIN
    w, h = float(cfg.sensor.image_width), float(cfg.sensor.image_height)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(name="lobby from above", origin="/world",
                              visual_bounds=rrb.VisualBounds2D(x_range=[-m, lob.width + m],
                                                               y_range=[-m, lob.depth + m])),
            rrb.Vertical(
                rrb.Spatial2DView(name="camera and tokens", origin="/camera",
                                  visual_bounds=rrb.VisualBounds2D(x_range=[0.0, w],
                                                                   y_range=[0.0, h])),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="model", origin="/model",
                                       axis_y=rrb.ScalarAxis(range=(0.0, 1.0))),
                    rrb.TimeSeriesView(name="rewards", origin="/rewards"),
                    active_tab=0),
                rrb.TextLogView(name="actions and responses", origin="/log"),
                row_shares=[3.0, 3.0, 2.0]),
            column_shares=[3.0, 2.0]),
        collapse_panels=False)


def format_action(action: Mapping[str, Any]) -> str:
    """One line for an action: ``"Good morning, sir! [smile, wave] -> ids 3,4 (#17 greet)"``.

    Args:
        action: keys ``utterance``, ``expression``, ``motion``, ``targets`` and optionally
            ``id`` and ``category``.
    """
    utterance = str(action.get("utterance", "")) or "(silent)"
    expr, motion = action.get("expression", "none"), action.get("motion", "none")
    targets = [int(t) for t in action.get("targets", ())]
    who = "ids " + ",".join(str(t) for t in targets) if targets else "nobody"
    tail = []
    if "id" in action:
        tail.append(f"#{int(action['id'])}")
    if action.get("category"):
        tail.append(str(action["category"]))
    suffix = f" ({' '.join(tail)})" if tail else ""
    return f"{utterance} [{expr}, {motion}] -> {who}{suffix}"


class RerunLogger:
    """Writes a lobby episode to a rerun recording (a ``.rrd`` file, a viewer, or memory).

    Args:
        cfg: the scenario (geometry, camera canvas size, FOV).
        path: ``.rrd`` file to write; ``None`` for no file.
        spawn: start a rerun viewer and stream to it (as well as to ``path`` if given).
        application_id: rerun application id.
        recording_id: rerun recording id (the same id merges recordings in the viewer).
        trail_seconds: how much of each person's path ``world/trails`` shows [s].
        camera_image_size: (width, height) [px] at which ``camera/image`` is painted (then
            scaled up to the sensor's canvas so the token boxes overlay it); ``None`` logs no
            image.
        blueprint: send :func:`lobby_blueprint` with the recording (into the ``.rrd`` file as
            its blueprint store, and to a spawned viewer), so the viewer opens on that layout.

    With neither ``path`` nor ``spawn`` the recording is kept in memory (:attr:`memory`), e.g.
    for tests: ``logger.memory.drain_as_bytes()``.

    Raises:
        ImportError: rerun-sdk is not installed.
    """

    def __init__(
        self,
        cfg: ScenarioConfig,
        path: str | os.PathLike[str] | None = None,
        spawn: bool = False,
        application_id: str = "lobby-sim",
        recording_id: str | None = None,
        trail_seconds: float = TRAIL_SECONDS,
        camera_image_size: tuple[int, int] | None = (320, 180),
        blueprint: bool = True,
    ) -> None:
        rr = _rerun()
        self._rr = rr
        self.cfg = cfg
        self.path = None if path is None else os.fspath(path)
        # The recording streams into a temporary sibling and is renamed onto ``path`` by
        # ``close`` (after the footer is written), so a crash never leaves a truncated .rrd.
        self._partial = None if path is None else os.fspath(temporary_name(path))
        self.trail_seconds = float(trail_seconds)
        self.camera_image_size = camera_image_size
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.memory = None
        if spawn and self.path is not None:
            self.rec.spawn(connect=False)
            self.rec.set_sinks(rr.GrpcSink(), rr.FileSink(self._partial))
        elif spawn:
            self.rec.spawn()
        elif self.path is not None:
            self.rec.save(self._partial)
        else:
            self.memory = self.rec.memory_recording()
        if blueprint:
            # Sent, not only a sink's default: it goes to every sink set above (the file's
            # blueprint store included) and is active when the viewer opens.
            self.rec.send_blueprint(lobby_blueprint(cfg), make_active=True, make_default=True)
        self._trails: dict[int, deque[tuple[float, float, float]]] = {}
        self._camera: Any = None
        self._camera_failed = False
        self._closed = False
        self.log_static(cfg)

    # ----------------------------------------------------------------------------------------
    # Static geometry

    def log_static(self, cfg: ScenarioConfig | None = None) -> None:
        """Log the lobby geometry once, as static data.

        The constructor does it; calling it again overwrites it (e.g. after switching scenario).

        Args:
            cfg: the scenario to draw; default the logger's.
        """
        rr, rec = self._rr, self.rec
        cfg = self.cfg if cfg is None else cfg
        lob = cfg.lobby
        self._depth = float(lob.depth)  # of the lobby on show: what every later step flips by
        d = self._depth
        walls = Obstacles(lob, cfg.robot.position, cfg.robot.radius).wall_segments
        rec.log("world/walls", rr.LineStrips2D([to_view([a, b], d) for a, b in walls],
                                               radii=0.06, colors=(45, 45, 50)), static=True)
        strips, colours, labels = [], [], []
        for o in lob.obstacles:
            if o.shape == "circle":
                strips.append(_circle(o.center, o.size[0]))
            else:
                hw, hd = 0.5 * o.size[0], 0.5 * o.size[1]
                cx, cy = o.center
                strips.append(_rect(cx - hw, cy - hd, cx + hw, cy + hd))
            colours.append(OBSTACLE_COLOURS.get(o.kind, (140, 140, 140)))
            labels.append(o.name)
        if strips:
            rec.log("world/obstacles", rr.LineStrips2D([to_view(x, d) for x in strips],
                                                       radii=0.04, colors=colours,
                                                       labels=labels), static=True)
        if lob.points_of_interest:
            rec.log("world/poi", rr.Points2D(
                to_view([p.position for p in lob.points_of_interest], d),
                radii=0.15, colors=(0, 120, 125),
                labels=[p.name for p in lob.points_of_interest]), static=True)
        rec.log("world/waiting_area", rr.LineStrips2D(
            [to_view(_rect(*lob.waiting_area), d)], radii=0.03, colors=(150, 120, 185),
            labels=["waiting area"]), static=True)

    # ----------------------------------------------------------------------------------------
    # Per step

    def log_step(
        self,
        snap: WorldSnapshot,
        frame: Any = None,
        model: Mapping[str, Any] | None = None,
        action: Mapping[str, Any] | int | None = None,
        responses: Iterable[tuple[int, str]] = (),
        rewards: Mapping[str, float] | None = None,
        library: Any = None,
    ) -> None:
        """Log one instant at ``sim_time = snap.time``.

        Args:
            snap: the world state.
            frame: the token frame seen at ``snap`` (a ``TokenFrame`` or any object with
                ``boxes`` (M, 4) normalised XYXY, ``classes`` (M,) and ``mask`` (M,)).
            model: model outputs: ``trigger_prob`` (float), ``threshold`` (float),
                ``target_prob`` ((M,) per token slot, shown in the box labels).
            action: an action started at this step: a dict with ``id``, ``utterance``,
                ``expression``, ``motion``, ``category``, ``targets``, or just an action id
                (then ``library`` fills the rest and the targets are ``snap.robot_targets``).
                Missing fields are filled from ``library`` when given. NULL (id 0) is not logged.
            responses: ``(ped_id, kind)`` pedestrian responses at this step.
            rewards: reward terms ``{name: value}``.
            library: the :class:`~lobby_sim.actions.ActionLibrary`, to fill action fields.
        """
        if self._closed:
            raise RuntimeError("RerunLogger: log_step after close()")
        rr, rec = self._rr, self.rec
        rec.set_time("sim_time", duration=float(snap.time))
        self._log_world(snap)
        if frame is not None:
            self._log_camera(snap, frame, model)
        if model is not None:
            for key in ("trigger_prob", "threshold"):
                if model.get(key) is not None:
                    rec.log(f"model/{key}", rr.Scalars(float(model[key])))
        if rewards:
            for term, value in rewards.items():
                rec.log(f"rewards/{term}", rr.Scalars(float(value)))
        if action is not None:
            act = self._action_dict(snap, action, library)
            if act is not None:
                rec.log("log/actions", rr.TextLog(format_action(act), level="INFO"))
        for ped_id, kind in responses:
            level = "WARN" if kind == "annoyed" else "INFO"
            rec.log("log/responses", rr.TextLog(f"ped {int(ped_id)}: {kind}", level=level))

    def _log_world(self, snap: WorldSnapshot) -> None:
        # Geometry is built in world coordinates and flipped (to_view) only when logged.
        rr, rec, cfg, d = self._rr, self.rec, self.cfg, self._depth
        pos = np.asarray(snap.positions, np.float64).reshape(-1, 2)
        ids = [int(i) for i in snap.ped_ids]
        colours = [INTENTION_COLOURS.get(str(k), UNKNOWN_INTENTION_COLOUR)
                   for k in snap.intentions]
        rec.log("world/pedestrians", rr.Points2D(
            to_view(pos, d), radii=np.full(len(ids), cfg.pedestrians.radius, np.float32),
            colors=colours,
            labels=[f"{i}:{k}" for i, k in zip(ids, snap.intentions, strict=True)]))
        head = np.stack([np.cos(snap.head_yaw), np.sin(snap.head_yaw)], axis=1).reshape(-1, 2)
        rec.log("world/pedestrians/heads", rr.LineStrips2D(
            [to_view(np.stack([p, p + _HEAD_LENGTH * h]), d)
             for p, h in zip(pos, head, strict=True)],
            radii=0.03, colors=colours))

        # Trails: kept here (the world keeps no history); people who left are dropped.
        now = float(snap.time)
        present = set(ids)
        for pid in list(self._trails):
            if pid not in present:
                del self._trails[pid]
        strips, trail_colours = [], []
        for pid, p, c in zip(ids, pos, colours, strict=True):
            trail = self._trails.setdefault(pid, deque())
            if trail and now < trail[-1][0]:
                trail.clear()  # time went backwards: a new episode
            trail.append((now, float(p[0]), float(p[1])))
            while trail and trail[0][0] < now - self.trail_seconds:
                trail.popleft()
            if len(trail) >= 2:
                strips.append(to_view([(x, y) for _, x, y in trail], d))
                trail_colours.append(c)
        rec.log("world/trails", rr.LineStrips2D(strips, radii=0.02, colors=trail_colours))

        # Carried objects whose carrier is present.
        owners = np.asarray(snap.obj_owner)
        keep = np.isin(owners, np.asarray(ids, np.int64)) if owners.size else owners.astype(bool)
        cls = np.asarray(snap.obj_class)[keep]
        rec.log("world/objects", rr.Points2D(
            to_view(np.asarray(snap.obj_positions, np.float64).reshape(-1, 2)[keep], d),
            radii=_OBJECT_RADIUS, colors=[CLASS_COLOURS.get(int(c), (90, 90, 90)) for c in cls],
            labels=[CLASS_NAMES[int(c)] if 0 <= int(c) < len(CLASS_NAMES) else str(int(c))
                    for c in cls]))

        robot = np.asarray(snap.robot_position, np.float64)
        busy = "busy" if snap.robot_busy else "idle"
        rec.log("world/robot", rr.Points2D(to_view(robot[None, :], d), radii=cfg.robot.radius,
                                           colors=(40, 50, 70), labels=[f"robot ({busy})"]))
        cone = fov_polygon(robot, float(snap.robot_head_yaw), math.radians(cfg.sensor.hfov_deg),
                           cfg.sensor.max_range)
        rec.log("world/robot/fov", rr.LineStrips2D([to_view(cone, d)], radii=0.02,
                                                   colors=(230, 180, 30)))

        rows = {pid: i for i, pid in enumerate(ids)}
        rings = [to_view(_circle(pos[rows[int(t)]], cfg.pedestrians.radius + 0.2), d)
                 for t in snap.robot_targets if int(t) in rows]
        rec.log("world/targets", rr.LineStrips2D(rings, radii=0.04, colors=(230, 20, 120)))

    def _log_camera(self, snap: WorldSnapshot, frame: Any, model: Mapping[str, Any] | None) -> None:
        rr, rec = self._rr, self.rec
        w, h = int(self.cfg.sensor.image_width), int(self.cfg.sensor.image_height)
        image = self._camera_image(snap, w, h)
        if image is not None:
            rec.log("camera/image", image)
        mask = np.asarray(frame.mask).astype(bool)
        slots = np.flatnonzero(mask)
        boxes = np.asarray(frame.boxes, np.float64).reshape(-1, 4)[slots] * np.array([w, h, w, h])
        classes = np.asarray(frame.classes)[slots]
        prob = None
        if model is not None and model.get("target_prob") is not None:
            prob = np.asarray(model["target_prob"], np.float64).reshape(-1)
        labels = []
        for k, c in zip(slots, classes, strict=True):
            name = CLASS_NAMES[int(c)] if 0 <= int(c) < len(CLASS_NAMES) else str(int(c))
            label = f"slot {int(k)}: {name}"
            if prob is not None and k < prob.shape[0]:
                label += f" (p={prob[k]:.2f})"
            labels.append(label)
        rec.log("camera/tokens", rr.Boxes2D(
            array=boxes, array_format=rr.Box2DFormat.XYXY, labels=labels,
            colors=[CLASS_COLOURS.get(int(c), (128, 128, 128)) for c in classes]))

    def _camera_image(self, snap: WorldSnapshot, w: int, h: int) -> Any:
        """The camera view scaled to the (w, h) canvas as a JPEG archetype, or None."""
        if self.camera_image_size is None or self._camera_failed:
            return None
        try:
            if self._camera is None:
                from lobby_sim.camera import Camera
                from lobby_sim.viz.camera_image import render_camera_image

                self._render_camera_image = render_camera_image
                self._camera = Camera(self.cfg)
        except ImportError:
            self._camera_failed = True  # that renderer is optional: tokens are logged anyway
            return None
        small = self._render_camera_image(snap, self._camera, tuple(self.camera_image_size))
        # Nearest-neighbour upscale to the sensor canvas, so the token boxes (in canvas pixels)
        # overlay it in the same 2D view.
        rows = (np.arange(h) * small.shape[0]) // h
        cols = (np.arange(w) * small.shape[1]) // w
        big = np.ascontiguousarray(small[rows][:, cols])
        img = self._rr.Image(big)
        try:
            return img.compress(jpeg_quality=80)
        except Exception:  # noqa: BLE001 - compression needs Pillow; raw pixels work too
            return img

    @staticmethod
    def _action_dict(snap: WorldSnapshot, action: Mapping[str, Any] | int,
                     library: Any) -> dict[str, Any] | None:
        if isinstance(action, Mapping):
            act = dict(action)
        else:
            act = {"id": int(action), "targets": tuple(snap.robot_targets)}
        if "id" in act and int(act["id"]) == 0:
            return None
        if library is not None and "id" in act:
            a = library.actions[int(act["id"])]
            act.setdefault("expression", a.expression)
            act.setdefault("motion", a.motion)
            act.setdefault("category", a.category)
            if "utterance" not in act:
                act["utterance"] = library.utterance_text(int(act["id"]), snap.clock_hour)
        utterance = str(act.get("utterance", ""))
        if "{" in utterance:
            from lobby_sim.actions import TIME_OF_DAY_PLACEHOLDER, time_of_day

            act["utterance"] = utterance.replace(TIME_OF_DAY_PLACEHOLDER,
                                                 time_of_day(snap.clock_hour))
        act.setdefault("targets", ())
        return act

    # ----------------------------------------------------------------------------------------
    # Lifetime

    def close(self) -> None:
        """Flush and disconnect (writes the ``.rrd`` footer). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        if self.memory is None:
            self.rec.disconnect()
        if self._partial is not None:
            os.replace(self._partial, self.path)

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reading back


def read_recording(path: str | os.PathLike[str]) -> dict[str, list[Any]]:
    """All chunks of an ``.rrd`` file as pyarrow record batches, per entity path.

    Args:
        path: a recording written by :class:`RerunLogger` (closed, so the footer is written).

    Returns:
        ``{entity_path: [pyarrow.RecordBatch, ...]}``, entity paths as rerun writes them, with a
        leading ``/`` (e.g. ``"/world/pedestrians"``). Columns are named like
        ``"Points2D:positions"``; temporal chunks have a ``sim_time`` duration column, static
        ones none.
    """
    _rerun()
    from rerun.chunk import RrdReader

    out: dict[str, list[Any]] = {}
    for chunk in RrdReader(os.fspath(path)).store().stream():
        out.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return out


def recorded_entities(path: str | os.PathLike[str]) -> set[str]:
    """Entity paths in an ``.rrd`` file, with a leading ``/`` (e.g. ``"/camera/tokens"``)."""
    _rerun()
    from rerun.chunk import RrdReader

    return {str(p) for p in RrdReader(os.fspath(path)).store().schema().entity_paths()}


def recorded_views(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The views of the blueprint stored in an ``.rrd`` file (none if it holds no blueprint).

    Args:
        path: a recording written by :class:`RerunLogger` (closed).

    Returns:
        one dict per view: ``kind`` (rerun's view class, e.g. ``"2D"``, ``"TimeSeries"``,
        ``"TextLog"``), ``name``, ``origin`` (e.g. ``"/world"``), ``application_id`` (of the
        blueprint store) and ``bounds`` (``{"x_range": [lo, hi], "y_range": [lo, hi]}`` of a 2D
        view's visual bounds, or None); sorted by origin, then name.
    """
    _rerun()
    from rerun.chunk import RrdReader

    reader = RrdReader(os.fspath(path))
    views: dict[str, dict[str, Any]] = {}
    for entry in reader.blueprints():
        for chunk in reader.stream(store=entry):
            batch = chunk.to_record_batch()
            path_s = str(chunk.entity_path)
            parts = path_s.strip("/").split("/")
            if len(parts) < 2 or parts[0] != "view":
                continue
            view = views.setdefault(parts[1], {"application_id": entry.application_id,
                                               "bounds": None})
            # log_time is left out: pyarrow cannot turn its nanoseconds into Python datetimes.
            cols = {n: batch.column(n).to_pylist() for n in batch.schema.names
                    if n.split(":")[0] in ("ViewBlueprint", "VisualBounds2D")}
            if len(parts) == 2:
                for key, col in (("kind", "ViewBlueprint:class_identifier"),
                                 ("name", "ViewBlueprint:display_name"),
                                 ("origin", "ViewBlueprint:space_origin")):
                    if _newest(cols, col) is not None:
                        view[key] = _newest(cols, col)
            elif parts[2] == "VisualBounds2D":
                view["bounds"] = _newest(cols, "VisualBounds2D:range")
    return sorted(views.values(), key=lambda v: (str(v.get("origin")), str(v.get("name"))))


def _newest(cols: Mapping[str, list[Any]], name: str) -> Any:
    """The newest value of a mono-component column (rows are one-element lists), or None."""
    vals = [v for v in cols.get(name, []) if v]
    return vals[-1][0] if vals else None
