"""Frame-to-keyframe point-to-plane ICP with a degeneracy check, a constant-velocity prior and
re-localisation after a failure.

Each frame is registered to the current keyframe (fewer chained estimates than frame-to-frame,
so less drift); a new keyframe starts when the camera has moved or the overlap has dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from core.se3 import inv_T, make_T, project_to_rotation, rotation_angle_rad
from core.uncertainty import point_to_plane_hessian as weighted_hessian

from .config import ReconConfig
from .preprocess import TrackingCloud, in_crop_box, plane_to_frame

reg = o3d.pipelines.registration


@dataclass
class IcpResult:
    T_ts: np.ndarray  # source camera -> target camera
    fitness: float
    inlier_rmse_m: float
    eig_ratio: float  # smallest / largest eigenvalue of the point-to-plane Hessian (1 = isotropic)
    degenerate: bool  # weak directions were taken from the prior


def fine_tukey_k_m(cfg: ReconConfig) -> float:
    return cfg.tukey_k_m if cfg.tukey_k_fine_m is None else cfg.tukey_k_fine_m


def icp_two_stage(src: TrackingCloud, tgt: TrackingCloud, T_init: np.ndarray,
                  cfg: ReconConfig) -> tuple[reg.RegistrationResult, bool]:
    """Coarse-then-fine point-to-plane ICP with a Tukey kernel (transformation maps source into
    target). Returns (the fine stage's result, True), or (the coarse stage's, False) when that one
    matched at most min_fitness of its points: the fine stage, at half the distance, then fails the
    gate as well (of 95 such registrations of a lost stretch none reached 0.2 there, best 0.18),
    and a failing registration is the slowest kind (no early convergence, searches that find
    nothing: 2.4 s against ~0.1 s for a frame that tracks at 640x480, three quarters of it fine)."""
    tgt.ensure_normals()
    T = np.asarray(T_init, dtype=np.float64)
    res = None
    for stage, ((s, t), dist, iters, k) in enumerate(zip(((src.coarse, tgt.coarse), (src.fine, tgt.fine)),
                                                         cfg.icp_max_dist_m, cfg.icp_iterations,
                                                         (cfg.tukey_k_m, fine_tukey_k_m(cfg)))):
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=k))
        res = reg.registration_icp(s, t, dist, T, est, reg.ICPConvergenceCriteria(1e-6, 1e-6, iters))
        T = np.asarray(res.transformation)
        if stage == 0 and res.fitness <= cfg.min_fitness:
            return res, False
    return res, True


def point_to_plane_hessian(src_pts_t: np.ndarray, tgt_pts: np.ndarray, tgt_normals: np.ndarray,
                           k_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton Hessian of the Tukey-weighted point-to-plane cost over matched pairs (N, 3) each,
    source points already in the target frame: core.uncertainty.point_to_plane_hessian with the
    Tukey biweights of the residuals at ``k_m``. Returns (H (6, 6), centroid (3,), L)."""
    r = ((src_pts_t - tgt_pts) * tgt_normals).sum(1)
    return weighted_hessian(src_pts_t, tgt_pts, tgt_normals, tukey_weights(r, k_m))


def tukey_weights(r_m: np.ndarray, k_m: float) -> np.ndarray:
    """Tukey biweight of residuals (N,) with parameter ``k_m``: (1 - (r/k)^2)^2 inside k, 0 beyond."""
    return np.where(np.abs(r_m) < k_m, (1 - (r_m / k_m) ** 2) ** 2, 0.0)


def hessian_eig_ratio(H: np.ndarray) -> float:
    """Smallest / largest eigenvalue of a 6x6 point-to-plane Hessian (1 = isotropic, 0 = a free direction)."""
    lam = np.linalg.eigvalsh(H)
    return float(max(lam[0], 0.0) / max(lam[-1], 1e-12))


def constrain_weak_directions(T_icp: np.ndarray, T_prior: np.ndarray, H: np.ndarray, c: np.ndarray,
                              L: float, ratio: float) -> tuple[np.ndarray, float, bool]:
    """Pull the ICP solution towards the prior along weakly constrained directions.

    The update D = T_icp @ inv(T_prior) is written as a twist xi about ``c`` in [L*omega, t]
    coordinates. When the smallest eigenvalue of ``H`` is below ``ratio`` times the largest, the prior
    is added as a soft constraint of weight w = ratio * lambda_max: xi' = (H + w I)^-1 H xi, so
    directions with eigenvalue >> w keep ICP's answer and those << w keep the prior's.
    Returns (T, eig_ratio, degenerate)."""
    lam = np.linalg.eigvalsh(H)
    lam_max = max(lam[-1], 1e-12)
    eig_ratio = float(max(lam[0], 0.0) / lam_max)
    if eig_ratio >= ratio:
        return T_icp, eig_ratio, False
    D = T_icp @ inv_T(T_prior)
    omega = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    t_c = D[:3, :3] @ c + D[:3, 3] - c  # translation of the rotation-about-c form
    xi = np.concatenate([omega * L, t_c])
    xi = np.linalg.solve(H + ratio * lam_max * np.eye(6), H @ xi)
    R = Rotation.from_rotvec(xi[:3] / L).as_matrix()
    D2 = make_T(R, c + xi[3:] - R @ c)
    return D2 @ T_prior, eig_ratio, True


def register(src: TrackingCloud, tgt: TrackingCloud, T_init: np.ndarray, T_prior: np.ndarray | None,
             cfg: ReconConfig) -> IcpResult:
    """Two-stage ICP of ``src`` onto ``tgt`` from ``T_init``; weak directions from ``T_prior``
    (source -> target, None: keep ICP's solution)."""
    res, fine = icp_two_stage(src, tgt, T_init, cfg)
    T = rigid(np.asarray(res.transformation))
    corr = np.asarray(res.correspondence_set)
    if len(corr) < 6 or not fine:  # stopped after the coarse stage: failed, no Hessian needed
        return IcpResult(T, float(res.fitness), float(res.inlier_rmse), 0.0, False)
    p = np.asarray(src.fine.points)[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    H, c, L = point_to_plane_hessian(p, np.asarray(tgt.fine.points)[corr[:, 1]],
                                     np.asarray(tgt.fine.normals)[corr[:, 1]], fine_tukey_k_m(cfg))
    if T_prior is None:
        return IcpResult(T, float(res.fitness), float(res.inlier_rmse), hessian_eig_ratio(H), False)
    T2, ratio, degenerate = constrain_weak_directions(T, T_prior, H, c, L, cfg.degeneracy_ratio)
    fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    if degenerate:  # score the constrained pose, not ICP's
        ev = reg.evaluate_registration(src.fine, tgt.fine, cfg.icp_max_dist_m[-1], T2)
        fitness, rmse = float(ev.fitness), float(ev.inlier_rmse)
    return IcpResult(T2, fitness, rmse, ratio, degenerate)


def fpfh_features(cloud: TrackingCloud, cfg: ReconConfig):
    """FPFH features of the coarse cloud (normals computed first), kept on ``cloud``: a keyframe is
    the target of every global registration near it, and its features do not change."""
    if cloud.fpfh is None:
        v = 2 * cfg.track_voxel_m
        cloud.ensure_normals()
        cloud.fpfh = reg.compute_fpfh_feature(cloud.coarse, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
    return cloud.fpfh


def global_register(src: TrackingCloud, tgt: TrackingCloud, cfg: ReconConfig) -> np.ndarray:
    """FPFH + RANSAC on the coarse clouds (no initial guess); returns T_ts (source -> target)."""
    v = 2 * cfg.track_voxel_m
    feats = [fpfh_features(p, cfg) for p in (src, tgt)]
    o3d.utility.random.seed(0)
    res = reg.registration_ransac_based_on_feature_matching(
        src.coarse, tgt.coarse, feats[0], feats[1], True, 3 * v,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(3 * v)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(res.transformation)


def free_space_violation(pts_c: np.ndarray, model_pts_c: np.ndarray, bin_rad: float, tol_m: float) -> float:
    """Share of the model's points that lie in front of the surface the camera sees, of those it
    could see: the camera's points ``pts_c`` (N, 3) and the model's ``model_pts_c`` (M, 3), both in
    the camera frame, metres, are binned by ray direction (x / z, y / z in bins of ``bin_rad``); a
    model point in a bin the camera saw is in front when nearer than the nearest seen depth by more
    than ``tol_m``, consistent when within ``tol_m`` of it (farther: occluded, not counted). A static
    scene seen from the right pose leaves ~1 % in front (noise at depth edges); a frame of another
    object posed onto the map leaves map surface where the camera saw through it (docs/recon.md,
    pipeline step 5). Returns 0 when nothing is comparable."""
    def ray_bins(p: np.ndarray) -> np.ndarray:
        uv = np.floor(p[:, :2] / p[:, 2:3] / bin_rad).astype(np.int64)
        return uv[:, 0] * 2_000_003 + uv[:, 1]

    seen = pts_c[pts_c[:, 2] > 0]
    model = model_pts_c[model_pts_c[:, 2] > 0]
    if len(seen) == 0 or len(model) == 0:
        return 0.0
    bins, inverse = np.unique(ray_bins(seen), return_inverse=True)
    z_seen = np.full(len(bins), np.inf)
    np.minimum.at(z_seen, inverse, seen[:, 2])
    model_bins = ray_bins(model)
    at = np.clip(np.searchsorted(bins, model_bins), 0, len(bins) - 1)
    hit = bins[at] == model_bins
    dz = model[hit, 2] - z_seen[at[hit]]
    front, near = int(np.sum(dz < -tol_m)), int(np.sum(np.abs(dz) <= tol_m))
    return front / (front + near) if front + near else 0.0


def nearest_keyframes(eyes_w: np.ndarray, eye_w: np.ndarray, n: int) -> list[int]:
    """Ids of the ``n`` keyframes whose camera centres (K, 3), world frame, lie nearest ``eye_w``
    (3,), nearest first (equal distances: the newer first). O(K) per call; K stays in the hundreds."""
    if len(eyes_w) == 0 or n <= 0:
        return []
    d = np.linalg.norm(np.asarray(eyes_w) - eye_w, axis=1)
    return [int(k) for k in np.lexsort((-np.arange(len(d)), d))[:n]]


def spread_keyframe(k: int, n: int) -> int:
    """The k-th (k >= 1) of a sequence of keyframe ids in [0, n) spread evenly whatever n
    (golden-ratio steps: consecutive ones land far apart, and n of them leave no gap wider than
    about 3 ids): the targets of the global registrations while tracking stays lost, when the
    prediction no longer says where the camera is."""
    return int((k * 0.6180339887498949) % 1.0 * n)


@dataclass
class Keyframe:
    frame: int  # position in the session's frame list
    T_wc: np.ndarray
    cloud: TrackingCloud
    ref: int | None = None  # keyframe id this one was registered to (pose-graph odometry edge)
    T_ref_kf: np.ndarray | None = None  # its pose in that keyframe's camera frame


@dataclass
class FrameTrack:
    """Tracking result of one frame. ``T_kf_c`` is the pose relative to keyframe ``keyframe``."""
    T_wc: np.ndarray | None
    fitness: float = 0.0
    inlier_rmse_m: float = float("nan")
    eig_ratio: float = float("nan")
    degenerate: bool = False
    relocalised: str | None = None
    dropped_reason: str | None = None
    keyframe: int | None = None
    T_kf_c: np.ndarray | None = None
    is_keyframe: bool = False
    cloud: TrackingCloud | None = None  # for the frame-to-model refinement (recon.refine); without its
    # fine cloud unless a keyframe (TrackingCloud.for_refinement: later passes read only the rest)


def rigid(T: np.ndarray) -> np.ndarray:
    """Re-orthonormalise the rotation block: chained float products drift off SO(3), and the drift
    grows once inverses (inv_T assumes a rotation) feed it back."""
    return make_T(project_to_rotation(T[:3, :3]), T[:3, 3])


def _step(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    D = inv_T(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(rotation_angle_rad(D[:3, :3])))


@dataclass
class Tracker:
    """Tracks frames one after another. State: keyframes and the last two tracked poses."""
    cfg: ReconConfig
    keyframes: list = field(default_factory=list)
    _last: tuple | None = None  # (frame position, T_wc) of the last tracked frame
    _velocity: np.ndarray = field(default_factory=lambda: np.eye(4))  # camera motion per frame
    _plane_w: np.ndarray | None = None  # the table plane in the world, from the last frame that saw it
    _pos: int = 0  # position of the frame being tracked
    _global_at: int | None = None  # position of the last frame that ran global registration
    _failed_at: int | None = None  # position of the last frame whose re-localisation failed
    global_registrations: int = 0  # how many ran (reported; the budget is relocalise_global_every)
    _lost_globals: int = 0  # global registrations since the last tracked frame
    _lost_since: int | None = None  # position of the first frame lost since the last tracked one

    def predict(self, pos: int) -> np.ndarray | None:
        """Constant-velocity prediction of T_wc for frame ``pos`` (None before the first frame)."""
        if self._last is None:
            return None
        last_pos, T_last = self._last
        gap = pos - last_pos
        return rigid(T_last @ np.linalg.matrix_power(self._velocity, gap)) if gap <= 2 else T_last

    def plane_hint(self, pos: int) -> np.ndarray | None:
        """The table plane predicted in frame ``pos``'s camera frame, or None."""
        T = self.predict(pos)
        return None if T is None or self._plane_w is None else plane_to_frame(self._plane_w, inv_T(T))

    def _good(self, r: IcpResult, min_fitness: float | None = None) -> bool:
        return (r.fitness > (self.cfg.min_fitness if min_fitness is None else min_fitness)
                and r.inlier_rmse_m < self.cfg.max_inlier_rmse_m)

    def track(self, pos: int, cloud: TrackingCloud) -> FrameTrack:
        """Track the frame at position ``pos``. A frame that does not become a keyframe keeps only
        what the later passes read of its cloud (``TrackingCloud.for_refinement``)."""
        out = self._track(pos, cloud)
        if out.cloud is not None and not out.is_keyframe:
            out.cloud = out.cloud.for_refinement()
        return out

    def _track(self, pos: int, cloud: TrackingCloud) -> FrameTrack:
        cfg = self.cfg
        self._pos = pos
        if len(cloud) < cfg.min_points:
            return FrameTrack(None, dropped_reason=f"too few points after cropping and plane removal "
                                                   f"({len(cloud)} < min_points {cfg.min_points})")
        if not self.keyframes:  # the first usable frame defines the world frame
            self.keyframes.append(Keyframe(pos, np.eye(4), cloud))
            self._last = (pos, np.eye(4))
            self._plane_w = cloud.plane
            return FrameTrack(np.eye(4), 1.0, 0.0, 1.0, keyframe=0, T_kf_c=np.eye(4), is_keyframe=True, cloud=cloud)
        last_pos, T_last = self._last
        gap = pos - last_pos
        T_prior = self.predict(pos)
        kid = len(self.keyframes) - 1
        kf = self.keyframes[kid]
        T_kc_prior = inv_T(kf.T_wc) @ T_prior
        r = register(cloud, kf.cloud, T_kc_prior, T_kc_prior, cfg)
        step_m, step_deg = _step(T_kc_prior, r.T_ts)
        relocalised, why = None, None
        # after dropped frames the prediction is the last good pose, however long ago: resuming there
        # is a re-localisation and needs its fitness (a frame of another object that fitted 0.28
        # after 21 lost frames was taken, and the rest of the session followed it: ATE 293 mm)
        resume = cfg.relocalise_min_fitness if gap > 1 else None
        failed = (not self._good(r, resume) or step_m > cfg.max_step_m or step_deg > cfg.max_step_deg
                  or (gap > 1 and not self._sees_map(cloud, kid, r.T_ts)))
        if failed and self._lost_since is None:
            self._lost_since = pos
        if failed or r.fitness < cfg.relocalise_min_fitness:  # lost, or a doubtful local minimum
            why = (f"fitness {r.fitness:.2f}, inlier RMSE {r.inlier_rmse_m * 1000:.1f} mm, "
                   f"{step_m * 1000:.0f} mm / {step_deg:.1f} deg from the prediction")
            if not self.relocalise_allowed():
                if failed:
                    return FrameTrack(None, dropped_reason=f"tracking lost ({why}); re-localisation paused "
                                                           f"(relocalise_every: the last failed at frame {self._failed_at})")
                kid2, r2 = None, None
            else:
                kid2, r2 = self._relocalise(cloud, T_prior)
                if r2 is None:
                    self._failed_at = pos
            if r2 is not None and (failed or (r2.fitness > r.fitness + 0.05 and self._near(kid2, r2, T_prior))):
                kid, r, kf = kid2, r2, self.keyframes[kid2]
                relocalised = f"against keyframe {kid} (frame {kf.frame}) after {why}"
            elif failed:
                return FrameTrack(None, dropped_reason=f"tracking lost ({why}); re-localisation failed")
        T_wc = rigid(kf.T_wc @ r.T_ts)
        out = FrameTrack(T_wc, r.fitness, r.inlier_rmse_m, r.eig_ratio, r.degenerate, relocalised,
                         keyframe=kid, T_kf_c=r.T_ts, cloud=cloud)
        self._velocity = inv_T(T_last) @ T_wc if gap == 1 else np.eye(4)
        self._last = (pos, T_wc)
        self._lost_globals, self._lost_since = 0, None
        if cloud.plane is not None:
            self._plane_w = plane_to_frame(cloud.plane, T_wc)
        step_m, step_deg = _step(kf.T_wc, T_wc)
        if (step_m > cfg.keyframe_step_m or step_deg > cfg.keyframe_step_deg or r.fitness < cfg.keyframe_fitness
                or relocalised is not None):
            self.keyframes.append(Keyframe(pos, T_wc, cloud, kid, r.T_ts))
            out.is_keyframe = True
            out.keyframe, out.T_kf_c = len(self.keyframes) - 1, np.eye(4)
        return out

    def _near(self, kid: int, r: IcpResult, T_prior: np.ndarray) -> bool:
        """Whether the pose ``r`` gives against keyframe ``kid`` is within the step limits of the
        prediction. A frame whose tracking only looked doubtful (low fitness, pose near the
        prediction) may switch to a better-fitting re-localisation nearby, not jump: on the flat laptop
        scan with 10 cm keyframes one such switch went 45 cm off and derailed the rest of the scan."""
        step_m, step_deg = _step(inv_T(self.keyframes[kid].T_wc) @ T_prior, r.T_ts)
        return step_m <= self.cfg.max_step_m and step_deg <= self.cfg.max_step_deg

    def _sees_map(self, cloud: TrackingCloud, kid: int, T_kc: np.ndarray) -> bool:
        """The free-space check of a re-localised pose ``T_kc`` (frame -> keyframe ``kid``): at most
        relocalise_max_violation of the keyframe's coarse points that fall in the frame's crop box
        lie in front of what the frame sees (``free_space_violation``; bins of one coarse voxel at
        the frame's median depth, tolerance three coarse voxels, the RANSAC inlier distance)."""
        cfg = self.cfg
        seen = np.asarray(cloud.coarse.points)
        seen = seen[seen[:, 2] > 0]
        if len(seen) == 0:  # nothing in front of the camera to compare with (only in synthetic tests)
            return True
        T_ck = inv_T(T_kc)
        model = np.asarray(self.keyframes[kid].cloud.coarse.points) @ T_ck[:3, :3].T + T_ck[:3, 3]
        box = in_crop_box(*model.T, cfg)
        v = 2 * cfg.track_voxel_m
        violation = free_space_violation(seen, model[box], v / float(np.median(seen[:, 2])), 3 * v)
        return violation <= cfg.relocalise_max_violation

    def _relocalisation_ok(self, cloud: TrackingCloud, kid: int, r: IcpResult) -> bool:
        """Whether ``r`` (frame -> keyframe ``kid``, no prior) is an acceptable re-localisation:
        relocalise_min_fitness, a well-constrained Hessian and the free-space check."""
        return (self._good(r, self.cfg.relocalise_min_fitness) and r.eig_ratio >= self.cfg.degeneracy_ratio
                and self._sees_map(cloud, kid, r.T_ts))

    def relocalise_candidates(self, T_prior: np.ndarray) -> list[int]:
        """The keyframes a failing frame is retried against: the relocalise_keyframes whose cameras
        are nearest the predicted camera centre (``nearest_keyframes``), nearest first. The newest
        ones were tried before; on a session of several loops the camera may be lost where an
        older loop left keyframes, and the newest may be far from where it is."""
        eyes = np.array([kf.T_wc[:3, 3] for kf in self.keyframes])
        return nearest_keyframes(eyes, T_prior[:3, 3], self.cfg.relocalise_keyframes)

    def relocalise_allowed(self) -> bool:
        """Whether the frame being tracked may be re-localised: within the first relocalise_every
        frames since tracking was lost every frame may (a short loss, a fast motion, gets every
        chance); after that only when no re-localisation failed in the last relocalise_every - 1
        frames. While tracking stays lost each one retried every candidate keyframe, registrations
        that fail slowly (~25 s a frame at 640x480 with the global one)."""
        if self._failed_at is None or self._lost_since is None:
            return True
        every = self.cfg.relocalise_every
        return self._pos - self._lost_since < every or self._pos - self._failed_at >= every

    def global_allowed(self) -> bool:
        """Whether the frame being tracked may run global registration: none ran in the last
        relocalise_global_every - 1 frames (it costs seconds; while tracking stays lost every
        frame would pay it)."""
        return self._global_at is None or self._pos - self._global_at >= self.cfg.relocalise_global_every

    def _relocalise(self, cloud: TrackingCloud, T_prior: np.ndarray):
        """Retry against the nearest keyframes (``relocalise_candidates``) from the prediction and
        from each keyframe's own pose, then, within the budget (``global_allowed``), globally (FPFH +
        RANSAC): against the nearest the first time since tracking was lost, then against keyframes
        spread over the whole map (``spread_keyframe``). The fittest acceptable pose over all the
        candidates wins, not the nearest keyframe's: a box seen on two flat faces also fits the map
        turned 90 deg, and after a long loss the nearest keyframes may be the ones that see it so
        (lost-stretch session: the nearest gave fitness 0.81 at 0.79 m off, a farther one 0.99 at
        11 mm; docs/recon.md). Returns (keyframe id, IcpResult) or (None, None)."""
        cfg = self.cfg
        ids = self.relocalise_candidates(T_prior)
        best_kid, best = None, None
        for kid in ids:
            kf = self.keyframes[kid]
            for T_init in (inv_T(kf.T_wc) @ T_prior, np.eye(4)):
                r = register(cloud, kf.cloud, T_init, None, cfg)
                if self._relocalisation_ok(cloud, kid, r) and (best is None or r.fitness > best.fitness):
                    best_kid, best = kid, r
        if best is not None:
            return best_kid, best
        if not ids or not self.global_allowed():
            return None, None
        # the first global registration since tracking was lost goes to the nearest keyframe; the
        # prediction then grows stale (the camera moves on while lost), so later ones spread over the map
        kid = ids[0] if self._lost_globals == 0 else spread_keyframe(self._lost_globals, len(self.keyframes))
        self._lost_globals += 1
        self._global_at, self.global_registrations = self._pos, self.global_registrations + 1
        T0 = global_register(cloud, self.keyframes[kid].cloud, cfg)
        r = register(cloud, self.keyframes[kid].cloud, T0, None, cfg)
        if self._relocalisation_ok(cloud, kid, r):
            return kid, r
        return None, None
