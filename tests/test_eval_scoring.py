"""eval.scoring: hand-checked cases, symmetric classes included, and the per part/class summary."""
import numpy as np
import pytest

from core.se3 import make_T, rot_axis_angle
from eval.scoring import score_frames, summarize_scores

T0 = make_T(rot_axis_angle([1, 2, 3], 0.7), [0.1, -0.05, 0.8])


def turned(T, axis, deg, dt=(0, 0, 0)):
    """``T`` turned by ``deg`` about its own (part-frame) ``axis`` and moved by camera-frame ``dt``."""
    out = T @ make_T(rot_axis_angle(axis, np.radians(deg)))
    out[:3, 3] += dt
    return out


def one(cls, T_pred):
    labels = {"p": {"class": cls, "frames": [{"index": 0, "T_cp": T0.tolist(), "visible_px": 10}]}}
    rows, missing = score_frames(labels, {"p": {0: T_pred}})
    assert not missing
    return rows[0]


# (class, part-frame axis, angle, expected symmetry-aware error, expected SAFAG-protocol error), by hand
CASES = [
    ("slider_drawer", [0, 0, 1], 30, 30, 30),          # no symmetry: the geodesic angle both ways
    ("slider_drawer", [1, 0, 0], 180, 180, 180),
    ("line_fixed_handle", [0, 0, 1], 180, 0, 0),       # C2 about z: a half turn about z is the same part
    ("line_fixed_handle", [1, 0, 0], 180, 180, 0),     # not in C2 about z; in the SAFAG mirror set {I,Rx,Ry,Rz}
    ("line_fixed_handle", [0, 0, 1], 170, 10, 10),     # 10 deg short of the symmetric pose
    ("hinge_door", [0, 1, 0], 180, 0, 0),              # C2 about y
    ("hinge_door", [0, 0, 1], 180, 180, 0),
    ("round_fixed_handle", [0, 0, 1], 90, 0, 0),       # continuous about z: spin is free
    ("round_fixed_handle", [1, 0, 0], 10, 10, 10),     # a 10 deg tilt of the axis
    ("round_fixed_handle", [1, 0, 0], 180, 180, 0),    # axis reversed: no flip in the group; SAFAG ignores sign
    ("hinge_knob", [1, 0, 0], 180, 0, 0),              # the knob's group has the flip
    ("hinge_knob", [0, 1, 0], 170, 10, 10),
]


@pytest.mark.parametrize("cls,axis,deg,want,want_safag", CASES)
def test_rotation_errors_hand_checked(cls, axis, deg, want, want_safag):
    r = one(cls, turned(T0, axis, deg))
    # 1e-4 deg: arccos near 1 resolves angles to about sqrt(machine eps) ~ 1e-6 deg
    assert r["rot_err_deg"] == pytest.approx(want, abs=1e-4)
    assert r["rot_err_safag_deg"] == pytest.approx(want_safag, abs=1e-4)
    assert r["trans_err_m"] == pytest.approx(0, abs=1e-12)


def test_translation_and_thresholds():
    r = one("slider_drawer", turned(T0, [0, 0, 1], 4, dt=(0.03, 0.0, -0.04)))
    assert r["trans_err_m"] == pytest.approx(0.05)  # a 3-4-5 triangle
    labels = {"p": {"class": "slider_drawer", "frames": [{"index": i, "T_cp": T0.tolist(), "visible_px": 5}
                                                         for i in range(4)]}}
    preds = {"p": {0: turned(T0, [0, 0, 1], 4, (0.01, 0, 0)),    # 4 deg 1 cm: within all four
                   1: turned(T0, [0, 0, 1], 4, (0.03, 0, 0)),    # 4 deg 3 cm: not 5deg2cm
                   2: turned(T0, [0, 0, 1], 8, (0.03, 0, 0)),    # 8 deg 3 cm: only the 10 deg ones
                   3: turned(T0, [0, 0, 1], 8, (0.07, 0, 0))}}   # 8 deg 7 cm: only 10deg10cm
    s = summarize_scores(*score_frames(labels, preds))
    o = s["overall"]
    assert (o["acc_5deg2cm"], o["acc_5deg5cm"], o["acc_10deg5cm"], o["acc_10deg10cm"]) == (0.25, 0.5, 0.75, 1.0)
    assert o["rot_err_deg"] == pytest.approx(6.0)
    assert o["trans_err_cm"] == pytest.approx(3.5)


def test_missing_invisible_flagged_and_class_mean():
    labels = {
        "d": {"class": "slider_drawer", "frames": [
            {"index": 0, "T_cp": T0.tolist(), "visible_px": 5},
            {"index": 1, "T_cp": T0.tolist(), "visible_px": 5, "flagged": True},
            {"index": 2, "T_cp": T0.tolist(), "visible_px": 0},           # not visible: never scored
            {"index": 3, "T_cp": T0.tolist(), "visible_px": 5}]},        # no prediction: a miss
        "h": {"class": "line_fixed_handle", "frames": [{"index": 0, "T_cp": T0.tolist(), "visible_px": 9}]},
    }
    preds = {"d": {0: T0, 1: T0, 2: turned(T0, [1, 0, 0], 90)}, "h": {0: turned(T0, [0, 0, 1], 20)}}
    rows, missing = score_frames(labels, preds)
    assert [(r["part"], r["index"]) for r in rows] == [("d", 0), ("d", 1), ("h", 0)]
    assert missing == [{"part": "d", "class": "slider_drawer", "index": 3}]
    s = summarize_scores(rows, missing)
    d = s["per_class"]["slider_drawer"]
    assert d["n"] == 2 and d["n_missing"] == 1 and d["n_flagged"] == 1
    assert d["rot_err_deg"] == pytest.approx(0, abs=1e-4) and d["acc_5deg2cm"] == pytest.approx(2 / 3)  # the miss is within no limit
    h = s["per_class"]["line_fixed_handle"]
    assert h["rot_err_deg"] == pytest.approx(20) and h["acc_10deg10cm"] == 0
    assert list(s["per_class"]) == ["line_fixed_handle", "slider_drawer"]  # GAPart id order
    m = s["mean_over_classes"]
    assert m["rot_err_deg"] == pytest.approx(10) and m["acc_10deg10cm"] == pytest.approx((2 / 3 + 0) / 2)
    assert s["per_part"]["d"]["class"] == "slider_drawer"
