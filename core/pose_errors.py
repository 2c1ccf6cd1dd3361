"""Pose error metrics (CONVENTIONS.md, "Errors"), pure functions in the BOP toolkit's style.

Rotations are 3x3 (part frame -> camera frame, i.e. the rotation block of ``T_cp``); translations
are box centres in metres.
"""
from __future__ import annotations

import numpy as np

from .gapart import AXIS, MIRROR, MIRROR_PROTOCOL_SYMS, GAPartClass, get_class
from .se3 import geodesic_angle_deg

THRESHOLDS = ((5.0, 0.02), (5.0, 0.05), (10.0, 0.05), (10.0, 0.10))  # (deg, m)
THRESHOLD_KEYS = ("acc_5deg2cm", "acc_5deg5cm", "acc_10deg5cm", "acc_10deg10cm")


def _axis_angle_deg(a: np.ndarray, b: np.ndarray, sign_free: bool) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    if sign_free:
        c = abs(c)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray, cls) -> float:
    """Symmetry-aware rotation error: the smallest geodesic angle from ``R_est`` to any rotation in
    the truth's symmetry group. Continuous symmetry about an axis reduces to the angle between the
    axes (sign-free where the group has the in-plane flips)."""
    c: GAPartClass = cls if isinstance(cls, GAPartClass) else get_class(cls)
    if c.continuous_axis is not None:
        k = c.continuous_axis
        return _axis_angle_deg(R_est[:, k], R_gt[:, k], sign_free=c.axis_flip)
    return min(geodesic_angle_deg(R_est, R_gt @ S) for S in c.discrete_syms)


def rotation_error_safag_deg(R_est: np.ndarray, R_gt: np.ndarray, cls) -> float:
    """The SAFAG paper's code protocol: none -> geodesic; axis -> angle between the symmetry axes,
    sign ignored; mirror -> minimum over {I, Rx(pi), Ry(pi), Rz(pi)}."""
    c: GAPartClass = cls if isinstance(cls, GAPartClass) else get_class(cls)
    if c.symmetry_type == AXIS:
        k = c.continuous_axis
        return _axis_angle_deg(R_est[:, k], R_gt[:, k], sign_free=True)
    if c.symmetry_type == MIRROR:
        return min(geodesic_angle_deg(R_est, R_gt @ S) for S in MIRROR_PROTOCOL_SYMS)
    return geodesic_angle_deg(R_est, R_gt)


def translation_error_m(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(t_est, float) - np.asarray(t_gt, float)))


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, cls) -> dict:
    """Both rotation protocols and the translation error of one 4x4 pose against the truth."""
    return {"rot_err_deg": rotation_error_deg(T_est[:3, :3], T_gt[:3, :3], cls),
            "rot_err_safag_deg": rotation_error_safag_deg(T_est[:3, :3], T_gt[:3, :3], cls),
            "trans_err_m": translation_error_m(T_est[:3, 3], T_gt[:3, 3])}


def accuracy_at_thresholds(rot_err_deg: np.ndarray, trans_err_m: np.ndarray) -> dict:
    """Fraction of samples within both limits at 5deg2cm, 5deg5cm, 10deg5cm, 10deg10cm."""
    r = np.asarray(rot_err_deg, float)
    t = np.asarray(trans_err_m, float)
    if r.size == 0:
        return {k: float("nan") for k in THRESHOLD_KEYS}
    return {k: float(np.mean((r <= d) & (t <= m))) for k, (d, m) in zip(THRESHOLD_KEYS, THRESHOLDS)}


def summarize(errors: list[dict]) -> dict:
    """Mean errors and accuracies of a list of ``pose_errors`` dicts (the paper's table row).
    ``trans_err_cm`` is reported in centimetres as the paper does."""
    if not errors:
        return {"n": 0}
    r = np.array([e["rot_err_deg"] for e in errors])
    rs = np.array([e["rot_err_safag_deg"] for e in errors])
    t = np.array([e["trans_err_m"] for e in errors])
    out = {"n": len(errors), "rot_err_deg": float(r.mean()), "rot_err_safag_deg": float(rs.mean()),
           "trans_err_cm": float(t.mean() * 100), "rot_err_median_deg": float(np.median(r)),
           "trans_err_median_cm": float(np.median(t) * 100)}
    out.update(accuracy_at_thresholds(r, t))
    return out
