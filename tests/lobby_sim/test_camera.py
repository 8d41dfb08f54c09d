"""Camera geometry, field of view, range and occlusion; the low-resolution camera image."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from snapshot_helpers import PILLAR_W, ROBOT, ahead, make_snapshot

from lobby_sim.camera import Camera
from lobby_sim.config import Obstacle, load_scenario
from lobby_sim.snapshot import CLASS_BACKPACK, CLASS_PHONE
from lobby_sim.viz.camera_image import render_camera_image


@pytest.fixture(scope="module")
def cfg():
    cfg = load_scenario("a_lobby")
    assert cfg.robot.yaw == pytest.approx(math.pi / 2)  # the layouts below assume it
    assert any(o.name == "pillar_w" and o.center == PILLAR_W for o in cfg.lobby.obstacles)
    return cfg


@pytest.fixture(scope="module")
def cam(cfg):
    return Camera(cfg)


def behind_pillar(extra: float = 1.0) -> tuple[float, float]:
    """A point ``extra`` m beyond pillar_w on the line from the camera."""
    c = np.array(ROBOT)
    d = np.array(PILLAR_W) - c
    return tuple(c + d * (1 + extra / np.linalg.norm(d)))


def test_focal_length(cam):
    assert cam.focal_px == pytest.approx(640.0 / math.tan(math.radians(45.0)))


@pytest.mark.parametrize("d", [2.0, 4.0, 7.0])
def test_person_straight_ahead_is_centred_with_pinhole_height(cam, d):
    h = 1.75
    proj = cam.project(np.array([ahead(d)]), 0.0, h, 0.5, position=ROBOT,
                       yaw=math.pi / 2, clip=False)
    x1, y1, x2, y2 = proj.boxes[0]
    assert (x1 + x2) / 2 == pytest.approx(0.5, abs=1e-9)
    assert y2 - y1 == pytest.approx(cam.focal_px * h / d / cam.image_height, rel=1e-9)
    assert x2 - x1 == pytest.approx(cam.focal_px * 0.5 / d / cam.image_width, rel=1e-9)
    # The horizon is the middle row: the camera height maps to y = 0.5.
    assert y1 + (y2 - y1) * (h - cam.camera_height) / h == pytest.approx(0.5, abs=1e-9)
    assert proj.depth[0] == pytest.approx(d)
    assert proj.in_view[0]


def test_right_of_the_camera_is_right_in_the_image(cam):
    # Looking along +y, world +x is on the right.
    proj = cam.project(np.array([ahead(4.0, 1.5), ahead(4.0, -1.5)]), 0.0, 1.75, 0.5,
                       position=ROBOT,
                       yaw=math.pi / 2)
    centres = proj.boxes[:, [0, 2]].mean(axis=1)
    assert centres[0] > 0.6 and centres[1] < 0.4


def test_boxes_are_clipped_to_the_image(cam):
    view = cam.look(make_snapshot(positions=[ahead(1.2), ahead(2.5, 1.6)]))
    assert np.all(view.boxes >= 0) and np.all(view.boxes <= 1)
    assert view.in_view[0]  # close: cut at the bottom, still mostly in the image
    assert view.image_fraction[0] < 1.0


def test_behind_beyond_range_and_outside_fov_are_not_in_view(cam):
    snap = make_snapshot(positions=[ahead(-1.0), ahead(10.5), ahead(9.5), ahead(1.0, 6.0),
                                    ahead(0.05)])
    view = cam.look(snap)
    # behind, 10.5 m (beyond the 10 m range), 9.5 m (in), 80 deg to the side, 5 cm away.
    assert view.in_view.tolist() == [False, False, True, False, False]
    assert np.all(view.visibility[~view.in_view] == 0)


def test_mostly_outside_the_image_is_not_in_view(cam):
    # At 4 m the half-width of the view is 4 m: a person centred there is half outside;
    # 0.15 m further out less than a third of the box is inside.
    view = cam.look(make_snapshot(positions=[ahead(4.0, 4.0), ahead(4.0, 4.2), ahead(4.0, 3.9)]))
    frac = view.image_fraction
    assert frac[0] == pytest.approx(0.5, abs=0.01)
    assert frac[1] < 0.3 and not view.in_view[1]
    assert view.in_view[0] and view.in_view[2]


def test_turning_the_head_brings_a_side_person_into_view(cam):
    side = [ahead(0.5, 4.0)]  # about 7 deg from +x: 83 deg off the default head yaw
    assert not cam.look(make_snapshot(positions=side)).in_view[0]
    view = cam.look(make_snapshot(positions=side, robot_head_yaw=0.3))
    assert view.in_view[0] and view.visibility[0] > 0.9
    # ... and the one straight ahead leaves it.
    assert not cam.look(make_snapshot(positions=[ahead(3.5)], robot_head_yaw=0.3)).in_view[0]


def test_person_behind_a_pillar_is_hidden(cam):
    hidden = behind_pillar(1.0)
    beside = (hidden[0] + 2.0, hidden[1])
    view = cam.look(make_snapshot(positions=[hidden, beside]))
    assert view.in_view.all()  # within FOV and range: only the pillar hides it
    assert view.obstacle_visibility[0] == 0.0 and view.visibility[0] == 0.0
    assert view.obstacle_visibility[1] == 1.0 and view.visibility[1] > 0.9


def test_person_half_behind_a_pillar_is_partly_visible(cam):
    c = np.array(ROBOT)
    d = np.array(PILLAR_W) - c
    n = d / np.linalg.norm(d)
    towards_centre = np.array([n[1], -n[0]])  # the pillar is near the left edge of the view
    # Behind the pillar's edge: some rays blocked, some not.
    pos = np.array(behind_pillar(2.0)) + towards_centre * 0.55
    view = cam.look(make_snapshot(positions=[tuple(pos)]))
    assert view.in_view[0] and 0.2 < view.obstacle_visibility[0] < 0.9


def test_low_desk_hides_only_the_lower_body(cfg):
    desk = Obstacle("desk_front", "desk", "box", ahead(1.5), (2.0, 0.6), height=1.1)
    cfg2 = dataclasses.replace(cfg, lobby=dataclasses.replace(
        cfg.lobby, obstacles=cfg.lobby.obstacles + (desk,)))
    cam2 = Camera(cfg2)
    view = cam2.look(make_snapshot(positions=[ahead(4.5)]))
    # Sight line over the desk's far edge (1.8 m away, 1.1 m high) from 1.3 m: at 4.5 m it is
    # at 1.3 - 0.2 * 4.5 / 1.8 = 0.8 m, so the top 0.95 m of a 1.75 m person is visible.
    assert view.obstacle_visibility[0] == pytest.approx(0.95 / 1.75, abs=0.01)
    # A tall pillar in the same place hides everyone behind it.
    pillar = Obstacle("pillar_front", "pillar", "circle", ahead(1.5), (0.5, 0.0), height=2.5)
    cam3 = Camera(dataclasses.replace(cfg, lobby=dataclasses.replace(
        cfg.lobby, obstacles=cfg.lobby.obstacles + (pillar,))))
    assert cam3.look(make_snapshot(positions=[ahead(4.5)])).obstacle_visibility[0] == 0.0
    # Sight-transparent obstacles (the sofa) are not in the occlusion space.
    assert "sofa" not in [o.name for o in cam2.obstacles]


def test_obstacle_visibility_matches_look(cam):
    pts = np.array([behind_pillar(1.0), ahead(3.5)])
    vis = cam.obstacle_visibility(pts, 0.0, 1.75, 0.5, position=ROBOT)
    assert vis.tolist() == [0.0, 1.0]


def test_nearer_person_occludes(cam):
    view = cam.look(make_snapshot(positions=[ahead(3.0), ahead(6.0), ahead(6.0, 1.8)]))
    assert view.person_occlusion[0] == 0.0  # the near one is not hidden by the far one
    assert view.person_occlusion[1] > 0.95 and view.visibility[1] < 0.05
    assert view.person_occlusion[2] == 0.0
    # Side by side at the same depth nobody hides anybody.
    view = cam.look(make_snapshot(positions=[ahead(3.0), ahead(3.0, 0.3)]))
    assert np.all(view.person_occlusion == 0.0)


def test_backpack_hidden_by_its_owner_when_facing_the_camera(cam):
    def snap(body_yaw):
        c, s = math.cos(body_yaw), math.sin(body_yaw)
        x, y = ahead(3.5)
        pack = (x - 0.18 * c, y - 0.18 * s)  # 0.18 m behind the body
        return make_snapshot(positions=[(x, y)], body_yaw=[body_yaw],
                             obj_owner=[1], obj_class=[CLASS_BACKPACK], obj_positions=[pack],
                             obj_z=[1.26], obj_size=[(0.34, 0.45)])

    facing = cam.look(snap(-math.pi / 2))  # towards the robot: the pack is behind them
    away = cam.look(snap(math.pi / 2))
    assert facing.visibility[1] < 0.05
    assert away.visibility[1] > 0.9


def test_phone_only_seen_when_raised(cam):
    def snap(raised, z):
        return make_snapshot(positions=[ahead(3.5)], phone_raised=[raised], obj_owner=[1],
                             obj_class=[CLASS_PHONE], obj_positions=[ahead(3.2)], obj_z=[z],
                             obj_size=[(0.08, 0.15)])

    assert cam.look(snap(True, 1.6)).in_view[1]
    assert not cam.look(snap(False, 1.6)).in_view[1]
    assert not cam.look(snap(True, 0.7)).in_view[1]  # below the waist: in a pocket


def test_objects_of_absent_owners_are_not_seen(cam):
    snap = make_snapshot(positions=[ahead(3.5)], obj_owner=[99], obj_class=[CLASS_BACKPACK],
                         obj_positions=[ahead(3.3)], obj_z=[1.2], obj_size=[(0.34, 0.45)])
    view = cam.look(snap)
    assert view.owner_rows[1] == -1 and not view.in_view[1]


def test_empty_lobby(cam):
    view = cam.look(make_snapshot(positions=np.zeros((0, 2))))
    assert view.boxes.shape == (0, 4) and view.visibility.shape == (0,)


# ----------------------------------------------------------------------------------------------
# Camera image


def test_camera_image_shape_dtype_and_determinism(cam):
    snap = make_snapshot(positions=[ahead(3.5), ahead(5.5, -1.5)])
    img = render_camera_image(snap, cam)
    assert img.shape == (36, 64, 3) and img.dtype == np.uint8
    assert np.array_equal(img, render_camera_image(snap, cam))
    big = render_camera_image(snap, cam, size=(128, 72))
    assert big.shape == (72, 128, 3)


def test_camera_image_person_changes_the_right_columns(cam):
    empty = render_camera_image(make_snapshot(positions=np.zeros((0, 2))), cam)
    snap = make_snapshot(positions=[ahead(4.0, 2.0)])  # to the right of the centre line
    img = render_camera_image(snap, cam)
    x1, _, x2, _ = cam.look(snap).boxes[0]
    changed = np.flatnonzero(np.any(img != empty, axis=(0, 2)))
    assert changed.size > 0
    # Only the columns the person's box covers (plus one for rounding and a raised arm).
    assert changed.min() >= math.floor(x1 * 64) - 1 and changed.max() <= math.ceil(x2 * 64) + 1
    assert changed.min() > 32


def test_camera_image_shows_facing(cam):
    def head_pixels(head_yaw):
        snap = make_snapshot(positions=[ahead(2.0)], head_yaw=[head_yaw])
        return render_camera_image(snap, cam, size=(128, 72)).astype(int)

    facing = head_pixels(-math.pi / 2)
    away = head_pixels(math.pi / 2)
    diff = np.any(facing != away, axis=2)
    rows = np.flatnonzero(diff.any(axis=1))
    assert rows.size > 0
    assert rows.max() < 36  # only the head (above the horizon) changes


def test_camera_image_pillar_and_raised_phone(cam):
    base = make_snapshot(positions=[ahead(3.5)])
    raised = make_snapshot(positions=[ahead(3.5)], phone_raised=[True])
    a, b = render_camera_image(base, cam), render_camera_image(raised, cam)
    assert np.any(a != b)
    # A person exactly behind a pillar is painted over by it.
    empty = render_camera_image(make_snapshot(positions=np.zeros((0, 2))), cam)
    hidden = render_camera_image(make_snapshot(positions=[behind_pillar(1.0)]), cam)
    changed = np.any(hidden != empty, axis=2)
    assert changed.sum() <= 6  # at most a few pixels of head above the pillar's top


def test_camera_image_backlit_and_noise(cam):
    snap = make_snapshot(positions=[ahead(3.5)])
    bright = render_camera_image(snap, cam, light=1.0, backlit=False)
    back = render_camera_image(snap, cam, light=0.45, backlit=True)
    # Bright windows at the top, darker person.
    assert back[:5].mean() > bright[:5].mean()
    x1, y1, x2, y2 = cam.look(snap).boxes[0]
    c = int((x1 + x2) / 2 * 64)
    r = int((0.5 * (y1 + y2)) * 36)
    assert back[r, c].mean() < bright[r, c].mean()
    n1 = render_camera_image(snap, cam, light=1.0, rng=np.random.default_rng(0)).astype(float)
    n2 = render_camera_image(snap, cam, light=0.3, rng=np.random.default_rng(0)).astype(float)
    clean1 = bright.astype(float)
    clean2 = render_camera_image(snap, cam, light=0.3).astype(float)
    assert np.std(n2 - clean2) > 2 * np.std(n1 - clean1) > 0
    assert np.array_equal(
        render_camera_image(snap, cam, rng=np.random.default_rng(5)),
        render_camera_image(snap, cam, rng=np.random.default_rng(5)))
