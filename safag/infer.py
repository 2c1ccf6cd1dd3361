"""Running the network on parts: the one loop ``safag.predict_batch`` and ``evaluate.predict_dataset``
share, with the point-subset ensemble (safag/ensemble.py) around it."""
from __future__ import annotations

import numpy as np

from core.gapart import CLASS_NAMES

from .ensemble import disjoint_samples, medoid_pose


def network_poses(model, pts: np.ndarray, cls: np.ndarray, batch_size: int = 32) -> tuple:
    """(T_cp (B, 4, 4) float64, learned axis (B, 3) unit, part frame) of the network on (B, n, 3)
    float32 point sets of classes ``cls`` (B,) (GAPart id - 1)."""
    import torch

    device = next(model.parameters()).device
    T = np.tile(np.eye(4), (len(pts), 1, 1))
    axis = np.zeros((len(pts), 3))
    model.eval()
    with torch.no_grad():
        for s in range(0, len(pts), batch_size):
            o = model(torch.as_tensor(pts[s:s + batch_size], dtype=torch.float32, device=device),
                      torch.as_tensor(cls[s:s + batch_size], dtype=torch.int64, device=device))
            T[s:s + batch_size, :3, :3] = o["R_cp"].double().cpu().numpy()
            T[s:s + batch_size, :3, 3] = o["t_cp"].double().cpu().numpy()
            a = o["axis_pi"].double().cpu().numpy()
            axis[s:s + batch_size] = a / np.linalg.norm(a, axis=1, keepdims=True)
    return T, axis


def ensemble_poses(model, points_list, cls: np.ndarray, subsets: int, batch_size: int = 32) -> tuple:
    """(T_cp (B, 4, 4), axis (B, 3)) for B parts (``points_list[i]`` (N_i, 3)): the network on up to
    ``subsets`` disjoint ``model.cfg.n_points`` draws of each part, the medoid pose kept (and the
    medoid's axis). ``subsets`` = 1: the network on one fixed draw."""
    n = model.cfg.n_points
    cls = np.asarray(cls, np.int64)
    draws = [disjoint_samples(p, n, subsets) for p in points_list]
    counts = np.array([len(d) for d in draws])
    T_all, axis_all = network_poses(model, np.concatenate(draws).astype(np.float32), np.repeat(cls, counts), batch_size)
    T, axis = np.zeros((len(draws), 4, 4)), np.zeros((len(draws), 3))
    start = np.concatenate([[0], np.cumsum(counts)])
    for i in range(len(draws)):
        a, b = start[i], start[i + 1]
        T[i], k = medoid_pose(T_all[a:b], CLASS_NAMES[cls[i]])
        axis[i] = axis_all[a + k]
    return T, axis
