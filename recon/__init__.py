"""Reconstruction: track the depth camera through a session and fuse a coloured mesh.

``run(session_dir, cfg)`` writes ``recon/trajectory.json`` and ``recon/mesh.ply`` (docs/recon.md).
The world frame is the camera frame of the first tracked frame (normally frame 0).
"""
from __future__ import annotations

import time
import numpy as np

from core.config import config_dict
from core.errors import ToolkitError
from core.io import StagedOutputs, write_json_atomic, write_with_temp
from core.lock import writes_session
from core.repeatable import repeatable
from core.se3 import inv_T
from core.formats import Session

from .config import ReconConfig

MIN_TRACKED_FRACTION = 0.5  # fewer tracked frames than this means the settings don't suit the data


def _progress(progress, stage: str, done: int, total: int) -> None:
    if progress is not None:
        progress(stage, done, total)


class CroppedDepth:
    """Each frame's cropped depth in the session's raw uint16 units (cropped readings 0): kept from
    the tracking pass (``keep``) up to ``cfg.depth_cache_mb``, and for the frames beyond that read
    from the session and cropped again when asked (``preprocess.crop_raw_depth``, as tracking did).
    Keeping every frame took 0.6 MB a frame at 640x480, 1.5 MB at 1024x768: over 1.5 GB for a
    1000-frame session; reading every frame again cost ~10 ms a frame at 1024x768."""

    def __init__(self, s: Session, cfg: ReconConfig):
        self.s, self.cfg = s, cfg
        self.kept: dict[int, np.ndarray] = {}
        self.budget = int(cfg.depth_cache_mb * 2**20)

    def keep(self, i: int, raw: np.ndarray) -> None:
        """Keep frame i's cropped raw depth while the budget lasts."""
        if raw.nbytes <= self.budget:
            self.kept[i], self.budget = raw, self.budget - raw.nbytes

    def __len__(self) -> int:
        return len(self.s)

    def __getitem__(self, i: int) -> np.ndarray:
        from .preprocess import crop_raw_depth

        if i in self.kept:
            return self.kept[i]
        return crop_raw_depth(self.s.read_depth_raw(i), self.s.depth_scale_m, self.s.depth_camera, self.cfg)[1]


def track_session(s: Session, cfg: ReconConfig, progress=None):
    """Pass 1: read and crop every depth frame, track it. Returns (FrameTrack list, Tracker, timings_s,
    the cropped depth per frame as a ``CroppedDepth``: kept up to cfg.depth_cache_mb, the rest read
    from the session again when the fusion pass asks)."""
    from .odometry import Tracker
    from .preprocess import crop_raw_depth, tracking_cloud

    cam = s.depth_camera
    tracker = Tracker(cfg)
    tracks, t_pre, t_icp = [], 0.0, 0.0
    depths = CroppedDepth(s, cfg)
    for i in range(len(s)):
        t0 = time.perf_counter()
        depth_m, raw = crop_raw_depth(s.read_depth_raw(i), s.depth_scale_m, cam, cfg)
        depths.keep(i, raw)
        cloud = tracking_cloud(depth_m, cam, cfg, tracker.plane_hint(i))
        t1 = time.perf_counter()
        tracks.append(tracker.track(i, cloud))
        t_pre, t_icp = t_pre + t1 - t0, t_icp + time.perf_counter() - t1
        _progress(progress, "tracking", i + 1, len(s))
    return tracks, tracker, {"preprocess": t_pre, "icp": t_icp}, depths


def poses_after_loop_closure(tracks, tracker, cfg: ReconConfig):
    """Optimise the keyframe graph and re-pose every frame by its keyframe. Returns (T_wc list with
    None for lost frames, loop edges)."""
    from .loop_closure import optimise_keyframes

    if cfg.loop_closure and len(tracker.keyframes) > cfg.loop_min_gap:
        T_wk, loops = optimise_keyframes(tracker.keyframes, cfg)
    else:
        T_wk, loops = [kf.T_wc for kf in tracker.keyframes], []
    poses = [None if t.T_wc is None else T_wk[t.keyframe] @ t.T_kf_c for t in tracks]
    # keep the world frame on the first tracked camera (pose-graph node 0 is fixed, but be exact)
    first = next((T for T in poses if T is not None), None)
    if first is not None:
        T0_inv = inv_T(first)
        poses = [None if T is None else T0_inv @ T for T in poses]
    return poses, loops


def fuse_session(s: Session, poses, used, cfg: ReconConfig, depths=None, progress=None):
    """Pass 2: integrate every frame marked ``used`` at its pose; ``depths[i]`` gives frame i's
    cropped raw depth (a ``CroppedDepth`` from ``track_session``, the default, or a list of
    arrays). Returns (mesh, surface points with normals for the frame-to-model refinement and the
    pose check, timings_s: the surface's extraction counts as ``refine``, or as ``pose_check`` when
    cfg.refine is off; reading and cropping the depth counts as ``fusion_prepare``)."""
    from .fusion import ColorToDepth, TSDFFusion

    depths = CroppedDepth(s, cfg) if depths is None else depths
    register_color = ColorToDepth(s.depth_camera, s.color_camera, s.T_kc)
    scale = np.float32(s.depth_scale_m)
    fusion = TSDFFusion(s.depth_camera, cfg)
    t_read, t_fuse = 0.0, 0.0
    for i in range(len(s)):
        if used[i]:
            t0 = time.perf_counter()
            raw = depths[i]  # kept from tracking, or read from the session now (CroppedDepth)
            depth_m = raw.astype(np.float32) * scale  # same values crop_depth gave in pass 1
            rgb = register_color(s.read_color(i), depth_m)
            t1 = time.perf_counter()
            fusion.integrate(raw, rgb, poses[i], 1.0 / s.depth_scale_m)  # raw uint16: no float copies
            t_read, t_fuse = t_read + t1 - t0, t_fuse + time.perf_counter() - t1
        _progress(progress, "fusion", i + 1, len(s))
    t0 = time.perf_counter()
    mesh = fusion.mesh()
    t_mesh = time.perf_counter() - t0
    t0 = time.perf_counter()
    surface = fusion.surface()  # the pose check needs it with cfg.refine off too
    t_surface = time.perf_counter() - t0
    return mesh, surface, {"fusion_prepare": t_read, "fusion": t_fuse, "mesh_extraction": t_mesh,
                           "refine": t_surface if cfg.refine else 0.0,
                           **({} if cfg.refine else {"pose_check": t_surface})}


def _onto_first_camera(poses, mesh):
    """The world moved back onto the first tracked camera, ``mesh`` with it (in place). Returns
    (poses, T_new_old (4, 4): maps the old world into the new one)."""
    first = next((T for T in poses if T is not None), None)
    if first is None or np.array_equal(first, np.eye(4)):  # already there (refine off): leave the bits alone
        return poses, np.eye(4)
    T0_inv = inv_T(first)
    mesh.transform(T0_inv)
    return [None if T is None else T0_inv @ T for T in poses], T0_inv


def _refine(tracks, poses, target, cfg: ReconConfig):
    from .refine import refine_poses_to

    if not cfg.refine or target is None:
        return list(poses), [None] * len(poses)
    return refine_poses_to(poses, [t.cloud for t in tracks], target, cfg)


def refine_session(tracks, poses, surface, mesh, cfg: ReconConfig):
    """Frame-to-model refinement (recon.refine) of the loop-closed ``poses`` against the fused
    ``surface`` (none when cfg.refine is off), then the world moved back onto the first tracked
    camera, ``mesh`` with it (in place). Returns (poses, per-frame translation corrections in metres
    or None, seconds)."""
    from .refine import refine_target

    t0 = time.perf_counter()
    if surface is None or not cfg.refine:
        return poses, [None] * len(poses), 0.0
    target = refine_target([t.cloud for t in tracks], poses, surface, cfg)
    poses, moved = _refine(tracks, poses, target, cfg)
    poses, _ = _onto_first_camera(poses, mesh)
    return poses, moved, time.perf_counter() - t0


def refine_and_check(tracks, poses, surface, mesh, cfg: ReconConfig):
    """``refine_session`` plus the pose check (recon.pose_check) of every tracked frame at its final
    pose against the refinement's target, built once. Returns (poses, per-frame translation
    corrections in metres or None, per-frame pose_check record or None, the check's summary (frame
    positions in ``flagged_frames``), {"refine": s, "pose_check": s})."""
    from .pose_check import check_poses, check_target
    from .refine import refine_source, refine_target

    t0 = time.perf_counter()
    target = refine_target([t.cloud for t in tracks], poses, surface, cfg)
    t_target = time.perf_counter() - t0
    refined, moved = _refine(tracks, poses, target, cfg)
    t1 = time.perf_counter()
    tgt = None if target is None else check_target(np.asarray(target.points), np.asarray(target.normals))
    src = [None if t.cloud is None else refine_source(t.cloud, cfg)[0] for t in tracks]
    ok = [None if not cfg.refine or target is None else (T is not None and m is not None)
          for T, m in zip(poses, moved)]
    refined_out, T_new_old = _onto_first_camera(refined, mesh)
    checks, summary = check_poses(src, poses, refined, ok, [t.relocalised for t in tracks], tgt, cfg, T_new_old)
    t2 = time.perf_counter()
    # the target serves both steps: without the refinement it is the check's cost
    t_loop = t1 - t0 - t_target
    timing = {"refine": t_loop + (t_target if cfg.refine else 0.0),
              "pose_check": t2 - t1 + (0.0 if cfg.refine else t_target)}
    return refined_out, moved, checks, summary, timing


def _frame_records(s: Session, poses, tracks, used, moved, checks=None) -> list[dict]:
    frames = []
    checks = checks or [None] * len(poses)
    for i, (T, t, u, m, c) in enumerate(zip(poses, tracks, used, moved, checks)):
        reason = t.dropped_reason
        if T is not None and not u:
            reason = f"failed the fusion gate (fitness {t.fitness:.2f}, inlier RMSE {t.inlier_rmse_m * 1000:.1f} mm)"
        frames.append({"index": s.frames[i]["index"], "T_wc": None if T is None else T.tolist(),
                       "used_for_fusion": bool(u), "fitness": float(t.fitness),
                       "inlier_rmse_m": None if not np.isfinite(t.inlier_rmse_m) else float(t.inlier_rmse_m),
                       "dropped_reason": reason, "relocalised": t.relocalised, "degenerate": bool(t.degenerate),
                       "eig_ratio": None if not np.isfinite(t.eig_ratio) else float(t.eig_ratio),
                       "keyframe": bool(t.is_keyframe), "refine_m": m, "pose_check": c})
    return frames


def tracking_quality(s: Session, tracks, poses, cfg: ReconConfig) -> dict:
    """Which frames tracking lost or re-localised, and whether that is more than ``cfg`` allows.
    Recorded in trajectory.json (summary.tracking); ``gt labels`` flags the affected frames."""
    n = len(s)
    idx = [int(f["index"]) for f in s.frames]
    relocalised = [idx[i] for i, t in enumerate(tracks) if t.relocalised is not None]
    dropped = [idx[i] for i, T in enumerate(poses) if T is None]
    lost = len(set(relocalised) | set(dropped)) / max(n, 1)
    stamps = [f.get("stamp_s") for f in s.frames]
    backwards = sum(1 for a, b in zip(stamps, stamps[1:]) if a is not None and b is not None and b < a)
    reasons = []
    if lost > cfg.max_lost_fraction:
        reasons.append(f"{len(relocalised)} frames re-localised and {len(dropped)} dropped of {n} "
                       f"({100 * lost:.0f}% > max_lost_fraction {100 * cfg.max_lost_fraction:.0f}%)")
    if backwards:
        reasons.append(f"frame time stamps go backwards {backwards} times (frames out of capture order?)")
    return {"verdict": "poor" if reasons else "ok", "reasons": reasons, "lost_fraction": lost,
            "max_lost_fraction": cfg.max_lost_fraction, "relocalised_frames": relocalised,
            "dropped_frames": dropped, "stamps_backwards": backwards}


# recon/check (recon-check's outputs) describes one trajectory: a new run removes it with the old one
RECON_OUTPUTS = ("recon/trajectory.json", "recon/mesh.ply", "recon/last_failure", "recon/check")


@writes_session
@repeatable  # Open3D on one thread: its multi-threaded results vary from run to run (core/repeatable.py)
def run(session_dir, cfg: ReconConfig | None = None, progress=None) -> dict:
    """Reconstruct ``session_dir``: writes recon/trajectory.json and recon/mesh.ply together.

    ``progress(stage, done, total)`` is called after each frame. Returns a summary dict (with
    ``tracking``, the tracking-quality verdict). Holds the session lock; outputs are staged and
    swapped in together only on success, so a failed or interrupted run leaves the previous ones
    exactly as they were. Raises ToolkitError for a session without frames, unreadable images, or
    when fewer than half the frames can be tracked; that run's per-frame reasons are written to
    recon/last_failure/trajectory.json (removed by the next successful run)."""
    import open3d as o3d

    cfg = cfg or ReconConfig()
    s = Session.load(session_dir)
    if len(s) == 0:
        raise ToolkitError(f"{s.json_path}: the session has no frames; capture some first")
    n = len(s)
    with StagedOutputs(s.root, "recon", list(RECON_OUTPUTS)) as staged:
        tracks, tracker, timing, depths = track_session(s, cfg, progress)
        t0 = time.perf_counter()
        poses, loops = poses_after_loop_closure(tracks, tracker, cfg)
        timing["loop_closure"] = time.perf_counter() - t0
        used = [T is not None and t.fitness > cfg.min_fitness and t.inlier_rmse_m < cfg.max_inlier_rmse_m
                for T, t in zip(poses, tracks)]
        n_tracked = sum(T is not None for T in poses)
        summary = {"frames": n, "tracked": n_tracked, "fused": int(sum(used)),
                   "keyframes": len(tracker.keyframes), "loop_edges": len(loops),
                   "relocalised": sum(t.relocalised is not None for t in tracks),
                   "degenerate": sum(t.degenerate for t in tracks),
                   "tracking": tracking_quality(s, tracks, poses, cfg)}
        if n_tracked < MIN_TRACKED_FRACTION * n or sum(used) == 0:
            failed = s.recon_dir / "last_failure" / "trajectory.json"
            write_json_atomic(failed, {"frames": _frame_records(s, poses, tracks, used, [None] * n),
                                       "config": config_dict(cfg), "loops": loops, "summary": summary})
            order = summary["tracking"]["stamps_backwards"]
            hint = (f"the frame time stamps go backwards {order} times: put session.json's frames in capture order"
                    if order else "loosen the crop (depth_min_m/depth_max_m/crop_x_m/crop_y_m) or plane_removal "
                                  "in a --config file")
            raise ToolkitError(f"{session_dir}: only {n_tracked} of {n} frames could be tracked and {sum(used)} fused "
                               f"(earlier recon outputs kept); see dropped_reason in {failed}; {hint}")
        mesh, surface, t_fuse = fuse_session(s, poses, used, cfg, depths, progress)
        timing.update(t_fuse)
        poses, moved, checks, check_summary, t_refine = refine_and_check(tracks, poses, surface, mesh, cfg)
        for k, v in t_refine.items():
            timing[k] = timing.get(k, 0.0) + v
        idx = [int(f["index"]) for f in s.frames]
        check_summary["flagged_frames"] = [idx[i] for i in check_summary["flagged_frames"]]
        summary["refined"] = sum(m is not None for m in moved)
        summary["pose_check"] = check_summary
        summary["timing_s"] = timing
        summary["mesh_vertices"] = len(mesh.vertices)
        summary["mesh_triangles"] = len(mesh.triangles)
        frames = _frame_records(s, poses, tracks, used, moved, checks)
        traj = {"frames": frames, "config": config_dict(cfg), "loops": loops, "summary": summary}
        n_tri = len(mesh.triangles)
        write_with_temp(staged.staged("recon/mesh.ply"), lambda p: o3d.io.write_triangle_mesh(p, mesh),
                        verify=lambda p: _mesh_problem(o3d, p, n_tri))
        write_json_atomic(staged.staged("recon/trajectory.json"), traj)
        staged.commit()
    out_dir = s.recon_dir
    return {**summary, "trajectory": str(out_dir / "trajectory.json"), "mesh": str(out_dir / "mesh.ply")}


def _mesh_problem(o3d, path: str, n_triangles: int) -> str | None:
    back = o3d.io.read_triangle_mesh(path)
    if len(back.triangles) != n_triangles:
        return f"{len(back.triangles)} of {n_triangles} triangles"
    return None
