"""Neighbourhoods and the memory-lean 3D-GCN support aggregation.

The 3D-GCN / HS-Pose graph convolution computes, per point i, support s and channel c,
``max_j relu(dir_ij . d_sc) * F_sc[nbr_ij]``. Written naively it materialises a
(B, N, M, S*C) tensor several times (7.5 GB and ~30 s per training step at full widths on 2 cores).
``gather_mul_max`` loops over the M neighbours, keeps a running max and the argmax (uint8), and in
the backward pass recomputes one neighbour at a time, so memory is O(B*N*S*C) and no compiled
extension is needed. The directions ``dir_ij`` depend only on point coordinates, so they carry no
gradient (the network's input points are data).
"""
from __future__ import annotations

import torch


def knn(x: torch.Tensor, k: int, query: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (B, Nq, k) of the k nearest rows of ``x`` (B, N, D) to each row of ``query``
    (default ``x`` itself, the point itself excluded)."""
    self_query = query is None
    q = x if self_query else query
    d = torch.cdist(q, x)
    if self_query:
        idx = d.topk(k + 1, dim=-1, largest=False).indices[:, :, 1:]
    else:
        idx = d.topk(k, dim=-1, largest=False).indices
    return idx


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, Nq, k) -> (B, Nq, k, C)."""
    B, Nq, k = idx.shape
    flat = idx.reshape(B, Nq * k, 1).expand(-1, -1, x.shape[-1])
    return torch.gather(x, 1, flat).reshape(B, Nq, k, x.shape[-1])


def _running_max(feat, dirs, D, nbr, track_arg: bool):
    """The forward loop of gather_mul_max on flattened rows: (best (B*N, SC), winning neighbour
    (B*N, SC) uint8 or None without ``track_arg``, flat rows of ``feat``, flat indices, flat dirs)."""
    B, Ns, SC = feat.shape
    _, N, M = nbr.shape
    flat = feat.reshape(B * Ns, SC)
    idx = (nbr + (torch.arange(B, device=nbr.device) * Ns).view(B, 1, 1)).reshape(B * N, M)
    d = dirs.reshape(B * N, M, 3)
    best = torch.relu_(d[:, 0] @ D).mul_(flat[idx[:, 0]])
    arg = torch.zeros(B * N, SC, dtype=torch.uint8, device=feat.device) if track_arg else None
    for j in range(1, M):
        v = torch.relu_(d[:, j] @ D).mul_(flat[idx[:, j]])
        if track_arg:
            arg.masked_fill_(v > best, j)
        torch.maximum(best, v, out=best)
    return best, arg, idx, d


class _GatherMulMax(torch.autograd.Function):
    # Forward keeps the running max and the winning neighbour (uint8); backward needs no loop: it
    # gathers each output's winning source row and direction and scatters the gradient back once.
    @staticmethod
    def forward(ctx, feat, dirs, D, nbr):
        best, arg, idx, d = _running_max(feat, dirs, D, nbr, track_arg=True)
        ctx.save_for_backward(feat, d, D, idx, arg)
        return best.reshape(nbr.shape[0], nbr.shape[1], feat.shape[2])

    @staticmethod
    def backward(ctx, g):
        feat, d, D, idx, arg = ctx.saved_tensors
        B, Ns, SC = feat.shape
        flat = feat.reshape(B * Ns, SC)
        g = g.reshape(-1, SC)
        j = arg.long()
        src = torch.gather(idx, 1, j)  # (B*N, SC) winning source row per output
        dsel = torch.gather(d, 1, j[..., None].expand(-1, -1, 3))  # (B*N, SC, 3) its direction
        lin = (dsel * D.T[None]).sum(-1)
        dflat = torch.zeros_like(flat).scatter_add_(0, src, g * torch.relu(lin))
        dth = g * torch.gather(flat, 0, src) * (lin > 0)
        dD = (dsel * dth[..., None]).sum(0).T
        return dflat.reshape(feat.shape), None, dD.contiguous(), None


def surface_max(dirs: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """max over neighbours of relu(dirs @ D): dirs (B, N, M, 3) -> (B, N, S*C). Autograd through a
    running max keeps M small (B*N, S*C) tensors, which is fine at this layer's size."""
    best = torch.relu(dirs[:, :, 0] @ D)
    for j in range(1, dirs.shape[2]):
        best = torch.maximum(best, torch.relu(dirs[:, :, j] @ D))
    return best


def gather_mul_max(feat: torch.Tensor, dirs: torch.Tensor, D: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
    """max over neighbours j of relu(dirs[b,i,j] @ D) * feat[b, nbr[b,i,j]].

    feat (B, Ns, S*C) support features of the source points, dirs (B, N, M, 3) unit neighbour
    directions (no gradient), D (3, S*C) support directions, nbr (B, N, M) indices into Ns.
    Returns (B, N, S*C). Without gradients (inference) the winning neighbours are not tracked: the
    backward pass alone needs them (a quarter of the layer's time).
    """
    dirs = dirs.detach().contiguous()
    if not (torch.is_grad_enabled() and (feat.requires_grad or D.requires_grad)):
        return _running_max(feat, dirs, D, nbr, track_arg=False)[0].reshape(nbr.shape[0], nbr.shape[1], feat.shape[2])
    return _GatherMulMax.apply(feat, dirs, D, nbr)


def gather_mul_max_reference(feat, dirs, D, nbr):
    """The naive materialising version (for tests)."""
    theta = torch.relu(dirs @ D)  # (B, N, M, SC)
    return (theta * gather(feat, nbr)).max(dim=2).values
