"""The hinge-side probe: a logistic regression on a door's point density near each edge (the handle
and its depth shadow sit near the free edge). Fitted on seen training doors, stored in the
checkpoint. Pure functions: points (N, 3) in the camera frame, metres."""
from __future__ import annotations

import numpy as np

from .geometry import as_points, pixel_area_weights

CAMERA_UP = np.array([0.0, -1.0, 0.0])   # OpenCV camera axes: image-up is -y
HINGE_FEATURES = "edge-bands-1"                            # the hinge_features version a probe was fitted on
HINGE_EDGE_BINS_M = np.arange(0.0, 0.081, 0.01)            # cells: 1 cm bands from each edge ...
HINGE_ALONG_BINS_M = (0.0, 0.03, 0.06, 0.10, 10.0)         # ... x distance from the door's middle along the hinge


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
    """(features (33,), hinge frame (3, 3)): the door's area-weighted point density in cells at
    HINGE_EDGE_BINS_M from each edge x HINGE_ALONG_BINS_M from its middle along the hinge,
    normalised by its mean density; the +y edge's cells minus the -y edge's, then the view
    direction's y in the hinge frame. Mirroring the door negates every feature. Points more than
    3 MAD off the door's plane (its thin side faces) are left out."""
    p = as_points(points_c)
    F = hinge_frame(p)
    q = (p - p.mean(0)) @ F
    r = q[:, 2] - np.median(q[:, 2])
    plane = np.abs(r) < 3 * 1.4826 * np.median(np.abs(r)) + 1e-9
    w = pixel_area_weights(p)[plane]
    w = w / w.mean()
    y, x = q[plane, 1], q[plane, 0]
    y_lo, y_hi = np.percentile(y, [0.5, 99.5])
    x_lo, x_hi = np.percentile(x, [0.5, 99.5])
    along = np.abs(x - (x_lo + x_hi) / 2)
    density = len(y) / max((y_hi - y_lo) * (x_hi - x_lo), 1e-6)   # points per m^2
    e, a = HINGE_EDGE_BINS_M, np.asarray(HINGE_ALONG_BINS_M)
    cell_area = np.diff(e)[:, None] * 2 * np.diff(np.minimum(a, (x_hi - x_lo) / 2))[None, :]
    cells = []
    for dist in (y_hi - y, y - y_lo):  # from the +y edge, from the -y edge
        h, _, _ = np.histogram2d(dist, along, bins=(e, a), weights=w)
        cells.append(h / (density * np.maximum(cell_area, 1e-4)))
    to_cam = -p.mean(0) / max(np.linalg.norm(p.mean(0)), 1e-12)
    return np.concatenate([(cells[0] - cells[1]).ravel(), [to_cam @ F[:, 1]]]), F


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
    frame's +y" from ``hinge_features``; C as chosen by ``bench_safag.py --refine-grid``'s
    cross-validation. Returns plain lists and the feature version (checkpoint)."""
    X, F = zip(*[hinge_features(p) for p in points_list])
    X, F = np.array(X), np.array(F)
    y = np.einsum("si,si->s", np.asarray(R_cp_true)[:, :, 1], F[:, :, 1]) > 0
    mu, sd, w, b = logistic_regression(X, y, C)
    return {"mu": mu.tolist(), "sd": sd.tolist(), "w": w.tolist(), "b": b, "n_train": int(len(y)), "C": C,
            "features": HINGE_FEATURES}


def hinge_logit(points_c: np.ndarray, probe: dict) -> tuple:
    """(logit that the free edge is at the hinge frame's +y, hinge frame (3, 3))."""
    x, F = hinge_features(points_c)
    return float(((x - np.asarray(probe["mu"])) / np.asarray(probe["sd"])) @ np.asarray(probe["w"]) + probe["b"]), F
