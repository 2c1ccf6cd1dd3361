"""Part boxes and axes drawn onto the colour image (OpenCV), through T_kc into the colour camera."""
from __future__ import annotations

import numpy as np

from core.camera import PinholeCamera
from core.se3 import transform_points

# GAPartNet's corner order (CONVENTIONS.md): signs of (x, y, z) for the 8 box vertices.
CORNER_SIGNS = np.array([[-1, 1, 1], [1, 1, 1], [1, -1, 1], [-1, -1, 1],
                         [-1, 1, -1], [1, 1, -1], [1, -1, -1], [-1, -1, -1]], dtype=np.float64)
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
AXIS_BGR = ((0, 0, 255), (0, 200, 0), (255, 0, 0))  # x red, y green, z blue
LABEL_BGR = (0, 225, 255)  # yellow: clear of the red/green/blue axes
PRED_BGR = (255, 60, 255)  # magenta
_SHIFT = 4  # sub-pixel bits for cv2 drawing


def box_corners_p(size_m) -> np.ndarray:
    """(8, 3) corners of the canonical box, in the part frame."""
    return CORNER_SIGNS * (np.asarray(size_m, dtype=np.float64) / 2.0)


def project_k(T_kp: np.ndarray, pts_p: np.ndarray, cam_k: PinholeCamera) -> np.ndarray | None:
    """(N, 2) colour-camera pixels of part-frame points, or None if any lies behind the camera."""
    uv, z = cam_k.project(transform_points(T_kp, pts_p))
    if np.any(z <= 1e-3) or not np.all(np.isfinite(uv)):
        return None
    return uv


def _pt(uv) -> tuple[int, int]:
    return int(round(uv[0] * (1 << _SHIFT))), int(round(uv[1] * (1 << _SHIFT)))


def draw_part(img_bgr: np.ndarray, cam_k: PinholeCamera, T_kc: np.ndarray, T_cp: np.ndarray, size_m,
              color_bgr, thickness: int = 2, axes: bool = True) -> bool:
    """Draw the part's box (edges) and canonical axes (from the centre, half the box's largest extent)
    onto ``img_bgr`` (H, W, 3) in place. Returns False where the box is behind the camera."""
    import cv2

    T_kp = T_kc @ T_cp
    uv = project_k(T_kp, box_corners_p(size_m), cam_k)
    if uv is None:
        return False
    for a, b in BOX_EDGES:
        cv2.line(img_bgr, _pt(uv[a]), _pt(uv[b]), color_bgr, thickness, cv2.LINE_AA, _SHIFT)
    if axes:
        L = 0.5 * float(np.max(size_m))
        ends = project_k(T_kp, np.vstack([np.zeros(3), np.eye(3) * L]), cam_k)
        if ends is not None:
            for k in range(3):
                cv2.line(img_bgr, _pt(ends[0]), _pt(ends[k + 1]), AXIS_BGR[k], thickness + 1, cv2.LINE_AA, _SHIFT)
    return True


def overlay(img_bgr: np.ndarray, cam_k: PinholeCamera, T_kc: np.ndarray, parts: list[dict]) -> np.ndarray:
    """A copy of the colour image with, for each part {"T_cp_label", "T_cp_pred" or None, "size_m",
    "name"}, the label's box (yellow) and the prediction's box (magenta), each with its axes."""
    import cv2

    out = img_bgr.copy()
    scale = max(1, round(out.shape[1] / 640))  # line widths readable at any resolution
    for p in parts:
        draw_part(out, cam_k, T_kc, p["T_cp_label"], p["size_m"], LABEL_BGR, 2 * scale)
        if p.get("T_cp_pred") is not None:
            draw_part(out, cam_k, T_kc, p["T_cp_pred"], p["size_m"], PRED_BGR, scale)
        uv = project_k(T_kc @ p["T_cp_label"], np.zeros((1, 3)), cam_k)
        if uv is not None:
            org = (int(uv[0, 0]) + 6 * scale, int(uv[0, 1]) - 6 * scale)
            cv2.putText(out, p["name"], org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0), 3 * scale, cv2.LINE_AA)
            cv2.putText(out, p["name"], org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (255, 255, 255), scale, cv2.LINE_AA)
    return out
