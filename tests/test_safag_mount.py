"""Scene-level cue: a fixed handle's and a drawer's axes from the front the handle stands on
(safag/refine: measure.py ``front_at_handle``, the rules "mounted" and "handle_front"; safag/predictor.py).

The scene: a drawer 38 cm deep with a 30 x 10 cm front, pulled open so that one tray wall shows,
seen 75 deg off its pull axis (past the training views, where the network is tens of degrees off),
with 1 mm depth noise; a bar handle 2.5 cm proud of the front's centre, along the drawer's y."""
import numpy as np
import pytest

from core.errors import ShapeError
from core.pose_errors import rotation_error_deg
from core.se3 import make_T, rot_axis_angle
from safag.predictor import refine_predictions
from safag.refine import RefineConfig, refine_scene
from safag.refine.measure import front_at_handle

FRONT_X = 0.19  # the front's outer face, drawer frame (box centre at the origin)


def _pose(view_deg: float) -> np.ndarray:
    """T_cp of a drawer whose front's centre is 0.8 m ahead and whose pull axis x is ``view_deg`` off
    the direction from there to the camera; its up z is the camera's up (-y)."""
    to_cam = np.array([0.0, 0.0, -1.0])
    up = np.array([0.0, -1.0, 0.0])
    x = rot_axis_angle(up, np.radians(view_deg)) @ to_cam
    R = np.stack([x, np.cross(up, x), up], 1)
    return make_T(R, np.array([0.0, -0.02, 0.8]) - FRONT_X * x)


T_DRAWER = _pose(75.0)
T_HANDLE = T_DRAWER @ make_T(np.stack([[0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]], 1), [FRONT_X + 0.025, 0, 0])


def _camera(T, q):
    return np.asarray(q, float) @ T[:3, :3].T + T[:3, 3]


def _drawer_points(rng, T=T_DRAWER, n=1024, front=(0.30, 0.10)):
    w, h = front
    m = n * 2 // 3  # the front, and a tray wall behind it
    f = np.c_[FRONT_X + rng.normal(0, 0.001, m), rng.uniform(-w / 2, w / 2, m), rng.uniform(-h / 2, h / 2, m)]
    f = f[np.abs(f[:, 1:]).max(1) > 0.02]  # the handle's shadow: no front points right behind it
    k = n - len(f)
    wall = np.c_[rng.uniform(-0.19, FRONT_X - 0.02, k), np.full(k, w / 2 - 0.01) + rng.normal(0, 0.001, k),
                 rng.uniform(-h / 2, h / 4, k)]
    return _camera(T, np.r_[f, wall])


def _handle_points(rng, T=T_HANDLE, n=200):
    return _camera(T, np.c_[rng.uniform(-0.06, 0.06, n), rng.normal(0, 0.004, (n, 2))])


def _on_front(T_part, part_points, cls, host_points, host_cls, rules):
    """The part's pose refined in a frame with its host (or its handle) and only ``rules``."""
    T = np.stack([T_part, np.eye(4)])
    out, _ = refine_scene(T, [part_points, host_points], [cls, host_cls], [0, 0], RefineConfig(rules=rules))
    return out[0]


def _err(T, T_true, cls):
    return rotation_error_deg(T[:3, :3], T_true[:3, :3], cls)


# network poses far off (applied on the right): x on the tray's side with z still about up, as on
# drawers seen obliquely; and a handle's z lying in its front
WRONG = make_T(rot_axis_angle([0.2, 0.3, 1.0], np.radians(85)))
WRONG_HANDLE = make_T(rot_axis_angle([1.0, 1.0, 0.0], np.radians(95)))


def test_front_normal_and_the_poses_it_sets():
    rng = np.random.default_rng(0)
    drawer, handle = _drawer_points(rng), _handle_points(rng)
    front, _ = front_at_handle(drawer, handle.mean(0))
    # the front's normal is the drawer's x to well under a degree (1 mm noise over a 14 cm patch)
    assert np.degrees(np.arccos(front.normal_c @ T_DRAWER[:3, 0])) < 1.0
    d0, h0 = T_DRAWER @ WRONG, T_HANDLE @ WRONG_HANDLE
    assert _err(d0, T_DRAWER, "slider_drawer") > 80 and _err(h0, T_HANDLE, "line_fixed_handle") > 80
    drawer_rules = ("slider_drawer:handle_front+outline", "line_fixed_handle:", "round_fixed_handle:")
    T = _on_front(d0, drawer, "slider_drawer", handle, "line_fixed_handle", drawer_rules)
    assert _err(T, T_DRAWER, "slider_drawer") < 2.0 and np.allclose(T[:3, 3], d0[:3, 3])
    T = _on_front(h0, handle, "line_fixed_handle", drawer, "slider_drawer", ("line_fixed_handle:mounted", "slider_drawer:"))
    assert _err(T, T_HANDLE, "line_fixed_handle") < 2.0  # z from the front, x from the bar's points
    T = _on_front(h0, handle, "round_fixed_handle", drawer, "slider_drawer", ("round_fixed_handle:mounted", "slider_drawer:"))
    assert _err(T, T_HANDLE, "round_fixed_handle") < 1.0  # an axis class: only z counts


def test_no_front_where_the_handle_is_not_standing_on_one():
    rng = np.random.default_rng(1)
    drawer = _drawer_points(rng)
    for q in ([FRONT_X + 0.09, 0, 0],       # 9 cm proud: further than a fixed handle stands
              [FRONT_X - 0.03, 0, 0],       # behind the front (inside the drawer): its normal faces away
              [FRONT_X + 0.025, 0.19, 0]):  # past the front's edge: the front's points lie to one side
        assert front_at_handle(drawer, _camera(T_DRAWER, q)) is None, q
    # that last one is refused for being off-centre only: without that test it would pass
    assert front_at_handle(drawer, _camera(T_DRAWER, [FRONT_X + 0.025, 0.19, 0]), RefineConfig(mount_max_off_centre_m=1.0))
    far = _camera(T_DRAWER, [FRONT_X + 0.025, 0.0, 0.0]) + [0.3, 0, 0]
    assert front_at_handle(drawer, far) is None  # no host points near it
    # the same scene seen from behind the front: a handle there cannot be on a front facing away
    behind = _pose(150.0)
    assert front_at_handle(_drawer_points(rng, behind), _camera(behind, [FRONT_X + 0.025, 0, 0])) is None
    with pytest.raises(ShapeError):
        front_at_handle(drawer[:, :2], np.zeros(3))


def test_drawer_axes_from_the_front_outline_wide_or_square():
    rng = np.random.default_rng(2)
    start = T_DRAWER @ make_T(rot_axis_angle([0.3, 1.0, 0.4], np.radians(40)))  # every axis some 15-40 deg off
    for size in ((0.30, 0.10), (0.14, 0.14)):
        drawer = _drawer_points(rng, front=size)
        T = _on_front(start, drawer, "slider_drawer", _handle_points(rng), "line_fixed_handle",
                      ("slider_drawer:handle_front+outline", "line_fixed_handle:"))
        assert _err(start, T_DRAWER, "slider_drawer") > 39 and _err(T, T_DRAWER, "slider_drawer") < 2.0, size


def test_refiner_sets_handles_and_their_drawer_and_leaves_the_rest():
    rng = np.random.default_rng(3)
    drawer, handle = _drawer_points(rng).astype(np.float32), _handle_points(rng).astype(np.float32)
    lone = _handle_points(rng, T_HANDLE @ make_T(None, [0, 0, 0.5])).astype(np.float32)  # 50 cm out: on nothing
    items = [{"part": "drawer_0", "class": "slider_drawer", "index": 7, "points_c": drawer},
             {"part": "handle_0", "class": "line_fixed_handle", "index": 7, "points_c": handle},
             {"part": "handle_9", "class": "round_fixed_handle", "index": 7, "points_c": lone},
             {"part": "drawer_0", "class": "slider_drawer", "index": 8, "points_c": drawer}]  # no handle in frame 8
    preds = {"drawer_0": {7: T_DRAWER @ WRONG, 8: T_DRAWER @ WRONG}, "handle_0": {7: T_HANDLE @ WRONG_HANDLE},
             "handle_9": {7: T_HANDLE @ WRONG_HANDLE}}
    scene_only = RefineConfig(rules=("slider_drawer:handle_front+outline", "line_fixed_handle:mounted",
                                      "round_fixed_handle:mounted"))
    out, records = refine_predictions(items, preds, scene_only)
    mounted = sorted((r["part"], r["index"], r["partner"]) for r in records if r["front_axis"] == "mount")
    assert mounted == [("drawer_0", 7, "handle_0"), ("handle_0", 7, "drawer_0")]
    assert _err(out["drawer_0"][7], T_DRAWER, "slider_drawer") < 2.0
    assert _err(out["handle_0"][7], T_HANDLE, "line_fixed_handle") < 2.0
    for part, idx in (("drawer_0", 8), ("handle_9", 7)):
        assert np.array_equal(out[part][idx], preds[part][idx])
    assert np.array_equal(preds["drawer_0"][7], T_DRAWER @ WRONG)  # the input is not modified
