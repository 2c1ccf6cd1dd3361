"""Uncertainty of the ground truth's links: the object registration ``T_wo``, the part definition
``T_op``, and each label ``T_cp = inv(T_wc) @ T_wo @ T_op`` (docs/uncertainty.md).

Covariances follow core/uncertainty.py: the error ``[theta (rad), rho (m)]`` of ``T_ab`` is
expressed in frame ``a``. The per-link estimates written beside ``T_wo`` and ``T_op`` are the raw
point-to-plane ones; the labels scale each link by the calibrated factors of ``LabelConfig``.
Pure functions: arrays in, arrays and dicts out.
"""
from __future__ import annotations

import numpy as np

from core import uncertainty as U


def _matched(src_pts: np.ndarray, tgt_pts: np.ndarray, tgt_normals: np.ndarray, max_dist_m: float):
    """Nearest target point of each source point within ``max_dist_m``: (src (M, 3), tgt (M, 3),
    normals (M, 3))."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(tgt_pts).query(src_pts, distance_upper_bound=max_dist_m)
    ok = np.isfinite(d)
    return src_pts[ok], tgt_pts[idx[ok]], tgt_normals[idx[ok]]


def registration_covariance(src_pts_a: np.ndarray, tgt_pts_a: np.ndarray, tgt_normals_a: np.ndarray,
                            t_ab: np.ndarray, max_dist_m: float, min_points: int = 20) -> tuple[np.ndarray | None, dict]:
    """Covariance (6, 6) of a registration ``T_ab`` (translation ``t_ab``) from the point-to-plane
    fit at its solution: source points (M, 3) and target points with unit normals (N, 3), all
    already in frame ``a``, matched to the nearest target within ``max_dist_m``. Which side was
    moved does not matter: moving one by a small ``D`` in frame ``a`` is moving the other by
    ``D^-1``, the same covariance. Returns (S_ab or None with fewer than ``min_points`` matches,
    details)."""
    src, tgt, nrm = _matched(np.asarray(src_pts_a, np.float64), np.asarray(tgt_pts_a, np.float64),
                             np.asarray(tgt_normals_a, np.float64), max_dist_m)
    if len(src) < min_points:
        return None, {"matched_points": int(len(src))}
    S, sigma = U.fit_covariance(src, tgt, nrm, t_ab)
    return S, {"matched_points": int(len(src)), "residual_sd_mm": 1000 * sigma}


def moved_covariance(T_ab: np.ndarray, S_ab: np.ndarray, T_ac: np.ndarray) -> np.ndarray:
    """Covariance of ``T_ac = T_ab @ T_bc`` where ``T_bc`` is exact (a box fixed in the registered
    mesh's frame): ``T_ab``'s error carried to ``T_ac``."""
    J_ab, _ = U.jacobians_of_product(T_ab, np.linalg.inv(T_ab) @ T_ac)
    return J_ab @ S_ab @ J_ab.T


def extract_covariance(T_op: np.ndarray, size_m, margin_m: float, plane_sd_m: float) -> np.ndarray:
    """A coarse covariance of a part box extracted from picked faces: each in-plane edge of the box is
    known to within the extraction margin (sd margin / 2 on the box centre along the box's two
    longest axes), its depth to ``plane_sd_m``, and its tilt to ``plane_sd_m`` over the box's half
    extent. Not calibrated (no benchmark extracts parts yet): docs/uncertainty.md."""
    size = np.maximum(np.asarray(size_m, np.float64), 1e-3)
    R = T_op[:3, :3]
    order = np.argsort(size)  # thinnest axis: the surface normal
    sd_t = np.empty(3)
    sd_t[order[0]] = plane_sd_m
    sd_t[order[1:]] = margin_m / 2
    sd_r = np.full(3, plane_sd_m / (size[order[1]] / 2))
    sd_r[order[0]] = margin_m / 2 / (size[order[2]] / 2)  # spin about the normal: an edge off by the margin
    S = np.zeros((6, 6))
    S[:3, :3] = R @ np.diag(sd_r ** 2) @ R.T
    S[3:, 3:] = R @ np.diag(sd_t ** 2) @ R.T
    return S


def depth_error(fit, T_cp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The label's error as its own frame's depth measures it (``labels.depth_fit`` of the posed
    object, camera frame): ``e`` (6,), the correction carried to the label's pose ``T_cp``
    (core.uncertainty's convention), and that estimate's own covariance (6, 6) from its fit."""
    M = U.parameter_map(fit.centre, fit.L, T_cp[:3, 3])
    return M @ fit.x, fit.sigma_m ** 2 * (M @ np.linalg.inv(fit.H) @ M.T)


def calibrated_covariance(shares: dict, scales, floor, inflation, depth_scale: float = 0.0) -> tuple[np.ndarray, dict]:
    """The label's covariance (6, 6, camera frame) under the calibrated model (docs/uncertainty.md):

        S_cp = B (k_wc^2 P_wc + k_wo^2 P_wo + k_op^2 P_op + F) B

    from the links' raw shares P (``shares``: {"T_wc", "T_wo", "T_op"}, each (6, 6) already carried
    into the label, core.uncertainty.label_covariance; or each (N, 6, 6) for N labels at once). ``scales`` = (k_wc, k_wo, k_op) the links'
    sd factors; ``floor`` = (deg, mm) the sd of an isotropic floor F in the camera frame (errors no
    link's fit sees: the reconstruction's own distortion); ``inflation`` = (s_rot, s_trans),
    B = diag(s_rot I, s_trans I). An optional share ``"depth"`` (``e e^T + cov(e)`` of
    ``depth_error``: what the frame's own depth says the label is off by) enters as
    ``k_depth^2 P_depth`` with ``k_depth = depth_scale``. Returns (S_cp, {each link and "floor": its
    share, inflated alike})."""
    k = dict(zip(("T_wc", "T_wo", "T_op"), (float(x) ** 2 for x in scales)))
    k["depth"] = float(depth_scale) ** 2
    F = np.diag([np.radians(floor[0]) ** 2] * 3 + [(floor[1] / 1000) ** 2] * 3)
    b = np.array([inflation[0]] * 3 + [inflation[1]] * 3, np.float64)
    parts = {name: k[name] * np.asarray(P) * np.outer(b, b) for name, P in shares.items()}
    parts["floor"] = F * np.outer(b, b)
    return sum(parts.values()), parts


def refined_shares(parts: dict, fit, T_cp: np.ndarray, noise_cov: np.ndarray) -> dict:
    """Each share (6, 6) of a label that was moved by its frame's depth measurement (``fit``, a
    ``labels.DepthFit``): the step removes the error along the directions the view holds, so the
    remaining error is ``(I - A) e - n`` with ``A`` the step's gain and ``n`` its noise
    (``noise_cov``: ``depth_error``'s covariance). Returns {name: (I - A) P (I - A)^T} plus "depth":
    cov(n); the "floor" (errors no fit sees: the mesh's and the rendering's own) is kept whole."""
    M = U.parameter_map(fit.centre, fit.L, T_cp[:3, 3])
    keep = np.eye(6) - M @ fit.gain() @ np.linalg.inv(M)
    out = {k: P if k == "floor" else keep @ P @ keep.T for k, P in parts.items()}
    out["depth"] = noise_cov
    return out


def label_uncertainty(T_wc: np.ndarray, S_wc: np.ndarray | None, T_wo: np.ndarray, S_wo: np.ndarray | None,
                      T_op: np.ndarray, S_op: np.ndarray, scales, floor, inflation, depth=None,
                      depth_scale: float = 0.0, refined: bool = False) -> dict | None:
    """One label's uncertainty (``calibrated_covariance`` of the links' shares, and of the frame's
    own depth's disagreement when ``depth``, a ``labels.DepthFit``, is given). None when T_wc's or
    T_wo's covariance is missing (files written before they were recorded): unknown, not zero.
    Returns {"T_cp_cov", readable figures (core.uncertainty.readable), "links": per term its
    rotation and translation sd in the label (deg, mm), "depth_error": the error the depth measures
    (6,) and "depth_error_cov" its own covariance (6, 6), or None}. ``refined``: the label was moved
    by that measurement (``LabelConfig.refine_to_depth``): the calibrated links without the depth
    share, each carried through the step (``refined_shares``), plus the step's own noise."""
    if S_wc is None or S_wo is None:
        return None
    _, shares = U.label_covariance(T_wc, S_wc, T_wo, S_wo, T_op, S_op)
    e = C = None
    T_cp = np.linalg.inv(T_wc) @ T_wo @ T_op
    if depth is not None:
        e, C = depth_error(depth, T_cp)
        shares["depth"] = np.outer(e, e) + C
    if refined and depth is not None:
        _, parts = calibrated_covariance({k: v for k, v in shares.items() if k != "depth"}, scales, floor, inflation)
        parts = refined_shares(parts, depth, T_cp, C)
        S = sum(parts.values())
    else:
        S, parts = calibrated_covariance(shares, scales, floor, inflation, depth_scale)
    links = {k: {"rot_sd_deg": float(np.degrees(np.sqrt(max(np.trace(P[:3, :3]), 0.0)))),
                 "trans_sd_mm": float(1000 * np.sqrt(max(np.trace(P[3:, 3:]), 0.0)))} for k, P in parts.items()}
    return {"T_cp_cov": S.tolist(), **U.readable(S), "links": links,
            "depth_error": None if e is None else e.tolist(), "depth_error_cov": None if C is None else C.tolist()}


def uncertainty_reasons(u: dict | None, max_rot_deg: float, max_trans_mm: float) -> list[str]:
    """Why a label's 95 % bounds make it too uncertain for the accuracies it will score (empty: fine)."""
    if u is None:
        return []
    out = []
    if u["rot_bound95_deg"] > max_rot_deg:
        out.append(f"label uncertainty: rotation 95 % bound {u['rot_bound95_deg']:.2f} deg > {max_rot_deg:g} deg")
    if u["trans_bound95_mm"] > max_trans_mm:
        out.append(f"label uncertainty: translation 95 % bound {u['trans_bound95_mm']:.1f} mm > {max_trans_mm:g} mm")
    return out
