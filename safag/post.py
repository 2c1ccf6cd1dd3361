"""Geometric post-steps on the network's pose, from all of the part's points (the network itself sees
only ``n_points`` of them).

1. **Surface-normal blend.** A flat part's visible face gives its normal to a fraction of a degree
   (a robust plane fit of every point), finer than the rotation head resolves (docs/model.md: the
   best of the 64 candidates is 2-5 deg off on lids whose plane normal is 0.5 deg off). The frame
   axis of ``R_cp`` nearest that normal is turned towards it by a weight that falls with the cloud's
   non-flatness ``f = s3 / s2`` (its third over its second singular value):
   ``w = 1 / (1 + (f / flatness_scale) ** flatness_power)``; the other two axes turn with it (the
   smallest rotation). A normal more than ``max_angle_deg`` from every axis is left alone: the
   network disagrees about which face is seen, and the network is right more often.
2. **Hinge side of doors.** The network guesses a door's hinge side at chance (docs/model.md); a
   logistic regression on a 10 x 3 point-density histogram (the handle and its depth shadow sit at
   the free edge) gets it right about 3 times in 4. Where it disagrees with the network's pose, the
   pose turns by pi about its z (the door's normal), which moves the hinge to the other edge.
   The probe is fitted on the training set (``fit_hinge_probe``) and stored in the checkpoint.

Settings were chosen on train_seen only (``benchmarks/bench_safag.py --post-grid``).
All functions are pure; rotations are (3, 3) float64, points (N, 3) camera-frame metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import ShapeError
from core.se3 import rot_axis_angle

CAMERA_UP = np.array([0.0, -1.0, 0.0])   # OpenCV camera axes: image-up is -y
HINGE_BINS = (10, 3)                      # density histogram: 10 bins along the hinge frame's y (hinge edge to free edge), 3 along its x


@dataclass(frozen=True)
class PostConfig:
    """Post-step settings (saved in the checkpoint; defaults chosen on train_seen, --post-grid)."""
    normal_blend: bool = True        # step 1 on/off
    flatness_scale: float = 0.6      # f at which the plane normal gets half the weight
    flatness_power: float = 2.0      # how fast the weight falls with f
    max_angle_deg: float = 30.0      # normals further than this from every frame axis are ignored
    robust_iters: int = 2            # plane refits without the points > robust_k * MAD off the plane
    robust_k: float = 2.5
    hinge_side: bool = True          # step 2 on/off (needs a fitted probe in the checkpoint)
    hinge_class: str = "hinge_door"  # the class step 2 applies to


def plane_normal(points_c: np.ndarray, robust_iters: int = 2, robust_k: float = 2.5) -> tuple:
    """(unit normal (3,), flatness s3/s2) of a robust least-squares plane through (N, 3) points.
    The normal's sign is arbitrary (callers align it)."""
    p = np.asarray(points_c, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ShapeError(f"points must be (N >= 3, 3), got {p.shape}")
    c = p.mean(0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    n, flatness = vt[2], float(s[2] / max(s[1], 1e-12))
    for _ in range(robust_iters):
        r = (p - c) @ n
        med = np.median(r)
        mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
        q = p[np.abs(r - med) < robust_k * mad]
        if len(q) < 3:
            break
        c = q.mean(0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][2]
    return n, flatness


def smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector ``a`` to unit vector ``b`` about their common normal
    (identity when they are parallel; ``a = -b`` is not handled, callers align signs first)."""
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    return rot_axis_angle(v, np.arctan2(s, float(a @ b)))


def blend_toward_normal(R_cp: np.ndarray, normal_c: np.ndarray, flatness: float, cfg: PostConfig = PostConfig()) -> np.ndarray:
    """Step 1: ``R_cp`` with its axis nearest ``normal_c`` turned towards it by the flatness weight."""
    d = R_cp.T @ normal_c
    j = int(np.argmax(np.abs(d)))
    if np.degrees(np.arccos(min(1.0, abs(d[j])))) > cfg.max_angle_deg:
        return R_cp
    a = R_cp[:, j]
    w = 1.0 / (1.0 + (flatness / cfg.flatness_scale) ** cfg.flatness_power)
    target = (1 - w) * a + w * np.sign(d[j]) * normal_c
    return smallest_rotation(a, target / np.linalg.norm(target)) @ R_cp


def hinge_frame(points_c: np.ndarray) -> np.ndarray:
    """(3, 3) columns x, y, z from the points and the camera alone: z = least-variance axis towards
    the camera, x = the in-plane principal axis nearest camera-up (signed up), y = z cross x. A door
    hangs with its hinge axis roughly vertical, so its hinge edge is at +y or -y of this frame."""
    p = np.asarray(points_c, float)
    c = p.mean(0)
    vt = np.linalg.svd(p - c, full_matrices=False)[2]
    to_cam = -c / max(np.linalg.norm(c), 1e-12)
    z = vt[2] * (1.0 if vt[2] @ to_cam >= 0 else -1.0)
    x = vt[0] if abs(vt[0] @ CAMERA_UP) > abs(vt[1] @ CAMERA_UP) else vt[1]
    x = x * (1.0 if x @ CAMERA_UP >= 0 else -1.0)
    return np.stack([x, np.cross(z, x), z], 1)


def hinge_features(points_c: np.ndarray) -> tuple:
    """(features (33,), hinge frame (3, 3)): the share of points in each cell of a 10 x 3 grid over
    the points' extent in the hinge frame (rows along its y), then the view direction in that frame."""
    p = np.asarray(points_c, float)
    F = hinge_frame(p)
    q = (p - p.mean(0)) @ F
    qn = 2 * (q - q.min(0)) / (q.max(0) - q.min(0) + 1e-12) - 1
    h, _, _ = np.histogram2d(np.clip(qn[:, 1], -1, 1 - 1e-9), np.clip(qn[:, 0], -1, 1 - 1e-9),
                             bins=HINGE_BINS, range=((-1, 1), (-1, 1)))
    to_cam = -p.mean(0) / max(np.linalg.norm(p.mean(0)), 1e-12)
    return np.concatenate([h.ravel() / len(q), to_cam @ F]), F


def logistic_regression(X: np.ndarray, y: np.ndarray, C: float = 1.0) -> tuple:
    """L2 logistic regression (LBFGS on standardised features): X (S, D), y (S,) bool ->
    (mu (D,), sd (D,), w (D,), b) with logit = ((x - mu) / sd) @ w + b."""
    import torch

    mu, sd = X.mean(0), X.std(0) + 1e-9
    A = torch.tensor((X - mu) / sd)
    t = torch.tensor(np.asarray(y, float))
    w = torch.zeros(A.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=500)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(A @ w[:-1] + w[-1], t) + (w[:-1] ** 2).sum() / (2 * C * len(t))
        loss.backward()
        return loss

    opt.step(closure)
    w = w.detach().numpy()
    return mu, sd, w[:-1], float(w[-1])


def fit_hinge_probe(points_list, R_cp_true: np.ndarray, C: float = 1.0) -> dict:
    """``logistic_regression`` of "the door's +y (its free edge, CONVENTIONS.md) points along the hinge
    frame's +y" from ``hinge_features``. C = 1 was the best of 0.1 / 1 / 10 in 5-fold cross-validation
    on train_seen's doors. Returns plain lists (checkpoint)."""
    X, F = zip(*[hinge_features(p) for p in points_list])
    X, F = np.array(X), np.array(F)
    y = np.einsum("si,si->s", np.asarray(R_cp_true)[:, :, 1], F[:, :, 1]) > 0
    mu, sd, w, b = logistic_regression(X, y, C)
    return {"mu": mu.tolist(), "sd": sd.tolist(), "w": w.tolist(), "b": b, "n_train": int(len(y)), "C": C}


def hinge_logit(points_c: np.ndarray, probe: dict) -> tuple:
    """(logit that the free edge is at the hinge frame's +y, hinge frame (3, 3))."""
    x, F = hinge_features(points_c)
    return float(((x - np.asarray(probe["mu"])) / np.asarray(probe["sd"])) @ np.asarray(probe["w"]) + probe["b"]), F


def hinge_side_fix(R_cp: np.ndarray, points_c: np.ndarray, probe: dict) -> np.ndarray:
    """Step 2: ``R_cp`` turned by pi about its own z where its free edge (+y) is on the side the probe rejects."""
    logit, F = hinge_logit(points_c, probe)
    if (R_cp[:, 1] @ F[:, 1] > 0) != (logit > 0):
        return R_cp @ np.diag([-1.0, -1.0, 1.0])
    return R_cp


def refine_poses(T_cp: np.ndarray, points_list, class_names, cfg: PostConfig = PostConfig(), hinge_probe: dict | None = None) -> np.ndarray:
    """Both steps on (B, 4, 4) poses of B parts (``points_list[i]`` (N_i, 3), ``class_names[i]``); a copy."""
    T = np.array(T_cp, float, copy=True)
    if len(T) != len(points_list) or len(T) != len(class_names):
        raise ShapeError(f"{len(T)} poses, {len(points_list)} point sets, {len(class_names)} classes")
    for i, (p, name) in enumerate(zip(points_list, class_names)):
        p = np.asarray(p, float)
        if cfg.hinge_side and hinge_probe is not None and name == cfg.hinge_class:
            T[i, :3, :3] = hinge_side_fix(T[i, :3, :3], p, hinge_probe)
        if cfg.normal_blend:
            n, f = plane_normal(p, cfg.robust_iters, cfg.robust_k)
            T[i, :3, :3] = blend_toward_normal(T[i, :3, :3], n, f, cfg)
    return T
