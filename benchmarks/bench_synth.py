"""Synthetic camera: render speed at the L515 profile and how the depth compares with the truth.

For each scene, a full-resolution capture (depth 1024x768, colour 1280x720, shadows on) through
``synth.run``: seconds per frame end to end (ray casts, noise, shading, PNG writes), a
split of one frame's time by step, and the measured depth against the true surfaces (distance of
each back-projected point to the true table + object, by range), the missing-reading fractions.
Run: .venv/bin/python benchmarks/bench_synth.py [--quick] [--frames N] [--scenes a,b]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


from benchmarks.common import peak_rss_mb, write_result  # noqa: E402

from synth import SCENE_NAMES, SynthConfig, run  # noqa: E402
from synth import render as R  # noqa: E402
from synth.scenes import build_scene  # noqa: E402
from core.se3 import inv_T, transform_points  # noqa: E402

RANGE_BINS_M = (0.0, 0.5, 0.7, 0.9, 1.2)


def step_split(cfg: SynthConfig, reps: int = 3) -> dict:
    """Median seconds of each step of one frame (drawer cabinet, first trajectory pose)."""
    rng = np.random.default_rng(0)
    sc = build_scene("drawer_cabinet", rng)
    world = R.make_world(sc, np.eye(4), rng, cfg)
    T = R.scan_trajectory(8, rng, cfg, target_w=(0, 0, 0.2), object_radius_m=0.3)[1]
    cam = cfg.depth_cam
    out = {}

    def timed(name, f, *a):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            r = f(*a)
            ts.append(time.perf_counter() - t)
        out[name] = float(np.median(ts))
        return r

    d, g, tid, n = timed("depth ray cast", R.render_depth, world.raycaster, cam, T)
    cos = timed("incidence", R.incidence_cos, cam, T, n)
    edges = timed("depth edges", R.depth_edges, d, cfg.edge_jump_m, cfg.edge_width_px)
    timed("L515 noise", R.l515_noise, d, cos, edges, rng, cfg)
    T_wk = T @ inv_T(np.asarray(cfg.T_kc))
    timed("colour (2 ray casts + shading)", R.shade_color, world, cfg.color_cam, T_wk, rng, cfg)
    return out


def depth_vs_truth(session) -> dict:
    """Point-to-true-surface distances of every frame's measured depth, binned by range."""
    import open3d as o3d
    import trimesh

    gt = session.ground_truth
    ob = gt["objects"][0]
    obj = trimesh.load(session.root / ob["mesh"], process=False)
    obj.apply_transform(np.array(ob["T_wo"]))
    table, _ = R.table_meshes(SynthConfig())
    m = trimesh.util.concatenate([obj, table])
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    cam = session.depth_camera
    z_all, d_all, missing_obj, n_obj = [], [], 0, 0
    import cv2

    for i in range(len(session)):
        depth = session.read_depth_m(i)
        ids = cv2.imread(str(session.root / "truth" / "part_ids" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        on_obj = ids >= R.ID_BODY
        n_obj += int(on_obj.sum())
        missing_obj += int((on_obj & (depth == 0)).sum())
        p_c, _ = cam.back_project(depth, stride=2)
        keep = p_c[:, 2] < RANGE_BINS_M[-1]
        p_w = transform_points(np.array(gt["T_wc"][i]), p_c[keep])
        z_all.append(p_c[keep, 2])
        d_all.append(sc.compute_distance(o3d.core.Tensor(p_w.astype(np.float32))).numpy())
    z, dist = np.concatenate(z_all), np.concatenate(d_all)
    bins = []
    for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:]):
        sel = (z >= lo) & (z < hi)
        if sel.sum() > 100:
            bins.append({"range_m": [lo, hi], "n": int(sel.sum()), "median_mm": float(np.median(dist[sel]) * 1000),
                         "p95_mm": float(np.percentile(dist[sel], 95) * 1000),
                         "within_1cm": float(np.mean(dist[sel] < 0.01))})
    return {"bins": bins, "missing_on_object": missing_obj / max(n_obj, 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="10 frames of two scenes")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--scenes", default=",".join(SCENE_NAMES))
    a = ap.parse_args()
    frames = 10 if a.quick else a.frames
    scenes = ["drawer_cabinet", "bucket"] if a.quick else a.scenes.split(",")
    cfg = SynthConfig()
    load = os.getloadavg()[0]
    split = step_split(cfg)
    rows, data = [], {"frames": frames, "split_s": split, "scenes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in scenes:
            t, c = time.perf_counter(), time.process_time()
            s = run(Path(tmp) / name, name, frames, seed=0, cfg=cfg)
            dt, cpu = time.perf_counter() - t, time.process_time() - c
            q = depth_vs_truth(s)
            data["scenes"][name] = {"total_s": dt, "s_per_frame": dt / frames, "cpu_s_per_frame": cpu / frames, **q}
            b = {tuple(x["range_m"]): x for x in q["bins"]}
            cells = []
            for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:]):
                x = b.get((lo, hi))
                cells.append(f"{x['median_mm']:.2f} / {x['p95_mm']:.1f}" if x else "-")
            rows.append(f"| {name} | {dt:.1f} | {dt / frames:.2f} | {cpu / frames:.2f} | " + " | ".join(cells)
                        + f" | {100 * q['missing_on_object']:.1f} |")
    hdr = " | ".join(f"{lo}-{hi} m" for lo, hi in zip(RANGE_BINS_M[:-1], RANGE_BINS_M[1:]))
    md = (f"Full-resolution synthetic captures ({frames} frames, seed 0): depth 1024x768 + colour 1280x720 with "
          f"shadows, written as PNGs. Depth error: distance of each measured point (every 2nd pixel, range < 1.2 m) "
          f"to the true table + object surface, median / 95th percentile in mm, by range.\n\n"
          f"| scene | total s | s/frame | CPU s/frame | {hdr} | object pixels missing % |\n|---|---|---|---|"
          + "---|" * (len(RANGE_BINS_M))
          + "\n" + "\n".join(rows)
          + "\n\nOne frame's steps (median of 3, seconds): "
          + ", ".join(f"{k} {v:.3f}" for k, v in split.items())
          + f".\n\nCPU s/frame counts every thread (Open3D's ray casts use both cores), so it is the figure "
            f"least affected by other load on the machine (load average at the start: {load:.1f}). "
            f"Peak memory {peak_rss_mb():.0f} MB.")
    data["peak_rss_mb"] = peak_rss_mb()
    data["load_average"] = load
    print(md)
    write_result("synth", "Synthetic camera: render speed and depth against the truth", md, data)


if __name__ == "__main__":
    main()
