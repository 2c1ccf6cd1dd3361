"""Loop closure over keyframes: find revisits, register them, optimise the pose graph (Open3D)."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from core.se3 import inv_T, rotation_angle_rad

from .config import ReconConfig
from .odometry import Keyframe, register

reg = o3d.pipelines.registration


def loop_candidates(T_wk: list[np.ndarray], cfg: ReconConfig) -> list[tuple[int, int]]:
    """Keyframe pairs (i, j), j - i >= loop_min_gap, whose camera centres are within loop_max_dist_m
    and whose optical axes differ by less than loop_max_angle_deg (by the current estimates).
    Per keyframe j at most two: the oldest such i (the longest loop) and the nearest one."""
    pos = np.array([T[:3, 3] for T in T_wk])
    axis = np.array([T[:3, 2] for T in T_wk])
    cos_max = np.cos(np.radians(cfg.loop_max_angle_deg))
    out = []
    for j in range(len(T_wk)):
        ok = [i for i in range(j - cfg.loop_min_gap + 1)
              if np.linalg.norm(pos[i] - pos[j]) < cfg.loop_max_dist_m and axis[i] @ axis[j] > cos_max]
        if ok:
            nearest = min(ok, key=lambda i: np.linalg.norm(pos[i] - pos[j]))
            out += [(i, j) for i in sorted({ok[0], nearest})]
    return out


def _information(kf_s: Keyframe, kf_t: Keyframe, T_ts: np.ndarray, cfg: ReconConfig) -> np.ndarray:
    return reg.get_information_matrix_from_point_clouds(kf_s.cloud.fine, kf_t.cloud.fine,
                                                        cfg.icp_max_dist_m[-1], T_ts)


def optimise_keyframes(keyframes: list[Keyframe], cfg: ReconConfig) -> tuple[list[np.ndarray], list[dict]]:
    """Pose-graph optimisation of keyframe poses T_wk (keyframe 0 fixed).

    Odometry edges come from tracking (each keyframe against the one it was registered to), loop
    edges from ICP between candidate pairs that pass loop_min_fitness and the degeneracy check.
    Returns (optimised T_wk per keyframe, accepted loop edges as dicts)."""
    T_wk = [kf.T_wc for kf in keyframes]
    graph = reg.PoseGraph()
    for T in T_wk:
        graph.nodes.append(reg.PoseGraphNode(T.copy()))
    for k, kf in enumerate(keyframes):
        if kf.ref is not None:  # edge source k -> target ref, transformation T_ref_k
            graph.edges.append(reg.PoseGraphEdge(k, kf.ref, kf.T_ref_kf,
                                                 _information(kf, keyframes[kf.ref], kf.T_ref_kf, cfg), uncertain=False))
    loops = []
    for i, j in loop_candidates(T_wk, cfg):
        T_init = inv_T(T_wk[i]) @ T_wk[j]  # keyframe j -> keyframe i by the tracked poses
        r = register(keyframes[j].cloud, keyframes[i].cloud, T_init, None, cfg)
        if r.fitness < cfg.loop_min_fitness or r.inlier_rmse_m > cfg.max_inlier_rmse_m or r.eig_ratio < cfg.loop_min_eig_ratio:
            continue
        D = inv_T(T_init) @ r.T_ts
        graph.edges.append(reg.PoseGraphEdge(j, i, r.T_ts, _information(keyframes[j], keyframes[i], r.T_ts, cfg),
                                             uncertain=True))
        loops.append({"keyframes": [i, j], "frames": [keyframes[i].frame, keyframes[j].frame],
                      "fitness": r.fitness, "correction_m": float(np.linalg.norm(D[:3, 3])),
                      "correction_deg": float(np.degrees(rotation_angle_rad(D[:3, :3])))})
    if not loops:
        return T_wk, loops
    option = reg.GlobalOptimizationOption(max_correspondence_distance=cfg.icp_max_dist_m[-1],
                                          edge_prune_threshold=0.25, preference_loop_closure=1.0,
                                          reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    return [np.asarray(n.pose).copy() for n in graph.nodes], loops
