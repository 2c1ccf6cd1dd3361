"""Segment one part's points from a depth frame: the label's mask, checked against the measured depth.

The mask says which pixels the labelled part covers; the measured depth at those pixels can still
belong to something else (background seen past a thin part's edge, an occluder in front of it, a
mask that is a pixel too wide). Keeping only the back-projected points that lie inside the label's
box (grown by a margin for depth noise) drops both.
"""
from __future__ import annotations

import numpy as np

from core.camera import PinholeCamera
from core.errors import ShapeError
from core.se3 import inv_T, transform_points


def part_points_from_mask(depth_m: np.ndarray, mask: np.ndarray, cam: PinholeCamera, T_cp: np.ndarray,
                          size_m, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points of the part in depth frame ``depth_m`` (H, W, metres, 0 = no reading).

    ``mask`` (H, W) bool: pixels of the part per its label. ``T_cp`` (4, 4) the label (part -> depth
    camera), ``size_m`` (3,) its box extents. Returns ``pts_c`` (N, 3) float64 depth-camera points
    and ``kept`` (H, W) bool: the mask pixels whose measured point lies within ``margin_m`` of the box.
    """
    depth_m = np.asarray(depth_m)
    mask = np.asarray(mask, dtype=bool)
    if depth_m.shape != (cam.height_px, cam.width_px) or mask.shape != depth_m.shape:
        raise ShapeError(f"depth {depth_m.shape} and mask {mask.shape} must both be "
                         f"{cam.height_px}x{cam.width_px}")
    vs, us = np.nonzero(mask & (depth_m > 0))
    kept = np.zeros(mask.shape, dtype=bool)
    if vs.size == 0:
        return np.zeros((0, 3)), kept
    pts_c = cam.back_project_pixels(np.stack([us, vs], axis=1), depth_m[vs, us])
    pts_p = transform_points(inv_T(T_cp), pts_c)
    half = np.asarray(size_m, dtype=np.float64) / 2.0 + margin_m
    inside = np.all(np.abs(pts_p) <= half, axis=1)
    kept[vs[inside], us[inside]] = True
    return pts_c[inside], kept


def sample_points(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` of the (N, 3) points as float32, without replacement where N >= n (else with)."""
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ShapeError(f"need a non-empty (N, 3) point array, got {pts.shape}")
    idx = rng.choice(len(pts), size=n, replace=len(pts) < n)
    return pts[idx].astype(np.float32)
