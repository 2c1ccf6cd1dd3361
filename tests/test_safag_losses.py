"""SAFAG's annotation-free symmetry losses: zero at every equivalent pose, positive elsewhere."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from safag.config import SafagConfig
from safag.geometry import axis_angle_R
from safag.losses import (axis_loss, diversity_loss, mirror_axes, mirror_chamfer, mirror_loss,
                          pair_scores_from_chamfer, plain_loss, symmetric_rotation_loss, warmup_best_axis)


R_GT = torch.tensor(Rotation.random(4, random_state=2).as_matrix())
EX, EY, EZ = torch.eye(3, dtype=torch.float64)


def _rot(axis, deg, n=4):
    return axis_angle_R(axis.expand(n, 3), torch.full((n,), math.radians(deg), dtype=torch.float64))


@pytest.mark.parametrize("n_eq", [18, 36, 72])
def test_axis_loss_zero_on_every_equivalent_pose(n_eq):
    z = EZ.expand(4, 3)
    for k in range(n_eq):
        L = axis_loss(R_GT @ _rot(EZ, 360.0 * k / n_eq), R_GT, z, n_eq, beta=10.0)
        assert L.abs().max() < 1e-9
    # any angle about the axis (the continuous symmetry) is also (near) free
    assert axis_loss(R_GT @ _rot(EZ, 7.3), R_GT, z, n_eq).abs().max() < 1e-3
    # tilting the axis is not: 20 degrees off costs about (1 - cos 20) / 2 = 0.03
    tilt = axis_loss(R_GT @ _rot(EX, 20.0), R_GT, z, n_eq)
    assert (tilt > 0.02).all()


def test_axis_loss_depends_on_the_predicted_axis():
    # the same pose error is free about the right axis and costly about the wrong one
    R = R_GT @ _rot(EZ, 90.0)
    assert axis_loss(R, R_GT, EZ.expand(4, 3)).abs().max() < 1e-9
    assert (axis_loss(R, R_GT, EX.expand(4, 3)) > 0.3).all()


def test_warmup_picks_the_true_axis():
    R = R_GT @ _rot(EY, 50.0) @ _rot(EX, 2.0)
    assert (warmup_best_axis(R, R_GT, SafagConfig()) == 1).all()


def test_mirror_loss_zero_for_equivalents_of_true_pairs_only():
    normals = mirror_axes(EX.expand(4, 3), EY.expand(4, 3))  # columns x, y, z
    ones = torch.ones(4, 3, dtype=torch.float64)
    assert mirror_loss(R_GT, R_GT, normals, ones).abs().max() < 1e-9
    for k, axis in enumerate((EX, EY, EZ)):
        assert mirror_loss(R_GT @ _rot(axis, 180.0), R_GT, normals, ones).abs().max() < 1e-9
    # a pose that is no equivalent costs
    assert (mirror_loss(R_GT @ _rot(EZ, 90.0), R_GT, normals, ones) > 0.3).all()
    # a pair with a low score (not a mirror pair of the points) does not make its rotation free
    low = torch.tensor([[1.0, 1e-3, 1.0]], dtype=torch.float64).expand(4, 3)
    assert (mirror_loss(R_GT @ _rot(EY, 180.0), R_GT, normals, low) > 0.5).all()
    assert mirror_loss(R_GT @ _rot(EZ, 180.0), R_GT, normals, low).abs().max() < 1e-9


def test_plain_loss_zero_only_at_truth():
    assert plain_loss(R_GT, R_GT).abs().max() < 1e-12
    assert (plain_loss(R_GT @ _rot(EZ, 180.0), R_GT) > 0.99).all()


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
