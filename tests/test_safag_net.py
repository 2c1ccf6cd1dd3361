"""SAFAG network: the fused graph-conv op, HyperS3's local frames, shapes, gradients, equivariance."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from safag.config import SafagConfig, TrainConfig
from safag.geometry import pca_frame, quat_to_R, R_to_quat
from safag.losses import total_loss
from safag.net import SAFAG, local_geometry
from safag.ops import gather_mul_max, gather_mul_max_reference, knn


TINY = SafagConfig(n_points=64, widths=(8, 8, 16, 16, 32), head_dim=32, n_candidates=8, noise_dim=4, support_num=2)


def _cloud(n=64, seed=0):
    rng = np.random.default_rng(seed)
    # an anisotropic, skewed blob: distinct PCA eigenvalues and third moments (a generic part)
    p = rng.normal(size=(n, 3)) * [0.04, 0.02, 0.008]
    p[:, 0] += 0.02 * p[:, 1] ** 2 / 0.02 ** 2 * 0.2 + 0.01 * (p[:, 0] > 0)
    return p + [0.05, -0.02, 0.6]


def test_gather_mul_max_matches_reference_and_gradients():
    torch.manual_seed(0)
    B, N, M, SC = 2, 30, 5, 6
    feat = torch.randn(B, N, SC, dtype=torch.float64, requires_grad=True)
    D = torch.randn(3, SC, dtype=torch.float64, requires_grad=True)
    nbr = knn(torch.randn(B, N, 3, dtype=torch.float64), M)
    dirs = torch.nn.functional.normalize(torch.randn(B, N, M, 3, dtype=torch.float64), dim=-1)
    assert torch.allclose(gather_mul_max(feat, dirs, D, nbr), gather_mul_max_reference(feat, dirs, D, nbr))
    assert torch.autograd.gradcheck(lambda f, d: gather_mul_max(f, dirs, d, nbr), (feat, D))
    with_grad = gather_mul_max(feat, dirs, D, nbr)
    with torch.no_grad():  # inference's path, which does not track the winners: the same values exactly
        assert torch.equal(gather_mul_max(feat, dirs, D, nbr), with_grad.detach())


def test_local_frame_is_rotation_equivariant_and_principal():
    pts = torch.tensor(_cloud(200), dtype=torch.float64)[None]
    R = torch.tensor(Rotation.random(random_state=3).as_matrix())
    nbr = knn(pts, 10)
    de, dl, stats, e1 = local_geometry(pts, nbr, power_iters=30)
    de2, dl2, stats2, e1r = local_geometry(pts @ R.T, nbr, power_iters=30)
    # e1 rotates with the input (start vector and sign rule are both equivariant)
    assert torch.allclose(e1r, e1 @ R.T, atol=1e-6)
    # trace and anisotropy of S_i are invariant, hence so is alpha_i
    assert torch.allclose(stats, stats2, atol=1e-6)
    # e1 is the principal eigenvector of the local second moment where it is well separated
    off = pts[0][nbr[0]] - pts[0][:, None]
    S = off.transpose(1, 2) @ off / 10
    ev, V = torch.linalg.eigh(S)
    good = ev[:, 2] > 3 * ev[:, 1]
    assert good.sum() > 10
    cos = (V[good, :, 2] * e1[0, good]).sum(-1).abs()
    assert cos.min() > 0.999


def test_quaternion_round_trip():
    R = torch.tensor(Rotation.random(20, random_state=1).as_matrix(), dtype=torch.float32)
    assert torch.allclose(quat_to_R(R_to_quat(R)), R, atol=1e-5)


def test_pca_frame_equivariant():
    x = torch.tensor(_cloud(300), dtype=torch.float32)
    x = (x - x.mean(0))[None]
    R = torch.tensor(Rotation.random(random_state=5).as_matrix(), dtype=torch.float32)
    v = torch.nn.functional.normalize(torch.tensor([[0.3, 0.1, -1.0]]), dim=-1)
    A, Ar = pca_frame(x, v), pca_frame(x @ R.T, v @ R.T)
    assert torch.allclose(Ar, R @ A, atol=1e-4)
    assert torch.allclose(torch.det(A), torch.ones(1), atol=1e-5)
    assert (A[0, :, 2] @ v[0]) > 0  # the normal axis faces the camera


@pytest.mark.parametrize("layer", ["hypers3", "hs"])
def test_shapes_and_gradients(layer):
    torch.manual_seed(0)
    cfg = SafagConfig(**{**TINY.__dict__, "layer": layer})
    m = SAFAG(cfg)
    B = 9  # one sample of every class: every head and loss term is exercised
    pts = torch.tensor(np.stack([_cloud(64, s) for s in range(B)]), dtype=torch.float32)
    cls = torch.arange(B)
    out = m(pts, cls)
    assert out["R_cp"].shape == (B, 3, 3) and out["t_cp"].shape == (B, 3)
    assert out["R_cand"].shape == (B, 8, 3, 3) and out["scores"].shape == (B, 8)
    assert out["axis_pi"].shape == (B, 3) and out["n1"].shape == (B, 3)
    assert torch.allclose(out["R_cp"] @ out["R_cp"].transpose(1, 2), torch.eye(3).expand(B, 3, 3), atol=1e-5)
    R_gt = torch.tensor(Rotation.random(B, random_state=0).as_matrix(), dtype=torch.float32)
    loss, parts = total_loss(out, pts, R_gt, pts.mean(1), cls, cfg, TrainConfig(), step=0)
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    n_zero = sum(int(p.grad.abs().sum() == 0) for p in m.parameters())
    assert n_zero == 0, f"{n_zero} parameters got no gradient"


def test_prediction_is_rotation_equivariant():
    """With PCA canonicalisation (and no camera prior), rotating the scene about the camera centre
    (points and camera direction together) moves the predicted pose with it."""
    torch.manual_seed(0)
    m = SAFAG(SafagConfig(**{**TINY.__dict__, "camera_prior": False})).eval()
    p = torch.tensor(_cloud(64, 1), dtype=torch.float32)
    R = torch.tensor(Rotation.random(random_state=7).as_matrix(), dtype=torch.float32)
    t = torch.zeros(3)
    with torch.no_grad():
        a = m(p[None], torch.tensor([3]))
        b = m((p @ R.T + t)[None], torch.tensor([3]))
    assert torch.allclose(b["R_cp"][0], R @ a["R_cp"][0], atol=2e-3)
    assert torch.allclose(b["t_cp"][0], R @ a["t_cp"][0] + t, atol=1e-4)
    # without canonicalisation it is not (the raw-point network has no such guarantee)
    m2 = SAFAG(SafagConfig(**{**TINY.__dict__, "pca_canonical": False, "camera_prior": False})).eval()
    with torch.no_grad():
        a2, b2 = m2(p[None], torch.tensor([3])), m2((p @ R.T + t)[None], torch.tensor([3]))
    assert not torch.allclose(b2["R_cp"][0], R @ a2["R_cp"][0], atol=2e-3)


def test_camera_prior_keeps_yaw_equivariance_only():
    """The camera prior sees which way is up (camera -y): turning the scene about the camera's
    vertical axis still moves the pose with it; rolling it about the view axis changes the answer
    (a drawer seen upside down is a different pose, not the same one rotated)."""
    torch.manual_seed(0)
    m = SAFAG(TINY).eval()
    p = torch.tensor(_cloud(64, 1), dtype=torch.float32)
    yaw = torch.tensor(Rotation.from_rotvec([0, 0.7, 0]).as_matrix(), dtype=torch.float32)
    roll = torch.tensor(Rotation.from_rotvec([0, 0, 0.7]).as_matrix(), dtype=torch.float32)
    with torch.no_grad():
        a = m(p[None], torch.tensor([4]))
        b = m((p @ yaw.T)[None], torch.tensor([4]))
        c = m((p @ roll.T)[None], torch.tensor([4]))
    assert torch.allclose(b["R_cp"][0], yaw @ a["R_cp"][0], atol=2e-3)
    assert not torch.allclose(c["R_cp"][0], roll @ a["R_cp"][0], atol=2e-3)
    # the prior's input: camera up and view direction expressed in the canonical frame
    d = SAFAG.camera_directions(a["R_ca"], a["centroid"])
    assert torch.allclose(d[0, :3] @ a["R_ca"][0].T, torch.tensor([0.0, -1.0, 0.0]), atol=1e-5)


def test_fixed_noise_keeps_candidate_identity_in_training():
    """fixed_noise: two training-mode passes over the same input give the same candidates (slot k is
    the same hypothesis every time, so its score can be learned); resampled noise does not."""
    torch.manual_seed(0)
    p = torch.tensor(_cloud(64, 2), dtype=torch.float32)[None].repeat(2, 1, 1)
    for fixed in (True, False):
        m = SAFAG(SafagConfig(**{**TINY.__dict__, "fixed_noise": fixed})).train()
        a, b = m(p, torch.tensor([1, 1])), m(p, torch.tensor([1, 1]))
        assert torch.allclose(a["q_raw"], b["q_raw"], atol=1e-5) == fixed


def test_silenced_modules_leave_predictions_of_an_older_model_unchanged():
    """Fine-tuning (--init) from a checkpoint without camera_prior / slot_scores / mean_pool: after
    silence() those modules add exactly nothing."""
    torch.manual_seed(0)
    added = ("camera_embed", "slot_logits", "mean_embed")
    old = SAFAG(SafagConfig(**{**TINY.__dict__, "camera_prior": False, "slot_scores": False, "mean_pool": False})).eval()
    new = SAFAG(TINY).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert not unexpected and {k.split(".")[0] for k in missing} == set(added)
    p = torch.tensor(_cloud(64, 3), dtype=torch.float32)[None]
    with torch.no_grad():
        before = new(p, torch.tensor([3]))["R_cp"]
        for name in added:
            new.silence(name)
        ref, got = old(p, torch.tensor([3])), new(p, torch.tensor([3]))
    assert not torch.allclose(before, ref["R_cp"], atol=1e-4)  # unsilenced, the new modules do act
    assert torch.allclose(got["R_cp"], ref["R_cp"], atol=1e-6) and torch.allclose(got["t_cp"], ref["t_cp"], atol=1e-6)
