"""How well a camera trajectory agrees with the depth it was recorded with: for frame pairs (i, j),
the overlap of frame j's points with frame i's at the trajectory's relative pose, and how far
point-to-plane ICP moves that pose. Needs no truth, so it can judge the truth itself: reference
poses from another tracker (KinectFusion's in 7-Scenes) are not exact, and a target stated against
them cannot be tighter than their own disagreement with the depth (docs/recon.md, In-situ scenes).

Pure: arrays in, arrays out. Frames: ``T_wc`` maps camera points into the trajectory's world
(CONVENTIONS.md); points are in their own camera frame, metres.
"""
from __future__ import annotations

import numpy as np

from core.se3 import inv_T, rotation_angle_rad


def depth_agreement(points_c: list, T_wc: np.ndarray, pairs, inlier_m: float = 0.01,
                    icp_max_dist_m: float = 0.03, normal_radius_m: float = 0.05) -> dict:
    """Agreement of a trajectory with its frames' depth over frame pairs.

    ``points_c``: per frame position, (M, 3) points in that frame's camera (already thinned, e.g.
    to 1 cm voxels). ``T_wc``: (N, 4, 4) poses by frame position. ``pairs``: (K, 2) int positions
    (i, j); frame j is registered onto frame i from ``inv(T_wc[i]) @ T_wc[j]``.

    Returns ``fitness`` (K,): the share of frame j's points within ``inlier_m`` of one of frame i's
    at the trajectory's pose; ``moved_m`` (K,) and ``moved_rad`` (K,): the translation and rotation
    of the correction ICP (point-to-plane, Tukey k = ``inlier_m``, pairs within ``icp_max_dist_m``,
    normals over ``normal_radius_m``, 30 iterations) makes to that pose: near zero where the
    trajectory and the depth agree."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    T_wc = np.asarray(T_wc, dtype=np.float64)
    fitness, moved_m, moved_rad = (np.zeros(len(pairs)) for _ in range(3))
    clouds: dict[int, o3d.geometry.PointCloud] = {}

    def cloud(k: int) -> o3d.geometry.PointCloud:
        if k not in clouds:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_c[k], dtype=np.float64)))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(normal_radius_m, 30))
            clouds[k] = pc
        return clouds[k]

    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=inlier_m))
    for n, (i, j) in enumerate(pairs):
        T0 = inv_T(T_wc[i]) @ T_wc[j]  # T_ci_cj by the trajectory
        fitness[n] = reg.evaluate_registration(cloud(j), cloud(i), inlier_m, T0).fitness
        res = reg.registration_icp(cloud(j), cloud(i), icp_max_dist_m, T0, est,
                                   reg.ICPConvergenceCriteria(1e-6, 1e-6, 30))
        D = inv_T(T0) @ np.asarray(res.transformation)
        moved_m[n], moved_rad[n] = np.linalg.norm(D[:3, 3]), rotation_angle_rad(D[:3, :3])
    return {"fitness": fitness, "moved_m": moved_m, "moved_rad": moved_rad}
