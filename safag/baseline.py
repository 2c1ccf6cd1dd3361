"""The non-learned baseline: an oriented-box (PCA) fit of the part's points with the class rules.

Axes of the points' principal-axis box: a0 (longest) .. a2 (shortest). The camera is at the origin,
so the visible face's outward normal points roughly towards -centroid. Per class (CONVENTIONS.md):
  bars (line_fixed_handle, hinge_handle): x = a0, z = the other axis closest to the camera direction;
  round parts (round_fixed_handle, slider_button, hinge_knob, slider_lid): z = a2 towards the camera;
  slabs (hinge_door, hinge_lid): z = a2 towards the camera, x = a0 (the hinge along the long edge);
  slider_drawer: x = a2 towards the camera (pull direction), z = a1 pointing image-up (-y).
The translation is the box centre of the points (a partial view's visible surface, not the part's
hidden back).
"""
from __future__ import annotations

import numpy as np

from core.gapart import get_class
from core.se3 import make_T

BARS = ("line_fixed_handle", "hinge_handle")
SLABS = ("hinge_door", "hinge_lid")


def _toward(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return v if v @ ref >= 0 else -v


def obb_pose(points_c: np.ndarray, class_name) -> np.ndarray:
    """T_cp (4, 4) from (N, 3) camera-frame points by the oriented-box rules above."""
    cls = get_class(class_name).name
    p = np.asarray(points_c, float)
    c = p.mean(0)
    _, _, Vt = np.linalg.svd(p - c, full_matrices=False)
    a0, a1, a2 = Vt
    to_cam = -c / max(np.linalg.norm(c), 1e-9)
    if cls in BARS:
        x = a0
        z = _toward(a1 if abs(a1 @ to_cam) > abs(a2 @ to_cam) else a2, to_cam)
    elif cls == "slider_drawer":
        xx = _toward(a2, to_cam)
        z = _toward(a1, np.array([0.0, -1.0, 0.0]))
        x = xx
    elif cls in SLABS:
        z = _toward(a2, to_cam)
        x = a0
    else:  # round parts: z out of the visible face
        z = _toward(a2, to_cam)
        x = a0
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    q = (p - c) @ R
    centre = c + R @ ((q.min(0) + q.max(0)) / 2)
    return make_T(R, centre)
