"""recon.depth_agreement: a trajectory's agreement with its own depth, on a known corner scene."""
import numpy as np
from scipy.spatial.transform import Rotation

from core.se3 import inv_T, look_at_T_wc, make_T, transform_points
from recon.depth_agreement import depth_agreement


def _corner_points_w(rng: np.random.Generator, n: int = 15000) -> np.ndarray:
    """A room corner (floor z = 0, walls x = 0 and y = 0, 1 m square each), n random points per plane:
    each view samples its own points, as two depth frames never hit the same surface points."""
    u, v = rng.uniform(0, 1, (2, n))
    zero = np.zeros(n)
    return np.vstack([np.c_[u, v, zero], np.c_[zero, u, v], np.c_[u, zero, v]])


def _views(rng: np.random.Generator):
    T_wc = np.array([look_at_T_wc(np.array(eye), np.array([0.3, 0.3, 0.3]))
                     for eye in ([1.6, 1.0, 1.1], [1.1, 1.6, 1.0])])
    points_c = [transform_points(inv_T(T), _corner_points_w(rng)) for T in T_wc]
    return points_c, T_wc


def test_true_poses_agree_and_a_known_error_is_measured_back():
    rng = np.random.default_rng(5)
    points_c, T_wc = _views(rng)
    exact = depth_agreement(points_c, T_wc, [(0, 1)])
    # the same surfaces sampled apart: at 15000 random points per square metre a point lacks a
    # neighbour within 1 cm with probability exp(-pi * 15000 * 0.01^2) ~ 1 %, and ICP has nothing
    # to correct (sub-mm: sampling)
    assert exact["fitness"][0] > 0.97
    assert exact["moved_m"][0] < 1e-3 and np.degrees(exact["moved_rad"][0]) < 0.05

    # frame 1's pose wrong by 11 mm and 0.3 deg: each plane's offset stays inside the Tukey
    # parameter (1 cm), so ICP brings it back and its correction is the error (measured to 0.02 mm;
    # 0.5 mm / 0.02 deg allowed)
    dT = make_T(Rotation.from_rotvec(np.radians(0.3) * np.array([0.6, -0.8, 0.0])).as_matrix(),
                np.array([0.008, -0.006, 0.005]))
    off = T_wc.copy()
    off[1] = T_wc[1] @ dT
    wrong = depth_agreement(points_c, off, [(0, 1)])
    # the overlap at the pose shows it too: a plane moved 8 / 6 / 5 mm along its normal keeps only
    # points with a neighbour within 6 / 8 / 8.7 mm in the plane, ~91 % in all by the density above
    assert wrong["fitness"][0] < exact["fitness"][0] - 0.04
    assert abs(wrong["moved_m"][0] - np.linalg.norm(dT[:3, 3])) < 0.5e-3
    assert abs(np.degrees(wrong["moved_rad"][0]) - 0.3) < 0.02
