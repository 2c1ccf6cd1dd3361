"""Reconstruction: trajectory error, speed, memory and mesh accuracy.

Synthetic full-resolution orbits (1024x768 depth, 120 frames, one scene per seed; seeds not used by
the tests) and the real tote recording. For each: ATE (rigid alignment, no scale) of our tracking
with and without loop closure, of Open3D's RGB-D odometry (``compute_rgbd_odometry`` with its
defaults, frame to frame, chained) on the same frames, the ratio; milliseconds per frame by step;
the symmetric Chamfer distance of the fused mesh to the true object (synthetic only).
Synthetic sessions are rendered once into --cache (about 6 minutes each on 2 cores) and re-used.

Section ``long`` (results/recon_long.md): bounded cost and memory on a 1000-frame session (8 orbits
of the drawer cabinet at 640x480, the size of the sequence reported in issue 15) and on a
failure-heavy one (its first 500 frames with 80 frames of a bucket spliced in: tracking lost
for 20 s). Each runs `recon.run` in its own process (its own peak memory): tracking and fusion
milliseconds per frame over the first and the last 100 frames and their ratio (target <= 1.2), the
per-session steps, peak memory (target <= 2 GB), ATE against the truth; for the lost stretch the
per-frame cost before, during and after it and the global registrations it ran.

Run: .venv/bin/python benchmarks/bench_recon.py [--sections scans,long] [--seeds 101,102,103,104,105]
     [--frames 120] [--skip-open3d] [--no-tote] [--cache DIR] [--quick]   (--quick: one seed, no Open3D)
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


from benchmarks.common import REPO, peak_rss_mb, write_result  # noqa: E402

SCENES = ("drawer_cabinet", "storage_box", "laptop", "bucket", "button_panel")
TOTE = REPO.parent / "shared" / "data" / "realsense_tote"


def synth_session(cache: Path, scene: str, seed: int, frames: int) -> Path:
    """Render (in a subprocess, so its memory is not counted here) or re-use a cached session."""
    root = cache / f"{scene}_s{seed}_f{frames}"
    if not (root / ".done").is_file():
        subprocess.run([sys.executable, str(REPO / "cli.py"), "capture", "synth", str(root), "--scene", scene,
                        "--frames", str(frames), "--seed", str(seed), "--overwrite"], check=True,
                       stdout=subprocess.DEVNULL)
        (root / ".done").touch()
    return root


def tote_session(cache: Path) -> Path:
    from capture.importers import import_tsdf_fusion

    root = cache / "tote"
    if not (root / "session.json").is_file():
        import_tsdf_fusion(TOTE, root, overwrite=True)
    return root


def open3d_odometry(s) -> list[np.ndarray]:
    """Open3D's RGB-D odometry with its defaults, frame i against frame i-1, chained (a failed pair
    keeps the previous pose). Colour is registered to depth first (Open3D assumes it is)."""
    import open3d as o3d

    from recon.fusion import ColorToDepth

    intr = s.depth_camera.to_open3d()
    register_color = ColorToDepth(s.depth_camera, s.color_camera, s.T_kc)

    def rgbd(i):
        depth_m = s.read_depth_m(i)
        rgb = register_color(s.read_color(i), depth_m)
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(depth_m), depth_scale=1.0)

    poses, prev = [np.eye(4)], rgbd(0)
    for i in range(1, len(s)):
        cur = rgbd(i)
        ok, T_prev_cur, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, prev, intr)
        poses.append(poses[-1] @ (T_prev_cur if ok else np.eye(4)))
        prev = cur
    return poses


def mesh_chamfer(s, mesh, T_true_est: np.ndarray) -> dict:
    """Symmetric Chamfer (point to surface, both ways) between the fused mesh and the true object,
    in the object's neighbourhood: its bounding box + 1 cm, above the table top (z > 5 mm in the object
    frame). The truth side is 50k area-uniform samples of the object mesh that at least one true
    camera sees (ray cast, incidence < 75 degrees), so unscanned surfaces (the underside) don't count."""
    import open3d as o3d
    import trimesh

    from core.se3 import inv_T, transform_points

    obj = s.ground_truth["objects"][0]
    T_wo = np.asarray(obj["T_wo"])
    ref = trimesh.load(s.root / obj["mesh"], process=False)
    lo, hi = ref.vertices.min(0) - 0.01, ref.vertices.max(0) + 0.01
    lo[2] = 0.005

    def inside(p_o):
        return np.all((p_o > lo) & (p_o < hi), axis=1)

    def scene_of(V, F):
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
        return sc

    V_o = transform_points(inv_T(T_wo) @ T_true_est, np.asarray(mesh.vertices))
    est_scene = scene_of(V_o, np.asarray(mesh.triangles))
    true_scene = scene_of(ref.vertices, ref.faces)
    est_pts = V_o[inside(V_o)]
    samples, face = trimesh.sample.sample_surface(ref, 50000, seed=0)
    normals = ref.face_normals[face]
    keep = inside(samples)
    seen = np.zeros(len(samples), bool)
    gt_T_wc = s.gt_T_wc()
    for T_wc in gt_T_wc[::5]:
        eye_o = transform_points(inv_T(T_wo), T_wc[None, :3, 3])[0]
        d = samples - eye_o
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        cos = -(d * normals).sum(1)
        rays = np.hstack([np.repeat(eye_o[None], len(d), 0), d]).astype(np.float32)
        t_hit = true_scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        seen |= (t_hit > dist - 0.002) & (cos > np.cos(np.radians(75))) & (dist < 1.2)
    truth_pts = samples[keep & seen]
    d_et = true_scene.compute_distance(o3d.core.Tensor(est_pts.astype(np.float32))).numpy()
    d_te = est_scene.compute_distance(o3d.core.Tensor(truth_pts.astype(np.float32))).numpy()
    return {"chamfer_m": float((d_et.mean() + d_te.mean()) / 2), "accuracy_m": float(d_et.mean()),
            "completeness_m": float(d_te.mean()), "est_points": len(est_pts), "truth_points": len(truth_pts)}


def bench_session(root: Path, skip_open3d: bool, with_mesh: bool) -> dict:
    from core.formats import Session
    from recon import fuse_session, poses_after_loop_closure, refine_session, track_session
    from recon.config import ReconConfig
    from recon.evaluate import ate

    s = Session.load(root)
    cfg = ReconConfig()
    gt = s.gt_T_wc()
    tracks, tracker, timing, depths = track_session(s, cfg)
    t0 = time.perf_counter()
    closed, loops = poses_after_loop_closure(tracks, tracker, cfg)
    timing["loop_closure"] = time.perf_counter() - t0
    chain, _ = poses_after_loop_closure(tracks, tracker, ReconConfig(loop_closure=False))
    poses = closed if cfg.loop_closure else chain
    used = [T is not None and t.fitness > cfg.min_fitness and t.inlier_rmse_m < cfg.max_inlier_rmse_m
            for T, t in zip(poses, tracks)]
    mesh, surface, t_fuse = fuse_session(s, poses, used, cfg, depths)
    timing.update(t_fuse)
    refined, _, t_refine = refine_session(tracks, poses, surface, mesh, cfg)  # moves the mesh with the world
    timing["refine"] += t_refine
    out = {"session": root.name, "frames": len(s), "size": f"{s.depth_camera.width_px}x{s.depth_camera.height_px}",
           "tracked": sum(T is not None for T in poses), "fused": int(sum(used)), "loops": len(loops),
           "relocalised": sum(t.relocalised is not None for t in tracks),
           "degenerate": sum(t.degenerate for t in tracks),
           "ate_chain_m": ate(chain, gt)[0], "ate_closed_m": ate(closed, gt)[0], "ate_refined_m": ate(refined, gt)[0],
           "ms_per_frame": {k: 1000 * v / len(s) for k, v in timing.items()}}
    out["ms_per_frame"]["total"] = sum(out["ms_per_frame"].values())
    if with_mesh:
        out.update(mesh_chamfer(s, mesh, ate(refined, gt)[1]))
    if not skip_open3d:
        t0 = time.perf_counter()
        out["ate_open3d_m"] = ate(open3d_odometry(s), gt)[0]
        out["open3d_ms_per_frame"] = 1000 * (time.perf_counter() - t0) / len(s)
    return out


def fmt_mm(v) -> str:
    return "-" if v is None else f"{v * 1000:.2f}"


def final_key() -> str:
    """The ATE column of the trajectory `recon` writes with its defaults."""
    from recon.config import ReconConfig

    c = ReconConfig()
    return "ate_refined_m" if c.refine else "ate_closed_m" if c.loop_closure else "ate_chain_m"


def verdict(rows: list[dict], peak_mb: float) -> str:
    """Which targets this run met, in words (computed, not typed)."""
    key = final_key()
    syn = [r for r in rows if "chamfer_m" in r]
    real = [r for r in rows if "chamfer_m" not in r]
    out = []
    if syn:
        miss = [r["session"] for r in syn if r[key] > 0.003]
        out.append(f"synthetic ATE <= 3 mm met on {len(syn) - len(miss)} of {len(syn)}"
                   + (f" (missed: {', '.join(miss)})" if miss else ""))
        miss = [r["session"] for r in syn if r["chamfer_m"] > 0.003]
        out.append(f"Chamfer <= 3 mm met on {len(syn) - len(miss)} of {len(syn)}")
        ms = np.mean([r["ms_per_frame"]["total"] for r in syn])
        out.append(f"speed {ms:.0f} ms/frame: target 250 ms {'met' if ms <= 250 else 'MISSED'} on this run's machine load")
    for r in real:
        out.append(f"{r['session']} ATE <= 10 mm {'met' if r[key] <= 0.010 else 'MISSED'}")
    out.append(f"peak memory <= 2 GB {'met' if peak_mb <= 2048 else 'MISSED'}")
    return "; ".join(out) + (". Tried for accuracy: keyframe tracking instead of frame-to-frame, a soft "
                             "constant-velocity prior on weak directions, the table plane followed between "
                             "frames, longer keyframe baselines, loop closure, looser loop checks (eigenvalue ratio "
                             "0.002, 40 cm / 45 deg: the laptop's true loops are now accepted), a coloured-ICP "
                             "refinement of every edge (rejected: far worse on the button panel, ~3 s a frame; "
                             "docs/recon.md), a frame-to-model refinement after loop closure with the table held to "
                             "one world plane (adopted; smoothing its corrections along the trajectory, re-fusing "
                             "and refining twice, and the fused table as target were not better: docs/recon.md), skip "
                             "edges k -> k+2 in the pose graph (adopted once the refinement matched only model points "
                             "facing each frame's camera: the laptop lid's back face had been matched), point-to-plane "
                             "edge information (measured, off: docs/recon.md). "
                             "Tracking keeps the paper's geometry-only ICP. Flat, low-relief objects (laptop, button "
                             "panel) drift most in tracking; the symmetric bucket's yaw is left to the loop-closed "
                             "poses by the degeneracy check. Open3D's RGB-D odometry with defaults "
                             "reports success on pairs it gets badly wrong (the tote: metres).")


def report(rows: list[dict], wall_s: float, peak_mb: float) -> str:
    from recon.config import ReconConfig

    c = ReconConfig()
    lines = ["Defaults of `ReconConfig` (loop closure " + ("on" if c.loop_closure else "off") + ", frame-to-model "
             "refinement " + ("on" if c.refine else "off") + " by default; the Open3D ratio and the verdict use the "
             "default's ATE). "
             "ATE: rigid alignment (Kabsch, no scale) of estimated to true camera positions, RMSE. "
             "Open3D: `o3d.pipelines.odometry.compute_rgbd_odometry` with its defaults, frame to frame, "
             "chained, on the same frames (colour registered to depth). Chamfer: fused mesh vs the true "
             "object, point to surface both ways, object box + 1 cm above the table, truth side only where "
             "a true camera sees it.\n",
             "| session | size | frames tracked / fused | loops | reloc. | degen. | ATE chain mm | ATE loop-closed mm "
             "| ATE refined mm | ATE Open3D mm | Open3D / ours | Chamfer mm (acc. / compl.) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ours = r.get(final_key(), r["ate_closed_m"])  # rows of runs before the refinement lack it
        o3 = r.get("ate_open3d_m")
        ratio = "-" if o3 is None else f"{o3 / ours:.1f}x"
        ch = "-" if "chamfer_m" not in r else (f"{r['chamfer_m'] * 1000:.2f} ({r['accuracy_m'] * 1000:.2f} / "
                                               f"{r['completeness_m'] * 1000:.2f})")
        lines.append(f"| {r['session']} | {r['size']} | {r['tracked']}/{r['frames']} / {r['fused']} | {r['loops']} "
                     f"| {r['relocalised']} | {r['degenerate']} | {fmt_mm(r['ate_chain_m'])} | "
                     f"{fmt_mm(r['ate_closed_m'])} | {fmt_mm(r.get('ate_refined_m'))} | {fmt_mm(o3)} | {ratio} | {ch} |")
    syn = [r for r in rows if "chamfer_m" in r]
    if syn:
        mean = lambda k: float(np.mean([r[k] for r in syn]))
        lines += ["", f"Synthetic mean: ATE chain {mean('ate_chain_m') * 1000:.2f} mm, loop-closed "
                      f"{mean('ate_closed_m') * 1000:.2f} mm, refined "
                      f"{(mean('ate_refined_m') * 1000 if 'ate_refined_m' in syn[0] else float('nan')):.2f} mm "
                      f"(target <= 3 mm); Chamfer {mean('chamfer_m') * 1000:.2f} mm "
                      f"(target <= 3 mm)."]
        keys = list(syn[0]["ms_per_frame"])
        lines += ["", "Milliseconds per frame at " + syn[0]["size"] + " (mean over the synthetic sessions; "
                  "preprocess = read + crop + plane + downsample, icp = tracking incl. normals of keyframes and "
                  "re-localisation, loop_closure = loop ICP + pose graph, fusion_prepare = read colour and "
                  "register it to depth (the cropped depth is kept from tracking up to depth_cache_mb, here all of it), fusion = TSDF integration, mesh_extraction once per scan, "
                  "refine = the model's surface points + frame-to-model ICP of every frame):", "",
                  "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys),
                  "| " + " | ".join(f"{np.mean([r['ms_per_frame'][k] for r in syn]):.1f}" for k in keys) + " |",
                  "", "Target: total <= 250 ms per frame (4 FPS capture)."]
        if "open3d_ms_per_frame" in syn[0]:
            lines.append(f"Open3D RGB-D odometry alone: {np.mean([r['open3d_ms_per_frame'] for r in syn]):.0f} ms per frame.")
    lines += ["", "Verdict: " + verdict(rows, peak_mb)]
    lines += ["", f"Peak memory of this process (all sessions in turn, rendering in subprocesses): {peak_mb:.0f} MB "
                  "(target <= 2 GB for 120 frames). Wall time of the whole benchmark: " f"{wall_s / 60:.1f} min."]
    return "\n".join(lines)


# ---- section "long": bounded cost and memory ------------------------------------------------------

LONG = {"scene": "drawer_cabinet", "seed": 201, "frames": 1000, "orbits": 8, "resolution_scale": 0.625}
OTHER = {"scene": "bucket", "seed": 202, "frames": 80, "resolution_scale": 0.625}  # the lost stretch: round, unlike the cabinet
LOST = {"frames": 500, "start": 250}  # the failure-heavy session: LONG's first 500 frames, OTHER's at 250-329
WINDOW = 100  # frames compared at the start and the end


def synth_long(cache: Path, spec: dict) -> Path:
    """Render (in a subprocess) or re-use a session of ``spec`` (scene, seed, frames, SynthConfig fields)."""
    import json

    synth_cfg = {k: v for k, v in spec.items() if k not in ("scene", "seed", "frames")}
    root = cache / (f"{spec['scene']}_s{spec['seed']}_f{spec['frames']}_" + "_".join(f"{k}{v}" for k, v in synth_cfg.items()))
    if not (root / ".done").is_file():
        cfg_file = cache / f"{root.name}.json"
        cfg_file.write_text(json.dumps(synth_cfg))
        subprocess.run([sys.executable, str(REPO / "cli.py"), "capture", "synth", str(root), "--scene", spec["scene"],
                        "--frames", str(spec["frames"]), "--seed", str(spec["seed"]), "--config", str(cfg_file),
                        "--overwrite"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        (root / ".done").touch()
    return root


def lost_stretch_session(cache: Path, base: Path, other: Path, n: int, start: int) -> Path:
    """A session of ``base``'s first ``n`` frames whose frames ``start`` .. ``start`` + len(other) - 1
    show ``other``'s frames instead (the camera pointed at another object, which no keyframe saw).
    Images are symbolic links; the truth stays ``base``'s (those frames are left out of the ATE)."""
    import json
    import os

    root = cache / f"lost_{base.name}_n{n}_at{start}_{other.name}"
    root.mkdir(parents=True, exist_ok=True)
    for name, target in (("depth", base / "depth"), ("color", base / "color"), ("other_depth", other / "depth"),
                         ("other_color", other / "color")):
        if not (root / name).exists():
            os.symlink(target, root / name)
    data = json.loads((base / "session.json").read_text())
    m = len(json.loads((other / "session.json").read_text())["frames"])
    if start + m > n:
        raise ValueError(f"{other.name}'s {m} frames do not fit at {start} in {n} frames")
    data["frames"], data["ground_truth"]["T_wc"] = data["frames"][:n], data["ground_truth"]["T_wc"][:n]
    for j in range(m):
        f = data["frames"][start + j]
        f["depth"], f["color"] = f"other_depth/{j:06d}.png", f"other_color/{j:06d}.png"
    data["ground_truth"]["objects"] = []  # the object's reference files are not linked
    (root / "session.json").write_text(json.dumps(data))
    return root


def long_worker(root: Path, out: Path, scene: str = "tabletop") -> None:
    """Run `recon.run` with the ``scene`` profile on ``root`` (this process does nothing else: its
    peak memory is recon's) and write per-frame wall and CPU times (from the progress callback;
    CPU time of all of the process's threads, which the machine's other load changes less), step
    times, counts and peak memory to ``out``. Global registrations are counted by wrapping
    ``recon.odometry.global_register``."""
    import json

    import recon
    from recon import odometry
    from recon.config import ReconConfig

    stamps = {"tracking": [], "fusion": []}
    cpu = {"tracking": [], "fusion": []}
    global_at = []
    real = odometry.global_register

    def counted(*args):
        global_at.append(len(stamps["tracking"]))  # the frame being tracked
        return real(*args)

    def stamp(stage, done, total):
        stamps[stage].append(time.perf_counter())
        cpu[stage].append(time.process_time())

    odometry.global_register = counted
    t0, c0 = time.perf_counter(), time.process_time()
    summary = recon.run(root, ReconConfig.for_scene(scene), progress=stamp)
    wall = time.perf_counter() - t0
    fusion_start = stamps["tracking"][-1] + summary["timing_s"]["loop_closure"]
    out.write_text(json.dumps({
        "wall_s": wall, "peak_rss_mb": peak_rss_mb(), "summary": summary, "global_registration_frames": global_at,
        "tracking_ms": (1000 * np.diff([t0] + stamps["tracking"])).tolist(),
        "fusion_ms": (1000 * np.diff([fusion_start] + stamps["fusion"])).tolist(),
        "tracking_cpu_ms": (1000 * np.diff([c0] + cpu["tracking"])).tolist(),
        "fusion_cpu_ms": (1000 * np.diff(cpu["fusion"])).tolist()}))  # frames 1..N-1: fusion's start is not stamped


def long_session(root: Path, lost: range | None = None, scene: str = "tabletop") -> dict:
    """One session through `long_worker` in a subprocess; figures of its first and last WINDOW
    frames (and of the ``lost`` stretch)."""
    import json

    from core.formats import Session
    from recon.evaluate import ate

    out = root.parent / f"{root.name}.worker.json"
    subprocess.run([sys.executable, str(Path(__file__).resolve()), "--long-worker", str(root), str(out), scene],
                   check=True)
    w = json.loads(out.read_text())
    s = Session.load(root)
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    poses = [None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]]
    gt = s.gt_T_wc()
    lost = lost or range(0)
    keep = [i for i in range(len(s)) if i not in lost]
    err, _, per_frame = ate([poses[i] for i in keep], gt[keep])
    trk, fus = np.array(w["tracking_ms"]), np.array(w["fusion_ms"])
    ts, n = w["summary"]["timing_s"], len(s)
    row = {"session": root.name, "frames": n, "size": f"{s.depth_camera.width_px}x{s.depth_camera.height_px}",
           "wall_s": w["wall_s"], "peak_rss_mb": w["peak_rss_mb"],
           "tracking_first_ms": float(trk[:WINDOW].mean()), "tracking_last_ms": float(trk[-WINDOW:].mean()),
           "fusion_first_ms": float(fus[:WINDOW].mean()), "fusion_last_ms": float(fus[-WINDOW:].mean()),
           "per_session_s": {k: ts[k] for k in ("loop_closure", "mesh_extraction", "refine", "pose_check")},
           "keyframes": w["summary"]["keyframes"], "loop_edges": w["summary"]["loop_edges"],
           "tracked": w["summary"]["tracked"], "relocalised": w["summary"]["relocalised"],
           "global_registrations": len(w["global_registration_frames"]),
           "ate_m": err, "ate_max_m": float(per_frame.max()), "ate_frames": len(per_frame)}
    tc, fc = np.array(w["tracking_cpu_ms"]), np.array(w["fusion_cpu_ms"])
    row["frame_cpu_first_ms"] = float(tc[:WINDOW].mean() + fc[:WINDOW].mean())
    row["frame_cpu_last_ms"] = float(tc[-WINDOW:].mean() + fc[-WINDOW:].mean())
    row["frame_cpu_ratio"] = row["frame_cpu_last_ms"] / row["frame_cpu_first_ms"]
    row["tracking_ratio"] = row["tracking_last_ms"] / row["tracking_first_ms"]
    row["frame_ratio"] = ((row["tracking_last_ms"] + row["fusion_last_ms"])
                          / (row["tracking_first_ms"] + row["fusion_first_ms"]))
    if len(lost):
        a, b = lost.start, lost.stop
        after = next((i for i in range(b, n) if poses[i] is not None), None)
        row["lost"] = {"frames": [a, b - 1], "before_ms": float(trk[max(a - WINDOW, 0):a].mean()),
                       "during_ms": float(trk[a:b].mean()), "during_max_ms": float(trk[a:b].max()),
                       "after_ms": float(trk[b:b + WINDOW].mean()),
                       "global_registrations": sum(a <= f < b for f in w["global_registration_frames"]),
                       "posed": sum(poses[i] is not None for i in lost),
                       "back_at_frame": after}
    return row


def long_report(rows: list[dict], wall_s: float) -> str:
    from recon.config import ReconConfig

    c = ReconConfig()
    lines = [f"`recon.run` with the defaults (relocalise_every {c.relocalise_every}, relocalise_global_every "
             f"{c.relocalise_global_every}, "
             f"relocalise_keyframes {c.relocalise_keyframes}), each session in its own process. Synthetic "
             f"{LONG['scene']} (seed {LONG['seed']}), {LONG['orbits']} orbits in {LONG['frames']} frames, "
             f"depth at resolution_scale {LONG['resolution_scale']}; the failure-heavy session is its first "
             f"{LOST['frames']} frames with {OTHER['frames']} frames of a {OTHER['scene']} (seed {OTHER['seed']}) "
             f"at {LOST['start']}-{LOST['start'] + OTHER['frames'] - 1}. Per frame: tracking = read + crop + "
             "tracking cloud + ICP + re-localisation; fusion = the cropped depth (kept up to depth_cache_mb, "
             f"{c.depth_cache_mb:.0f} MB, else read again) + colour + TSDF. Frame ratio: tracking + fusion of the "
             f"last {WINDOW} frames over the first {WINDOW}, by wall time and by CPU time (all threads; the "
             "machine's other load moves it less). "
             "ATE: rigid alignment, RMSE, over the frames of the scanned object (the spliced frames left out).\n",
             f"| session | size | frames tracked | tracking ms/frame first {WINDOW} / last {WINDOW} (ratio) | "
             f"fusion ms/frame first / last | frame ratio wall / CPU | loop closure / mesh / refine / pose check s | "
             "keyframes | loops | reloc. | global reg. | peak MB | ATE mm (max) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = r["per_session_s"]
        lines.append(
            f"| {r['session']} | {r['size']} | {r['tracked']}/{r['frames']} | {r['tracking_first_ms']:.0f} / "
            f"{r['tracking_last_ms']:.0f} ({r['tracking_ratio']:.2f}) | {r['fusion_first_ms']:.0f} / "
            f"{r['fusion_last_ms']:.0f} | {r['frame_ratio']:.2f} / {r['frame_cpu_ratio']:.2f} | {p['loop_closure']:.1f} / {p['mesh_extraction']:.1f} / "
            f"{p['refine']:.1f} / {p['pose_check']:.1f} | {r['keyframes']} | {r['loop_edges']} | {r['relocalised']} | "
            f"{r['global_registrations']} | {r['peak_rss_mb']:.0f} | {r['ate_m'] * 1000:.2f} ({r['ate_max_m'] * 1000:.1f}) |")
    for r in rows:
        if "lost" in r:
            L = r["lost"]
            lines += ["", f"Lost stretch of {r['session']} (frames {L['frames'][0]}-{L['frames'][1]}): tracking "
                          f"{L['before_ms']:.0f} ms/frame over the {WINDOW} frames before, {L['during_ms']:.0f} during "
                          f"(worst frame {L['during_max_ms']:.0f}), {L['after_ms']:.0f} over the {WINDOW} after; "
                          f"{L['global_registrations']} global registrations during it; {L['posed']} of its frames "
                          f"given a pose; tracking back at frame {L['back_at_frame']}."]
    big = rows[0]
    lines += ["", f"Verdict: per-frame cost of the last {WINDOW} frames "
                  f"{'within' if max(big['frame_ratio'], big['frame_cpu_ratio']) <= 1.2 else 'NOT within'} 1.2x of the first {WINDOW} "
                  f"({big['frame_ratio']:.2f}x wall, {big['frame_cpu_ratio']:.2f}x CPU, tracking + fusion); peak memory {big['peak_rss_mb']:.0f} MB "
                  f"({'met' if big['peak_rss_mb'] <= 2048 else 'MISSED'}: target <= 2 GB for {big['frames']} frames). "
                  f"Wall time of the section: {wall_s / 60:.1f} min (rendering excluded)."]
    return "\n".join(lines)


def run_long(cache: Path) -> None:
    base = synth_long(cache, LONG)
    other = synth_long(cache, OTHER)
    lost = lost_stretch_session(cache, base, other, LOST["frames"], LOST["start"])
    t0 = time.perf_counter()
    rows = [long_session(base)]
    print(rows[-1], flush=True)
    rows.append(long_session(lost, range(LOST["start"], LOST["start"] + OTHER["frames"])))
    print(rows[-1], flush=True)
    wall = time.perf_counter() - t0
    write_result("recon_long", "Reconstruction: bounded cost and memory on long sessions", long_report(rows, wall),
                 {"rows": rows, "wall_s": wall, "long": LONG, "other": OTHER, "lost": LOST})


# ---- section "insitu": no table, 0.5-3 m, and the baselines on the same frames ------------------

INSITU = {"scene": "drawer_cabinet", "seed": 501, "frames": 240, "setting": "in-situ", "orbits": 2,
          "resolution_scale": 0.625}  # test seed: the profile was chosen on seeds 401 (one sweep) and 402 (two)


def trajectory_errors(poses: list, gt: np.ndarray) -> dict:
    """ATE (rigid alignment, RMSE) and RPE over 1 frame (translation RMSE, rotation RMSE) of ``poses``
    (4x4 T_wc or None) against ``gt`` (N, 4, 4), over the frames with a pose; ``recon.check``'s
    functions, as `recon-check` computes them."""
    from recon.check import absolute_trajectory_error, error_stats, frame_pairs, relative_pose_error

    ok = np.array([T is not None for T in poses])
    if ok.sum() < 3:
        return {"posed": int(ok.sum()), "ate_m": None, "rpe_m": None, "rpe_deg": None}
    P = np.array([np.eye(4) if T is None else np.asarray(T) for T in poses])
    _, err = absolute_trajectory_error(P[ok], gt[ok])
    pairs, _ = frame_pairs(ok, 1)
    t, r = relative_pose_error(P, gt, pairs)
    return {"posed": int(ok.sum()), "ate_m": error_stats(err)["rmse"], "ate_max_m": float(err.max()),
            "rpe_m": error_stats(t)["rmse"], "rpe_deg": float(np.degrees(error_stats(r)["rmse"] or 0.0))}


AGREEMENT = {"gap": 30, "every": 40, "voxel_m": 0.01, "depth_max_m": 3.0}  # pairs (i, i + 30), i = 0, 40, ...


def agreement_inputs(s) -> tuple[list, np.ndarray]:
    """Frame pairs for ``recon.depth_agreement`` (AGREEMENT) and their frames' depth points: every
    pixel within 0.3 m to AGREEMENT's depth_max_m back-projected, at 1 cm voxels (camera frame)."""
    import open3d as o3d

    pairs = np.array([(i, i + AGREEMENT["gap"]) for i in range(0, len(s) - AGREEMENT["gap"], AGREEMENT["every"])])
    points = [None] * len(s)
    for k in np.unique(pairs):
        d = s.read_depth_m(int(k))
        d[(d < 0.3) | (d > AGREEMENT["depth_max_m"])] = 0.0
        p, _ = s.depth_camera.back_project(d)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))  # back_project gives float64
        points[k] = np.asarray(pc.voxel_down_sample(AGREEMENT["voxel_m"]).points)
    return points, pairs


def agreement_figures(points: list, pairs: np.ndarray, poses) -> dict:
    """Medians of ``recon.depth_agreement`` over the pairs both of whose frames ``poses`` has."""
    from recon.depth_agreement import depth_agreement

    P = np.array([np.full((4, 4), np.nan) if T is None else np.asarray(T) for T in poses])
    keep = pairs[~np.isnan(P[pairs[:, 0], 0, 0]) & ~np.isnan(P[pairs[:, 1], 0, 0])]
    a = depth_agreement(points, P, keep, inlier_m=AGREEMENT["voxel_m"])
    return {"agree_pairs": int(len(keep)), "agree_fitness": float(np.median(a["fitness"])),
            "agree_moved_m": float(np.median(a["moved_m"])),
            "agree_moved_deg": float(np.degrees(np.median(a["moved_rad"])))}


def insitu_rows(root: Path, label: str, baselines: bool) -> list[dict]:
    """Ours (the in-situ profile, `long_worker` in its own process) and the baselines
    (benchmarks/recon_baselines.py, their tuned settings) on the session at ``root``."""
    import json

    from core.formats import Session

    s = Session.load(root)
    gt = s.gt_T_wc()
    points, pairs = agreement_inputs(s)
    rows = [{"session": label, "method": "reference poses (the session's)", "frames": len(s),
             "ms_per_frame": None, "posed": len(s), "ate_m": None, "rpe_m": None, "rpe_deg": None,
             **agreement_figures(points, pairs, list(gt))}]
    r = long_session(root, scene="in-situ")
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    ours = [None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]]
    rows += [{"session": label, "method": "ours (recon --scene in-situ)", "frames": len(s),
             "ms_per_frame": 1000 * r["wall_s"] / len(s), "peak_rss_mb": r["peak_rss_mb"],
             "frame_ratio": r["frame_ratio"], "frame_cpu_ratio": r["frame_cpu_ratio"],
             **trajectory_errors(ours, gt), **agreement_figures(points, pairs, ours)}]
    if baselines:
        from benchmarks.recon_baselines import run_baselines

        for name, b in run_baselines(root).items():
            rows.append({"session": label, "method": name, "frames": len(s), "ms_per_frame": b["ms_per_frame"],
                         "failures": b["failures"], "settings": b["settings"], **trajectory_errors(b["poses"], gt),
                         **agreement_figures(points, pairs, b["poses"])})
    return rows


def insitu_report(rows: list[dict], wall_s: float, real: Path | None) -> str:
    def mm(v):
        return "-" if v is None else f"{1000 * v:.1f}"

    def peak(r):
        return f"{r['peak_rss_mb']:.0f}" if r.get("peak_rss_mb") else "-"

    lines = [f"Synthetic in-situ: {INSITU['scene']} x2.1 (a 0.8 m kitchen base cabinet) on a floor against a wall, "
             f"seed {INSITU['seed']}, {INSITU['frames']} frames in {INSITU['orbits']} sweeps of +-70 deg 1.3-2.3 m "
             f"away, depth at resolution_scale {INSITU['resolution_scale']} (640x480); the profile's tracking "
             "settings were chosen on seeds 401 and 402 only, its loop-closure settings on those and on the real "
             "sequence's frames 0-299 (docs/recon.md, Scene profiles). "
             + (f"Real: {real} (7-Scenes redkitchen, 1000 Kinect v1 frames at 640x480, the copy in "
                "andyzeng/tsdf-fusion-python's data folder; reference poses from KinectFusion, not motion capture; "
                "imported with `capture import tsdf-fusion`); not an independent check any more: its first 300 "
                "frames were used to choose the loop-closure settings." if real
                else "Real in-situ sequence: not run (pass --real-insitu SESSION).")
             + " Every method on the same frames; ATE: rigid alignment (no scale), RMSE over the frames it posed; "
             "RPE: 1-frame steps, RMSE. ms/frame: wall time of the whole run over its frames on this loaded "
             "2-core machine (ours: tracking, loop closure, fusion, refinement and pose check; the baselines: "
             "their odometry only). Baseline settings and how they were tuned: docs/recon_baselines.md. "
             f"Depth agreement (recon.depth_agreement; no truth needed, so the reference poses get a row too): "
             f"frame pairs (i, i + {AGREEMENT['gap']}) for i = 0, {AGREEMENT['every']}, ..., each frame's depth "
             f"0.3-{AGREEMENT['depth_max_m']:.0f} m at {1000 * AGREEMENT['voxel_m']:.0f} mm voxels; the median over "
             f"the pairs of the share of frame i + {AGREEMENT['gap']}'s points within {1000 * AGREEMENT['voxel_m']:.0f} "
             "mm of frame i's at the trajectory's relative pose, and of how far point-to-plane ICP moves that pose "
             "(0: the trajectory and the depth agree). It favours ICP-based trajectories, which minimise a "
             "similar cost: it shows whether the reference is consistent with the depth, not that ours is right.", "",
             "| session | method | posed / frames | ATE mm (max) | RPE mm / deg | depth agreement: fitness, ICP move mm / deg "
             "| ms/frame | peak MB |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rpe = "-" if r["rpe_m"] is None else f"{mm(r['rpe_m'])} / {r['rpe_deg'] or 0:.3f}"
        agree = (f"{r['agree_fitness']:.3f}, {1000 * r['agree_moved_m']:.1f} / {r['agree_moved_deg']:.2f}"
                 if r.get("agree_fitness") is not None else "-")
        ms = "-" if r["ms_per_frame"] is None else f"{r['ms_per_frame']:.0f}"
        ate_txt = "-" if r["ate_m"] is None else f"{mm(r['ate_m'])} ({mm(r.get('ate_max_m'))})"
        lines.append(f"| {r['session']} | {r['method']} | {r['posed']}/{r['frames']} | {ate_txt} | {rpe} | {agree} "
                     f"| {ms} | {peak(r)} |")
    ours = {r["session"]: r for r in rows if r["method"].startswith("ours")}
    verdict = []
    for sess, target in (("synthetic", 10), ("real", 20)):
        if sess in ours and ours[sess]["ate_m"] is not None:
            a = 1000 * ours[sess]["ate_m"]
            verdict.append(f"{sess} ATE {a:.1f} mm: target <= {target} mm {'met' if a <= target else 'MISSED'}")
    ref = {r["session"]: r for r in rows if r["method"].startswith("reference") and r.get("agree_fitness") is not None}
    if "real" in ref and "real" in ours:
        verdict.append(f"on the real sequence the reference poses themselves disagree with the depth by a median "
                       f"{1000 * ref['real']['agree_moved_m']:.1f} mm / {ref['real']['agree_moved_deg']:.2f} deg over "
                       f"{AGREEMENT['gap']} frames (ours {1000 * ours['real']['agree_moved_m']:.1f} mm / "
                       f"{ours['real']['agree_moved_deg']:.2f} deg), so an ATE against them is bounded by their error")
    lines += ["", "Verdict: " + "; ".join(verdict) + f". Wall time of the section: {wall_s / 60:.1f} min."]
    return "\n".join(lines)


def run_insitu(cache: Path, real: Path | None, baselines: bool = True) -> None:
    t0 = time.perf_counter()
    rows = insitu_rows(synth_long(cache, INSITU), "synthetic", baselines)
    if real is not None:
        rows += insitu_rows(real, "real", baselines)
    for r in rows:
        print({k: v for k, v in r.items() if k != "settings"}, flush=True)
    wall = time.perf_counter() - t0
    write_result("recon_insitu", "Reconstruction in situ: no table, 0.5-3 m, with baselines",
                 insitu_report(rows, wall, real), {"rows": rows, "wall_s": wall, "insitu": INSITU,
                                                   "real": str(real) if real else None})


def main() -> None:
    if len(sys.argv) in (4, 5) and sys.argv[1] == "--long-worker":  # internal: one session of "long" / "insitu"
        long_worker(Path(sys.argv[2]), Path(sys.argv[3]), *sys.argv[4:])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="101,102,103,104,105", help="one seed per scene, in SCENES order")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--no-tote", action="store_true")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/gapart_bench_recon"))
    ap.add_argument("--quick", action="store_true", help="first seed only, no Open3D baseline")
    ap.add_argument("--open3d-from", type=Path, default=None,
                    help="with --skip-open3d: copy the Open3D baseline (ATE, ms) per session from this earlier "
                         "recon.json (it does not depend on our code; it takes ~30 of the ~40 minutes)")
    ap.add_argument("--rerender", action="store_true",
                    help="rewrite recon.md from the rows in results/recon.json (no measuring)")
    ap.add_argument("--sections", default="scans,long,insitu",
                    help="comma-separated: scans (the 120-frame scans and the tote: results/recon.md), "
                         "long (1000-frame and lost-tracking sessions: results/recon_long.md), "
                         "insitu (no table, with the baselines: results/recon_insitu.md), "
                         "insitu-tune (how the in-situ profile was chosen, on its development sessions: "
                         "results/recon_insitu_tune.md; not in the default)")
    ap.add_argument("--real-insitu", type=Path, default=None,
                    help="a session of a real in-situ sequence with reference poses for section insitu (e.g. "
                         "7-Scenes redkitchen imported with `capture import tsdf-fusion`: docs/recon.md)")
    a = ap.parse_args()
    sections = set(a.sections.split(","))
    known = {"scans", "long", "insitu", "insitu-tune"}
    if not sections <= known:
        ap.error(f"--sections: unknown {', '.join(sorted(sections - known))}; choose from {', '.join(sorted(known))}")
    if a.rerender:
        import json

        from benchmarks.common import RESULTS

        d = json.loads((RESULTS / "recon.json").read_text())
        body = (f"Re-rendered from the measurements of `{d['command']}` ({d['date']}).\n\n"
                + d.get("note", "") + report(d["rows"], d["wall_s"], d["peak_rss_mb"]))
        write_result("recon", "Reconstruction: trajectory error, speed, memory, mesh accuracy", body, d)
        return
    a.cache.mkdir(parents=True, exist_ok=True)
    if "insitu-tune" in sections:
        from benchmarks.recon_tuning import run_tuning

        md, data = run_tuning(a.cache, synth_long)
        write_result("recon_insitu_tune", "Reconstruction in situ: how the profile's tracking settings were chosen", md, data)
    if "insitu" in sections:
        run_insitu(a.cache, a.real_insitu)
    if "long" in sections:
        run_long(a.cache)
    if "scans" in sections:
        run_scans(a)


def run_scans(a) -> None:
    seeds = [int(x) for x in a.seeds.split(",")][: 1 if a.quick else None]
    skip = a.skip_open3d or a.quick
    t0 = time.perf_counter()
    rows = []
    for k, seed in enumerate(seeds):
        root = synth_session(a.cache, SCENES[k % len(SCENES)], seed, a.frames)
        rows.append(bench_session(root, skip, with_mesh=True))
        print(rows[-1], flush=True)
    if not a.no_tote:
        rows.append(bench_session(tote_session(a.cache), skip, with_mesh=False))
        print(rows[-1], flush=True)
    wall = time.perf_counter() - t0
    note = ""
    if a.open3d_from is not None:
        import json

        old = json.loads(a.open3d_from.read_text())
        by_name = {r["session"]: r for r in old["rows"]}
        for r in rows:
            for k in ("ate_open3d_m", "open3d_ms_per_frame"):
                if k not in r and k in by_name.get(r["session"], {}):
                    r[k] = by_name[r["session"]][k]
        note = (f"Open3D baseline columns copied from the run of {old['date']} (`{old['command']}`); "
                "everything else measured in this run.\n\n")
    write_result("recon", "Reconstruction: trajectory error, speed, memory, mesh accuracy",
                 note + report(rows, wall, peak_rss_mb()), {"rows": rows, "wall_s": wall, "peak_rss_mb": peak_rss_mb(), "note": note})


if __name__ == "__main__":
    main()
