"""SAFAG's annotation-free symmetry losses: zero at every equivalent pose, positive elsewhere."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from safag.config import SafagConfig
from safag.geometry import ROT_DISTANCES, axis_angle_R, rot_angle, rot_dist
from safag.losses import (axis_loss, candidate_term, diversity_loss, mirror_axes, mirror_chamfer, mirror_loss,
                          pair_scores_from_chamfer, plain_loss, symmetric_rotation_loss, warmup_best_axis)


R_GT = torch.tensor(Rotation.random(4, random_state=2).as_matrix())
EX, EY, EZ = torch.eye(3, dtype=torch.float64)


def _rot(axis, deg, n=4):
    return axis_angle_R(axis.expand(n, 3), torch.full((n,), math.radians(deg), dtype=torch.float64))


# a 20 degree tilt: (1 - cos 20) / 2 = 0.030 chordal, 0.349 rad as the angle, less the soft minimum's
# own value at the truth (0.26-0.31 rad measured for N_eq 18-72 at beta 10)
TILT_20 = {"chordal": 0.02, "angle": 0.2}
# the soft minimum's ripple between equivalents 360 / N_eq apart, at 7.3 degrees: ~0 for the chordal
# distance (beta 10 makes it nearly flat), up to 0.10 rad with the angle and N_eq = 18 (measured)
RIPPLE = {"chordal": 1e-3, "angle": 0.12}


def test_rot_angle_is_the_angle_and_pulls_near_zero():
    for deg in (0.0, 0.5, 20.0, 90.0, 179.0):
        assert torch.allclose(rot_angle(R_GT, R_GT @ _rot(EY, deg)), torch.full((4,), math.radians(deg), dtype=torch.float64),
                              atol=2e-6)  # sqrt(eps) = 1e-6 rad at the identity
    # the slope per radian of error at 0.5 degrees: 1 for the angle, sin(0.5 deg) / 2 = 0.0044 chordal
    a = torch.tensor(math.radians(0.5), dtype=torch.float64, requires_grad=True)
    R = R_GT[:1] @ axis_angle_R(EX[None], a[None])
    (g_angle,) = torch.autograd.grad(rot_angle(R, R_GT[:1]).sum(), a)
    (g_chord,) = torch.autograd.grad(rot_dist(R_GT[:1] @ axis_angle_R(EX[None], a[None]), R_GT[:1]).sum(), a)
    assert abs(float(g_angle) - 1.0) < 1e-6 and abs(float(g_chord) - math.sin(math.radians(0.5)) / 2) < 1e-9


@pytest.mark.parametrize("dist_name", sorted(ROT_DISTANCES))
@pytest.mark.parametrize("n_eq", [18, 36, 72])
def test_axis_loss_zero_on_every_equivalent_pose(n_eq, dist_name):
    dist = ROT_DISTANCES[dist_name]
    z = EZ.expand(4, 3)
    for k in range(n_eq):
        L = axis_loss(R_GT @ _rot(EZ, 360.0 * k / n_eq), R_GT, z, n_eq, beta=10.0, dist=dist)
        assert L.abs().max() < 1e-6  # rot_angle's 1e-6 rad floor at the identity (float64 otherwise)
    # any angle about the axis (the continuous symmetry) is also (near) free: at most the ripple
    assert axis_loss(R_GT @ _rot(EZ, 7.3), R_GT, z, n_eq, dist=dist).abs().max() < RIPPLE[dist_name]
    # tilting the axis is not free
    tilt = axis_loss(R_GT @ _rot(EX, 20.0), R_GT, z, n_eq, dist=dist)
    assert (tilt > TILT_20[dist_name]).all()


def test_axis_loss_depends_on_the_predicted_axis():
    # the same pose error is free about the right axis and costly about the wrong one
    R = R_GT @ _rot(EZ, 90.0)
    assert axis_loss(R, R_GT, EZ.expand(4, 3)).abs().max() < 1e-9
    assert (axis_loss(R, R_GT, EX.expand(4, 3)) > 0.3).all()


def test_warmup_picks_the_true_axis():
    R = R_GT @ _rot(EY, 50.0) @ _rot(EX, 2.0)
    assert (warmup_best_axis(R, R_GT, SafagConfig()) == 1).all()


@pytest.mark.parametrize("dist_name", sorted(ROT_DISTANCES))
def test_mirror_loss_zero_for_equivalents_of_true_pairs_only(dist_name):
    dist = ROT_DISTANCES[dist_name]
    normals = mirror_axes(EX.expand(4, 3), EY.expand(4, 3))  # columns x, y, z
    ones = torch.ones(4, 3, dtype=torch.float64)
    assert mirror_loss(R_GT, R_GT, normals, ones, dist=dist).abs().max() < 1e-6
    for k, axis in enumerate((EX, EY, EZ)):
        assert mirror_loss(R_GT @ _rot(axis, 180.0), R_GT, normals, ones, dist=dist).abs().max() < 1e-6
    # a pose that is no equivalent costs (90 degrees from every equivalent: 0.5 chordal, 1.57 rad)
    assert (mirror_loss(R_GT @ _rot(EZ, 90.0), R_GT, normals, ones, dist=dist) > 0.3).all()
    # a pair with a low score (not a mirror pair of the points) does not make its rotation free
    low = torch.tensor([[1.0, 1e-3, 1.0]], dtype=torch.float64).expand(4, 3)
    assert (mirror_loss(R_GT @ _rot(EY, 180.0), R_GT, normals, low, dist=dist) > 0.5).all()
    assert mirror_loss(R_GT @ _rot(EZ, 180.0), R_GT, normals, low, dist=dist).abs().max() < 1e-6


def test_candidate_term_mean_and_min():
    l_cand = torch.tensor([[0.0, 0.2, 0.4], [0.3, 0.3, 0.0]])
    assert torch.allclose(candidate_term(l_cand, "mean"), torch.tensor([0.2, 0.2]))
    assert torch.allclose(candidate_term(l_cand, "min"), torch.tensor([0.0, 0.0]))
    with pytest.raises(ValueError, match="candidate_loss"):
        candidate_term(l_cand, "max")


def test_plain_loss_zero_only_at_truth():
    assert plain_loss(R_GT, R_GT).abs().max() < 1e-12
    assert (plain_loss(R_GT @ _rot(EZ, 180.0), R_GT) > 0.99).all()
    assert plain_loss(R_GT, R_GT, rot_angle).abs().max() < 2e-6
    assert (plain_loss(R_GT @ _rot(EZ, 180.0), R_GT, rot_angle) > 3.14).all()


def test_dispatch_by_symmetry_type_and_ablation():
    R = R_GT @ _rot(EZ, 40.0)
    sym = torch.tensor([0, 1, 2, 1])
    normals = mirror_axes(EX.expand(4, 3), EY.expand(4, 3))
    L = symmetric_rotation_loss(R, R_GT, sym, EZ.expand(4, 3), normals, torch.ones(4, 3, dtype=torch.float64), SafagConfig())
    assert L[0] > 0.1 and L[1].abs() < 1e-3 and L[2] > 0.05 and L[3].abs() < 1e-3
    plain = symmetric_rotation_loss(R, R_GT, sym, EZ.expand(4, 3), normals, torch.ones(4, 3, dtype=torch.float64),
                                    SafagConfig(symmetry_aware=False))
    assert torch.allclose(plain, plain_loss(R, R_GT))


def test_mirror_chamfer_scores_true_planes():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (400, 3)) * [1.0, 0.5, 0.2]
    p = torch.tensor(np.concatenate([p, p * [-1, 1, 1]]), dtype=torch.float64)[None]  # mirror-symmetric in x
    p[..., 1] += 0.3 * (p[..., 1] > 0)  # but not in y
    ch = mirror_chamfer(p, torch.eye(3, dtype=torch.float64)[None])
    assert ch[0, 0] < 1e-9 and ch[0, 1] > 0.05
    s = pair_scores_from_chamfer(ch, 0.05)
    assert s.shape == (1, 3) and s[0, 1] > s[0, 0]  # the pair (x, z) -> rotation about y scores best


def test_diversity_loss_range():
    q = torch.nn.functional.normalize(torch.randn(2, 512, 4, dtype=torch.float64), dim=-1)
    assert diversity_loss(q).sub(0.25).abs().max() < 0.02  # spread uniformly: 1/4
    assert diversity_loss(q[:, :1].expand(-1, 8, -1)).sub(1).abs().max() < 1e-9  # collapsed: 1
