"""Reader for GAPartNet's released, sampled point-cloud data (its `convert_rendered_into_input`
output), so a user who has the dataset can train and test SAFAG on it.

Layout: ROOT/pth/NAME.pth and ROOT/meta/NAME.txt. Each .pth is a torch-saved tuple
(points (N,3) float32 normalised, rgb (N,3), semantic (N,) int32 with 0 = other and 1..9 = the
GAPart class id, instance (N,) int32 with -100 = other, npcs (N,3) float32 in [-1, 1], pixel (N,2));
meta/NAME.txt holds 4 numbers [max_radius, cx, cy, cz] so that camera-frame points are
points * max_radius + c. A part's truth T_cp is the similarity fit (Umeyama) of its NPCS
coordinates to its camera-frame points: p_c = s R npcs + t, so R is the canonical part rotation
and t the box centre (NPCS are centred on the box, axes the GAPart canonical axes); the scale s is
dropped (SAFAG predicts rotation and translation only).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import ToolkitError
from core.gapart import BY_ID
from core.se3 import make_T


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple:
    """Similarity (s, R, t) minimising sum ||s R src_i + t - dst_i||^2, proper rotation. (N,3) each."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / max(var, 1e-12))
    return s, R, mu_d - s * R @ mu_s


def read_sample(pth_path, meta_path=None, min_points: int = 32) -> list:
    """The parts of one GAPartNet sample: [{"points_c" (n,3) float32, "class" name, "T_cp" (4,4),
    "npcs_scale_m", "instance"}]. Parts with fewer than ``min_points`` points are skipped."""
    import torch

    pth_path = Path(pth_path)
    if meta_path is None:
        meta_path = pth_path.parent.parent / "meta" / (pth_path.stem + ".txt")
    try:
        obj = torch.load(pth_path, map_location="cpu", weights_only=False)
        pts, _, sem, ins, npcs = (np.asarray(obj[i]) for i in range(5))
    except Exception as e:
        raise ToolkitError(f"{pth_path}: not a GAPartNet sample (.pth tuple points, rgb, semantic, instance, npcs, idx): {e}") from None
    try:
        meta = np.loadtxt(meta_path, delimiter=",").reshape(-1)
    except Exception as e:
        raise ToolkitError(f"{meta_path}: missing or unreadable GAPartNet meta file ({e}); it sits in ROOT/meta/NAME.txt") from None
    if meta.size != 4 or pts.ndim != 2 or pts.shape[1] != 3 or npcs.shape != pts.shape or sem.shape != (len(pts),):
        raise ToolkitError(f"{pth_path}: unexpected array shapes (points {pts.shape}, npcs {npcs.shape}, meta {meta.size} values)")
    pts_c = pts.astype(np.float64) * meta[0] + meta[1:4]
    out = []
    for inst in np.unique(ins[ins >= 0]):
        m = ins == inst
        cid = int(np.bincount(sem[m].astype(np.int64)).argmax())
        if cid not in BY_ID or m.sum() < min_points:
            continue
        s, R, t = umeyama(npcs[m].astype(np.float64), pts_c[m])
        out.append({"points_c": pts_c[m].astype(np.float32), "class": BY_ID[cid].name, "T_cp": make_T(R, t),
                    "npcs_scale_m": s, "instance": int(inst)})
    return out


def read_folder(root, n_points: int = 1024, seed: int = 0) -> dict:
    """Every part of every ROOT/pth/*.pth as a SAFAG dataset dict (points sampled to n_points)."""
    root = Path(root)
    files = sorted((root / "pth").glob("*.pth"))
    if not files:
        raise ToolkitError(f"{root}: no pth/*.pth files (expected GAPartNet's sampled-data layout ROOT/pth, ROOT/meta)")
    rng = np.random.default_rng(seed)
    pts, T, cls, names = [], [], [], []
    for f in files:
        for part in read_sample(f):
            p = part["points_c"]
            pts.append(p[rng.choice(len(p), n_points, replace=len(p) < n_points)])
            T.append(part["T_cp"])
            cls.append([c.id for c in BY_ID.values() if c.name == part["class"]][0] - 1)
            names.append(f"{f.stem}#{part['instance']}")
    if not pts:
        raise ToolkitError(f"{root}: no GAPart parts with enough points in {len(files)} samples")
    return {"points": np.stack(pts).astype(np.float32), "T_cp": np.stack(T), "cls": np.array(cls, np.int64),
            "visible": np.array([n_points] * len(pts)), "family": names, "host": ["gapartnet"] * len(pts)}
