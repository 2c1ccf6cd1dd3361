"""SAFAG: part-level 6D pose from one segmented partial point cloud and its GAPart class
("Generalizable and Actionable Parts Pose Estimation with Symmetry Annotation-Free Learning
Strategy", ICML 2026). See docs/model.md and safag/MODEL_CARD.md.

    model = safag.load_model()                       # the bundled checkpoint
    T_cp = safag.predict(model, points_c, "hinge_knob")   # (4, 4), part -> camera
"""
from __future__ import annotations

import numpy as np

from core.errors import ShapeError, ToolkitError
from core.gapart import get_class

__all__ = ["load_model", "predict", "predict_batch", "DEFAULT_CHECKPOINT"]

from .checkpoint import DEFAULT_CHECKPOINT  # noqa: E402


def load_model(checkpoint=None, device: str = "cpu"):
    """The SAFAG model in eval mode (``checkpoint`` None: safag/checkpoints/safag_default.pt)."""
    import torch

    from .checkpoint import load_checkpoint

    if device == "cuda" and not torch.cuda.is_available():
        raise ToolkitError("device 'cuda' requested but no CUDA device is available; use device='cpu'")
    model, _ = load_checkpoint(checkpoint, device)
    return model


def _finite(points_c) -> np.ndarray:
    p = np.asarray(points_c, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"points must be (N, 3) camera-frame metres, got {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 16:
        raise ShapeError(f"need at least 16 finite part points, got {len(p)}")
    return p


def predict_batch(model, list_of_points, list_of_classes, batch_size: int = 32, refine: bool = True) -> np.ndarray:
    """Poses T_cp (B, 4, 4) float64 for B segmented parts: points (N_i, 3) in the camera frame, metres
    (any N_i >= 16: drawn, or repeated, to the model's n_points, up to ``model.subsets`` disjoint
    draws, safag/ensemble.py), classes by GAPart name or id; ``refine``: then the refiner on each part
    alone (safag/refine)."""
    if len(list_of_points) != len(list_of_classes):
        raise ShapeError(f"{len(list_of_points)} point sets but {len(list_of_classes)} classes")
    if len(list_of_points) == 0:
        return np.zeros((0, 4, 4))
    from .infer import ensemble_poses
    from .refine import refine_poses

    finite = [_finite(p) for p in list_of_points]
    classes = [get_class(c) for c in list_of_classes]
    cls = np.array([c.id - 1 for c in classes], np.int64)
    out, _ = ensemble_poses(model, finite, cls, model.subsets, batch_size)
    if not refine:
        return out
    # the refiner sees every finite point, not only the network's samples
    return refine_poses(out, finite, [c.name for c in classes], model.refine_cfg, model.hinge_probe)


def predict(model, points_c, class_name) -> np.ndarray:
    """Pose T_cp (4, 4) float64 of one segmented part (points (N, 3), camera frame, metres)."""
    return predict_batch(model, [points_c], [class_name])[0]
