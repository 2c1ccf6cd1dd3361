"""Register a reference mesh to observed points: FPFH + RANSAC, a yaw search about the table normal,
multi-stage point-to-plane ICP, closed-form alignment from picks, and the quality that flags a bad fit.

ICP always moves the *observed* points (source) onto the *reference* points (target), because the
reference carries exact normals from its mesh; the result ``T_ref_obs`` is inverted where needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.errors import ToolkitError
from core.se3 import geodesic_angle_deg, inv_T, kabsch, make_T, rot_axis_angle, transform_points


@dataclass
class RefPoints:
    """Points sampled on a mesh in its own frame: (N, 3) points and (N, 3) unit normals."""
    pts: np.ndarray
    normals: np.ndarray


def sample_mesh(mesh, n_points: int, seed: int = 0) -> RefPoints:
    """Area-uniform samples of a trimesh mesh with their face normals."""
    import trimesh

    if len(mesh.faces) == 0:
        raise ToolkitError("the mesh has no faces: cannot sample points on it")
    pts, face_idx = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    return RefPoints(np.asarray(pts, np.float64), np.asarray(mesh.face_normals[face_idx], np.float64))


def _pcd(pts, normals=None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc


def _with_normals(pc, radius_m: float):
    import open3d as o3d

    if not pc.has_normals():
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
    return pc


def fpfh_ransac(obs_pts: np.ndarray, ref: RefPoints, voxel_m: float, max_iterations: int = 100000,
                confidence: float = 0.999, seed: int = 0) -> np.ndarray:
    """Global registration at ``voxel_m``: returns ``T_ref_obs`` (4x4) from FPFH matches + RANSAC."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    src = _with_normals(_pcd(obs_pts).voxel_down_sample(voxel_m), 2 * voxel_m)
    dst = _pcd(ref.pts, ref.normals).voxel_down_sample(voxel_m)
    if len(src.points) < 10 or len(dst.points) < 10:
        raise ToolkitError(f"too few points at {voxel_m} m for global registration "
                           f"({len(src.points)} observed, {len(dst.points)} reference)")
    feat = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100)
    f_src = reg.compute_fpfh_feature(src, feat)
    f_dst = reg.compute_fpfh_feature(dst, feat)
    dist = 1.5 * voxel_m
    res = reg.registration_ransac_based_on_feature_matching(
        src, dst, f_src, f_dst, False, dist, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(max_iterations, confidence))
    return np.asarray(res.transformation, np.float64)


def icp_point_to_plane(obs_pts: np.ndarray, ref: RefPoints, T_ref_obs: np.ndarray, voxels_m,
                       max_dist_m, iterations, downsample_obs: bool = True) -> np.ndarray:
    """Multi-stage point-to-plane ICP (coarse to fine), ``T_ref_obs`` in and out.
    ``downsample_obs=False`` keeps every observed point (the reference is still downsampled per
    stage): points seen by several frames then weigh as many times as they were seen."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(T_ref_obs, np.float64).copy()
    full_src, full_dst = _pcd(obs_pts), _pcd(ref.pts, ref.normals)
    for voxel, dist, iters in zip(voxels_m, max_dist_m, iterations):
        src = full_src.voxel_down_sample(voxel) if voxel > 0 and downsample_obs else full_src
        dst = full_dst.voxel_down_sample(voxel) if voxel > 0 else full_dst
        if len(src.points) < 6:
            continue
        res = reg.registration_icp(src, dst, dist, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(1e-7, 1e-7, int(iters)))
        if len(res.correspondence_set) >= 6:
            T = np.asarray(res.transformation, np.float64)
    return T


class SurfaceDistance:
    """Unsigned distance from points (in the mesh's frame) to a trimesh mesh, exact (Open3D).
    Keeps the mesh's (V, 3) vertices and (F, 3) face normals for the plausibility checks."""

    def __init__(self, mesh):
        import open3d as o3d

        self.vertices = np.asarray(mesh.vertices, np.float64)
        self.face_normals = np.asarray(mesh.face_normals, np.float64)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))

    def __call__(self, pts: np.ndarray) -> np.ndarray:
        import open3d as o3d

        q = o3d.core.Tensor(np.asarray(pts, np.float32))
        return self._scene.compute_distance(q).numpy().astype(np.float64)

    def closest(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N,) distances, (N, 3) closest surface points and (N,) their face indices."""
        import open3d as o3d

        pts = np.asarray(pts, np.float64)
        r = self._scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        cp = r["points"].numpy().astype(np.float64)
        return np.linalg.norm(cp - pts, axis=1), cp, r["primitive_ids"].numpy().astype(np.int64)


@dataclass
class FitQuality:
    fitness: float          # fraction of observed points within inlier_dist_m of the posed mesh
    inlier_rmse_m: float    # RMS distance of those inliers
    median_dist_m: float    # median distance of all observed points
    n_points: int

    def to_dict(self) -> dict:
        return {"fitness": self.fitness, "inlier_rmse_m": self.inlier_rmse_m,
                "median_dist_m": self.median_dist_m, "n_points": self.n_points}


def fit_quality(dist: SurfaceDistance, obs_pts: np.ndarray, T_ref_obs: np.ndarray, inlier_dist_m: float) -> FitQuality:
    d = dist(transform_points(T_ref_obs, obs_pts))
    inl = d <= inlier_dist_m
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    return FitQuality(float(inl.mean()) if len(d) else 0.0, rmse, float(np.median(d)) if len(d) else float("inf"), len(d))


def align_up(R_wo: np.ndarray, up_w: np.ndarray) -> np.ndarray:
    """The smallest rotation of ``R_wo`` that makes the object's z axis point along ``up_w``."""
    z = R_wo[:, 2]
    axis = np.cross(z, up_w)
    s, c = np.linalg.norm(axis), float(np.clip(z @ up_w, -1.0, 1.0))
    if s < 1e-9:
        return R_wo if c > 0 else rot_axis_angle(R_wo[:, 0], np.pi) @ R_wo
    return rot_axis_angle(axis, np.arctan2(s, c)) @ R_wo


@dataclass
class Hypothesis:
    T_wo: np.ndarray
    quality: FitQuality
    yaw_deg: float | None = None
    source: str = ""


@dataclass
class RegistrationResult:
    T_wo: np.ndarray
    quality: FitQuality
    method: str
    suspect: bool
    reasons: list = field(default_factory=list)
    runner_up: Hypothesis | None = None
    details: dict = field(default_factory=dict)


def _suspicion(q: FitQuality, cfg) -> list[str]:
    reasons = []
    if q.fitness < cfg.min_fitness:
        reasons.append(f"low fitness {q.fitness:.2f} < {cfg.min_fitness} (fraction of object points "
                       f"within {cfg.inlier_dist_m * 1000:.0f} mm of the reference)")
    if q.inlier_rmse_m > cfg.max_rmse_m:
        reasons.append(f"high inlier RMSE {q.inlier_rmse_m * 1000:.1f} mm > {cfg.max_rmse_m * 1000:.1f} mm")
    return reasons


def table_gap_m(dist: SurfaceDistance, T_wo: np.ndarray, plane_w: np.ndarray) -> float:
    """Height (m) of the posed reference's lowest vertex above the table plane [n, d] (n up);
    negative: it sinks into the table. An object standing on the table touches it: ~0."""
    v_w = transform_points(T_wo, dist.vertices)
    return float(np.min(v_w @ plane_w[:3] + plane_w[3]))


def back_face_fraction(dist: SurfaceDistance, obs_pts_w: np.ndarray, T_wo: np.ndarray, cam_centres_w: np.ndarray,
                       inlier_dist_m: float, max_cams: int = 30) -> float:
    """Fraction of the inlier object points (within ``inlier_dist_m``) whose closest reference face
    faces away from every camera (M, 3): a surface no camera saw cannot have produced them. A slab
    whose seen top is matched to its hidden bottom (point-to-plane ICP ignores the normals' sign)
    has many; a correct pose only the few at thin walls and edges."""
    d, cp_o, fid = dist.closest(transform_points(inv_T(T_wo), obs_pts_w))
    inl = d <= inlier_dist_m
    if not inl.any():
        return 0.0
    cams = np.asarray(cam_centres_w, np.float64)
    cams_o = transform_points(inv_T(T_wo), cams[::max(1, len(cams) // max_cams)])
    cp, n = cp_o[inl], dist.face_normals[fid[inl]]
    seen = np.zeros(len(cp), bool)
    for c in cams_o:  # a face is seen when some camera is in front of it
        seen |= np.einsum("ij,ij->i", c - cp, n) > 0
    return float(np.mean(~seen))


def _plausibility(dist: SurfaceDistance, obs_pts_w, T_wo, plane_w, cam_centres_w, cfg) -> tuple[list[str], dict]:
    """Physical checks of a pose that fits well: it stands on the table, and the points it matches
    lie on faces the cameras could see. Returns (reasons, measured values)."""
    reasons, vals = [], {"table_gap_m": table_gap_m(dist, T_wo, plane_w)}
    gap = vals["table_gap_m"]
    if abs(gap) > cfg.max_table_gap_m:
        where = f"floats {gap * 1000:.0f} mm above" if gap > 0 else f"sinks {-gap * 1000:.0f} mm into"
        reasons.append(f"off the table: the posed reference {where} the table plane (limit "
                       f"{cfg.max_table_gap_m * 1000:.0f} mm); it may have slid along a weakly constrained "
                       "direction (e.g. a slab's seen top matched to its hidden bottom)")
    if cam_centres_w is not None and len(cam_centres_w):
        vals["back_face_fraction"] = back_face_fraction(dist, obs_pts_w, T_wo, cam_centres_w, cfg.inlier_dist_m)
        if vals["back_face_fraction"] > cfg.max_back_face_fraction:
            reasons.append(f"back faces: {vals['back_face_fraction']:.0%} of the matched points lie on reference "
                           f"faces no camera faces (limit {cfg.max_back_face_fraction:.0%}): a surface matched "
                           "to the wrong side of the object")
    return reasons, vals


def reseat_on_table(obs_pts_w: np.ndarray, ref: RefPoints, dist: SurfaceDistance, T_wo: np.ndarray,
                    plane_w: np.ndarray, cfg) -> tuple[np.ndarray, FitQuality]:
    """Drop a pose that floats above (or sinks into) the table onto it, along the table normal, and
    refine it by the multi-stage ICP again: a slab's top and bottom are parallel, so ICP can settle
    with the seen top on the hidden bottom; started on the table it finds the top. (T_wo, quality)."""
    T0 = make_T(t=-table_gap_m(dist, T_wo, plane_w) * np.asarray(plane_w[:3], np.float64)) @ T_wo
    T_ow = icp_point_to_plane(obs_pts_w, ref, inv_T(T0), cfg.icp_voxels_m, cfg.icp_max_dist_m, cfg.icp_iterations)
    return inv_T(T_ow), fit_quality(dist, obs_pts_w, T_ow, cfg.inlier_dist_m)


def register_automatic(obs_pts_w: np.ndarray, plane_w: np.ndarray, ref: RefPoints, dist: SurfaceDistance,
                       cfg, cam_centres_w: np.ndarray | None = None) -> RegistrationResult:
    """FPFH + RANSAC, then a yaw search about the table normal (upright hypotheses standing on the
    table, each refined by coarse ICP), then multi-stage ICP on the best; ``T_wo`` out.
    A winner off the table is re-seated on it and refined again; it is kept when it then passes the
    plausibility checks and fits within ``ambiguity_margin`` of the original.

    ``obs_pts_w`` (N, 3) object points in the world, ``plane_w`` [n, d] with n up,
    ``cam_centres_w`` (M, 3) the cameras' centres (for the back-face check; None skips it)."""
    up, d = plane_w[:3], plane_w[3]
    T_ow_f = fpfh_ransac(obs_pts_w, ref, cfg.fpfh_voxel_m, cfg.ransac_max_iterations, cfg.ransac_confidence, cfg.seed)
    R0 = align_up(inv_T(T_ow_f)[:3, :3], up)
    c_obs, c_ref = obs_pts_w.mean(0), ref.pts.mean(0)
    coarse = dict(voxels_m=cfg.icp_voxels_m[:1], max_dist_m=cfg.icp_max_dist_m[:1], iterations=cfg.icp_iterations[:1])
    hyps = []
    for yaw in np.arange(0.0, 360.0, cfg.yaw_step_deg):
        R = rot_axis_angle(up, np.radians(yaw)) @ R0
        t = c_obs - R @ c_ref
        t -= (up @ t + d) * up  # the object frame's origin sits on the table (footprint centre)
        T_ow = icp_point_to_plane(obs_pts_w, ref, inv_T(make_T(R, t)), **coarse)
        hyps.append(Hypothesis(inv_T(T_ow), fit_quality(dist, obs_pts_w, T_ow, cfg.icp_max_dist_m[0] / 2), float(yaw), "yaw"))
    T_ow = icp_point_to_plane(obs_pts_w, ref, T_ow_f, **coarse)
    hyps.append(Hypothesis(inv_T(T_ow), fit_quality(dist, obs_pts_w, T_ow, cfg.icp_max_dist_m[0] / 2), None, "fpfh"))
    hyps.sort(key=lambda h: (-h.quality.fitness, h.quality.inlier_rmse_m))
    best = hyps[0]
    rival = next((h for h in hyps[1:] if geodesic_angle_deg(h.T_wo[:3, :3], best.T_wo[:3, :3]) > cfg.ambiguity_min_deg), None)
    finals = []
    for h in [best] + ([rival] if rival else []):
        T_ow = icp_point_to_plane(obs_pts_w, ref, inv_T(h.T_wo), cfg.icp_voxels_m, cfg.icp_max_dist_m, cfg.icp_iterations)
        finals.append(Hypothesis(inv_T(T_ow), fit_quality(dist, obs_pts_w, T_ow, cfg.inlier_dist_m), h.yaw_deg, h.source))
    finals.sort(key=lambda h: (-h.quality.fitness, h.quality.inlier_rmse_m))
    win = finals[0]
    plaus, vals = _plausibility(dist, obs_pts_w, win.T_wo, plane_w, cam_centres_w, cfg)
    reseat = None
    if cfg.reseat_on_table and abs(vals["table_gap_m"]) > cfg.max_table_gap_m:
        T2, q2 = reseat_on_table(obs_pts_w, ref, dist, win.T_wo, plane_w, cfg)
        p2, v2 = _plausibility(dist, obs_pts_w, T2, plane_w, cam_centres_w, cfg)
        kept = not p2 and q2.fitness >= win.quality.fitness - cfg.ambiguity_margin
        reseat = {"table_gap_before_m": vals["table_gap_m"], "fitness_before": win.quality.fitness,
                  "T_wo_before": win.T_wo, "fitness_after": q2.fitness, **{f"{k}_after": x for k, x in v2.items()},
                  "kept": bool(kept)}
        if kept:
            win, plaus, vals = Hypothesis(T2, q2, win.yaw_deg, win.source + "+reseat"), p2, v2
        else:
            plaus.append(f"re-seated on the table it does not settle (fitness {q2.fitness:.3f} vs "
                         f"{win.quality.fitness:.3f}{'; ' + p2[0].split(':')[0] if p2 else ''})")
    reasons = _suspicion(win.quality, cfg) + plaus
    runner = finals[1] if len(finals) > 1 else None
    if runner is not None and runner.quality.fitness >= win.quality.fitness - cfg.ambiguity_margin \
            and geodesic_angle_deg(runner.T_wo[:3, :3], win.T_wo[:3, :3]) > cfg.ambiguity_min_deg:
        ang = geodesic_angle_deg(runner.T_wo[:3, :3], win.T_wo[:3, :3])
        reasons.append(f"ambiguous: a pose rotated {ang:.0f} deg fits almost as well (fitness "
                       f"{runner.quality.fitness:.3f} vs {win.quality.fitness:.3f})")
    details = {"fpfh_T_wo": inv_T(T_ow_f), "winner_source": win.source, "winner_yaw_deg": win.yaw_deg,
               "hypotheses": len(hyps), **vals, "reseat": reseat}
    return RegistrationResult(win.T_wo, win.quality, "fpfh_ransac+yaw_search+icp", bool(reasons), reasons, runner, details)


def check_pick_geometry(pts: np.ndarray, min_spread_m: float, what: str) -> None:
    """Raise unless (N, 3) picks are >= 3 and not collinear (spread off their best line)."""
    pts = np.asarray(pts, np.float64)
    if len(pts) < 3:
        raise ToolkitError(f"{what}: {len(pts)} point pair(s); at least 3 are needed for a rigid alignment")
    s = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
    spread = s[1] / np.sqrt(len(pts))  # RMS distance from the best-fit line
    if spread < min_spread_m:
        raise ToolkitError(f"{what}: the points are (nearly) collinear (spread {spread * 1000:.1f} mm off "
                           f"their line, need {min_spread_m * 1000:.0f} mm); pick points not on one line")


def picks_pose(ref_pts_o: np.ndarray, scene_pts_w: np.ndarray, min_spread_m: float, what: str = "picks",
               sides: tuple[str, str] = ("reference side", "scene side")) -> np.ndarray:
    """``T_wo`` (4, 4) from picked (N, 3) pairs, reference (o) and scene (w), metres: Kabsch (SVD, no
    scale, no reflection) after checking each side is usable (``check_pick_geometry``; an error names
    ``what`` and the side)."""
    check_pick_geometry(ref_pts_o, min_spread_m, f"{what} ({sides[0]})")
    check_pick_geometry(scene_pts_w, min_spread_m, f"{what} ({sides[1]})")
    return kabsch(ref_pts_o, scene_pts_w)


def register_from_picks(ref_pts_o: np.ndarray, scene_pts_w: np.ndarray, obs_pts_w: np.ndarray | None,
                        ref: RefPoints, dist: SurfaceDistance, cfg, frame_weighted: bool = False) -> RegistrationResult:
    """Kabsch (SVD, no scale, no reflection) on the picked pairs, then multi-stage point-to-plane ICP
    of the observed object points (if given) onto the reference. ``frame_weighted``: ``obs_pts_w`` are
    every frame's points (localize.frame_weighted_points), used without downsampling so that each
    frame's view counts."""
    T_wo0 = picks_pose(ref_pts_o, scene_pts_w, cfg.pick_min_spread_m)
    pick_res = np.linalg.norm(transform_points(T_wo0, ref_pts_o) - scene_pts_w, axis=1)
    reasons = []
    if pick_res.max() > cfg.pick_max_residual_m:
        reasons.append(f"picks disagree: pair {int(pick_res.argmax())} is {pick_res.max() * 1000:.0f} mm off "
                       "after the alignment (a wrong or swapped pick?)")
    details = {"picks_T_wo": T_wo0, "pick_residuals_m": pick_res.tolist()}
    if obs_pts_w is None or len(obs_pts_w) < 10:
        q = FitQuality(float("nan"), float("nan"), float("nan"), 0)
        return RegistrationResult(T_wo0, q, "picks_svd", bool(reasons), reasons, None, details)
    T_ow = icp_point_to_plane(obs_pts_w, ref, inv_T(T_wo0), cfg.icp_voxels_m, cfg.icp_max_dist_m, cfg.icp_iterations,
                              downsample_obs=not frame_weighted)
    q = fit_quality(dist, obs_pts_w, T_ow, cfg.inlier_dist_m)
    reasons = _suspicion(q, cfg) + reasons
    return RegistrationResult(inv_T(T_ow), q, "picks_svd+icp", bool(reasons), reasons, None, details)
