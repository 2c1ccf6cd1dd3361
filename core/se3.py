"""SE(3) helpers. ``T_ab`` is a 4x4 float64 matrix mapping frame-b points into frame a.

Inner letters cancel: ``T_ac = T_ab @ T_bc``. Rotations are 3x3, translations in metres.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ShapeError

RIGID_TOL = 1e-4  # orthonormality tolerance; JSON round trips keep ~1e-12, hand edits less


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a 3-vector (either may be None)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T_ab: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: returns ``T_ba``. Works on (4, 4) or (N, 4, 4)."""
    T_ab = np.asarray(T_ab, dtype=np.float64)
    R = T_ab[..., :3, :3]
    t = T_ab[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T_ab)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_ab: np.ndarray, pts_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a."""
    pts_b = np.asarray(pts_b, dtype=np.float64)
    if pts_b.ndim != 2 or pts_b.shape[1] != 3:
        raise ShapeError(f"points must be (N, 3), got {pts_b.shape}")
    return pts_b @ T_ab[:3, :3].T + T_ab[:3, 3]


def rigidity_problem(T: np.ndarray, tol: float = RIGID_TOL) -> str | None:
    """Return why ``T`` is not a rigid 4x4 transform, or None if it is."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return f"shape {T.shape}, expected (4, 4)"
    if not np.all(np.isfinite(T)):
        return "contains NaN or inf"
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        return f"last row {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=tol):
        return "rotation block is not orthonormal (scale or shear?)"
    if np.linalg.det(R) < 0:
        return "rotation block has determinant -1 (a reflection)"
    return None


def is_rigid(T: np.ndarray, tol: float = RIGID_TOL) -> bool:
    return rigidity_problem(T, tol) is None


def project_to_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD, determinant +1) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def rotation_angle_rad(R: np.ndarray) -> float:
    """Geodesic angle of a rotation matrix, in [0, pi]."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def geodesic_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic distance between two rotations, degrees."""
    return float(np.degrees(rotation_angle_rad(np.asarray(R_a).T @ np.asarray(R_b))))


def rot_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation about a (not necessarily unit) axis."""
    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad).as_matrix()


def quat_wxyz_from_R(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def R_from_quat_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(quat_wxyz, dtype=np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def kabsch(pts_src: np.ndarray, pts_dst: np.ndarray) -> np.ndarray:
    """Closed-form rigid alignment (no scale, no reflection): ``T_dst_src`` minimising
    sum ||T @ src_i - dst_i||^2. Both (N, 3) with N >= 3 and not collinear."""
    src = np.asarray(pts_src, dtype=np.float64)
    dst = np.asarray(pts_dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ShapeError(f"kabsch needs two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ShapeError(f"kabsch needs at least 3 point pairs, got {src.shape[0]}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    H = (src - mu_s).T @ (dst - mu_d)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_T(R, mu_d - R @ mu_s)


def look_at_T_wc(eye_w: np.ndarray, target_w: np.ndarray, up_w=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose (OpenCV axes: x right, y down, z forward) at ``eye_w`` looking at ``target_w``."""
    eye_w = np.asarray(eye_w, dtype=np.float64)
    z = np.asarray(target_w, dtype=np.float64) - eye_w
    z /= np.linalg.norm(z)
    up = np.asarray(up_w, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye_w)
