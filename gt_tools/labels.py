"""Per-frame part labels: ``T_cp = inv(T_wc) @ T_wo @ T_op``, the part's visible pixels by ray casting
the posed reference mesh (the whole object, so the rest of it occludes), and the depth residual that
says how good each label is. Plus the BOP export (millimetres, BOP field names).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import PinholeCamera, camera_rays
from core.se3 import inv_T, make_T, transform_points


def faces_in_box(ref_mesh, T_op: np.ndarray, size_m, margin_m: float) -> np.ndarray:
    """(F,) bool: reference faces with all three vertices in the part box grown by ``margin_m``.

    All vertices, not the centroid: a body face lying on the box's surface (a cabinet wall beside a
    closed drawer) has its centroid inside the grown box but reaches out of it."""
    v_p = transform_points(inv_T(T_op), ref_mesh.vertices)
    inside = np.all(np.abs(v_p) <= np.asarray(size_m) / 2 + margin_m, axis=1)
    return inside[ref_mesh.faces].all(axis=1)


def faces_near_mesh(ref_mesh, part_mesh_o, dist_m: float) -> np.ndarray:
    """(F,) bool: reference faces with all three vertices within ``dist_m`` of a part mesh (object
    frame); as in ``faces_in_box``, a large body face touching the part is not taken for it."""
    from .register import SurfaceDistance

    near = SurfaceDistance(part_mesh_o)(ref_mesh.vertices) <= dist_m
    return near[ref_mesh.faces].all(axis=1)


class Renderer:
    """Ray casts a mesh posed in the world into a pinhole camera. One instance per mesh."""

    def __init__(self, vertices_w: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(vertices_w, np.float32)),
                                  o3d.core.Tensor(np.asarray(faces, np.uint32)))

    def render(self, camera: PinholeCamera, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m (H, W) float64, 0 = no hit; face id (H, W) int64, -1 = no hit)."""
        import open3d as o3d

        ans = self._scene.cast_rays(o3d.core.Tensor(camera_rays(camera, T_wc)))
        t = ans["t_hit"].numpy().astype(np.float64)  # z-depth: the rays have unit camera z
        hit = np.isfinite(t)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return np.where(hit, t, 0.0), np.where(hit, prim, -1)


@dataclass
class FrameLabel:
    visible: np.ndarray        # (H, W) bool: part pixel, not occluded, measured depth agrees
    all_mask: np.ndarray       # (H, W) bool: the part's silhouette alone (no occlusion)
    rendered_px: int           # part pixels after occlusion by the object, before the depth check
    valid_px: int              # silhouette pixels with a depth reading (BOP px_count_valid)
    depth_residual_mm: float | None   # median |measured - rendered| on visible pixels
    depth_bias_mm: float | None       # median (measured - rendered): sign says nearer/farther
    agree_fract: float | None         # visible / part pixels that have a depth reading


def label_frame(depth_m: np.ndarray, rend_depth_m: np.ndarray, rend_face: np.ndarray, part_faces: np.ndarray,
                alone_depth_m: np.ndarray, agree_tol_m: float) -> FrameLabel:
    """One frame of one part. ``rend_*`` from the whole posed object, ``alone_depth_m`` from the
    part's faces alone, ``part_faces`` (F,) bool; all images (H, W), depth in metres."""
    part = (rend_face >= 0) & part_faces[np.maximum(rend_face, 0)]
    has = part & (depth_m > 0)
    diff = depth_m - rend_depth_m
    vis = has & (np.abs(diff) <= agree_tol_m)
    all_mask = alone_depth_m > 0
    n_has, n_vis = int(has.sum()), int(vis.sum())
    res = float(np.median(np.abs(diff[vis])) * 1000) if n_vis else None
    bias = float(np.median(diff[vis]) * 1000) if n_vis else None
    return FrameLabel(vis, all_mask, int(part.sum()), int((all_mask & (depth_m > 0)).sum()), res, bias,
                      (n_vis / n_has) if n_has else None)


@dataclass
class DepthFit:
    """What a frame's own depth says about the posed mesh: the small rigid correction ``x = [L omega,
    t_c]`` (camera frame; rotate by ``omega`` about ``centre``, then translate by ``t_c``; ``L`` the
    points' RMS radius, so all six are metres) that moves the rendered surface onto the measured one.
    ``core.uncertainty.parameter_map`` turns it into a pose error."""
    x: np.ndarray         # (6,) the correction, metres
    centre: np.ndarray    # (3,) camera frame, m
    L: float              # m
    H: np.ndarray         # (6, 6) Gauss-Newton Hessian of the inlier residuals, damped as solved (x's units)
    sigma_m: float        # robust sd of the point-to-plane residuals after the correction
    pixels: int           # inlier pixels of the final round
    damping: float = 0.0  # what was added to H's diagonal: the undamped Hessian is H - damping I

    def delta_T(self) -> np.ndarray:
        """(4, 4) the correction as a camera-frame transform: ``delta_T @ T_co`` is the posed mesh
        moved onto the measured depth."""
        from scipy.spatial.transform import Rotation

        R = Rotation.from_rotvec(self.x[:3] / self.L).as_matrix()
        return make_T(R, self.centre + self.x[3:] - R @ self.centre)

    def gain(self) -> np.ndarray:
        """(6, 6) ``A`` in x's units: the share of a true error the step removes (x_hat = A x_true
        + noise); 1 along directions the view holds, 0 along damped ones."""
        return np.eye(6) - self.damping * np.linalg.inv(self.H)


def depth_fit(depth_m: np.ndarray, rend_depth_m: np.ndarray, rend_face: np.ndarray, face_normals_c: np.ndarray,
              camera: PinholeCamera, agree_tol_m: float, min_px: int = 500, damping: float = 1e-3,
              rounds: int = 3) -> DepthFit | None:
    """One robust Gauss-Newton point-to-plane step of the posed mesh (rendered, ``rend_*`` (H, W)
    as ``Renderer.render`` gives them) onto the measured depth ``depth_m`` (H, W, metres), over the
    pixels where both agree within ``agree_tol_m``. ``face_normals_c`` (F, 3): the mesh's unit face
    normals in the camera frame. Each round keeps the pixels whose residual after the step lies
    within 3 robust sd (1.4826 MAD; mixed pixels at edges, a hand in front). Directions the view does
    not hold (a flat face seen head-on cannot tell a slide along it) are damped to no correction:
    ``H + damping * max eigenvalue * I``. None with fewer than ``min_px`` pixels."""
    m = (rend_face >= 0) & (depth_m > 0) & (np.abs(depth_m - rend_depth_m) <= agree_tol_m)
    if int(m.sum()) < min_px:
        return None
    v, u = np.nonzero(m)
    ray = np.c_[(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px, np.ones(len(u))]
    p, q = ray * depth_m[m][:, None], ray * rend_depth_m[m][:, None]  # measured, rendered: z-depth
    n = face_normals_c[rend_face[m]]
    r = ((p - q) * n).sum(1)
    c = q.mean(0)
    L = float(np.sqrt(((q - c) ** 2).sum(1).mean())) or 1.0
    J = np.hstack([np.cross(q - c, n) / L, n])
    w = np.ones(len(r), bool)
    for k in range(rounds + 1):  # each round re-weights; the last solves with the final inliers
        H = J[w].T @ J[w]
        lam = damping * float(np.linalg.eigvalsh(H)[-1])
        H = H + lam * np.eye(6)
        x = np.linalg.solve(H, J[w].T @ r[w])
        if k == rounds:
            break
        after = r - J @ x
        sd = 1.4826 * float(np.median(np.abs(after[w])))
        w = np.abs(after) <= 3 * max(sd, 1e-6)
        if int(w.sum()) < min_px:
            return None
    sigma = float(np.sqrt(np.mean((r[w] - J[w] @ x) ** 2)))
    return DepthFit(x, c, L, H, sigma, int(w.sum()), lam)


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP bounding box [x, y, w, h] of a mask; [-1, -1, -1, -1] when empty (as BOP writes it)."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def bop_camera_entry(camera: PinholeCamera, depth_scale_m: float, T_wc: np.ndarray) -> dict:
    """scene_camera.json entry: cam_K row-major, depth_scale in mm per raw unit (BOP's definition),
    cam_R_w2c / cam_t_w2c (mm) of the world -> camera transform."""
    T_cw = inv_T(T_wc)
    return {"cam_K": camera.K.reshape(-1).tolist(), "depth_scale": depth_scale_m * 1000.0,
            "cam_R_w2c": T_cw[:3, :3].reshape(-1).tolist(), "cam_t_w2c": (T_cw[:3, 3] * 1000.0).tolist()}


def bop_gt_entry(T_cp: np.ndarray, obj_id: int) -> dict:
    return {"cam_R_m2c": T_cp[:3, :3].reshape(-1).tolist(), "cam_t_m2c": (T_cp[:3, 3] * 1000.0).tolist(),
            "obj_id": int(obj_id)}


def bop_info_entry(lab: FrameLabel) -> dict:
    n_all, n_vis = int(lab.all_mask.sum()), int(lab.visible.sum())
    return {"bbox_obj": bbox_xywh(lab.all_mask), "bbox_visib": bbox_xywh(lab.visible), "px_count_all": n_all,
            "px_count_valid": lab.valid_px, "px_count_visib": n_vis,
            "visib_fract": (n_vis / n_all) if n_all else 0.0}
