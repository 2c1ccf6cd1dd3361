"""The point-subset ensemble (safag/ensemble.py, safag/infer.py): disjoint draws, the symmetry-aware
medoid, and predict_batch using it."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import safag
from core.errors import ShapeError
from core.gapart import CLASS_NAMES
from core.se3 import geodesic_angle_deg
from safag.config import SafagConfig
from safag.ensemble import disjoint_samples, medoid_pose
from safag.infer import network_poses
from safag.net import SAFAG

TINY = SafagConfig(n_points=64, widths=(8, 8, 16, 16, 32), head_dim=32, n_candidates=8, noise_dim=4, support_num=2)


def _T(R, t=(0.0, 0.0, 0.6)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_disjoint_samples_use_each_point_once():
    p = np.random.default_rng(0).normal(size=(1030, 3))
    d = disjoint_samples(p, 256, 8)
    assert d.shape == (4, 256, 3)  # 1030 points hold 4 draws of 256, not 8
    rows = {tuple(r) for r in d.reshape(-1, 3)}
    assert len(rows) == 4 * 256  # no point drawn twice
    # draw 0 is the one-draw sample, and the draws do not depend on how many are asked for
    assert np.array_equal(disjoint_samples(p, 256, 1)[0], d[0])
    assert np.array_equal(disjoint_samples(p, 256, 2), d[:2])
    assert np.array_equal(disjoint_samples(p, 256, 8), d)  # the same input, the same draws
    # fewer points than the network reads: one draw with repeats; exactly as many: as given
    small = disjoint_samples(p[:100], 256, 4)
    assert small.shape == (1, 256, 3) and {tuple(r) for r in small[0]} <= {tuple(r) for r in p[:100]}
    assert np.array_equal(disjoint_samples(p[:256], 256, 4)[0], p[:256])
    with pytest.raises(ShapeError):
        disjoint_samples(p[:, :2], 256, 4)
    with pytest.raises(ShapeError):
        disjoint_samples(p, 256, 0)


def test_medoid_drops_the_odd_pose_out_and_respects_symmetry():
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    near = [Rotation.from_rotvec(np.radians(2.0) * v).as_matrix() @ R0 for v in np.eye(3)]
    odd = Rotation.from_rotvec([0, np.pi / 2, 0]).as_matrix() @ R0
    T = np.stack([_T(R, (0.01 * i, 0, 0.6)) for i, R in enumerate([odd, *near])])
    M, k = medoid_pose(T, "hinge_knob")  # no symmetry
    assert k != 0 and geodesic_angle_deg(M[:3, :3], R0) < 2.5
    assert np.allclose(M[:3, 3], [0.015, 0, 0.6])  # the mean translation of all four
    # hinge_door is C2 about its y (CONVENTIONS.md): a pose turned by pi about y is the same pose, so
    # two of three candidates agree although their matrices are 180 deg apart
    flip = R0 @ Rotation.from_rotvec([0, np.pi, 0]).as_matrix()
    other = R0 @ Rotation.from_rotvec([0, 0, np.radians(40.0)]).as_matrix()
    _, k = medoid_pose(np.stack([_T(other), _T(R0), _T(flip)]), "hinge_door")
    assert k in (1, 2)
    _, k = medoid_pose(np.stack([_T(other), _T(R0), _T(flip)]), "hinge_knob")  # without it, the flip is the odd one
    assert k != 2
    assert medoid_pose(T[:1], "hinge_knob")[1] == 0
    with pytest.raises(ShapeError):
        medoid_pose(T[:, :3], "hinge_knob")


def test_predict_batch_keeps_one_of_its_draws_poses():
    torch.manual_seed(0)
    model = SAFAG(TINY).eval()
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=0.03, size=(300, 3)) + [0, 0, 0.6]
    draws = disjoint_samples(pts.astype(np.float32), TINY.n_points, 4)
    assert len(draws) == 4
    T_draws, _ = network_poses(model, draws, np.full(4, CLASS_NAMES.index("hinge_knob")))  # no symmetry
    model.subsets = 4
    T = safag.predict_batch(model, [pts], ["hinge_knob"], refine=False)[0]
    M, k = medoid_pose(T_draws, "hinge_knob")
    assert np.allclose(T, M, atol=1e-6)
    # one draw: the network on draw 0, as before the ensemble
    model.subsets = 1
    assert np.allclose(safag.predict_batch(model, [pts], ["hinge_knob"], refine=False)[0], T_draws[0], atol=1e-6)
    # the knob's rules (core/gapart.py) hold none: predict's refiner leaves the ensemble's pose as it is
    assert np.allclose(safag.predict(model, pts, "hinge_knob"), T_draws[0], atol=1e-9)
