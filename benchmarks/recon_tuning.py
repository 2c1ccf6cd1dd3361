"""How the in-situ profile's tracking settings were chosen (bench_recon section ``insitu-tune``):
the shipped recon, run with each variant over the profile, on the two synthetic development
sessions only (never the benchmark's seed 501 or a real sequence).

Each variant is a dict of ReconConfig overrides on top of ``--scene in-situ``; the report gives the
refined ATE (rigid alignment) and the scale a similarity alignment finds (a shrinking trajectory is
the in-situ failure mode: docs/recon.md, Scene profiles).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

DEV = ({"scene": "drawer_cabinet", "seed": 401, "frames": 120, "setting": "in-situ", "resolution_scale": 0.625},
       {"scene": "drawer_cabinet", "seed": 402, "frames": 240, "setting": "in-situ", "orbits": 2,
        "resolution_scale": 0.625})

# (name, overrides of the in-situ profile); the shipped profile is the first
VARIANTS = (
    ("shipped: 35 mm voxels, 100 mm normals", {}),
    ("12 mm voxels, 45 mm normals (first guess)", {"track_voxel_m": 0.012, "normal_radius_m": 0.045}),
    ("8 mm voxels, 30 mm normals", {"track_voxel_m": 0.008, "normal_radius_m": 0.03}),
    ("12 mm voxels, 60 mm normals", {"track_voxel_m": 0.012, "normal_radius_m": 0.06}),
    ("18 mm voxels, 60 mm normals", {"track_voxel_m": 0.018, "normal_radius_m": 0.06}),
    ("18 mm voxels, 80 mm normals", {"track_voxel_m": 0.018, "normal_radius_m": 0.08}),
    ("25 mm voxels, 80 mm normals, ICP 12 / 6 cm, fine Tukey 25 mm",
     {"track_voxel_m": 0.025, "normal_radius_m": 0.08, "icp_max_dist_m": (0.12, 0.06), "tukey_k_fine_m": 0.025}),
    ("35 mm voxels, ICP 14 / 7 cm", {"icp_max_dist_m": (0.14, 0.07)}),
    ("50 mm voxels, 140 mm normals", {"track_voxel_m": 0.05, "normal_radius_m": 0.14}),
)


def similarity_scale(P: np.ndarray, Q: np.ndarray) -> float:
    """Scale of the least-squares similarity (Umeyama) taking positions P (N, 3) onto Q (N, 3)."""
    p, q = P - P.mean(0), Q - Q.mean(0)
    s = np.linalg.svd(q.T @ p / len(P), compute_uv=False)
    return float(s.sum() / (p ** 2).sum(1).mean())  # det > 0 for any sane trajectory


def run_variant(root: Path, overrides: dict) -> dict:
    """recon --scene in-situ with ``overrides`` on the session at ``root``: ATE, the tracked
    trajectory's scale relative to the truth (the similarity taking the true camera positions onto
    the tracked ones), time."""
    import json

    import recon
    from core.formats import Session
    from recon.config import ReconConfig
    from recon.evaluate import ate

    t0 = time.perf_counter()
    recon.run(root, ReconConfig.for_scene("in-situ", **overrides))
    wall = time.perf_counter() - t0
    frames = json.loads((root / "recon" / "trajectory.json").read_text())["frames"]
    gt = Session.load(root).gt_T_wc()
    ok = [i for i, f in enumerate(frames) if f["T_wc"] is not None]
    est = np.array([frames[i]["T_wc"] for i in ok])
    return {"ate_m": float(ate(est, gt[ok])[0]), "scale": similarity_scale(gt[ok][:, :3, 3], est[:, :3, 3]),
            "tracked": len(ok), "frames": len(frames), "wall_s": wall}


def run_tuning(cache: Path, synth_long, variants=VARIANTS) -> tuple[str, dict]:
    """Every variant on both development sessions (rendered by ``synth_long`` into ``cache``)."""
    roots = [synth_long(cache, spec) for spec in DEV]
    rows = []
    for name, over in variants:
        row = {"variant": name, "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in over.items()}}
        for spec, root in zip(DEV, roots):
            row[str(spec["seed"])] = run_variant(root, over)
        print(row, flush=True)
        rows.append(row)
    head = [str(s["seed"]) for s in DEV]
    lines = ["The shipped recon with each variant over `--scene in-situ`, on the development sessions only: "
             + "; ".join(f"seed {s['seed']}: {s['scene']} in situ, {s['frames']} frames, {s.get('orbits', 1)} "
                         f"sweep(s), resolution_scale {s['resolution_scale']}" for s in DEV)
             + ". ATE after refinement (rigid alignment, RMSE) and the scale of a similarity alignment "
             "(below 1: the tracked trajectory is too short).", "",
             "| variant | " + " | ".join(f"seed {h} ATE mm (scale)" for h in head) + " | time s |",
             "|---" * (len(head) + 2) + "|"]
    for r in rows:
        cells = [f"{1000 * r[h]['ate_m']:.2f} ({r[h]['scale']:.3f})" for h in head]
        lines.append(f"| {r['variant']} | " + " | ".join(cells) + f" | {sum(r[h]['wall_s'] for h in head):.0f} |")
    return "\n".join(lines), {"rows": rows, "dev": list(DEV)}
