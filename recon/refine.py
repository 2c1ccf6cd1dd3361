"""Frame-to-model refinement after loop closure: every tracked frame is registered once more, against
the surface of the fused model (which averages all frames), from its loop-closed pose.

Tracking chains frame-to-keyframe estimates, and loop edges remove only part of the drift they
accumulate; a frame registered against the whole model is held by every frame that saw the same
surface. The table is removed from the model (as from the tracking clouds); instead each frame's
table points are held to the one world table plane (the median of the frames' planes), which pins
height and tilt of flat, low-relief views.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from core.se3 import transform_points

from .config import ReconConfig
from .odometry import _step, constrain_weak_directions, point_to_plane_hessian, rigid
from .preprocess import TrackingCloud, plane_to_frame

reg = o3d.pipelines.registration


def world_table_plane(planes_c: list, poses: list) -> np.ndarray | None:
    """The table in the world frame: the per-component median of each frame's table plane (camera
    frame, (4,) or None) moved to the world by its pose (4x4 or None), its normal turned towards the
    cameras. Returns (4,) [n, d] with unit n, or None when no frame saw the table."""
    ps = np.array([plane_to_frame(p, T) for p, T in zip(planes_c, poses) if p is not None and T is not None])
    if len(ps) == 0:
        return None
    ps *= np.sign(ps[:, :3] @ ps[0, :3])[:, None]  # RANSAC returns either orientation
    plane = np.median(ps, axis=0)
    plane /= np.linalg.norm(plane[:3])
    eyes = np.array([T[:3, 3] for T in poses if T is not None])
    return plane if np.median(eyes @ plane[:3] + plane[3]) >= 0 else -plane


def model_target(surface: o3d.geometry.PointCloud, table_w: np.ndarray | None,
                 cfg: ReconConfig) -> o3d.geometry.PointCloud:
    """The model part of the ICP target: the model surface (world frame, with normals) without the
    table and what lies under it (points within plane_distance_m above the table plane or below it),
    downsampled to refine_model_voxel_m (fewer points: a cheaper search tree, same planes)."""
    if table_w is not None:
        h = np.asarray(surface.points) @ table_w[:3] + table_w[3]
        surface = surface.select_by_index(np.nonzero(h > cfg.plane_distance_m)[0])
    if cfg.refine_model_voxel_m > 0:
        surface = surface.voxel_down_sample(cfg.refine_model_voxel_m)  # averages the normals
        surface.normalize_normals()
    return surface


def table_target(table_pts_c: list, poses: list, table_w: np.ndarray, cfg: ReconConfig) -> np.ndarray:
    """The table part of the ICP target: every frame's table inliers ((M, 3) camera frame) moved to
    the world by its pose and projected onto the world table plane, at refine_table_voxel_m.
    Returns (K, 3)."""
    pts = [transform_points(T, p) for p, T in zip(table_pts_c, poses) if T is not None and len(p)]
    if not pts:
        return np.zeros((0, 3))
    pts = np.vstack(pts)
    pts -= (pts @ table_w[:3] + table_w[3])[:, None] * table_w[:3]
    return _voxel(pts, cfg.refine_table_voxel_m)


def _voxel(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    return np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel_m).points)


def facing_camera(target: o3d.geometry.PointCloud, eye_w: np.ndarray) -> o3d.geometry.PointCloud:
    """The points of ``target`` (world frame, with outward normals) whose normal faces the camera
    centre ``eye_w`` (3,): n . (eye - p) > 0. A frame cannot see the others, but within the ICP
    distance it would match them: the back face of a thin part (the synthetic laptop lids are 5-9 mm
    thick) lies within the correspondence distance behind the front face the frame sees. The table
    plane's normal faces the cameras, so the table stays."""
    pts, nrm = np.asarray(target.points), np.asarray(target.normals)
    keep = ((eye_w - pts) * nrm).sum(1) > 0
    out = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[keep]))
    out.normals = o3d.utility.Vector3dVector(nrm[keep])
    return out


def refine_tukey_k_m(cfg: ReconConfig) -> float:
    return cfg.tukey_k_m if cfg.refine_tukey_k_m is None else cfg.refine_tukey_k_m


def refine_source(cloud: TrackingCloud, cfg: ReconConfig) -> tuple[np.ndarray, int]:
    """A frame's source points for the refinement and the pose check (camera frame): its coarse
    tracking cloud, then its table inliers at refine_table_voxel_m when refine_table. Returns
    ((N, 3), the number of object points, which come first)."""
    src_pts = np.asarray(cloud.coarse.points)
    n_obj = len(src_pts)
    if cfg.refine_table and len(cloud.table_pts):
        src_pts = np.vstack([src_pts, _voxel(cloud.table_pts, cfg.refine_table_voxel_m)])
    return src_pts, n_obj


def refine_frame(cloud: TrackingCloud, target: o3d.geometry.PointCloud, T_wc: np.ndarray,
                 cfg: ReconConfig) -> tuple[np.ndarray, float, bool]:
    """One frame registered to the target (world frame, with normals: the model surface, and the
    world table plane when refine_table) from ``T_wc``. The source is the frame's coarse tracking
    cloud (camera frame), with its table inliers (at refine_table_voxel_m) when refine_table. One point-to-plane ICP stage
    (Tukey loss) at refine_max_dist_m, then the degeneracy check of tracking with ``T_wc`` as the
    prior (weak directions keep the current pose); the check's Hessian counts only the object's
    points (the table's many points would make the object's weak directions look weaker still).
    Returns (T_wc refined, fitness, accepted); a result with fitness <= min_fitness or a step beyond
    max_step_m / max_step_deg is not accepted and ``T_wc`` is returned unchanged."""
    k_m = refine_tukey_k_m(cfg)
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=k_m))
    src_pts, n_obj = refine_source(cloud, cfg)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_pts))
    res = reg.registration_icp(src, target, cfg.refine_max_dist_m, T_wc, est,
                               reg.ICPConvergenceCriteria(1e-6, 1e-6, cfg.refine_iterations))
    corr = np.asarray(res.correspondence_set)
    corr = corr[corr[:, 0] < n_obj] if len(corr) else corr
    if len(corr) < 6 or res.fitness <= cfg.min_fitness:
        return T_wc, float(res.fitness), False
    T = rigid(np.asarray(res.transformation))
    p = src_pts[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    H, c, L = point_to_plane_hessian(p, np.asarray(target.points)[corr[:, 1]],
                                     np.asarray(target.normals)[corr[:, 1]], k_m)
    T, _, _ = constrain_weak_directions(T, T_wc, H, c, L, cfg.degeneracy_ratio)
    T = rigid(T)
    step_m, step_deg = _step(T_wc, T)
    if step_m > cfg.max_step_m or step_deg > cfg.max_step_deg:
        return T_wc, float(res.fitness), False
    return T, float(res.fitness), True


def refine_target(clouds: list, poses: list, surface: o3d.geometry.PointCloud,
                  cfg: ReconConfig) -> o3d.geometry.PointCloud | None:
    """The refinement's target (world frame, with normals), built once per session from the poses
    (4x4 T_wc or None) and TrackingClouds (or None) the model was fused with: the model surface
    without the table (``model_target``), plus the world table plane's points when refine_table.
    None when the model has fewer than min_points points."""
    table_w = world_table_plane([None if c is None else c.plane for c in clouds], poses)
    model = model_target(surface, table_w, cfg)
    if len(model.points) < cfg.min_points:
        return None
    if not (cfg.refine_table and table_w is not None):
        return model
    table = table_target([np.zeros((0, 3)) if c is None else c.table_pts for c in clouds], poses, table_w, cfg)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([np.asarray(model.points), table])))
    target.normals = o3d.utility.Vector3dVector(np.vstack([np.asarray(model.normals),
                                                           np.tile(table_w[:3], (len(table), 1))]))
    return target


def refine_poses_to(poses: list, clouds: list, target: o3d.geometry.PointCloud,
                    cfg: ReconConfig) -> tuple[list, list]:
    """Every pose (4x4 T_wc or None) with its TrackingCloud (or None) refined against ``target``
    (``refine_target``); with refine_cull_backfaces each frame sees only the target points facing
    its camera. Returns (refined poses, per frame the translation correction in metres, None for a
    frame without pose or whose refinement was not accepted)."""
    out, moved = [], []
    for T, cloud in zip(poses, clouds):
        if T is None or cloud is None:
            out.append(T)
            moved.append(None)
            continue
        tgt = facing_camera(target, T[:3, 3]) if cfg.refine_cull_backfaces else target
        T2, _, ok = refine_frame(cloud, tgt, T, cfg)
        out.append(T2)
        moved.append(float(np.linalg.norm(T2[:3, 3] - T[:3, 3])) if ok else None)
    return out, moved


def refine_poses(poses: list, clouds: list, surface: o3d.geometry.PointCloud,
                 cfg: ReconConfig) -> tuple[list, list]:
    """Frame-to-model refinement of every pose (4x4 T_wc or None) with its TrackingCloud (or None)
    against ``surface``, the fused model's points with normals (world frame): ``refine_target``
    then ``refine_poses_to``. The poses stay in the model's world (the caller moves the world back
    onto the first camera, mesh included). Returns (refined poses, per frame the translation
    correction in metres, None for a frame without pose or whose refinement was not accepted)."""
    target = refine_target(clouds, poses, surface, cfg)
    if target is None:
        return list(poses), [None] * len(poses)
    return refine_poses_to(poses, clouds, target, cfg)
