"""Scoring a reconstruction against known truth (benchmarks, tests and `recon-check`; the recon stage never
calls it)."""
from __future__ import annotations

import numpy as np

from core.se3 import kabsch, transform_points


def ate(T_wc_est, T_wc_true: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Absolute trajectory error: rigid (no scale) alignment of the estimated camera positions to the
    true ones, then the RMSE of the position differences.

    ``T_wc_est`` is a list of 4x4 (None for lost frames, skipped), ``T_wc_true`` (N, 4, 4).
    Returns (rmse_m, T_true_est (4, 4) the alignment, per-frame errors_m of the tracked frames)."""
    ok = [i for i, T in enumerate(T_wc_est) if T is not None]
    est = np.array([np.asarray(T_wc_est[i])[:3, 3] for i in ok])
    true = np.asarray(T_wc_true)[ok, :3, 3]
    T_align = kabsch(est, true)
    err = np.linalg.norm(transform_points(T_align, est) - true, axis=1)
    return float(np.sqrt(np.mean(err ** 2))), T_align, err


def chamfer_m(pts_a: np.ndarray, pts_b: np.ndarray) -> tuple[float, float, float]:
    """Symmetric Chamfer distance of two (N, 3) point sets: (mean of both directions, a->b, b->a)."""
    from scipy.spatial import cKDTree

    d_ab = cKDTree(pts_b).query(pts_a, workers=-1)[0].mean()
    d_ba = cKDTree(pts_a).query(pts_b, workers=-1)[0].mean()
    return float((d_ab + d_ba) / 2), float(d_ab), float(d_ba)
