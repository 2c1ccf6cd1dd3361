"""Pose uncertainty: 6x6 covariances of rigid transforms, their propagation through products and
inverses, and the readable figures written beside each label (docs/uncertainty.md).

Convention (CONVENTIONS.md, "Uncertainty"). The covariance ``S_ab`` of an estimate ``T_ab`` is that
of the error vector ``e = [theta (rad, 3), rho (m, 3)]`` with

    R_ab_true = Exp(theta) @ R_ab,        t_ab_true = t_ab + rho,

both expressed in frame ``a`` (the frame ``T_ab`` maps into). So ``|theta|`` is the geodesic
rotation error and ``|rho|`` the translation error of the estimate: the two numbers a pose metric
measures. Rotation first, as Open3D's information matrices order it.

All functions are pure: arrays in, arrays out.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

ZERO = np.zeros((6, 6))


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = np.asarray(v, np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """(6,) error vector ``[theta, rho]`` of ``T_est`` (4, 4) against ``T_true`` in this module's
    convention: ``R_true = Exp(theta) R_est``, ``t_true = t_est + rho``."""
    theta = Rotation.from_matrix(T_true[:3, :3] @ T_est[:3, :3].T).as_rotvec()
    return np.concatenate([theta, T_true[:3, 3] - T_est[:3, 3]])


def jacobians_of_product(T_ab: np.ndarray, T_bc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J_ab, J_bc), each (6, 6): first-order maps of the errors of ``T_ab`` and ``T_bc`` onto the
    error of ``T_ac = T_ab @ T_bc``."""
    R_ab = T_ab[:3, :3]
    J_ab = np.eye(6)
    J_ab[3:, :3] = -skew(R_ab @ T_bc[:3, 3])
    J_bc = np.zeros((6, 6))
    J_bc[:3, :3] = J_bc[3:, 3:] = R_ab
    return J_ab, J_bc


def jacobian_of_inverse(T_ab: np.ndarray) -> np.ndarray:
    """(6, 6): first-order map of the error of ``T_ab`` onto the error of ``T_ba = inv(T_ab)``."""
    R_t = T_ab[:3, :3].T
    J = np.zeros((6, 6))
    J[:3, :3] = -R_t
    J[3:, :3] = -R_t @ skew(T_ab[:3, 3])
    J[3:, 3:] = -R_t
    return J


def label_covariance(T_wc: np.ndarray, S_wc: np.ndarray, T_wo: np.ndarray, S_wo: np.ndarray,
                     T_op: np.ndarray, S_op: np.ndarray) -> tuple[np.ndarray, dict]:
    """Covariance of ``T_cp = inv(T_wc) @ T_wo @ T_op`` from its three links' covariances (each
    (6, 6), links independent). Returns (S_cp (6, 6), {link: its share of S_cp}) with links
    ``"T_wc"``, ``"T_wo"``, ``"T_op"``: the shares sum to S_cp."""
    T_cw = np.linalg.inv(T_wc)
    T_wp = T_wo @ T_op
    J_cw, J_wp = jacobians_of_product(T_cw, T_wp)
    J_wo, J_op = jacobians_of_product(T_wo, T_op)
    J = {"T_wc": J_cw @ jacobian_of_inverse(T_wc), "T_wo": J_wp @ J_wo, "T_op": J_wp @ J_op}
    S = {"T_wc": S_wc, "T_wo": S_wo, "T_op": S_op}
    parts = {k: J[k] @ S[k] @ J[k].T for k in J}
    return sum(parts.values()), parts


def norm_quantile(S3: np.ndarray, q: float) -> float:
    """The ``q`` quantile of ``|x|`` for ``x ~ N(0, S3)`` ((3, 3) covariance), by the
    Welch-Satterthwaite fit of ``|x|^2`` (a weighted sum of chi-square(1) terms) with a scaled
    chi-square ``a chi2(nu)``: exact for isotropic S3 and for one dominant direction."""
    lam = np.clip(np.linalg.eigvalsh(S3), 0.0, None)
    total = float(lam.sum())
    if total <= 0.0:
        return 0.0
    a = float((lam ** 2).sum()) / total
    nu = total / a
    return float(np.sqrt(a * chi2.ppf(q, nu)))


def readable(S: np.ndarray) -> dict:
    """The label's uncertainty as numbers a reader can use: per block the standard deviation of the
    error's size (sqrt of the trace: the RMS of |theta| or |rho|), the 95 % bound on it
    (``norm_quantile``), and the translation's worst direction (unit vector in the frame the
    covariance is expressed in) with its standard deviation."""
    S = np.asarray(S, np.float64)
    lam, vec = np.linalg.eigh(S[3:, 3:])
    return {"rot_sd_deg": float(np.degrees(np.sqrt(max(np.trace(S[:3, :3]), 0.0)))),
            "trans_sd_mm": float(1000 * np.sqrt(max(np.trace(S[3:, 3:]), 0.0))),
            "rot_bound95_deg": float(np.degrees(norm_quantile(S[:3, :3], 0.95))),
            "trans_bound95_mm": float(1000 * norm_quantile(S[3:, 3:], 0.95)),
            "trans_worst_dir": vec[:, -1].tolist(), "trans_worst_sd_mm": float(1000 * np.sqrt(max(lam[-1], 0.0)))}


def mahalanobis_sq(e: np.ndarray, S: np.ndarray) -> float:
    """``e^T S^-1 e`` for an error (k,) and covariance (k, k); pseudo-inverse for a singular S (a
    direction with zero variance and zero error adds nothing, one with error adds a huge value)."""
    e = np.asarray(e, np.float64)
    return float(e @ np.linalg.pinv(S, rcond=1e-12, hermitian=True) @ e)


def within_bound(e: np.ndarray, S: np.ndarray, q: float) -> tuple[bool, bool]:
    """Whether the rotation and the translation block of an error (6,) lie inside the ``q``
    confidence ellipsoid of their (3, 3) blocks of ``S`` (Mahalanobis distance against chi2(3))."""
    lim = chi2.ppf(q, 3)
    return (mahalanobis_sq(e[:3], S[:3, :3]) <= lim, mahalanobis_sq(e[3:], S[3:, 3:]) <= lim)


def covariance_from_hessian(H_x: np.ndarray, sigma2: float, centre: np.ndarray, L: float,
                            t_ab: np.ndarray) -> np.ndarray:
    """Covariance (6, 6) of a registered pose ``T_ab`` (translation ``t_ab`` (3,)) in this module's
    convention, from the Gauss-Newton Hessian ``H_x`` (6, 6) of a point-to-plane fit whose
    parameters are ``x = [L omega, t_c]``: the update rotates by ``omega`` about ``centre`` (3,),
    frame ``a``, then translates by ``t_c`` (the parameterisation of
    ``recon.odometry.point_to_plane_hessian``). ``sigma2`` is the residual variance (m^2), so
    ``cov(x) = sigma2 H_x^-1``. A singular direction gets the pseudo-inverse's zero: give ``H_x``
    its prior first (``H_x + w I``) where the estimator used one."""
    cov_x = sigma2 * np.linalg.pinv(H_x, rcond=1e-12, hermitian=True)
    M = parameter_map(centre, L, t_ab)
    return M @ cov_x @ M.T


def parameter_map(centre: np.ndarray, L: float, t_ab: np.ndarray) -> np.ndarray:
    """(6, 6) ``M``: a small update ``x = [L omega, t_c]`` (rotate by ``omega`` about ``centre`` (3,),
    then translate by ``t_c``, frame ``a``) as the error ``e = M x`` of a pose with translation
    ``t_ab`` (3,) in this module's convention."""
    M = np.zeros((6, 6))
    M[:3, :3] = np.eye(3) / L                       # theta = omega
    M[3:, :3] = -skew(np.asarray(t_ab) - centre) / L  # rho = t_c + omega x (t - c)
    M[3:, 3:] = np.eye(3)
    return M


def point_to_plane_hessian(src_pts_t: np.ndarray, tgt_pts: np.ndarray, tgt_normals: np.ndarray,
                           weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Gauss-Newton Hessian ``sum w J^T J`` of a point-to-plane fit over matched pairs.

    ``src_pts_t`` (N, 3) source points already in the target frame, matched to ``tgt_pts`` /
    ``tgt_normals`` (N, 3); ``weights`` (N,) or None (all 1). Parameters are ``x = [L omega, t_c]``
    with the rotation about the points' centroid ``c`` and ``L`` their RMS radius, so rotation and
    translation have the same units (metres). Returns (H (6, 6), c (3,), L)."""
    c = src_pts_t.mean(0)
    q = src_pts_t - c
    L = float(np.sqrt((q ** 2).sum(1).mean())) or 1.0
    J = np.hstack([np.cross(q, tgt_normals) / L, tgt_normals])
    w = np.ones(len(J)) if weights is None else np.asarray(weights, np.float64)
    return (J * w[:, None]).T @ J, c, L


def fit_covariance(src_pts_t: np.ndarray, tgt_pts: np.ndarray, tgt_normals: np.ndarray, t_ab: np.ndarray,
                   weights: np.ndarray | None = None, min_sigma_m: float = 0.0) -> tuple[np.ndarray, float]:
    """Covariance (6, 6) of a pose ``T_ab`` (translation ``t_ab``) fitted point-to-plane: matched
    source points moved into frame ``a`` (N, 3) against target points and normals (N, 3). The
    residual variance is the (weighted) mean squared point-to-plane residual, at least
    ``min_sigma_m`` squared. Returns (S_ab, sigma_m)."""
    r = ((src_pts_t - tgt_pts) * tgt_normals).sum(1)
    w = np.ones(len(r)) if weights is None else np.asarray(weights, np.float64)
    sigma2 = max(float((w * r ** 2).sum() / max(w.sum(), 1e-12)), min_sigma_m ** 2)
    H, c, L = point_to_plane_hessian(src_pts_t, tgt_pts, tgt_normals, w)
    return covariance_from_hessian(H, sigma2, c, L, t_ab), float(np.sqrt(sigma2))
