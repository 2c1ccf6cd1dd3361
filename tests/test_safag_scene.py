"""Scene-level cue: a door's hinge side from the handle seen on it (safag/refine "handle_side";
safag/predictor.py refines any method's poses with it)."""
import numpy as np

from core.pose_errors import rotation_error_deg
from core.se3 import make_T, rot_axis_angle
from safag.predictor import refine_predictions
from safag.refine import RefineConfig
from safag.refine.solve import handle_side_vote

SIZE = np.array([0.40, 0.30, 0.02])  # x along the hinge, hinge edge at y = -0.15
R_TRUE = rot_axis_angle(np.array([1.0, 0.3, 0.2]), 2.5)  # any orientation: the rule works in the door's frame
T_TRUE = make_T(R_TRUE, np.array([0.05, -0.02, 0.7]))
TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])


def _to_camera(q_door):
    return np.asarray(q_door, float) @ R_TRUE.T + T_TRUE[:3, 3]


def _door_points(rng, n=800):
    q = rng.uniform(-SIZE / 2, SIZE / 2, size=(n, 3)) * [1, 1, 0.1]  # the visible front, a thin slab
    return _to_camera(q)


def door_side_from_handles(T, pts, handles, cfg=RefineConfig()):
    """(the door's pose turned where the vote says, the deciding handle, whether it turned)."""
    k, turn = handle_side_vote(T, pts, handles, cfg)
    return (T @ TURN_Z if turn else T), k, turn


def _door_err(T):
    return rotation_error_deg(T[:3, :3], R_TRUE, "hinge_door")


def test_handle_at_the_free_edge_sets_the_hinge_side():
    pts = _door_points(np.random.default_rng(0))
    handle = _to_camera([[0.02, 0.12, 0.03]])  # 3 cm proud of the front, 3 cm from the free edge
    T, k, turned = door_side_from_handles(T_TRUE, pts, handle)
    assert k == 0 and not turned and np.allclose(T, T_TRUE)  # right side already: unchanged
    flipped = T_TRUE @ TURN_Z
    assert _door_err(flipped) > 179  # the hinge on the wrong edge is a 180 deg error
    T, k, turned = door_side_from_handles(flipped, pts, handle)
    assert k == 0 and turned and _door_err(T) < 1e-4  # arccos near 1: ~1e-6 deg of rounding


def test_no_decision_without_a_clear_handle_on_the_door():
    pts = _door_points(np.random.default_rng(1))
    flipped = T_TRUE @ TURN_Z
    for q in ([0.05, 0.01, 0.03],    # on the hinge axis' line: |y| < min_offset_m
              [0.15, 0.08, 0.03],    # further along the hinge than across: |x| > |y|
              [0.02, 0.30, 0.03],    # beside the door, not on it
              [0.02, 0.12, 0.40]):   # in front of the door, far off its plane
        T, k, turned = door_side_from_handles(flipped, pts, _to_camera([q]))
        assert k is None and not turned and np.allclose(T, flipped), q


def test_the_handle_on_the_door_decides_among_several():
    pts = _door_points(np.random.default_rng(2))
    other_door_handle = _to_camera([[0.0, -0.45, 0.03]])[0]  # a neighbour's handle, off this door
    this_handle = _to_camera([[0.0, -0.13, 0.03]])[0]
    # the pose is right but the handle sits at -y: a door hung the other way, so it turns
    T, k, turned = door_side_from_handles(T_TRUE, pts, np.stack([other_door_handle, this_handle]))
    assert k == 1 and turned
    # the grown extent: a larger margin takes the neighbour's handle in (and it is further to one side)
    _, k, _ = door_side_from_handles(T_TRUE, pts, np.stack([other_door_handle, this_handle]), RefineConfig(side_grow_m=0.5))
    assert k == 0


def test_refiner_turns_only_doors_with_a_handle_in_the_same_frame():
    rng = np.random.default_rng(3)
    door, handle = _door_points(rng).astype(np.float32), _to_camera(rng.normal([0.0, 0.12, 0.03], 0.005, (50, 3)))
    items = [{"part": "door", "class": "hinge_door", "index": 4, "points_c": door},
             {"part": "knob", "class": "round_fixed_handle", "index": 4, "points_c": handle.astype(np.float32)},
             {"part": "door", "class": "hinge_door", "index": 5, "points_c": door}]  # no handle seen in frame 5
    flipped = T_TRUE @ TURN_Z
    preds = {"door": {4: flipped, 5: flipped}, "knob": {4: T_TRUE}}
    only_side = RefineConfig(rules=("hinge_door:handle_side", "round_fixed_handle:"))
    out, records = refine_predictions(items, preds, only_side)
    assert _door_err(out["door"][4]) < 1e-4 and np.allclose(out["door"][5], flipped)
    assert np.allclose(preds["door"][4], flipped)  # the input is not modified
    decided = [r for r in records if r["side"] is not None]
    assert [(r["part"], r["index"], r["side"], r["turned"], r["partner"]) for r in decided] == [("door", 4, "handle", True, "knob")]
    assert decided[0]["class"] == "hinge_door"
    # a method without a prediction for a part-frame: nothing is invented for it
    out, records = refine_predictions(items, {"door": {5: flipped}}, only_side)
    assert set(out) == {"door"} and set(out["door"]) == {5} and len(records) == 1
