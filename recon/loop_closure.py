"""Loop closure over keyframes: find revisits, register them, optimise the pose graph (Open3D)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from core.se3 import inv_T, rotation_angle_rad

from .config import ReconConfig
from .odometry import Keyframe, hessian_eig_ratio, point_to_plane_hessian, register

reg = o3d.pipelines.registration


def loop_candidates(T_wk: list[np.ndarray], cfg: ReconConfig) -> list[tuple[int, int]]:
    """Keyframe pairs (i, j), j - i >= loop_min_gap, whose camera centres are within loop_max_dist_m
    and whose optical axes differ by less than loop_max_angle_deg (by the current estimates).
    Per keyframe j at most two: the oldest such i (the longest loop) and the nearest one. The pairs
    within reach come from a KD-tree over the camera centres (all pairs were tested before: O(K^2),
    ~1 s at 1000 keyframes), so the cost grows with the pairs that are near, not with K^2."""
    if len(T_wk) == 0:
        return []
    pos = np.array([T[:3, 3] for T in T_wk])
    axis = np.array([T[:3, 2] for T in T_wk])
    cos_max = np.cos(np.radians(cfg.loop_max_angle_deg))
    near = cKDTree(pos).query_ball_point(pos, cfg.loop_max_dist_m)  # within the distance, inclusive
    out = []
    for j in range(len(T_wk)):
        i = np.sort(np.asarray(near[j], dtype=np.int64))
        i = i[i <= j - cfg.loop_min_gap]
        d = np.linalg.norm(pos[i] - pos[j], axis=1)
        keep = (d < cfg.loop_max_dist_m) & (axis[i] @ axis[j] > cos_max)
        i, d = i[keep], d[keep]
        if len(i):
            nearest = int(i[np.argmin(d)])  # the first of equal distances, as min() took
            out += [(a, j) for a in sorted({int(i[0]), nearest})]
    return out


def register_skip(src: Keyframe, tgt: Keyframe, T_init: np.ndarray, cfg: ReconConfig):
    """Cheap ICP for a skip edge (keyframe k + d -> k): one point-to-plane stage of skip_iterations on
    the coarse clouds at the fine distance (the tracked chain starts it within millimetres).
    Returns (T_ts, fitness, inlier RMSE, eigenvalue ratio of the point-to-plane Hessian)."""
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=cfg.tukey_k_m))
    tgt.cloud.ensure_normals()
    s_pc, t_pc = src.cloud.coarse, tgt.cloud.coarse
    res = reg.registration_icp(s_pc, t_pc, cfg.icp_max_dist_m[-1], T_init, est,
                               reg.ICPConvergenceCriteria(1e-6, 1e-6, cfg.skip_iterations))
    T, corr = np.asarray(res.transformation), np.asarray(res.correspondence_set)
    if len(corr) < 6:
        return T, float(res.fitness), float(res.inlier_rmse), 0.0
    p = np.asarray(s_pc.points)[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    H, _, _ = point_to_plane_hessian(p, np.asarray(t_pc.points)[corr[:, 1]], np.asarray(t_pc.normals)[corr[:, 1]],
                                     cfg.tukey_k_m)
    return T, float(res.fitness), float(res.inlier_rmse), hessian_eig_ratio(H)


def point_to_plane_information(src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, max_dist_m: float,
                               T_ts: np.ndarray) -> np.ndarray:
    """6x6 information matrix of a pose-graph edge (Open3D's order: rotation, then translation, in the
    target frame about its origin) from the point-to-plane residuals of the registration: sum of
    J^T J with J = [p x n, n] over source points ``T_ts`` moves within ``max_dist_m`` of their
    nearest target point p (normal n; ``tgt`` needs normals). Open3D's
    ``get_information_matrix_from_point_clouds`` uses point-to-point rows instead, which also count
    the directions a flat or symmetric view does not constrain (ICP slides along them)."""
    p = np.asarray(src.points) @ T_ts[:3, :3].T + T_ts[:3, 3]
    q, n = np.asarray(tgt.points), np.asarray(tgt.normals)
    d, idx = cKDTree(q).query(p, distance_upper_bound=max_dist_m)
    ok = np.isfinite(d)
    J = np.hstack([np.cross(q[idx[ok]], n[idx[ok]]), n[idx[ok]]])
    return J.T @ J


def _information(src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, T_ts: np.ndarray,
                 cfg: ReconConfig) -> np.ndarray:
    if cfg.information_point_to_plane:
        return point_to_plane_information(src, tgt, cfg.icp_max_dist_m[-1], T_ts)
    return reg.get_information_matrix_from_point_clouds(src, tgt, cfg.icp_max_dist_m[-1], T_ts)


def optimise_keyframes(keyframes: list[Keyframe], cfg: ReconConfig) -> tuple[list[np.ndarray], list[dict]]:
    """Pose-graph optimisation of keyframe poses T_wk (keyframe 0 fixed).

    Odometry edges come from tracking (each keyframe against the one it was registered to), loop
    edges from ICP between candidate pairs that pass loop_min_fitness and the degeneracy check, skip
    edges (keyframe k + d -> k for d in skip_edges, ``register_skip``) from the same checks.
    Returns (optimised T_wk per keyframe, accepted loop edges as dicts)."""
    T_wk = [kf.T_wc for kf in keyframes]
    graph = reg.PoseGraph()
    for T in T_wk:
        graph.nodes.append(reg.PoseGraphNode(T.copy()))
    for k, kf in enumerate(keyframes):
        if kf.ref is not None:  # edge source k -> target ref, transformation T_ref_k
            info = _information(kf.cloud.fine, keyframes[kf.ref].cloud.ensure_normals().fine, kf.T_ref_kf, cfg)
            graph.edges.append(reg.PoseGraphEdge(k, kf.ref, kf.T_ref_kf, info, uncertain=False))
    loops = []
    for i, j in loop_candidates(T_wk, cfg):
        T_init = inv_T(T_wk[i]) @ T_wk[j]  # keyframe j -> keyframe i by the tracked poses
        r = register(keyframes[j].cloud, keyframes[i].cloud, T_init, None, cfg)
        if r.fitness < cfg.loop_min_fitness or r.inlier_rmse_m > cfg.max_inlier_rmse_m or r.eig_ratio < cfg.loop_min_eig_ratio:
            continue
        D = inv_T(T_init) @ r.T_ts
        info = _information(keyframes[j].cloud.fine, keyframes[i].cloud.fine, r.T_ts, cfg)
        graph.edges.append(reg.PoseGraphEdge(j, i, r.T_ts, info, uncertain=True))
        loops.append({"keyframes": [i, j], "frames": [keyframes[i].frame, keyframes[j].frame],
                      "fitness": r.fitness, "correction_m": float(np.linalg.norm(D[:3, 3])),
                      "correction_deg": float(np.degrees(rotation_angle_rad(D[:3, :3])))})
    n_skip = 0
    for d in cfg.skip_edges:  # verified like loop edges; uncertain, so the line process can drop them
        for i in range(len(keyframes) - d):
            j = i + d
            T, fit, rmse, eig = register_skip(keyframes[j], keyframes[i], inv_T(T_wk[i]) @ T_wk[j], cfg)
            if fit < cfg.loop_min_fitness or rmse > cfg.max_inlier_rmse_m or eig < cfg.loop_min_eig_ratio:
                continue
            info = _information(keyframes[j].cloud.coarse, keyframes[i].cloud.coarse, T, cfg)
            graph.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=True))
            n_skip += 1
    if not loops and not n_skip:
        return T_wk, loops
    option = reg.GlobalOptimizationOption(max_correspondence_distance=cfg.icp_max_dist_m[-1],
                                          edge_prune_threshold=0.25, preference_loop_closure=1.0,
                                          reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    return [np.asarray(n.pose).copy() for n in graph.nodes], loops
