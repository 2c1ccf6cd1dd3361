"""Per-frame pose check: every tracked frame's final camera pose against the fused model, a verdict
("ok" or "flagged", with reasons) and a covariance of ``T_wc`` (docs/recon.md, Pose check).

Tracking's fitness / RMSE gate is taken against one keyframe, which drifted or mis-tracked frames
can still fit; the fused model averages every frame, so a frame whose final pose is wrong (a wrong
depth scale, a wrong re-localisation) disagrees with it, except where the view cannot tell (a wrong
depth scale on a flat view looks like a shift along the camera axis; the covariance then carries
the prior's spread along directions the model does not hold). Per frame, at
its final pose, one nearest-neighbour query of its refinement source points (coarse tracking cloud
plus table points, ``refine.refine_source``) against the refinement's target
(``refine.refine_target``) gives:

- ``model_fitness``: share of the source points with a target point within refine_max_dist_m;
- ``model_residual_m``: median |point-to-plane residual| of the matched points;
- the Tukey-weighted point-to-plane Gauss-Newton Hessian at the pose
  (``odometry.point_to_plane_hessian``: parameters ``x = [L omega, t_c]``) and the weighted mean
  squared residual ``sigma2``.

Covariance (``core.uncertainty``'s convention: errors ``[theta, rho]`` in the world frame,
rotation first, rad and m): ``S_wc = (H / sigma2 + prior information)^-1``. The prior is the pose
the frame had before the refinement; its (isotropic) spread is the RMS of the refinement's
corrections over the session, since along a direction the model does not constrain (a slide along
a flat table) the refinement cannot move the pose and its error stays the pre-refinement error.

Functions are pure: arrays in, arrays or dicts out; the search tree is built once per session.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.se3 import rotation_angle_rad, transform_points
from core.uncertainty import covariance_from_hessian, readable, skew

from .config import ReconConfig
from .odometry import point_to_plane_hessian, tukey_weights

NEIGHBOURS = 8  # target candidates per source point: the nearest one facing the camera is its match
MIN_MATCHES = 6  # a 6-parameter fit needs at least this many
SIGMA_FLOOR_M = 1e-4  # residual sd floor: below the depth quantisation (L515: 0.25 mm units) it means nothing
MAD_TO_SD = 1.4826  # MAD of a normal distribution times this is its standard deviation


@dataclass(frozen=True)
class CheckTarget:
    """The model the frames are checked against (world frame): (K, 3) points, (K, 3) unit outward
    normals, and a KD-tree over the points (built once per session)."""
    points_w: np.ndarray
    normals_w: np.ndarray
    tree: cKDTree


@dataclass(frozen=True)
class FrameFit:
    """One frame's agreement with the model at its pose. ``H_x`` (6, 6), ``centre_w`` (3,) and
    ``L_m`` are the Hessian's parameterisation (``odometry.point_to_plane_hessian``); ``step_x`` (6,)
    the Gauss-Newton step from the pose towards the model in the same coordinates."""
    fitness: float
    residual_m: float  # median |point-to-plane residual| of the matches; nan without matches
    n_matched: int
    H_x: np.ndarray | None
    centre_w: np.ndarray | None
    L_m: float
    sigma2_m2: float
    step_x: np.ndarray | None


def check_target(points_w: np.ndarray, normals_w: np.ndarray) -> CheckTarget:
    """A CheckTarget from (K, 3) world points and their (K, 3) normals (copied; tree built here)."""
    pts = np.array(points_w, np.float64)
    return CheckTarget(pts, np.array(normals_w, np.float64), cKDTree(pts))


def match_to_model(src_w: np.ndarray, eye_w: np.ndarray, target: CheckTarget,
                   max_dist_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each source point (N, 3), world frame, matched to the nearest of its NEIGHBOURS nearest target
    points within ``max_dist_m`` whose normal faces the camera centre ``eye_w`` (3,): the
    refinement's back-face culling (``refine.facing_camera``) without a tree per frame. Returns
    (indices of the matched source points (M,), their target indices (M,))."""
    n_tgt = len(target.points_w)
    if len(src_w) == 0 or n_tgt == 0:
        return np.zeros(0, int), np.zeros(0, int)
    _, j = target.tree.query(src_w, k=1, distance_upper_bound=max_dist_m)  # workers=1: repeatable
    found = j < n_tgt  # no neighbour within max_dist_m comes back as index n_tgt
    j = np.where(found, j, 0)
    ok = found & (((eye_w - target.points_w[j]) * target.normals_w[j]).sum(1) > 0)
    again = np.nonzero(found & ~ok)[0]  # nearest is a back face: look further (few points; k=8 for all cost 4x)
    if len(again) and n_tgt > 1:
        _, jk = target.tree.query(src_w[again], k=min(NEIGHBOURS, n_tgt), distance_upper_bound=max_dist_m)
        has = jk < n_tgt
        jk = np.where(has, jk, 0)
        face = has & (((eye_w - target.points_w[jk]) * target.normals_w[jk]).sum(-1) > 0)
        first = face.argmax(1)  # neighbours come nearest first
        hit = face.any(1)
        ok[again[hit]] = True
        j[again[hit]] = jk[hit, first[hit]]
    src_idx = np.nonzero(ok)[0]
    return src_idx, j[src_idx]


def fit_to_model(src_c: np.ndarray, T_wc: np.ndarray, target: CheckTarget, max_dist_m: float,
                 tukey_k_m: float) -> FrameFit:
    """A frame's source points ``src_c`` (N, 3), camera frame, at pose ``T_wc`` (4, 4) against the
    model: fitness, median |residual|, and over all matches the Tukey-weighted point-to-plane
    Hessian, its weighted mean squared residual and the Gauss-Newton step."""
    p_w = transform_points(T_wc, src_c)
    i, j = match_to_model(p_w, T_wc[:3, 3], target, max_dist_m)
    fitness = len(i) / max(len(src_c), 1)
    if len(i) < MIN_MATCHES:
        return FrameFit(fitness, float("nan"), len(i), None, None, 1.0, float("nan"), None)
    p, q, n = p_w[i], target.points_w[j], target.normals_w[j]
    r = ((p - q) * n).sum(1)
    H, c, L = point_to_plane_hessian(p, q, n, tukey_k_m)
    w = tukey_weights(r, tukey_k_m)
    sigma2 = float((w * r ** 2).sum() / max(w.sum(), 1e-12))
    J = np.hstack([np.cross(p - c, n) / L, n])
    step, *_ = np.linalg.lstsq(H, -(J * (w * r)[:, None]).sum(0), rcond=1e-9)  # free directions: no step
    return FrameFit(fitness, float(np.median(np.abs(r))), len(i), H, c, L, sigma2, step)


def x_to_error(centre_w: np.ndarray, L_m: float, t_wc: np.ndarray) -> np.ndarray:
    """(6, 6) map of a small update in the Hessian's ``x = [L omega, t_c]`` (rotation about
    ``centre_w``) onto the error ``[theta, rho]`` of a pose with translation ``t_wc`` (the map
    ``core.uncertainty.covariance_from_hessian`` applies)."""
    M = np.eye(6)
    M[:3, :3] /= L_m
    M[3:, :3] = -skew(np.asarray(t_wc) - centre_w) / L_m
    return M


def prior_covariance(sd_trans_m: float, sd_rot_rad: float) -> np.ndarray:
    """(6, 6) isotropic prior: RMS rotation error ``sd_rot_rad`` and RMS translation error
    ``sd_trans_m`` (the sizes |theta|, |rho|: each axis gets a third of the variance)."""
    return np.diag([sd_rot_rad ** 2 / 3] * 3 + [sd_trans_m ** 2 / 3] * 3)


def pose_covariance(fit: FrameFit | None, t_wc: np.ndarray, prior: np.ndarray, use_fit: bool = True) -> np.ndarray:
    """S_wc (6, 6) of a pose with translation ``t_wc`` (3,): the model fit's information
    ``H_x / sigma2`` (sigma2 floored at SIGMA_FLOOR_M^2) plus the ``prior``'s (6, 6, convention
    coordinates) mapped into the fit's x coordinates, inverted and mapped back
    (``covariance_from_hessian``). Without a fit (or ``use_fit`` False: a pose not fitted to the
    model) the prior alone."""
    if fit is None or fit.H_x is None or not use_fit:
        return np.array(prior, np.float64)
    M = x_to_error(fit.centre_w, fit.L_m, t_wc)
    info_x = fit.H_x / max(fit.sigma2_m2, SIGMA_FLOOR_M ** 2) + M.T @ np.linalg.inv(prior) @ M
    S = covariance_from_hessian(info_x, 1.0, fit.centre_w, fit.L_m, t_wc)
    return (S + S.T) / 2


def correction(T_before: np.ndarray, T_after: np.ndarray) -> tuple[float, float]:
    """How far a pose moved: (camera-centre distance in metres, rotation angle in radians)."""
    return (float(np.linalg.norm(T_after[:3, 3] - T_before[:3, 3])),
            float(rotation_angle_rad(T_after[:3, :3] @ T_before[:3, :3].T)))


def step_size(fit: FrameFit, t_wc: np.ndarray) -> tuple[float, float]:
    """The size of a fit's Gauss-Newton step as a pose error: (|rho| in metres, |theta| in radians)."""
    e = x_to_error(fit.centre_w, fit.L_m, t_wc) @ fit.step_x
    return float(np.linalg.norm(e[3:])), float(np.linalg.norm(e[:3]))


def prior_sd(corrections: list, cfg: ReconConfig) -> tuple[float, float]:
    """The prior's RMS translation (m) and rotation (rad) error from the session's corrections
    [(metres, radians), ...]: their RMS, at least pose_check_prior_floor_m / _deg."""
    c = np.array(corrections, np.float64).reshape(-1, 2)
    rms = np.sqrt((c ** 2).mean(0)) if len(c) else np.zeros(2)
    return (max(float(rms[0]), cfg.pose_check_prior_floor_m),
            max(float(rms[1]), np.radians(cfg.pose_check_prior_floor_deg)))


def _median_mad(values) -> tuple[float, float] | None:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if len(v) == 0:
        return None
    med = float(np.median(v))
    return med, MAD_TO_SD * float(np.median(np.abs(v - med)))


def residual_threshold_m(residuals_m, cfg: ReconConfig) -> float:
    """The session's residual limit: median + pose_check_mad_k x 1.4826 MAD of the frames' median
    residuals (a robust mean + k sd, KISS-ICP style), at least pose_check_residual_floor_m."""
    m = _median_mad(residuals_m)
    if m is None:
        return cfg.pose_check_residual_floor_m
    return max(m[0] + cfg.pose_check_mad_k * m[1], cfg.pose_check_residual_floor_m)


def fitness_threshold(fitnesses, cfg: ReconConfig) -> float:
    """The session's fitness limit: median - pose_check_mad_k x 1.4826 MAD of the frames' model
    fitness, at most pose_check_min_fitness (a frame as good as that is never flagged for it) and at
    least pose_check_fitness_floor. Relative because how much of a frame the model holds depends on
    the scan (surfaces only the ends of an open path saw, clutter), not only on its pose."""
    m = _median_mad(fitnesses)
    if m is None:
        return cfg.pose_check_min_fitness
    return float(min(cfg.pose_check_min_fitness, max(m[0] - cfg.pose_check_mad_k * m[1], cfg.pose_check_fitness_floor)))


def verdict(fit: FrameFit | None, residual_limit_m: float, fitness_limit: float, refine_rejected: bool,
            relocalised: str | None) -> tuple[str, list]:
    """("ok" or "flagged", reasons) of one frame against the session's limits."""
    reasons = []
    if fit is None or fit.H_x is None:
        reasons.append("no model to check the pose against" if fit is None else
                       f"only {fit.n_matched} points matched the fused model")
    else:
        if fit.fitness < fitness_limit:
            reasons.append(f"model fitness {fit.fitness:.2f} < {fitness_limit:.2f} (the session's median - "
                           "pose_check_mad_k MAD, within pose_check_fitness_floor and pose_check_min_fitness)")
        if fit.residual_m > residual_limit_m:
            reasons.append(f"model residual {fit.residual_m * 1000:.2f} mm > {residual_limit_m * 1000:.2f} mm "
                           "(the session's median + pose_check_mad_k MAD)")
    if refine_rejected:
        reasons.append("the frame-to-model refinement rejected this frame (it kept its loop-closed pose)")
    if relocalised is not None:
        reasons.append(f"tracking re-localised this frame ({relocalised})")
    return ("flagged" if reasons else "ok"), reasons


def check_poses(src_c: list, poses_before: list, poses_final: list, refined: list, relocalised: list,
                target: CheckTarget | None, cfg: ReconConfig, T_out_w: np.ndarray | None = None) -> tuple[list, dict]:
    """The pose check of a session. Per frame: ``src_c`` its source points (N, 3) camera frame or
    None, ``poses_before`` / ``poses_final`` its pose before and after the refinement (4x4 world
    frame of ``target``, or None: untracked), ``refined`` whether the refinement was accepted (None:
    the refinement did not run), ``relocalised`` tracking's note or None. ``T_out_w`` (4, 4) moves
    the target's world into the world the covariances are written in (rotates them; taken as exact).

    Returns (per frame a record dict or None for untracked frames, the session summary with the
    flagged frames' positions in these lists, ``flagged_frames``). A pose the refinement did not fit
    to the model (refinement off, or rejected) gets the prior alone as its covariance: it keeps its
    error in every direction. Without a refinement the prior's spread comes from the Gauss-Newton
    steps towards the model instead of the refinement's corrections."""
    k_m = cfg.tukey_k_m if cfg.refine_tukey_k_m is None else cfg.refine_tukey_k_m
    did_refine = any(r is not None for r in refined)
    fits = [None if T is None or p is None or target is None
            else fit_to_model(p, T, target, cfg.refine_max_dist_m, k_m) for p, T in zip(src_c, poses_final)]
    if did_refine:
        corr = [correction(Tb, Tf) for Tb, Tf, ok in zip(poses_before, poses_final, refined) if ok]
    else:
        corr = [step_size(f, T[:3, 3]) for f, T in zip(fits, poses_final) if f is not None and f.H_x is not None]
    sd_m, sd_rad = prior_sd(corr, cfg)
    prior = prior_covariance(sd_m, sd_rad)
    thr = residual_threshold_m([f.residual_m for f in fits if f is not None], cfg)
    fit_thr = fitness_threshold([f.fitness for f in fits if f is not None], cfg)
    R_out = np.eye(3) if T_out_w is None else np.asarray(T_out_w)[:3, :3]
    J_out = np.kron(np.eye(2), R_out)  # a fixed change of world rotates both error blocks
    records, flagged = [], []
    for i, (T, f) in enumerate(zip(poses_final, fits)):
        if T is None:
            records.append(None)
            continue
        v, reasons = verdict(f, thr, fit_thr, refined[i] is False, relocalised[i])
        S = J_out @ pose_covariance(f, T[:3, 3], prior, use_fit=refined[i] is True) @ J_out.T
        ok = f is not None and f.H_x is not None
        records.append({"verdict": v, "reasons": reasons,
                        "model_fitness": None if f is None else float(f.fitness),
                        "model_residual_mm": float(1000 * f.residual_m) if ok else None,
                        "T_wc_cov": S.tolist(), **readable(S)})
        if v == "flagged":
            flagged.append(i)
    summary = {"flagged_frames": flagged, "residual_threshold_mm": 1000 * thr,
               "min_fitness": fit_thr, "prior_sd_mm": 1000 * sd_m,
               "prior_sd_deg": float(np.degrees(sd_rad)),
               "prior_from": "refinement corrections" if did_refine else "Gauss-Newton steps towards the model"}
    return records, summary
