"""Geometry the refiner's measurements and solver are built from. Pure functions: points (N, 3) in
the camera frame, metres; rotations (3, 3) float64."""
from __future__ import annotations

import numpy as np

from core.errors import ShapeError
from core.gapart import get_class
from core.se3 import rot_axis_angle


def as_points(points_c) -> np.ndarray:
    p = np.asarray(points_c, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ShapeError(f"points must be (N >= 3, 3), got {p.shape}")
    return p


def pixel_area_weights(points_c: np.ndarray, k: int = 16, min_incidence_cos: float = 0.2) -> np.ndarray:
    """(N,) surface area each point's pixel covers, up to one factor per cloud, for (N, 3) points
    sampled uniformly from a depth image's pixels: z^2 cos(a) / cos(i), with a the pixel's off-axis
    angle and i the incidence angle from each point's local normal (PCA of its ``k`` nearest
    neighbours, the cosine clipped at ``min_incidence_cos``). Pixel sampling over-represents the near
    and face-on parts of a surface; these weights make a fit see it evenly."""
    from scipy.spatial import cKDTree

    p = as_points(points_c)
    _, nb = cKDTree(p).query(p, min(k, len(p)))
    q = p[nb] - p[nb].mean(1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    cos_incidence = np.abs(np.einsum("ni,ni->n", normals, ray)).clip(min_incidence_cos, 1.0)
    return p[:, 2] ** 2 * ray[:, 2] / cos_incidence


def plane_normal(points_c: np.ndarray, robust_iters: int = 2, robust_k: float = 2.5, weights: np.ndarray | None = None) -> tuple:
    """(unit normal (3,), flatness s3/s2) of a robust (weighted) least-squares plane through (N, 3)
    points, ``weights`` (N,) >= 0 or None for equal; each refit drops the points more than
    ``robust_k`` MADs off the plane. The normal's sign is arbitrary. The flatness (third over second
    singular value) comes from the first, unweighted fit: it describes the cloud's shape."""
    p = as_points(points_c)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, float)
    if w.shape != (len(p),):
        raise ShapeError(f"weights must be ({len(p)},), got {w.shape}")
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    flatness = float(s[2] / max(s[1], 1e-12))

    def fit(keep):
        wk = w * keep
        c = (wk[:, None] * p).sum(0) / wk.sum()
        return c, np.linalg.eigh(((p - c) * wk[:, None]).T @ (p - c))[1][:, 0]

    keep = np.ones(len(p))
    c, n = fit(keep)
    for _ in range(robust_iters):
        r = (p - c) @ n
        med = np.median(r)
        mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
        new = (np.abs(r - med) < robust_k * mad).astype(float)
        if np.count_nonzero(new * w) < 3:
            break
        keep = new
        c, n = fit(keep)
    return n, flatness


def ransac_plane(points_c: np.ndarray, distance_m: float = 0.004, iterations: int = 500, seed: int = 0) -> tuple:
    """(unit normal (3,) signed towards the camera at the origin, offset_m, inlier mask (N,)) of the
    largest plane RANSAC (Open3D) finds in (N, 3) points: the plane is ``normal @ x = offset_m``.
    Seeded, so the same input gives the same plane."""
    import open3d as o3d

    p = as_points(points_c)
    o3d.utility.random.seed(seed)
    plane, inliers = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).segment_plane(distance_m, 3, iterations)
    scale = float(np.linalg.norm(plane[:3]))
    n, offset = np.asarray(plane[:3], float) / scale, -float(plane[3]) / scale
    mask = np.zeros(len(p), bool)
    mask[np.asarray(inliers, int)] = True
    return (n, offset, mask) if n @ p.mean(0) < 0 else (-n, -offset, mask)


def smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector ``a`` to unit vector ``b`` about their common normal
    (identity when they are parallel; ``a = -b`` is not handled, callers align signs first)."""
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    return rot_axis_angle(v, np.arctan2(s, float(a @ b)))


def axis_onto(R_cp: np.ndarray, axis: int, target_c: np.ndarray) -> np.ndarray:
    """``R_cp`` with its column ``axis`` turned onto the unit ``target_c`` by the smallest rotation
    (by pi about the next axis where it points exactly away)."""
    if R_cp[:, axis] @ target_c < -1 + 1e-9:
        return rot_axis_angle(R_cp[:, (axis + 1) % 3], np.pi) @ R_cp
    return smallest_rotation(R_cp[:, axis], target_c) @ R_cp


def frame_from(axis: int, axis_c: np.ndarray, second: int, second_c: np.ndarray) -> np.ndarray:
    """The right-handed rotation whose column ``axis`` is ``axis_c`` and column ``second`` is
    ``second_c`` (both unit and perpendicular)."""
    R = np.zeros((3, 3))
    R[:, axis], R[:, second] = axis_c, second_c
    third = 3 - axis - second
    R[:, third] = np.cross(R[:, (third + 1) % 3], R[:, (third + 2) % 3])
    return R


def edge_angle_deg(R_cp: np.ndarray, points_c: np.ndarray, axis: int = 2) -> float:
    """The turn about the pose's ``axis`` (deg, in [-45, 45)) that puts the next axis on the nearest
    edge of the smallest rectangle (OpenCV's minAreaRect) around the points seen along ``axis``."""
    import cv2

    p = as_points(points_c)
    a, b = (axis + 1) % 3, (axis + 2) % 3  # right-handed: a turn about ``axis`` takes a towards b
    uv = ((p - p.mean(0)) @ R_cp[:, [a, b]]).astype(np.float32)
    (_, _), (_, _), angle = cv2.minAreaRect(uv)
    return float((angle + 45.0) % 90.0 - 45.0)


def edge_snap(R_cp: np.ndarray, points_c: np.ndarray, axis: int = 2, max_turn_deg: float = 45.0) -> np.ndarray:
    """``R_cp`` turned about its ``axis`` by ``edge_angle_deg`` where that is at most ``max_turn_deg``
    (past 45 deg the nearest edge is the other one: a swap of the in-plane axes is not fixed)."""
    ang = edge_angle_deg(R_cp, points_c, axis)
    if abs(ang) > max_turn_deg:
        return R_cp
    return R_cp @ rot_axis_angle(np.eye(3)[axis], np.radians(ang))


def flips_z(cls_name: str) -> bool:
    """Whether the class's symmetry group holds a rotation taking z to -z (CONVENTIONS.md table)."""
    c = get_class(cls_name)
    if c.continuous_axis is not None:
        return c.axis_flip
    return any(S[2, 2] < 0 for S in c.discrete_syms)
