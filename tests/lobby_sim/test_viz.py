"""Rendering: the top-down rgb_array raster and the rerun logger (real rerun, read back)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from lobby_sim import World, load_scenario
from lobby_sim.actions import default_library
from lobby_sim.pedestrians import Obstacles
from lobby_sim.snapshot import WorldSnapshot
from lobby_sim.viz.bitmap_font import GLYPH_H, text_mask, text_width
from lobby_sim.viz.topdown import INTENTION_COLOURS, legend_items, render_topdown, save_png

rerun = pytest.importorskip("rerun")

from lobby_sim.viz.rerun_logger import (  # noqa: E402
    RerunLogger,
    format_action,
    read_recording,
    recorded_entities,
    recorded_views,
)

STEP = 0.25  # logging interval [s] (one policy step)
SUBSTEPS = 5
N_STEPS = 80  # 20 s
ACTION_STEP = 20  # step at which a known action is logged
LIB_ACTION_STEP = 30  # step at which an action given by id (filled from the library) is logged
ANNOYED_STEP = 40
TARGET_STEP = 44  # the robot starts addressing someone here
ACTION = {
    "id": 17,
    "utterance": "Good morning, sir!",
    "expression": "smile",
    "motion": "wave",
    "category": "greet",
    "targets": (3, 4),
}


def _scenario():
    # A busier lobby than the preset, so the short run is never empty.
    return load_scenario("a_lobby", {"arrivals.rate_per_minute": 12.0})


def _fake_frame(snap: WorldSnapshot, m: int, rng: np.random.Generator) -> SimpleNamespace:
    """A TokenFrame-like object: one person box per pedestrian (up to m), random boxes."""
    n = min(snap.num_pedestrians, m)
    boxes = np.zeros((m, 4), np.float32)
    lo = rng.uniform(0.0, 0.6, (n, 2))
    boxes[:n, :2] = lo
    boxes[:n, 2:] = lo + rng.uniform(0.05, 0.3, (n, 2))
    classes = np.zeros(m, np.int64)
    classes[:n] = 1
    mask = np.zeros(m, np.int8)
    mask[:n] = 1
    pids = np.full(m, -1, np.int64)
    pids[:n] = snap.ped_ids[:n]
    return SimpleNamespace(features=np.zeros((m, 8), np.float32), boxes=boxes, classes=classes,
                           mask=mask, person_ids=pids, owner_ids=pids.copy(),
                           false_positive=np.zeros(m, bool), distances=np.zeros(m, np.float32))


def _sensor(cfg):
    try:
        from lobby_sim.tokens import VisualTokenSensor
    except ImportError:
        return None
    return VisualTokenSensor(cfg)


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _rows(batches) -> list[tuple[int | None, dict]]:
    """(sim_time [ns] or None for static, {data column: value}) for every row of the batches."""
    out = []
    for b in batches:
        names = [n for n in b.schema.names
                 if n not in ("rerun.controls.RowId", "log_time", "log_tick", "sim_time")]
        times = (b.column("sim_time").cast("int64").to_pylist() if "sim_time" in b.schema.names
                 else [None] * b.num_rows)
        cols = {n: b.column(n).to_pylist() for n in names}
        for r in range(b.num_rows):
            out.append((times[r], {n: cols[n][r] for n in names}))
    return out


def _at(rows, t_ns: int, column: str):
    """Values of ``column`` logged at ``t_ns`` (within 1 µs), non-null ones (one per row)."""
    return [d[column] for t, d in rows
            if t is not None and abs(t - t_ns) < 1000 and d.get(column) is not None]


def _texts_at(rows, t_ns: int, column: str) -> list:
    """Mono-components (one instance per row, e.g. TextLog) logged at ``t_ns``, flattened."""
    return [x for v in _at(rows, t_ns, column) for x in v]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Run a real world for 20 s, log every 0.25 s to an .rrd file; return what was logged."""
    cfg = _scenario()
    world = World(cfg, np.random.default_rng(1), warmup=20.0)
    sensor = _sensor(cfg)
    sensor_rng = np.random.default_rng(7)
    fake_rng = np.random.default_rng(8)
    library = default_library()
    path = tmp_path_factory.mktemp("rrd") / "t.rrd"
    m = cfg.sensor.max_tokens
    expected = {"valid": {}, "times": [], "action_time": None, "lib_action_time": None,
                "annoyed": None, "target_time": None, "target_id": None}
    with RerunLogger(cfg, path=path, recording_id="test-viz") as logger:
        for k in range(N_STEPS):
            if k == TARGET_STEP:
                pid = int(world.snapshot().ped_ids[0])
                world.start_robot_action(5, [pid], 3.0)
                expected["target_id"] = pid
            for _ in range(SUBSTEPS):
                world.step(STEP / SUBSTEPS)
            snap = world.snapshot()
            frame = (sensor.observe(snap, sensor_rng) if sensor is not None
                     else _fake_frame(snap, m, fake_rng))
            model = {"trigger_prob": 0.5 + 0.4 * np.sin(0.3 * k), "threshold": 0.6,
                     "target_prob": np.linspace(0.0, 1.0, m)}
            rewards = {"engage": 0.0, "action_cost": -0.05 * (k % 2)}
            action = None
            responses = ()
            if k == ACTION_STEP:
                action = ACTION
                expected["action_time"] = snap.time
            if k == LIB_ACTION_STEP:
                action = {"id": 5, "targets": (int(snap.ped_ids[0]),)}
                expected["lib_action_time"] = snap.time
                expected["lib_action_text"] = format_action(
                    {"id": 5, "utterance": library.utterance_text(5, snap.clock_hour),
                     "expression": library.actions[5].expression,
                     "motion": library.actions[5].motion,
                     "category": library.actions[5].category,
                     "targets": (int(snap.ped_ids[0]),)})
            if k == ANNOYED_STEP:
                responses = ((int(snap.ped_ids[0]), "annoyed"), (99, "engage"))
                expected["annoyed"] = (snap.time, int(snap.ped_ids[0]))
            if k == TARGET_STEP:
                expected["target_time"] = snap.time
                assert expected["target_id"] in snap.robot_targets
            logger.log_step(snap, frame=frame, model=model, action=action, responses=responses,
                            rewards=rewards, library=library)
            expected["valid"][_ns(snap.time)] = int(np.asarray(frame.mask).sum())
            expected["times"].append(snap.time)
    return SimpleNamespace(path=path, cfg=cfg, expected=expected, data=read_recording(path))


# --------------------------------------------------------------------------------------------
# rerun


def test_entities_present(recording):
    ents = recorded_entities(recording.path)
    need = {
        "/world/walls", "/world/obstacles", "/world/poi", "/world/waiting_area",
        "/world/pedestrians", "/world/pedestrians/heads", "/world/trails", "/world/objects",
        "/world/robot", "/world/robot/fov", "/world/targets", "/camera/tokens",
        "/model/trigger_prob", "/model/threshold", "/rewards/engage", "/rewards/action_cost",
        "/log/actions", "/log/responses",
    }
    assert need <= ents, sorted(need - ents)
    assert need <= set(recording.data)


def test_static_geometry(recording):
    cfg = recording.cfg
    walls = _rows(recording.data["/world/walls"])
    assert walls and all(t is None for t, _ in walls)  # static: no timeline
    strips = walls[-1][1]["LineStrips2D:strips"]
    pieces = Obstacles(cfg.lobby, cfg.robot.position, cfg.robot.radius).wall_segments
    assert len(strips) == len(pieces) > 4  # the portals split the four walls
    poi = _rows(recording.data["/world/poi"])[-1][1]
    assert poi["Points2D:labels"] == [p.name for p in cfg.lobby.points_of_interest]
    obst = _rows(recording.data["/world/obstacles"])[-1][1]
    assert len(obst["LineStrips2D:strips"]) == len(cfg.lobby.obstacles)


def test_pedestrians_inside_lobby(recording):
    lob = recording.cfg.lobby
    rows = _rows(recording.data["/world/pedestrians"])
    times = {t for t, d in rows if d.get("Points2D:positions") is not None}
    assert len(times) == N_STEPS
    seen = 0
    margin = 0.8  # people step through doorways on the wall line
    for _, d in rows:
        pos = d.get("Points2D:positions")
        if not pos:
            continue
        p = np.asarray(pos)
        seen += len(p)
        assert (p[:, 0] >= -margin).all() and (p[:, 0] <= lob.width + margin).all()
        assert (p[:, 1] >= -margin).all() and (p[:, 1] <= lob.depth + margin).all()
        labels = d["Points2D:labels"]
        assert len(labels) == len(p)
        assert all(lab.split(":")[1] in INTENTION_COLOURS for lab in labels)
    assert seen > 0


def test_token_boxes_match_valid_tokens(recording):
    rows = _rows(recording.data["/camera/tokens"])
    cfg = recording.cfg
    nonempty = 0
    for t_ns, n_valid in recording.expected["valid"].items():
        logged = _at(rows, t_ns, "Boxes2D:half_sizes")
        assert len(logged) == 1, t_ns
        assert len(logged[0]) == n_valid
        nonempty += n_valid > 0
        centres = np.asarray(_at(rows, t_ns, "Boxes2D:centers")[0]).reshape(-1, 2)
        # Pixel coordinates of the sensor's canvas (normalised boxes lie in [0, 1] +- jitter).
        assert (centres[:, 0] > -0.2 * cfg.sensor.image_width).all()
        assert (centres[:, 0] < 1.2 * cfg.sensor.image_width).all()
        labels = _at(rows, t_ns, "Boxes2D:labels")
        if n_valid:
            assert labels[0][0].startswith("slot ") and "(p=" in labels[0][0]
    assert nonempty > N_STEPS // 2


def test_action_text_at_its_time(recording):
    rows = _rows(recording.data["/log/actions"])
    exp = recording.expected
    texts = _texts_at(rows, _ns(exp["action_time"]), "TextLog:text")
    assert texts == ["Good morning, sir! [smile, wave] -> ids 3,4 (#17 greet)"]
    lib_texts = _texts_at(rows, _ns(exp["lib_action_time"]), "TextLog:text")
    assert lib_texts == [exp["lib_action_text"]]
    assert "{time_of_day}" not in lib_texts[0]
    assert len([1 for t, d in rows if d.get("TextLog:text")]) == 2  # only those two


def test_responses_levels(recording):
    rows = _rows(recording.data["/log/responses"])
    t, pid = recording.expected["annoyed"]
    texts = _texts_at(rows, _ns(t), "TextLog:text")
    levels = _texts_at(rows, _ns(t), "TextLog:level")
    assert texts == [f"ped {pid}: annoyed", "ped 99: engage"]
    assert levels == ["WARN", "INFO"]


def test_scalars(recording):
    rows = _rows(recording.data["/model/trigger_prob"])
    vals = {t: v[0] for t, d in rows if (v := d.get("Scalars:scalars"))}
    assert len(vals) == N_STEPS
    t0 = _ns(recording.expected["times"][3])
    assert vals[min(vals, key=lambda t: abs(t - t0))] == pytest.approx(0.5 + 0.4 * np.sin(0.9))
    thr = [v[0] for _, d in _rows(recording.data["/model/threshold"])
           if (v := d.get("Scalars:scalars"))]
    assert thr == [0.6] * N_STEPS
    cost = [v[0] for _, d in _rows(recording.data["/rewards/action_cost"])
            if (v := d.get("Scalars:scalars"))]
    assert len(cost) == N_STEPS and min(cost) == pytest.approx(-0.05)


def test_trails_targets_and_fov(recording):
    exp = recording.expected
    rings = _rows(recording.data["/world/targets"])
    at_target = _at(rings, _ns(exp["target_time"]), "LineStrips2D:strips")
    assert len(at_target) == 1 and len(at_target[0]) == 1  # one ring, round the addressed person
    trails = _rows(recording.data["/world/trails"])
    longest = max(len(s) for _, d in trails for s in (d.get("LineStrips2D:strips") or []))
    # At most 8 s of samples at 4 Hz (plus the current one).
    assert 2 <= longest <= int(8.0 / STEP) + 1
    fov = _rows(recording.data["/world/robot/fov"])
    cone = np.asarray([s for _, d in fov for s in (d.get("LineStrips2D:strips") or [])][0])
    x, y = recording.cfg.robot.position
    robot = np.array([x, recording.cfg.lobby.depth - y])  # logged in the picture's frame
    reach = np.linalg.norm(cone - robot, axis=1)
    assert reach.max() == pytest.approx(recording.cfg.sensor.max_range, rel=1e-4)


def test_camera_image_logged_if_available(recording):
    try:
        import lobby_sim.viz.camera_image  # noqa: F401
    except ImportError:
        pytest.skip("camera image renderer not available")
    assert "/camera/image" in recording.data


def test_in_memory_and_closed(tmp_path):
    cfg = _scenario()
    world = World(cfg, np.random.default_rng(2), warmup=2.0)
    logger = RerunLogger(cfg, camera_image_size=None)
    logger.log_step(world.snapshot(), action=0)  # NULL is not logged
    logger.close()
    logger.close()  # twice is fine
    data = logger.memory.drain_as_bytes()
    assert len(data) > 100
    with pytest.raises(RuntimeError):
        logger.log_step(world.snapshot())


def test_missing_rerun_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` fail
    with pytest.raises(ImportError, match="pip install rerun-sdk"):
        RerunLogger(_scenario())


def test_lobby_sim_does_not_import_rerun():
    code = ("import sys, numpy as np; import lobby_sim, lobby_sim.viz.topdown as t; "
            "from lobby_sim import World, load_scenario; "
            "import lobby_sim.viz.rerun_logger; "
            "print('rerun' in sys.modules, 'gymnasium' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


# --------------------------------------------------------------------------------------------
# rgb_array


def _busy_snapshot():
    cfg = _scenario()
    world = World(cfg, np.random.default_rng(1), warmup=20.0)
    snap = world.snapshot()
    assert snap.num_pedestrians > 0
    return cfg, snap


def _lone_person(snap: WorldSnapshot, xy, intention: str, yaw: float = 0.0) -> WorldSnapshot:
    """A snapshot with one person (no objects) at ``xy`` looking along ``yaw``."""
    arrays = WorldSnapshot.empty_arrays()
    one = {k: np.asarray(getattr(snap, k))[:1].copy() for k in arrays
           if not k.startswith("obj_")}
    one["positions"] = np.array([xy], np.float64)
    one["head_yaw"] = np.array([yaw])
    one["body_yaw"] = np.array([yaw])
    one["intentions"] = np.array([intention])
    return dataclasses.replace(snap, **{**arrays, **one}, robot_targets=())


def test_rgb_array_shape_and_determinism():
    cfg, snap = _busy_snapshot()
    a = render_topdown(cfg, snap)
    b = render_topdown(cfg, snap)
    assert a.shape == (360, 480, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    c = render_topdown(cfg, snap, size=(200, 300))
    assert c.shape == (300, 200, 3)
    # Not a blank image: floor, walls and people give many distinct colours.
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 10


def test_rgb_array_pedestrian_disc_at_its_location():
    cfg, snap = _busy_snapshot()
    empty = dataclasses.replace(snap, **WorldSnapshot.empty_arrays(), robot_targets=())
    xy = (5.0, 4.0)  # open floor in a_lobby
    lone = _lone_person(snap, xy, "photo", yaw=0.0)
    base = render_topdown(cfg, empty, legend=False)
    img = render_topdown(cfg, lone, legend=False)
    h, w = img.shape[:2]
    # The same fit as the renderer without a legend: margin 8 px, lobby centred.
    s = min((w - 16) / cfg.lobby.width, (h - 16) / cfg.lobby.depth)
    ox, oy = 0.5 * (w - cfg.lobby.width * s), 0.5 * (h - cfg.lobby.depth * s)
    u, v = ox + xy[0] * s, oy + (cfg.lobby.depth - xy[1]) * s
    r = cfg.pedestrians.radius * s
    # Behind the head tick (which points +x), inside the disc: the intention colour.
    col, row = int(u - 0.5 * r), int(v)
    assert tuple(img[row, col]) == INTENTION_COLOURS["photo"]
    assert not np.array_equal(img[row, col], base[row, col])
    changed = np.argwhere(np.any(img != base, axis=2))
    assert len(changed) > 0
    centre = changed.mean(axis=0)
    assert abs(centre[0] - v) < r and abs(centre[1] - u) < 2 * r
    # A ring is drawn round a target.
    ringed = render_topdown(cfg, lone, targets=(int(lone.ped_ids[0]),), legend=False)
    assert np.any(ringed != img)


def test_rgb_array_real_pedestrians_and_trails():
    cfg, snap = _busy_snapshot()
    empty = dataclasses.replace(snap, **WorldSnapshot.empty_arrays(), robot_targets=())
    base, img = render_topdown(cfg, empty), render_topdown(cfg, snap)
    assert np.any(base != img)
    pid = int(snap.ped_ids[0])
    trail = snap.positions[0][None, :] + np.linspace(0.0, 1.0, 20)[:, None] * np.array([0.0, -2])
    with_trail = render_topdown(cfg, snap, trails={pid: trail})
    assert np.any(with_trail != img)


def test_save_png(tmp_path):
    import matplotlib.image as mpimg

    cfg, snap = _busy_snapshot()
    img = render_topdown(cfg, snap, size=(160, 120))
    path = tmp_path / "lobby.png"
    save_png(path, img)
    back = mpimg.imread(path)
    assert back.shape[:2] == (120, 160)
    assert np.allclose(back[..., :3] * 255.0, img, atol=1.0)


# --------------------------------------------------------------------------------------------
# The legend


WALL = (45, 45, 50)  # the renderer's wall colour
TEXT = (25, 25, 25)  # the legend's text colour


def _pixels(img: np.ndarray, colour) -> np.ndarray:
    """(K, 2) (row, col) of the pixels exactly of ``colour``."""
    return np.argwhere(np.all(img == np.asarray(colour, np.uint8), axis=2))


def _has_text(img: np.ndarray, label: str) -> bool:
    """Whether ``label`` is written in the text colour somewhere, glyph for glyph."""
    mask = text_mask(label)
    dark = np.all(img == np.asarray(TEXT, np.uint8), axis=2)
    win = np.lib.stride_tricks.sliding_window_view(dark, mask.shape)
    return bool(np.any(np.all(win == mask, axis=(2, 3))))


def _empty_snapshot(cfg):
    world = World(cfg, np.random.default_rng(1), warmup=0.0)
    return dataclasses.replace(world.snapshot(), **WorldSnapshot.empty_arrays(), robot_targets=())


def test_bitmap_font_widths_and_scale():
    assert text_width("ab") == 11 and text_width("") == 0 and text_width("ab", 2) == 22
    one, two = text_mask("lost"), text_mask("lost", 2)
    assert one.shape == (GLYPH_H, text_width("lost"))
    assert two.shape == (2 * GLYPH_H, 2 * one.shape[1])
    assert np.array_equal(two[::2, ::2], one)
    assert not one[:, 5].any()  # the column between two letters is blank
    assert not np.array_equal(text_mask("photo"), text_mask("phota"))
    with pytest.raises(ValueError, match="no glyph"):
        text_mask("Lost")


def test_legend_names_every_intention_colour():
    labels = [label for label, _, _ in legend_items()]
    assert set(INTENTION_COLOURS) <= set(labels)
    assert {"robot", "field of view", "addressed"} <= set(labels)
    for label, kind, colour in legend_items():
        if label in INTENTION_COLOURS:
            assert kind == "person" and colour == INTENTION_COLOURS[label]


def test_legend_below_a_wide_lobby_shows_each_intention_colour_and_name():
    cfg = _scenario()  # a_lobby: 16 m x 12 m, as wide as the 4:3 picture
    empty = _empty_snapshot(cfg)
    for size in ((480, 360), (640, 480)):
        img = render_topdown(cfg, empty, size=size)
        bare = render_topdown(cfg, empty, size=size, legend=False)
        assert img.shape == (size[1], size[0], 3) and img.dtype == np.uint8
        walls = _pixels(img, WALL)
        assert len(walls) > 0
        bottom_wall = walls[:, 0].max()
        for name, colour in INTENTION_COLOURS.items():
            # No one is in the lobby: the legend's icons are the only pixels of these colours.
            assert len(_pixels(bare, colour)) == 0, name
            where = _pixels(img, colour)
            assert len(where) >= 9, (size, name)
            assert where[:, 0].min() > bottom_wall, (size, name)  # below the lobby
            assert _has_text(img, name), (size, name)
        for label in ("robot", "field of view", "addressed"):
            assert _has_text(img, label), (size, label)
        # The lobby made room: it is drawn smaller, still whole (walls inside the image).
        assert np.ptp(walls[:, 0]) < np.ptp(_pixels(bare, WALL)[:, 0])
        assert walls[:, 0].min() >= 0 and walls[:, 1].max() < size[0]


def test_legend_right_of_a_square_lobby():
    cfg = load_scenario("b_lobby")  # 14 m x 14 m: a 4:3 picture has room at its side
    assert cfg.lobby.width == cfg.lobby.depth
    img = render_topdown(cfg, _empty_snapshot(cfg), size=(640, 480))
    right_wall = _pixels(img, WALL)[:, 1].max()
    for name, colour in INTENTION_COLOURS.items():
        where = _pixels(img, colour)
        assert len(where) > 0 and where[:, 1].min() > right_wall, name
        assert _has_text(img, name), name


def test_no_legend_where_it_would_not_fit():
    cfg = _scenario()
    empty = _empty_snapshot(cfg)
    small = render_topdown(cfg, empty, size=(60, 45))
    assert np.array_equal(small, render_topdown(cfg, empty, size=(60, 45), legend=False))
    # The env's picture has one.
    assert not np.array_equal(render_topdown(cfg, empty),
                              render_topdown(cfg, empty, legend=False))


# --------------------------------------------------------------------------------------------
# rerun's view: oriented as the top-down picture, and the blueprint


def _two_people(snap: WorldSnapshot, far_xy, near_xy) -> WorldSnapshot:
    """A snapshot with a 'photo' person at ``far_xy`` and a 'lost' one at ``near_xy``, both
    looking along +y (towards the far wall), no objects."""
    arrays = WorldSnapshot.empty_arrays()
    assert snap.num_pedestrians >= 2
    two = {k: np.asarray(getattr(snap, k))[:2].copy() for k in arrays if not k.startswith("obj_")}
    two["positions"] = np.array([far_xy, near_xy], np.float64)
    two["head_yaw"] = two["body_yaw"] = np.full(2, np.pi / 2)
    two["intentions"] = np.array(["photo", "lost"])
    return dataclasses.replace(snap, **{**arrays, **two}, robot_targets=())


def test_rerun_view_is_oriented_like_the_topdown_picture(tmp_path):
    cfg, snap = _busy_snapshot()
    far, near = (4.0, 10.0), (11.0, 2.0)  # far: near the wall at y = depth
    two = _two_people(snap, far, near)
    # The picture: the far person is near its top, the near one near its bottom.
    img = render_topdown(cfg, two, legend=False)
    row_far = _pixels(img, INTENTION_COLOURS["photo"])[:, 0].mean()
    row_near = _pixels(img, INTENTION_COLOURS["lost"])[:, 0].mean()
    assert row_far < 0.35 * img.shape[0] and row_near > 0.65 * img.shape[0]
    path = tmp_path / "orient.rrd"
    with RerunLogger(cfg, path=path, camera_image_size=None) as logger:
        logger.log_step(two)
    data = read_recording(path)
    pos = np.asarray(_rows(data["/world/pedestrians"])[-1][1]["Points2D:positions"])
    labels = _rows(data["/world/pedestrians"])[-1][1]["Points2D:labels"]
    assert [lab.split(":")[1] for lab in labels] == ["photo", "lost"]
    depth = cfg.lobby.depth
    # rerun's 2D view puts small y on top: the far person's logged y is small.
    assert pos[0] == pytest.approx([far[0], depth - far[1]])
    assert pos[1] == pytest.approx([near[0], depth - near[1]])
    assert pos[0, 1] < pos[1, 1]
    # Looking at the far wall (world +y) points up in the view: towards smaller logged y.
    heads = [np.asarray(h) for h in _rows(data["/world/pedestrians/heads"])[-1][1][
        "LineStrips2D:strips"]]
    assert heads[0][1, 1] < heads[0][0, 1] and heads[0][1, 0] == pytest.approx(heads[0][0, 0])
    # The static geometry in the same frame: the robot's desk side of the room is at the bottom.
    rob = np.asarray(_rows(data["/world/robot"])[-1][1]["Points2D:positions"])[0]
    assert rob == pytest.approx([cfg.robot.position[0], depth - cfg.robot.position[1]])
    poi = np.asarray(_rows(data["/world/poi"])[-1][1]["Points2D:positions"])
    want = np.array([(p.position[0], depth - p.position[1])
                     for p in cfg.lobby.points_of_interest])
    assert np.allclose(poi, want)
    walls = np.concatenate([np.asarray(s) for s in
                            _rows(data["/world/walls"])[-1][1]["LineStrips2D:strips"]])
    assert walls[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert walls[:, 1].max() == pytest.approx(depth, abs=1e-6)


def test_blueprint_opens_on_lobby_camera_and_model(recording):
    views = recorded_views(recording.path)
    by_origin = {v["origin"]: v for v in views}
    assert {v["application_id"] for v in views} == {"lobby-sim"}  # the recording's app
    lobby, camera, model = by_origin["/world"], by_origin["/camera"], by_origin["/model"]
    assert lobby["kind"] == camera["kind"] == "2D" and model["kind"] == "TimeSeries"
    cfg = recording.cfg
    # The lobby view shows the whole lobby; the camera view the sensor's whole canvas.
    xr, yr = lobby["bounds"]["x_range"], lobby["bounds"]["y_range"]
    assert xr[0] < 0 < cfg.lobby.width < xr[1] and yr[0] < 0 < cfg.lobby.depth < yr[1]
    assert camera["bounds"] == {"x_range": [0.0, float(cfg.sensor.image_width)],
                                "y_range": [0.0, float(cfg.sensor.image_height)]}
    # What those views show is in the recording.
    ents = recorded_entities(recording.path)
    for origin in ("/world", "/camera", "/model", "/rewards", "/log"):
        assert origin in by_origin and any(e.startswith(origin + "/") for e in ents), origin


def test_no_blueprint_when_asked(tmp_path):
    cfg = _scenario()
    world = World(cfg, np.random.default_rng(2), warmup=1.0)
    path = tmp_path / "plain.rrd"
    with RerunLogger(cfg, path=path, camera_image_size=None, blueprint=False) as logger:
        logger.log_step(world.snapshot())
    assert recorded_views(path) == []
    assert "/world/pedestrians" in recorded_entities(path)
