"""Torch rotation helpers for SAFAG: quaternions (always ``quat_wxyz``), tangent maps, PCA frames.

All functions are batched over leading dimensions and differentiable where it makes sense.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

EPS = 1e-8


def quat_mul(a_wxyz: torch.Tensor, b_wxyz: torch.Tensor) -> torch.Tensor:
    """Hamilton product of (..., 4) quaternions."""
    aw, ax, ay, az = a_wxyz.unbind(-1)
    bw, bx, by, bz = b_wxyz.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_conj(q_wxyz: torch.Tensor) -> torch.Tensor:
    return q_wxyz * q_wxyz.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_exp(v: torch.Tensor) -> torch.Tensor:
    """Tangent vector (..., 3) (rotation vector / 2) -> unit quaternion (..., 4)."""
    theta = v.norm(dim=-1, keepdim=True).clamp(min=EPS)
    return torch.cat([torch.cos(theta), torch.sin(theta) * v / theta], dim=-1)


def quat_log(q_wxyz: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (..., 4) with w >= 0 -> tangent vector (..., 3) (half the rotation vector)."""
    w = q_wxyz[..., :1].clamp(-1.0, 1.0)
    xyz = q_wxyz[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True).clamp(min=EPS)
    return torch.atan2(s, w) * xyz / s


def quat_to_R(q_wxyz: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion (normalised here) -> (..., 3, 3) rotation matrix."""
    q = F.normalize(q_wxyz, dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
                       dim=-1).reshape(q.shape[:-1] + (3, 3))


def R_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 4) quaternion wxyz with w >= 0 (no gradient needed: targets)."""
    m = R.reshape(-1, 3, 3)
    t = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = torch.stack([
        torch.stack([1 + t, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        torch.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
        torch.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
    ], 1)  # (n, 4 candidates, 4); pick the best-conditioned one
    best = cand.norm(dim=-1).argmax(dim=1)
    q = F.normalize(cand[torch.arange(m.shape[0]), best], dim=-1)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def axis_angle_R(axis: torch.Tensor, angle_rad: torch.Tensor) -> torch.Tensor:
    """Rodrigues: unit axes (..., 3) and angles (...) -> (..., 3, 3)."""
    a = F.normalize(axis, dim=-1)
    x, y, z = a.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(a.shape[:-1] + (3, 3))
    s = torch.sin(angle_rad)[..., None, None]
    c = torch.cos(angle_rad)[..., None, None]
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(Kx.shape)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


def rot_dist(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """(1 - cos(angle)) / 2 in [0, 1] between (..., 3, 3) rotations: smooth, 0 iff equal."""
    tr = (R_a * R_b).sum(dim=(-1, -2))
    return ((3.0 - tr) / 4.0).clamp(min=0.0)


def rot_angle(R_a: torch.Tensor, R_b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """The angle (radians, [0, pi]) between (..., 3, 3) rotations, as atan2(sin, cos) of their
    relative rotation: its pull stays 1 per radian down to zero, where (1 - cos) / 2 fades (its slope
    is sin / 2). ``eps`` keeps the sine's square root differentiable at the identity (an offset of
    sqrt(eps) = 1e-6 rad there)."""
    R = R_a.transpose(-1, -2) @ R_b
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sqrt((w * w).sum(-1) / 4 + eps)
    return torch.atan2(sin, cos)


ROT_DISTANCES = {"chordal": rot_dist, "angle": rot_angle}


def rot_angle_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    tr = (R_a * R_b).sum(dim=(-1, -2))
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0)))


def pca_frame(pts: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """Sign-stable principal-axis frame of centred (B, N, 3) points -> (B, 3, 3), columns = axes.

    Axes by decreasing variance. The third (the visible surface's normal for a partial view) points
    towards the camera (``view`` (B, 3): from the points towards the camera); the first points where
    the points' third moment along it is positive; the second completes a right-handed frame.
    Rotating the points and the camera direction together rotates the frame with them:
    ``pca_frame(P @ R.T, v @ R.T) = R @ pca_frame(P, v)`` for a generic cloud.
    """
    cov = pts.transpose(1, 2) @ pts / pts.shape[1]
    _, vecs = torch.linalg.eigh(cov.double())  # ascending eigenvalues
    vecs = vecs.flip(-1).to(pts.dtype)
    a0, a2 = vecs[:, :, 0], vecs[:, :, 2]
    skew = ((pts @ a0[..., None]).squeeze(-1) ** 3).sum(1, keepdim=True)
    a0 = a0 * torch.where(skew < 0, -1.0, 1.0).to(pts.dtype)
    a2 = a2 * torch.where((a2 * view).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(pts.dtype)
    a1 = torch.cross(a2, a0, dim=-1)
    return torch.stack([a0, a1, a2], dim=-1)
