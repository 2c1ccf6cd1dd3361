"""A tiny analytic scene for the eval tests: one box part in front of a wall, an occluder, known truth.

Depth is ray-cast exactly (slab test per pixel), so which pixel sees which surface is known: the
truth part-id image. The label mask is the part rendered alone (it cannot know the occluder) and
grown by 2 px, as a real mask is slightly wide; segmentation must drop what does not belong.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.camera import PinholeCamera
from core.io import write_json_atomic, write_png_atomic
from core.se3 import inv_T, make_T
from core.formats import SessionWriter, new_session_data

CAM_D = PinholeCamera(160, 120, 150.0, 150.0, 79.5, 59.5)
CAM_K = PinholeCamera(320, 240, 300.0, 300.0, 159.5, 119.5)
T_KC = make_T(np.eye(3), [-0.02, 0.0, 0.0])  # colour camera 2 cm to the right of the depth camera
SIZE_M = np.array([0.20, 0.10, 0.06])
WALL_Z_M = 1.1
OCCLUDER_SIZE_M = np.array([0.05, 0.05, 0.02])
DEPTH_SCALE_M = 0.0005


def _rays(cam: PinholeCamera) -> np.ndarray:
    u, v = np.meshgrid(np.arange(cam.width_px), np.arange(cam.height_px))
    return np.stack([(u - cam.cx_px) / cam.fx_px, (v - cam.cy_px) / cam.fy_px, np.ones_like(u, float)], -1)


def box_depth(cam: PinholeCamera, T_cb: np.ndarray, size_m) -> np.ndarray:
    """(H, W) z-depth of the box surface, inf where the ray misses (rays have d_z = 1, so t = z)."""
    d = _rays(cam) @ T_cb[:3, :3]  # ray directions in the box frame (R^T d)
    o = -T_cb[:3, :3].T @ T_cb[:3, 3]
    h = np.asarray(size_m) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - o) / d, (h - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
    return np.where(hit, tmin, np.inf)


def part_pose(i: int, n: int) -> np.ndarray:
    """T_cp of frame i: the part turns and drifts across the view."""
    a = i / max(1, n - 1)
    R = Rotation.from_euler("xyz", [-20 + 30 * a, 35 - 70 * a, 10 * a], degrees=True).as_matrix()
    return make_T(R, [0.05 - 0.1 * a, 0.02, 0.75 + 0.1 * a])


def make_session(root: Path, n_frames: int = 6, occlude=(1, 3), seed: int = 0,
                 flagged=(2,), invisible=(4,)) -> dict:
    """Write a session with labels, masks and parts for one part "drawer" (slider_drawer).

    Frames in ``occlude`` have a small box in front of the part; frames in ``invisible`` are
    labelled ``visible_px: 0``. Returns the truth: {"T_cp": [...], "part_id": [(H, W) bool]}."""
    rng = np.random.default_rng(seed)
    w = SessionWriter(root, new_session_data(CAM_D, DEPTH_SCALE_M, CAM_K, T_KC))
    truth = {"T_cp": [], "part_id": [], "occluder": []}
    frames = []
    for i in range(n_frames):
        T_cp = part_pose(i, n_frames)
        z_part = box_depth(CAM_D, T_cp, SIZE_M)
        z_occ = np.full_like(z_part, np.inf)
        if i in occlude:  # in front of the box centre, 15 cm closer to the camera
            z_occ = box_depth(CAM_D, make_T(np.eye(3), T_cp[:3, 3] + [0.03, 0.0, -0.15]), OCCLUDER_SIZE_M)
        z = np.minimum(np.minimum(z_part, z_occ), WALL_Z_M)
        part_id = np.isfinite(z_part) & (z_part <= z_occ)
        z_noisy = z + rng.normal(0, 0.001, z.shape)  # 1 mm depth noise
        depth_raw = np.round(z_noisy / DEPTH_SCALE_M).astype(np.uint16)
        zk = box_depth(CAM_K, T_KC @ T_cp, SIZE_M)
        color = np.full((CAM_K.height_px, CAM_K.width_px, 3), 90, np.uint8)
        color[np.isfinite(zk)] = (160, 120, 60)
        w.add_frame(color, depth_raw, stamp_s=i / 30)
        import cv2

        mask = cv2.dilate(np.isfinite(z_part).astype(np.uint8) * 255, np.ones((5, 5), np.uint8))
        if i in invisible:
            mask[:] = 0
        write_png_atomic(root / "gt" / "masks" / "drawer" / f"{i:06d}.png", mask)
        truth["T_cp"].append(T_cp)
        truth["part_id"].append(part_id)
        truth["occluder"].append(np.isfinite(z_occ) & (z_occ < z_part))
        frames.append({"index": i, "T_cp": T_cp.tolist(), "visible_px": 0 if i in invisible else int(part_id.sum()),
                       "depth_residual_mm": 1.0, "flagged": i in flagged})
    write_json_atomic(root / "gt" / "parts" / "drawer.json",
                      {"name": "drawer", "class": "slider_drawer", "T_op": np.eye(4).tolist(),
                       "size_m": SIZE_M.tolist(), "mesh": "reference/parts/drawer.ply"})
    write_json_atomic(root / "gt" / "labels" / "drawer.json",
                      {"part": "drawer", "class": "slider_drawer", "frames": frames})
    return truth


def write_predictions_file(path: Path, parts: dict, method="test") -> None:
    """{part: {index: T}} as a predictions JSON."""
    doc = {"format": "gapart-predictions", "version": 1, "method": method,
           "parts": {p: [{"index": int(i), "T_cp": np.asarray(T).tolist()} for i, T in per.items()]
                     for p, per in parts.items()}}
    path.write_text(json.dumps(doc))


def perturb(T: np.ndarray, rot_deg: float, trans_m: float, axis=(0, 0, 1), direction=(1, 0, 0)) -> np.ndarray:
    """T rotated by ``rot_deg`` about the part-frame ``axis`` and moved ``trans_m`` along camera ``direction``."""
    R = Rotation.from_rotvec(np.radians(rot_deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()
    out = T @ make_T(R)
    out[:3, 3] += trans_m * np.asarray(direction, float) / np.linalg.norm(direction)
    return out


__all__ = ["make_session", "write_predictions_file", "perturb", "inv_T", "CAM_D", "SIZE_M"]
