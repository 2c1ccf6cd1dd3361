"""The SAFAG network: HyperS3 graph-convolution backbone, K-candidate rotation head, translation
head and symmetry network.

Frames: the input is (B, N, 3) camera-frame points in metres. The model centres them on their
centroid, scales by their RMS radius and (``pca_canonical``) rotates them into their sign-stable
PCA frame ``R_ca`` (a = canonicalised input frame; the normal axis points to the camera); every head works there and the outputs are
composed back: ``R_cp = R_ca @ R_ap``, ``t_cp = centroid + scale * R_ca @ t_a``. So the whole
prediction is equivariant to rotations about the camera centre by construction (tests/test_safag_net.py checks it).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from core.gapart import CLASSES

from .config import SafagConfig
from .geometry import pca_frame, quat_conj, quat_exp, quat_log, quat_mul, quat_to_R
from .ops import gather, gather_mul_max, knn, surface_max
from .refine import RefineConfig

N_CLASSES = len(CLASSES)
SYM_CODE = {"none": 0, "axis": 1, "mirror": 2}
CLASS_SYM = torch.tensor([SYM_CODE[c.symmetry_type] for c in CLASSES])  # by class index (id - 1)


@torch.no_grad()
def local_geometry(pts: torch.Tensor, nbr: torch.Tensor, power_iters: int = 8):
    """HyperS3's per-point local analysis.

    pts (B, N, 3), nbr (B, N, M). Offsets R_ij = p_j - p_i; second moment S_i = mean_j R_ij R_ij^T;
    principal direction e1 by ``power_iters`` power-iteration steps started from the longest offset
    (deterministic and rotation-equivariant, unlike the paper's single random step), its sign chosen
    so the offsets' third moment along it is >= 0 (sign-stable); local frame E_i = [e1, e2, e3] with
    e2 from the reference [1,0,0] ([0,1,0] when |e1.x| > 0.9). Returns unit Euclidean directions
    (B, N, M, 3), unit local-frame directions (B, N, M, 3), stats (B, N, 2) = (log trace S_i,
    lambda1 / trace), and e1 (B, N, 3).
    """
    R = gather(pts, nbr) - pts[:, :, None]
    M = R.shape[2]
    S = R.transpose(-1, -2) @ R / M  # (B, N, 3, 3)
    j = R.norm(dim=-1).argmax(dim=-1)
    v = torch.gather(R, 2, j[..., None, None].expand(-1, -1, 1, 3)).squeeze(2)
    v = F.normalize(v, dim=-1)
    for _ in range(power_iters):
        v = F.normalize((S @ v[..., None]).squeeze(-1), dim=-1)
    third = ((R * v[:, :, None]).sum(-1) ** 3).sum(-1)
    e1 = v * torch.where(third < 0, -1.0, 1.0)[..., None]
    ref = torch.zeros_like(e1)
    near_x = e1[..., 0].abs() > 0.9
    ref[..., 0] = (~near_x).float()
    ref[..., 1] = near_x.float()
    e2 = F.normalize(ref - (ref * e1).sum(-1, keepdim=True) * e1, dim=-1)
    e3 = torch.cross(e1, e2, dim=-1)
    E = torch.stack([e1, e2, e3], dim=-1)  # (B, N, 3, 3), columns e1 e2 e3
    local = R @ E  # offsets' coordinates in the local frame
    tr = S.diagonal(dim1=-2, dim2=-1).sum(-1).clamp(min=1e-12)
    lam1 = ((S @ e1[..., None]).squeeze(-1) * e1).sum(-1)
    stats = torch.stack([torch.log(tr), lam1 / tr], dim=-1)
    return F.normalize(R, dim=-1), F.normalize(local, dim=-1), stats, e1


def _support_param(c: int, s: int) -> nn.Parameter:
    stdv = 1.0 / math.sqrt(s * c)
    return nn.Parameter(torch.empty(3, s * c).uniform_(-stdv, stdv))


class HSConv(nn.Module):
    """One HS-Pose graph layer with HyperS3's two branches (``hypers3``) or the Euclidean branch
    only (``hs``, the plain HS layer): 3D-GCN support kernels + STE (a linear map of the input
    feature added to the output) + ORL (the neighbourhood-max global context, residual).
    ``in_c = 0`` makes the surface layer (directions only, no input feature)."""

    def __init__(self, in_c: int, out_c: int, support_num: int, hypers3: bool):
        super().__init__()
        self.in_c, self.out_c, self.S, self.hypers3 = in_c, out_c, support_num, hypers3
        branches = 2 if hypers3 else 1
        self.D = nn.ParameterList([_support_param(out_c, support_num) for _ in range(branches)])
        if in_c > 0:
            self.W = nn.ModuleList([nn.Linear(in_c, (support_num + 1) * out_c) for _ in range(branches)])
        self.ste = nn.Linear(in_c if in_c > 0 else 3, out_c, bias=False)
        self.orl = nn.Linear(2 * out_c, out_c, bias=False)
        if hypers3:
            self.alpha = nn.Sequential(nn.Linear(2, 16), nn.ReLU(), nn.Linear(16, 1))

    def _branch(self, b: int, feat, dirs, nbr):
        B, N, M = nbr.shape
        S, C = self.S, self.out_c
        if self.in_c == 0:  # surface layer: max_j relu(dir . d) averaged over supports
            return surface_max(dirs, self.D[b]).view(B, N, S, C).mean(2)
        f = self.W[b](feat)
        center, support = f[..., :C], f[..., C:].contiguous()
        act = gather_mul_max(support, dirs, self.D[b], nbr)
        return center + act.view(B, N, S, C).mean(2)

    def forward(self, pts, feat, nbr, nbr_spatial, power_iters: int = 8):
        """pts (B, N, 3), feat (B, N, in_c) or None, nbr (B, N, M) the receptive field (spatial in
        the first layer, feature space after), nbr_spatial (B, N, M) for ORL. -> (B, N, out_c)."""
        dirs_e, dirs_l, stats, _ = local_geometry(pts, nbr, power_iters)
        out = self._branch(0, feat, dirs_e, nbr)
        if self.hypers3:
            a = torch.sigmoid(self.alpha(stats))  # alpha_i from (trace, anisotropy) of S_i
            out = a * self._branch(1, feat, dirs_l, nbr) + (1 - a) * out
        ctx = gather(out, nbr_spatial).max(dim=2).values.mean(dim=1, keepdim=True).expand_as(out)
        out = out + self.orl(torch.cat([out, ctx], dim=-1))
        return out + self.ste(pts if self.in_c == 0 else feat)


class Backbone(nn.Module):
    """(128, 128, pool, 256, 256, pool, 512) as 3D-GCN / HS-Pose; returns the global feature (the max
    over points of every layer) and, with ``mean_pool``, the mean over points of every layer (else None)."""

    def __init__(self, cfg: SafagConfig):
        super().__init__()
        w = cfg.widths
        h = cfg.layer == "hypers3"
        self.cfg = cfg
        self.convs = nn.ModuleList([HSConv(0, w[0], cfg.support_num, h), HSConv(w[0], w[1], cfg.support_num, h),
                                    HSConv(w[1], w[2], cfg.support_num, h), HSConv(w[2], w[3], cfg.support_num, h),
                                    HSConv(w[3], w[4], cfg.support_num, h)])
        self.bns = nn.ModuleList([nn.BatchNorm1d(c) for c in w])
        self.out_dim = sum(w)

    def _layer(self, i, pts, feat, nbr_sp):
        nbr = nbr_sp if feat is None else knn(feat.detach(), nbr_sp.shape[2])
        f = self.convs[i](pts, feat, nbr, nbr_sp, self.cfg.power_iters)
        return F.relu(self.bns[i](f.transpose(1, 2)).transpose(1, 2))

    def _pool(self, pts, feat, nbr_sp):
        # max over the 4 nearest neighbours, then keep every pool_rate-th point (the input order is
        # random already; a fixed stride keeps inference deterministic)
        pooled = gather(feat, nbr_sp[:, :, :4]).max(dim=2).values
        r = self.cfg.pool_rate
        return pts[:, ::r].contiguous(), pooled[:, ::r].contiguous()

    def forward(self, pts):
        M = min(self.cfg.n_neighbors, pts.shape[1] // self.cfg.pool_rate ** 2 - 1)
        nb0 = knn(pts, M)
        f0 = self._layer(0, pts, None, nb0)
        f1 = self._layer(1, pts, f0, nb0)
        p1, g1 = self._pool(pts, f1, nb0)
        nb1 = knn(p1, M)
        f2 = self._layer(2, p1, g1, nb1)
        f3 = self._layer(3, p1, f2, nb1)
        p2, g2 = self._pool(p1, f3, nb1)
        nb2 = knn(p2, M)
        f4 = self._layer(4, p2, g2, nb2)
        fs = (f0, f1, f2, f3, f4)
        g = torch.cat([f.max(dim=1).values for f in fs], dim=-1)
        return g, (torch.cat([f.mean(dim=1) for f in fs], dim=-1) if self.cfg.mean_pool else None)


def _mlp(*dims):
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def candidate_stats(q: torch.Tensor):
    """The candidate encoder's statistics of (B, K, 4) unit quaternions (wxyz).

    Signs aligned to candidate 0; mean quaternion q_bar; tangent residuals r_k = log(q_bar^-1 q_k);
    their mean; the mean squared cosine; eigenvalues (descending) and sign-normalised eigenvectors of
    their second moment (the eigen-decomposition carries no gradient: degenerate spectra make it
    unstable). Returns (q_aligned (B,K,4), q_bar (B,4), r (B,K,3), stats (B,20)).
    """
    s = torch.where((q * q[:, :1]).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    qa = q * s
    qbar = F.normalize(qa.mean(1), dim=-1)
    rel = quat_mul(quat_conj(qbar)[:, None].expand_as(qa), qa)
    rel = rel * torch.where(rel[..., :1] < 0, -1.0, 1.0)
    r = quat_log(rel)
    cos2 = ((qa * qbar[:, None]).sum(-1) ** 2).mean(1, keepdim=True)
    with torch.no_grad():
        C = r.transpose(1, 2) @ r / r.shape[1]
        ev, V = torch.linalg.eigh(C.double() + 1e-12 * torch.eye(3, dtype=torch.float64, device=C.device))
        ev, V = ev.flip(-1).float(), V.flip(-1).float()
        big = V.abs().argmax(dim=1, keepdim=True)
        V = V * torch.where(torch.gather(V, 1, big) < 0, -1.0, 1.0)
    stats = torch.cat([qbar, r.mean(1), cos2, ev, V.reshape(-1, 9)], dim=-1)
    return qa, qbar, r, stats


class SAFAG(nn.Module):
    def __init__(self, cfg: SafagConfig = SafagConfig()):
        super().__init__()
        self.cfg = cfg
        # inference settings outside forward(): the point-subset ensemble's size (safag/ensemble.py), the
        # refiner's settings and its fitted hinge probe (safag/refine); a checkpoint carries them (checkpoint.py)
        self.subsets = 4
        self.refine_cfg = RefineConfig()
        self.hinge_probe = None
        self.backbone = Backbone(cfg)
        H = cfg.head_dim
        self.embed = _mlp(self.backbone.out_dim + N_CLASSES, H, H)
        self.trans = _mlp(H, 256, 3)
        self.gen = _mlp(H + cfg.noise_dim, 256, 256, 4)          # one shared network, all K at once
        self.enc = _mlp(20, 128, 128)
        self.refine = _mlp(H + 128 + 3 + 4, 256, 4)               # tangent offset (3) + score (1)
        # camera prior: (up, view) directions in the canonical frame, added to the point feature
        self.camera_embed = nn.Linear(6, H) if cfg.camera_prior else None
        # slot scores: with fixed noise, candidate k is the same hypothesis "slot" in every sample, so
        # which slot is right is a K-way classification of the feature (multiple-choice learning)
        self.slot_logits = _mlp(H, 256, cfg.n_candidates) if cfg.slot_scores else None
        # mean pool: a max over points sees which features occur, not how often; a door's hinge side
        # shows only as a density difference (the handle's shadow near the free edge, docs/model.md)
        self.mean_embed = nn.Linear(self.backbone.out_dim, H) if cfg.mean_pool else None
        self.axis_logits = _mlp(H, 64, 3)
        self.mirror_normals = _mlp(H, 64, 6)
        g = torch.Generator().manual_seed(1234)
        self.register_buffer("eval_noise", torch.randn(cfg.n_candidates, cfg.noise_dim, generator=g))

    def canonicalise(self, pts_c: torch.Tensor):
        """(B, N, 3) camera points -> (pts_a (B,N,3), R_ca (B,3,3), centroid (B,3), scale (B,))."""
        centroid = pts_c.mean(1)
        x = pts_c - centroid[:, None]
        scale = x.pow(2).sum(-1).mean(1).sqrt().clamp(min=1e-6)
        x = x / scale[:, None, None]
        if self.cfg.pca_canonical:  # the camera sits at the origin: the view direction is -centroid
            R_ca = pca_frame(x, -centroid / centroid.norm(dim=-1, keepdim=True).clamp(min=1e-9))
        else:
            R_ca = torch.eye(3, dtype=x.dtype, device=x.device).expand(x.shape[0], 3, 3)
        return x @ R_ca, R_ca, centroid, scale

    def silence(self, name: str) -> None:
        """Zero the output layer of the optional module ``name`` ("camera_embed", "slot_logits", "mean_embed"), so
        it adds nothing: a checkpoint trained without it then predicts exactly as before (fine-tuning)."""
        m = getattr(self, name)
        last = m[-1] if isinstance(m, nn.Sequential) else m
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    @staticmethod
    def camera_directions(R_ca: torch.Tensor, centroid: torch.Tensor) -> torch.Tensor:
        """(B, 6): the camera's up direction (-y, OpenCV camera axes) and the unit direction from the
        points to the camera, both in the canonical frame. Scans are taken with the camera roughly
        level, so "up" tells a drawer's z or a door's hinge axis apart, which the PCA frame alone
        cannot (it keeps only the points' shape)."""
        up_c = torch.tensor([0.0, -1.0, 0.0], dtype=R_ca.dtype, device=R_ca.device).expand_as(centroid)
        view_c = -centroid / centroid.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        return torch.cat([(up_c[:, None] @ R_ca)[:, 0], (view_c[:, None] @ R_ca)[:, 0]], dim=-1)

    def forward(self, pts_c: torch.Tensor, cls_idx: torch.Tensor) -> dict:
        """pts_c (B, N, 3) camera-frame points (m), cls_idx (B,) class index (GAPart id - 1).

        Returns R_cp (B,3,3), t_cp (B,3), candidates R_cand (B,K,3,3), scores (B,K), the raw
        candidate quaternions q_raw (B,K,4) (input-frame), axis_pi (B,3) and mirror normals
        n1, n2 (B,3) in the part frame, and the canonicalisation (R_ca, centroid, scale).
        """
        cfg = self.cfg
        x, R_ca, centroid, scale = self.canonicalise(pts_c)
        B, K = x.shape[0], cfg.n_candidates
        g, g_mean = self.backbone(x)
        h = self.embed(torch.cat([g, F.one_hot(cls_idx, N_CLASSES).to(g.dtype)], -1))
        if self.mean_embed is not None:
            h = h + self.mean_embed(g_mean)
        if self.camera_embed is not None:
            h = h + self.camera_embed(self.camera_directions(R_ca, centroid))
        h = F.relu(h)
        t_a = self.trans(h)
        # decision: candidate k keeps its noise vector (and so its identity) in training too, so its
        # score is a learnable classification; resampled noise left the scores at chance (docs/model.md)
        if self.training and not cfg.fixed_noise:
            noise = torch.randn(B, K, cfg.noise_dim, device=x.device)
        else:
            noise = self.eval_noise.expand(B, -1, -1)
        q = F.normalize(self.gen(torch.cat([h[:, None].expand(-1, K, -1), noise], -1)), dim=-1)
        qa, qbar, r, stats = candidate_stats(q)
        ctx = F.relu(self.enc(stats))
        o = self.refine(torch.cat([h[:, None].expand(-1, K, -1), ctx[:, None].expand(-1, K, -1), r, qa], -1))
        q_ref = F.normalize(quat_mul(qa, quat_exp(0.5 * torch.tanh(o[..., :3]))), dim=-1)
        scores = o[..., 3] if self.slot_logits is None else o[..., 3] + self.slot_logits(h)
        w = torch.softmax(scores, dim=1)
        # aggregation: the score-weighted mean of the candidates near the best-scored one (within
        # 20 degrees; a mean across symmetric modes would land between them)
        top = q_ref[torch.arange(B), scores.argmax(1)]
        dot = (q_ref * top[:, None]).sum(-1, keepdim=True)
        q_al = q_ref * torch.where(dot < 0, -1.0, 1.0)
        near = (dot.abs() > math.cos(math.radians(10.0))).to(w.dtype)
        q_final = F.normalize((w[..., None] * near * q_al).sum(1), dim=-1)
        R_cp = R_ca @ quat_to_R(q_final)
        R_cand = R_ca[:, None] @ quat_to_R(q_ref)
        t_cp = centroid + scale[:, None] * (R_ca @ t_a[..., None]).squeeze(-1)
        nn_ = self.mirror_normals(h)
        n1 = F.normalize(nn_[:, :3], dim=-1)
        n2 = nn_[:, 3:] - (nn_[:, 3:] * n1).sum(-1, keepdim=True) * n1
        return {"R_cp": R_cp, "t_cp": t_cp, "R_cand": R_cand, "scores": scores, "weights": w, "q_raw": q,
                "axis_logits": self.axis_logits(h), "axis_pi": torch.softmax(self.axis_logits(h), -1),
                "n1": n1, "n2": F.normalize(n2, dim=-1), "R_ca": R_ca, "centroid": centroid, "scale": scale}


def symmetry_axis(out: dict) -> torch.Tensor:
    """The learned axis n = pi_x x + pi_y y + pi_z z in the part frame, (B, 3) (not normalised)."""
    return out["axis_pi"]
