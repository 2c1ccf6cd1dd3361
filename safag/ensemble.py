"""Point-subset ensemble: the network reads ``n_points`` (256) of a part's points, while a stored
sample holds 1024 and a real segment thousands. The network runs on up to ``max_subsets`` disjoint
samples of the points; the kept rotation is their medoid under the class's symmetry-aware rotation
distance (CONVENTIONS.md, ``core.pose_errors.rotation_error_deg``), the kept translation their mean.
Which points are drawn moves a single prediction by several degrees (docs/model.md); the medoid uses
every point and drops the odd one out.

Pure functions: points (N, 3) camera-frame metres, poses (M, 4, 4) part -> camera.
"""
from __future__ import annotations

import numpy as np

from core.errors import ShapeError
from core.gapart import get_class
from core.pose_errors import rotation_error_deg


def disjoint_samples(points_c: np.ndarray, n_points: int, max_subsets: int, seed: int = 0) -> np.ndarray:
    """(M, n_points, 3): M = min(max_subsets, N // n_points) disjoint draws of the points, seeded so the
    same input always gives the same draws. Draw 0 is the single sample a one-draw prediction uses
    (with repeats when N < n_points)."""
    p = np.asarray(points_c)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ShapeError(f"points must be (N > 0, 3), got {p.shape}")
    if max_subsets < 1 or n_points < 1:
        raise ShapeError(f"need n_points >= 1 and max_subsets >= 1, got {n_points}, {max_subsets}")
    if len(p) == n_points:  # already the network's size: as given
        return p[None]
    rng = np.random.default_rng(seed)
    first = rng.choice(len(p), n_points, replace=len(p) < n_points)  # the single-draw sample, kept as draw 0
    m = min(max_subsets, max(1, len(p) // n_points))
    if m == 1:
        return p[first][None]
    rest = np.setdiff1d(np.arange(len(p)), first)
    more = rng.permutation(rest)[:(m - 1) * n_points]
    return np.concatenate([p[first], p[more]]).reshape(m, n_points, 3)


def medoid_pose(T_cp: np.ndarray, class_name) -> tuple:
    """(T (4, 4), medoid index) from M candidate poses (M, 4, 4) of one part of class ``class_name``:
    the rotation whose summed symmetry-aware distance to the others is least, and the mean
    translation. M = 1 returns the pose itself."""
    T = np.asarray(T_cp, float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ShapeError(f"poses must be (M > 0, 4, 4), got {T.shape}")
    cls = get_class(class_name)
    m = len(T)
    dist = np.zeros((m, m))
    for a in range(m):
        for b in range(a + 1, m):
            dist[a, b] = dist[b, a] = rotation_error_deg(T[a, :3, :3], T[b, :3, :3], cls)
    k = int(np.argmin(dist.sum(1)))
    out = T[k].copy()
    out[:3, 3] = T[:, :3, 3].mean(0)
    return out, k
