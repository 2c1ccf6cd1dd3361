"""core/uncertainty.py against finite differences and Monte Carlo with known truth."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.se3 import inv_T, make_T
from core import uncertainty as U


def _random_T(rng, scale_m=0.5):
    return make_T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3) * scale_m)


def _perturb(T, e):
    """The pose whose error against T is e (the module's convention)."""
    return make_T(Rotation.from_rotvec(e[:3]).as_matrix() @ T[:3, :3], T[:3, 3] + e[3:])


def test_pose_error_inverts_the_perturbation():
    rng = np.random.default_rng(0)
    T = _random_T(rng)
    e = rng.normal(size=6) * 0.01
    assert np.allclose(U.pose_error(T, _perturb(T, e)), e, atol=1e-12)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    A, B = _random_T(rng), _random_T(rng)
    J_a, J_b = U.jacobians_of_product(A, B)
    J_inv = U.jacobian_of_inverse(A)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        # columns by central differences; first order, so 1e-6 relative is far below the O(h) error
        col_a = (U.pose_error(A @ B, _perturb(A, d) @ B) - U.pose_error(A @ B, _perturb(A, -d) @ B)) / (2 * h)
        col_b = (U.pose_error(A @ B, A @ _perturb(B, d)) - U.pose_error(A @ B, A @ _perturb(B, -d))) / (2 * h)
        col_i = (U.pose_error(inv_T(A), inv_T(_perturb(A, d))) - U.pose_error(inv_T(A), inv_T(_perturb(A, -d)))) / (2 * h)
        assert np.allclose(J_a[:, k], col_a, atol=1e-6)
        assert np.allclose(J_b[:, k], col_b, atol=1e-6)
        assert np.allclose(J_inv[:, k], col_i, atol=1e-6)


def test_label_covariance_matches_monte_carlo():
    """Small link errors (1-5 mm, ~0.3 deg): first order holds, so the sampled covariance of T_cp's
    error must equal the propagated one to sampling noise (20000 samples: ~2 % on a variance)."""
    rng = np.random.default_rng(2)
    T_wc, T_wo, T_op = _random_T(rng), _random_T(rng), _random_T(rng, 0.1)
    S = []
    for s_rot, s_t in ((0.005, 0.003), (0.003, 0.005), (0.002, 0.001)):
        A = rng.normal(size=(6, 6)) * np.r_[[s_rot] * 3, [s_t] * 3][:, None]
        S.append(A @ A.T / 6)
    S_cp, parts = U.label_covariance(T_wc, S[0], T_wo, S[1], T_op, S[2])
    assert np.allclose(sum(parts.values()), S_cp)
    T_cp = inv_T(T_wc) @ T_wo @ T_op
    n = 20000
    errs = np.empty((n, 6))
    draws = [rng.multivariate_normal(np.zeros(6), s, size=n) for s in S]
    for i in range(n):
        T = inv_T(_perturb(T_wc, draws[0][i])) @ _perturb(T_wo, draws[1][i]) @ _perturb(T_op, draws[2][i])
        errs[i] = U.pose_error(T_cp, T)
    emp = np.cov(errs.T)
    scale = np.sqrt(np.outer(np.diag(S_cp), np.diag(S_cp)))
    assert np.max(np.abs(emp - S_cp) / scale) < 0.05  # 5 %: 2.5x the sampling noise, far below a wrong term


def test_norm_quantile_matches_sampling():
    rng = np.random.default_rng(3)
    for lam in ((1.0, 1.0, 1.0), (1.0, 0.01, 0.01), (1.0, 0.5, 0.1)):
        Q = Rotation.random(random_state=4).as_matrix()
        S3 = Q @ np.diag(lam) @ Q.T
        x = rng.multivariate_normal(np.zeros(3), S3, size=200000)
        want = np.quantile(np.linalg.norm(x, axis=1), 0.95)
        # the Welch-Satterthwaite fit is exact for the first two and within ~2 % for mixed spreads
        assert abs(U.norm_quantile(S3, 0.95) - want) / want < 0.03


def test_covariance_from_hessian_matches_noisy_fits():
    """Point-to-plane fits of noisy points on three walls: the scatter of the solved poses equals the
    covariance built from one fit's Hessian (known truth: the points' noise sigma)."""
    from recon.odometry import point_to_plane_hessian

    rng = np.random.default_rng(5)
    sigma = 0.002
    n = 600
    walls = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0.3, 0.2, 1.0])]
    pts, nrm = [], []
    for w in walls:
        w = w / np.linalg.norm(w)
        basis = np.linalg.svd(w[None])[2][1:]
        q = rng.uniform(-0.2, 0.2, size=(n, 2)) @ basis + 0.3 * w
        pts.append(q)
        nrm.append(np.tile(w, (n, 1)))
    P, N = np.vstack(pts), np.vstack(nrm)
    T_true = _random_T(rng, 0.2)
    H, c, L = point_to_plane_hessian(P, P, N, k_m=1.0)  # k huge: unit weights
    S = U.covariance_from_hessian(H, sigma ** 2, c, L, np.zeros(3))
    # linear least squares of the update x = [L w, t_c] from noisy residuals, n_trials times
    J = np.hstack([np.cross(P - c, N) / L, N])
    est = []
    for _ in range(3000):
        r = rng.normal(size=len(P)) * sigma
        x = np.linalg.lstsq(J, r, rcond=None)[0]
        w, t_c = x[:3] / L, x[3:]
        R = Rotation.from_rotvec(w).as_matrix()
        D = make_T(R, c + t_c - R @ c)
        est.append(U.pose_error(np.eye(4), D))
    emp = np.cov(np.array(est).T)
    scale = np.sqrt(np.outer(np.diag(S), np.diag(S)))
    assert np.max(np.abs(emp - S) / scale) < 0.1  # 3000 samples: ~5 % noise on a variance
    del T_true


def test_within_bound_counts_gaussian_draws():
    rng = np.random.default_rng(6)
    A = rng.normal(size=(6, 6))
    S = A @ A.T
    e = rng.multivariate_normal(np.zeros(6), S, size=4000)
    inside = np.array([U.within_bound(x, S, 0.95) for x in e])
    # 4000 draws: the share's standard error is 0.35 %, so 1.5 % is > 4 standard errors
    assert abs(inside[:, 0].mean() - 0.95) < 0.015 and abs(inside[:, 1].mean() - 0.95) < 0.015
