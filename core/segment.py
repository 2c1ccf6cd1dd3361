"""Segment one part's points from a depth frame: the label's mask, checked against the measured depth.

The mask says which pixels the labelled part covers; the measured depth at those pixels can still
belong to something else (background seen past a thin part's edge, an occluder in front of it, a
mask that is a pixel too wide). A mask pixel is kept only where its ray passes through the label's
box (grown by ``grow_m``: label and mask edges are not exact) and the measured depth lies between
where the ray enters and leaves the box, give or take ``depth_margin_m`` (depth noise). Background
is behind the box, occluders in front of it, and a too-wide mask's pixels miss it.
"""
from __future__ import annotations

import numpy as np

from .camera import PinholeCamera
from .errors import ShapeError

# eval's defaults, which the model's training data copies (safag/data.py "label" segmentation)
DEPTH_MARGIN_M = 0.01  # measured depth this far in front of or behind the label's box still belongs (noise)
BOX_GROW_M = 0.003  # the box is grown by this for the pixel test (label and mask edges are not exact)


def ray_box_depths(uv_px: np.ndarray, cam: PinholeCamera, T_cp: np.ndarray, half_m: np.ndarray):
    """Where the rays through pixels (N, 2) enter and leave the box of half-extents ``half_m`` posed
    at ``T_cp``, as camera z-depths (N,) each; NaN where a ray misses the box."""
    d_c = np.stack([(uv_px[:, 0] - cam.cx_px) / cam.fx_px, (uv_px[:, 1] - cam.cy_px) / cam.fy_px,
                    np.ones(len(uv_px))], axis=1)  # d_z = 1, so the ray parameter is the z-depth
    R, t = T_cp[:3, :3], T_cp[:3, 3]
    d_p = d_c @ R  # R^T d per row: the rays in the part frame
    o_p = -R.T @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half_m - o_p) / d_p, (half_m - o_p) / d_p
    t_in = np.nanmax(np.minimum(t1, t2), axis=1)
    t_out = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_out >= np.maximum(t_in, 0)) & np.isfinite(t_in) & np.isfinite(t_out)
    return np.where(hit, t_in, np.nan), np.where(hit, t_out, np.nan)


def part_points_from_mask(depth_m: np.ndarray, mask: np.ndarray, cam: PinholeCamera, T_cp: np.ndarray,
                          size_m, depth_margin_m: float = DEPTH_MARGIN_M, grow_m: float = BOX_GROW_M) -> tuple[np.ndarray, np.ndarray]:
    """Points of the part in depth frame ``depth_m`` (H, W, metres, 0 = no reading).

    ``mask`` (H, W) bool: pixels of the part per its label. ``T_cp`` (4, 4) the label (part -> depth
    camera), ``size_m`` (3,) its box extents. Returns ``pts_c`` (N, 3) float64 depth-camera points
    and ``kept`` (H, W) bool: the mask pixels that pass the depth check (module docstring).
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
    uv = np.stack([us, vs], axis=1).astype(np.float64)
    z = depth_m[vs, us].astype(np.float64)
    z_in, z_out = ray_box_depths(uv, cam, np.asarray(T_cp, float), np.asarray(size_m, float) / 2 + grow_m)
    with np.errstate(invalid="ignore"):  # NaN (ray misses the box) compares False: dropped
        ok = (z >= z_in - depth_margin_m) & (z <= z_out + depth_margin_m)
    kept[vs[ok], us[ok]] = True
    return cam.back_project_pixels(uv[ok], z[ok]), kept


def sample_points(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` of the (N, 3) points as float32, without replacement where N >= n (else with)."""
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ShapeError(f"need a non-empty (N, 3) point array, got {pts.shape}")
    idx = rng.choice(len(pts), size=n, replace=len(pts) < n)
    return pts[idx].astype(np.float32)
