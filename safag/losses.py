"""SAFAG's annotation-free symmetry losses. Only the class's symmetry type (none / axis / mirror)
is given; never its axis or planes.

A distance d(R_a, R_b) between rotations is either the angle in radians (``"angle"``, the paper's)
or (1 - cos angle) / 2 in [0, 1] (``"chordal"``, the first checkpoints'; its pull fades near zero).
The soft minimum over a set of equivalent truths {R_gt Q_e} with weights m_e is
S = -1/beta log sum_e m_e exp(-beta d_e).

Decision (the paper leaves it open): each symmetric loss is S(R_pred) - S(R_gt), the soft minimum
measured relative to its value at the truth. For the N_eq rotations about an axis the multiset of
distances from any equivalent pose is the same (a cyclic group; both distances depend on the angle
alone), so the loss is exactly 0 at every one of the N_eq equivalent poses (and ~0 for any rotation
about the axis, the continuous symmetry), and positive away from them; the plain soft minimum would
carry a constant negative bias that depends on beta and N_eq. For mirror classes the weights m_e are
the plane-pair scores, so an equivalent pose costs -1/beta log m_e: zero exactly when that plane pair
is a perfect mirror pair.

The K candidates' term (``TrainConfig.candidate_loss``): ``"mean"``, the mean over the candidates of
each one's symmetric loss (the paper and its code); ``"min"``, winner-takes-all over K.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .geometry import ROT_DISTANCES, axis_angle_R, rot_dist

AXES = torch.eye(3)


def soft_min(d: torch.Tensor, beta: float, log_w: torch.Tensor | None = None) -> torch.Tensor:
    """-1/beta log sum_e w_e exp(-beta d_e) over the last dimension."""
    z = -beta * d if log_w is None else -beta * d + log_w
    return -torch.logsumexp(z, dim=-1) / beta


def axis_equivalents(n_p: torch.Tensor, n_eq: int) -> torch.Tensor:
    """Rotations 2 pi k / n_eq about part-frame axes n_p (B, 3) -> (B, n_eq, 3, 3)."""
    ang = torch.arange(n_eq, dtype=n_p.dtype, device=n_p.device) * (2 * math.pi / n_eq)
    return axis_angle_R(n_p[:, None].expand(-1, n_eq, -1), ang[None].expand(n_p.shape[0], -1))


def _rel_dists(R_pred: torch.Tensor, R_eq: torch.Tensor, dist=rot_dist) -> torch.Tensor:
    """R_pred (B, [K,] 3, 3) against R_eq (B, E, 3, 3) -> (B, [K,] E)."""
    if R_pred.dim() == 4:
        return dist(R_pred[:, :, None], R_eq[:, None])
    return dist(R_pred[:, None], R_eq)


def axis_loss(R_pred, R_gt, n_p, n_eq: int = 36, beta: float = 10.0, dist=rot_dist) -> torch.Tensor:
    """Axis classes. R_pred (B,[K,]3,3), R_gt (B,3,3), n_p (B,3) the predicted axis in the part
    frame; ``dist`` a distance of ROT_DISTANCES. Returns (B,[K])."""
    R_eq = R_gt[:, None] @ axis_equivalents(n_p, n_eq)
    ref = soft_min(dist(R_gt[:, None], R_eq), beta)  # constant: depends only on the angles
    s = soft_min(_rel_dists(R_pred, R_eq, dist), beta)
    return s - (ref[:, None] if s.dim() == 2 else ref)


def mirror_axes(n1: torch.Tensor, n2: torch.Tensor) -> torch.Tensor:
    """Plane normals n1, n2 (B,3) (orthonormal) and n3 = n1 x n2 -> (B, 3, 3), columns n1 n2 n3.
    The two reflections in a pair of orthogonal planes compose to a rotation by pi about the
    third normal: pair (n2, n3) -> axis n1, (n1, n3) -> n2, (n1, n2) -> n3."""
    return torch.stack([n1, n2, torch.cross(n1, n2, dim=-1)], dim=-1)


def mirror_loss(R_pred, R_gt, normals, pair_scores, beta: float = 10.0, dist=rot_dist) -> torch.Tensor:
    """Mirror classes. normals (B,3,3) columns n1 n2 n3 (part frame); pair_scores (B,3) in (0, 1]:
    the score of the plane pair whose composition rotates about column k. Equivalents: identity
    (weight 1) and pi about each n_k (weight pair_scores[:, k]). Returns (B,[K])."""
    B = R_gt.shape[0]
    Q = torch.cat([torch.eye(3, dtype=R_gt.dtype, device=R_gt.device).expand(B, 1, 3, 3),
                   axis_angle_R(normals.transpose(1, 2), torch.full((B, 3), math.pi, dtype=R_gt.dtype, device=R_gt.device))], 1)
    R_eq = R_gt[:, None] @ Q
    log_w = torch.cat([torch.zeros(B, 1, dtype=R_gt.dtype, device=R_gt.device), torch.log(pair_scores.clamp(min=1e-6))], 1)
    ref = soft_min(dist(R_gt[:, None], R_eq), beta, log_w)
    d = _rel_dists(R_pred, R_eq, dist)
    s = soft_min(d, beta, log_w[:, None] if d.dim() == 3 else log_w)
    return s - (ref[:, None] if s.dim() == 2 else ref)


def plain_loss(R_pred, R_gt, dist=rot_dist) -> torch.Tensor:
    """Asymmetric classes (and the no-symmetry ablation): the plain distance. (B,[K])."""
    return dist(R_pred, R_gt[:, None] if R_pred.dim() == 4 else R_gt)


def mirror_chamfer(pts_p: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Bidirectional Chamfer between part-frame points (B,N,3) and their reflections in the planes
    through the origin with normals (B,3,P) -> (B,P) mean nearest distance (points' units)."""
    out = []
    for k in range(normals.shape[-1]):
        n = normals[:, :, k]
        refl = pts_p - 2 * (pts_p @ n[..., None]) * n[:, None]
        d = torch.cdist(pts_p, refl)
        out.append(0.5 * (d.min(2).values.mean(1) + d.min(1).values.mean(1)))
    return torch.stack(out, dim=-1)


def pair_scores_from_chamfer(ch: torch.Tensor, tau: float) -> torch.Tensor:
    """Plane scores exp(-chamfer / tau) (B,3) -> pair scores for the rotation about each normal:
    the product of the other two planes' scores."""
    s = torch.exp(-ch / tau)
    return torch.stack([s[:, 1] * s[:, 2], s[:, 0] * s[:, 2], s[:, 0] * s[:, 1]], dim=-1)


def warmup_best_axis(R_pred, R_gt, cfg, dist=rot_dist) -> torch.Tensor:
    """Warm-up for axis classes: try x, y and z as the axis and keep the best. (B,) index."""
    B = R_gt.shape[0]
    per_axis = torch.stack([axis_loss(R_pred, R_gt, AXES[k].to(R_gt).expand(B, 3), cfg.n_eq, cfg.beta, dist)
                            for k in range(3)], dim=-1)
    return per_axis.argmin(-1)


def symmetric_rotation_loss(R_pred, R_gt, sym, axis_n, normals, pair_scores, cfg, dist=rot_dist) -> torch.Tensor:
    """Rotation loss by symmetry type ``sym`` (B,) (0 none, 1 axis, 2 mirror): R_pred (B,3,3) or
    candidates (B,K,3,3); axis_n (B,3) the axis used for axis classes (learned, or the warm-up's
    pick); normals (B,3,3) and pair_scores (B,3) for mirror classes. -> (B,) or (B,K)."""
    plain = plain_loss(R_pred, R_gt, dist)
    if not cfg.symmetry_aware:
        return plain
    ax = axis_loss(R_pred, R_gt, axis_n, cfg.n_eq, cfg.beta, dist)
    mi = mirror_loss(R_pred, R_gt, normals, pair_scores, cfg.beta, dist)
    s = sym.view(-1, *([1] * (plain.dim() - 1)))
    return torch.where(s == 1, ax, torch.where(s == 2, mi, plain))


CANDIDATE_LOSSES = ("mean", "min")


def candidate_term(l_cand: torch.Tensor, kind: str) -> torch.Tensor:
    """The K candidates' symmetric losses (B, K) -> (B,): their mean (the paper's) or their minimum
    (winner-takes-all)."""
    if kind == "mean":
        return l_cand.mean(dim=1)
    if kind == "min":
        return l_cand.min(dim=1).values
    raise ValueError(f"candidate_loss {kind!r}: choose one of {CANDIDATE_LOSSES}")


def diversity_loss(q: torch.Tensor) -> torch.Tensor:
    """Mean squared cosine between distinct candidates (B,K,4): 1/4 when spread uniformly on S3,
    1 when collapsed onto one."""
    K = q.shape[1]
    c2 = (q @ q.transpose(1, 2)) ** 2
    return (c2.sum((1, 2)) - K) / (K * (K - 1))


def translation_loss(t_pred, t_gt, scale) -> torch.Tensor:
    """Smooth L1 in the input's normalised units (scale = the points' RMS radius). (B,)"""
    return F.smooth_l1_loss(t_pred / scale[:, None], t_gt / scale[:, None], reduction="none", beta=0.05).sum(-1)


def total_loss(out: dict, pts_c, R_gt, t_gt, cls_idx, cfg, tcfg, step: int, batch_cls=None) -> tuple:
    """The training objective. pts_c (B,N,3), R_gt (B,3,3), t_gt (B,3), cls_idx (B,).
    Returns (scalar loss, dict of float parts for the log).

    Every term is a mean over the batch's samples but two: the axis warm-up and the mirror Chamfer term
    average over the batch's axis or mirror samples only. ``batch_cls`` (B_global,): the classes of the
    whole global batch when this call sees one rank's share of it (DDP, safag/distributed.py); those two
    terms are then this share's sum over the global batch's count, times the number of shares, so the
    mean over ranks (DDP's gradient average, the logged parts') is exactly the global batch's term."""
    from .net import CLASS_SYM

    sym = CLASS_SYM.to(cls_idx.device)[cls_idx]
    B = R_gt.shape[0]
    scale = out["scale"]
    # mirror-consistency of the points in the (given) true part frame, normalised units
    sub = pts_c[:, :: max(1, pts_c.shape[1] // 256)]
    pts_p = (sub - t_gt[:, None]) @ R_gt / scale[:, None, None]
    normals = mirror_axes(out["n1"], out["n2"])
    ch = mirror_chamfer(pts_p, normals)
    pairs = pair_scores_from_chamfer(ch, cfg.chamfer_tau)
    dist = ROT_DISTANCES[tcfg.rot_distance]
    warm = cfg.symmetry_aware and step < tcfg.warmup_axis_steps
    if warm:
        best_axis = warmup_best_axis(out["R_cp"].detach(), R_gt, cfg, dist)
        axis_n = AXES.to(R_gt)[best_axis]
    else:
        axis_n = out["axis_pi"]
    l_rot = symmetric_rotation_loss(out["R_cp"], R_gt, sym, axis_n, normals, pairs, cfg, dist)
    l_cand = symmetric_rotation_loss(out["R_cand"], R_gt, sym, axis_n, normals, pairs, cfg, dist)
    l_min, best = l_cand.min(dim=1)
    l_cands = candidate_term(l_cand, tcfg.candidate_loss)
    l_score = F.cross_entropy(out["scores"], best.detach())
    l_expect = (out["weights"] * l_cand.detach()).sum(1)  # the scores learn which candidates are good
    l_div = diversity_loss(out["q_raw"]).mean()
    l_t = translation_loss(out["t_cp"], t_gt, scale)
    is_axis, is_mirror = (sym == 1).float(), (sym == 2).float()
    if batch_cls is None:
        n_axis, n_mirror = is_axis.sum().clamp(min=1), is_mirror.sum().clamp(min=1)
    else:  # one rank's share: the global batch's counts, per share
        sym_all, shares = CLASS_SYM.to(cls_idx.device)[batch_cls], len(batch_cls) / B
        n_axis, n_mirror = ((sym_all == c).float().sum().clamp(min=1) / shares for c in (1, 2))
    l_axis = (F.cross_entropy(out["axis_logits"], best_axis, reduction="none") * is_axis).sum() / n_axis \
        if warm else torch.zeros((), device=R_gt.device)
    l_ch = (ch[:, :2].mean(-1) * is_mirror).sum() / n_mirror if cfg.symmetry_aware else torch.zeros((), device=R_gt.device)
    loss = (l_rot.mean() + tcfg.w_cand * l_cands.mean() + tcfg.w_score * l_score + tcfg.w_expect * l_expect.mean()
            + tcfg.w_div * l_div
            + tcfg.w_trans * l_t.mean() + l_axis + tcfg.w_chamfer * l_ch)
    parts = {k: float(v.detach().mean()) for k, v in (("loss", loss), ("rot", l_rot), ("cand", l_cands), ("cand_min", l_min), ("score", l_score), ("expect", l_expect),
                                                     ("div", l_div), ("trans", l_t), ("axis", l_axis), ("chamfer", l_ch))}
    return loss, parts
