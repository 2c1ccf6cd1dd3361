"""Trajectory baselines for the reconstruction benchmark, run on the same frames as our tracking.

Three methods, each a function ``(session, settings, info=None) -> (poses, seconds per frame)``:
``poses`` is one 4x4 T_wc per frame (world = the first frame's camera, so ``poses[0]`` is the
identity; None where the method gave the frame no pose), the time is the wall time of the whole call
(reading the frames included, as for our tracking) divided by the number of frames. ``info``, when
given, receives the failure count and the settings actually used (values derived from the data
resolved to numbers). ``run_baselines`` runs them on one session and scores them with
``recon.evaluate.ate``.

- ``open3d_rgbd_odometry``: ``o3d.pipelines.odometry.compute_rgbd_odometry``, frame i against frame
  i-1, chained; hybrid (photometric + geometric) Jacobian; colour registered to the depth camera
  (Open3D assumes it is) and the depth camera's intrinsics; the raw 16-bit depth with the session's
  depth scale; OdometryOption's depth_max / depth_diff_max set for the sensor and frame rate.
- ``open3d_icp_chained``: Open3D point-to-plane ICP (``registration_icp``), frame i against frame
  i-1, chained, on voxel-downsampled back-projected depth with normals.
- ``kiss_icp``: KISS-ICP 1.3.0 (``kiss_icp.kiss_icp.KissICP``) on the back-projected depth in the
  camera frame, deskewing off (a global-shutter depth camera has no per-point time).

None of them sees the truth: every value taken "from the data" is computed from the depth images
(``depth_stats``: percentiles of depth and range, the fraction of pixels with a reading) or the time
stamps. Each settings field's docstring says what it sets, the value kept and the dev ATEs that
chose it; docs/recon_baselines.md has every trial. Dev data: synthetic sessions with seeds 301-304
(never the benchmark's 101-105, 201, 202) and the real tote (which the benchmark also scores: it was
used as the one real, sparse sensor, and is flagged as such in the doc).

What mattered most: (1) every method needs the far limit set near the scene (the synthetic floor
3-4.6 m behind the table ruins all three); (2) Open3D's RGB-D odometry must see only depth pixels
that have colour (``color_window``): the L515's 16:9 colour leaves black rows in the registered image,
a fixed edge that holds the photometric term at no motion (box: 530 mm uncropped, 4.5 mm cropped);
(3) Open3D's image pyramid breaks on sparse depth (one level there).

Run (tuning / a quick look): .venv/bin/python benchmarks/recon_baselines.py SESSION [SESSION ...]
    [--which rgbd_odometry,icp_chained,kiss_icp] [--set icp_chained.voxel_frac=0.01 ...]
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

METHODS = ("rgbd_odometry", "icp_chained", "kiss_icp")


# ---- what the data says ---------------------------------------------------------------------------

def depth_stats(s, samples: int = 12, stride: int = 4) -> dict:
    """Percentiles of the valid depth (z, metres) and of the point range (|p|, metres) over
    ``samples`` frames spread over the session (every ``stride``-th pixel), and the frame rate from
    the time stamps (median interval), the mean fraction of pixels with a reading. Only the depth
    images and the stamps are read, never the truth."""
    idx = np.unique(np.linspace(0, len(s) - 1, min(samples, len(s))).round().astype(int))
    cam = s.depth_camera
    z_all, r_all, valid = [], [], []
    for i in idx:
        depth = s.read_depth_m(int(i))
        valid.append(float((depth > 0).mean()))
        pts, _ = cam.back_project(depth, stride=stride)
        z_all.append(pts[:, 2])
        r_all.append(np.linalg.norm(pts, axis=1))
    z, r = np.concatenate(z_all), np.concatenate(r_all)
    if len(z) == 0:
        raise ValueError(f"{s.root}: no valid depth in the sampled frames")
    stamps = np.array([f.get("stamp_s", np.nan) for f in s.frames], dtype=float)
    dt = np.diff(stamps)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    q = (0.5, 1, 5, 50, 95, 99, 99.5, 100)
    return {"z_pct": dict(zip(q, np.percentile(z, q).tolist())), "range_pct": dict(zip(q, np.percentile(r, q).tolist())),
            "fps": float(1.0 / np.median(dt)) if len(dt) else None, "valid_fraction": float(np.mean(valid))}


def _pct(stats: dict, key: str, p: float) -> float:
    """Percentile ``p`` of ``stats[key]`` (interpolated between the stored ones if need be)."""
    d = stats[key]
    ks = sorted(d)
    return float(np.interp(p, ks, [d[k] for k in ks]))


def _cap(stats: dict, key: str, percentile: float, median_x: float | None) -> float:
    """The far limit: percentile ``percentile`` of ``stats[key]``, no more than ``median_x`` times its
    median (None: no such bound)."""
    v = _pct(stats, key, percentile)
    return v if median_x is None else min(v, median_x * _pct(stats, key, 50))


def _cloud(s, i: int, stride: int, z_min: float, z_max: float) -> np.ndarray:
    """(N, 3) camera-frame points of frame ``i``'s depth, every ``stride``-th pixel, z_min < z <= z_max."""
    pts, _ = s.depth_camera.back_project(s.read_depth_m(i), stride=stride)
    return pts[(pts[:, 2] > z_min) & (pts[:, 2] <= z_max)]


def color_window(s, z_m) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1), end exclusive: a rectangle of depth pixels (peeled from the rows and
    columns mostly inside, border line by border line) whose
    colour (through T_kc) lies inside the colour image at every depth in ``z_m``. Outside it the
    registered colour is black: an edge fixed in the image, which pulls a photometric term towards
    no motion (the L515's 16:9 colour covers about three quarters of its 4:3 depth's rows)."""
    cd, ck = s.depth_camera, s.color_camera
    uu, vv = np.meshgrid(np.arange(cd.width_px, dtype=float), np.arange(cd.height_px, dtype=float))
    ray = np.stack([(uu - cd.cx_px) / cd.fx_px, (vv - cd.cy_px) / cd.fy_px, np.ones_like(uu)], -1)
    R, tr = s.T_kc[:3, :3], s.T_kc[:3, 3]
    ok = np.ones(uu.shape, bool)
    for z in z_m:
        p = z * ray @ R.T + tr
        u = ck.fx_px * p[..., 0] / p[..., 2] + ck.cx_px
        v = ck.fy_px * p[..., 1] / p[..., 2] + ck.cy_px
        ok &= (p[..., 2] > 0) & (u >= 0) & (u <= ck.width_px - 1) & (v >= 0) & (v <= ck.height_px - 1)
    rows = np.nonzero(ok.mean(1) >= 0.5)[0]
    cols = np.nonzero(ok.mean(0) >= 0.5)[0]
    if len(rows) == 0 or len(cols) == 0:
        raise ValueError(f"{s.root}: the colour camera sees too little of the depth image")
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    while not ok[r0:r1, c0:c1].all():  # peel off the border line with the most pixels outside
        bad = ~ok[r0:r1, c0:c1]
        side = int(np.argmax([bad[0].sum(), bad[-1].sum(), bad[:, 0].sum(), bad[:, -1].sum()]))
        if side == 0:
            r0 += 1
        elif side == 1:
            r1 -= 1
        elif side == 2:
            c0 += 1
        else:
            c1 -= 1
    return int(r0), int(r1), int(c0), int(c1)


# ---- 1. Open3D RGB-D odometry ---------------------------------------------------------------------

@dataclass(frozen=True)
class RgbdOdometrySettings:
    """Open3D RGB-D odometry. Dev ATEs behind each value (mm; box = storage_box seed 301 at 512x384,
    laptop = seed 302 at 1024x768, tote = the real 50 frames) are in docs/recon_baselines.md."""
    crop_to_color: bool = True
    """Crop depth, registered colour and intrinsics to the depth pixels the colour camera sees
    (color_window). Kept: the decisive setting. Uncropped, the black rows where the 16:9 colour has
    no data are an edge fixed in the image and the photometric term holds the camera still: every
    uncropped variant gave 507-532 mm on the box (the trajectory collapsed); cropped, 4.5 mm."""
    depth_max_percentile: float = 99.5
    """OdometryOption.depth_max and the RGBDImage's depth_trunc = this percentile of the valid depth
    (Open3D's default is 4 m) ..."""
    depth_max_median_x: float | None = 2.0
    """... but at most this times the median valid depth. Kept 2.0: the percentile alone (3.7 m,
    the floor behind the table) 20.7 on the box; x1.5 4.58 box, 1.04 laptop; x2 4.48 box, 0.90 laptop."""
    depth_min_m: float = 0.0
    """OdometryOption.depth_min (Open3D's default; the sensor drops what is too near). Not tuned."""
    motion_per_s_m: float = 0.2
    """depth_diff_max = this / frame rate, at least 0.03 m (Open3D's default, for 30 fps): 0.05 m at
    4 fps, 0.03 m on the 15 fps tote. Weakly tuned: 0.03 vs 0.05 on the box 4.54 vs 4.58; 0.1 m made
    the tote diverge (4.6 m)."""
    depth_diff_max_m: float | None = None
    """A fixed depth_diff_max instead (None: from motion_per_s_m and the frame rate)."""
    iterations: tuple[int, ...] = (20, 10, 5)
    """Iterations per pyramid level, coarse first (Open3D's default) ..."""
    sparse_below: float = 0.5
    """... but where fewer than this fraction of the depth pixels have a reading (the tote: 35 %; the
    synthetic L515: 66-72 %) ..."""
    iterations_sparse: tuple[int, ...] = (20,)
    """... these: one level. Open3D's pyramid averages a sparse image's holes into its coarse levels:
    with 60 % of the box's depth dropped in 8x8 blocks, the pyramid's worst pair was 1.5 m off, one
    level's 2.4 mm; the tote 219-8954 mm with the pyramid, 28-143 mm with one level (20 iterations;
    the tote varies from run to run). On dense data one level matches the pyramid (laptop 1.04 both)."""
    init: str = "constant_velocity"
    """odo_init of each pair: the previous step ('constant_velocity', kept: box 4.58 vs 7.59 with
    'identity', Open3D's default; the tote 74 m with 'identity')."""
    jacobian: str = "hybrid"
    """RGBDOdometryJacobianFromHybridTerm (photometric + depth; the issue asks for it) or 'color'."""
    intensity: str = "color"
    """'color': the registered colour's intensity (kept); 'constant': flat grey, which leaves the
    hybrid term only its depth part: a diagnostic, not Open3D's RGB-D odometry any more."""


def open3d_rgbd_odometry(s, settings: RgbdOdometrySettings = RgbdOdometrySettings(), info: dict | None = None):
    """Open3D's RGB-D odometry, frame i (source) against frame i-1 (target), chained:
    T_w,i = T_w,i-1 @ T_i-1,i. A pair that reports failure keeps the predicted step (the previous
    step, or the identity with init='identity') and is counted in ``info['failures']``."""
    import open3d as o3d

    from core.camera import PinholeCamera
    from recon.fusion import ColorToDepth

    t0 = time.perf_counter()
    st = depth_stats(s)
    depth_max = _cap(st, "z_pct", settings.depth_max_percentile, settings.depth_max_median_x)
    fps = st["fps"] or 30.0
    diff_max = (settings.depth_diff_max_m if settings.depth_diff_max_m is not None
                else max(0.03, settings.motion_per_s_m / fps))
    sparse = st["valid_fraction"] < settings.sparse_below
    iterations = settings.iterations_sparse if sparse else settings.iterations
    option = o3d.pipelines.odometry.OdometryOption(
        iteration_number_per_pyramid_level=o3d.utility.IntVector(list(iterations)),
        depth_diff_max=diff_max, depth_min=settings.depth_min_m, depth_max=depth_max)
    jac = {"hybrid": o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm,
           "color": o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm}[settings.jacobian]()
    cd = s.depth_camera
    r0, r1, c0, c1 = (color_window(s, (_pct(st, "z_pct", 1), depth_max)) if settings.crop_to_color
                      else (0, cd.height_px, 0, cd.width_px))
    intr = PinholeCamera(c1 - c0, r1 - r0, cd.fx_px, cd.fy_px, cd.cx_px - c0, cd.cy_px - r0).to_open3d()
    register_color = ColorToDepth(s.depth_camera, s.color_camera, s.T_kc)
    scale = 1.0 / s.depth_scale_m  # raw units per metre, as Open3D's depth_scale wants

    def rgbd(i):
        raw = s.read_depth_raw(i)
        rgb = register_color(s.read_color(i), raw.astype(np.float32) * np.float32(s.depth_scale_m))
        if settings.intensity == "constant":
            rgb = np.full_like(rgb, 128)
        rgb, raw = rgb[r0:r1, c0:c1], raw[r0:r1, c0:c1]
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(raw)),
            depth_scale=scale, depth_trunc=depth_max, convert_rgb_to_intensity=True)

    poses, step, failures = [np.eye(4)], np.eye(4), 0
    prev = rgbd(0)
    for i in range(1, len(s)):
        cur = rgbd(i)
        guess = step if settings.init == "constant_velocity" else np.eye(4)
        ok, T_prev_cur, _ = o3d.pipelines.odometry.compute_rgbd_odometry(cur, prev, intr, guess, jac, option)
        if ok:
            step = np.asarray(T_prev_cur)
        else:
            failures += 1
            step = guess
        poses.append(poses[-1] @ step)
        prev = cur
    sec = (time.perf_counter() - t0) / len(s)
    if info is not None:
        info.update(failures=failures, settings={**dataclasses.asdict(settings), "depth_max_m": depth_max,
                                                 "depth_diff_max_m": diff_max, "fps": fps,
                                                 "valid_fraction": st["valid_fraction"],
                                                 "iterations_used": list(iterations),
                                                 "depth_scale": scale, "intrinsics": "depth camera",
                                                 "window_rows_cols": [r0, r1, c0, c1]})
    return poses, sec


# ---- 2. Open3D point-to-plane ICP, chained -------------------------------------------------------

@dataclass(frozen=True)
class IcpChainedSettings:
    """Open3D point-to-plane ICP, frame to frame. Dev ATEs (mm) in docs/recon_baselines.md."""
    stride: int = 2
    """Back-project every n-th row and column; the voxel grid is coarser anyway. Not tuned."""
    depth_max_percentile: float = 99.5
    """Points farther than this percentile of the valid depth are dropped ..."""
    depth_max_median_x: float | None = 1.25
    """... and those farther than this times the median valid depth. Kept 1.25: the percentile alone
    (the floor in view) 134 on the box (no kernel, 3-voxel distance); with the kept kernel and
    distance x2 10.5 box / 3.81 tote, x1.5 8.66 / 2.17 / 10.6 laptop, x1.25 8.04 / 2.56 / 9.36."""
    voxel_frac: float = 0.01
    """Voxel size = this x the median valid depth (1 % of the viewing distance: 7.7 mm on the box,
    6.8 mm laptop, 4 mm tote). Kept: 0.005 gave 11.3 box / 32.7 laptop at 3-4x the time (final
    settings otherwise); before the kernel (x2 cap, 3-voxel distance) 0.005 / 0.01 / 0.02 gave 34.1 /
    36.7 / 33.6 on the box and 7.85 / 17.2 / 22.2 on the tote."""
    normal_radius_voxels: float = 3.0
    """Normal estimation radius in voxels (at most 30 neighbours). Not tuned."""
    max_dist_voxels: float = 1.5
    """ICP's maximum correspondence distance in voxels. Kept 1.5: with the x1.5 cap and the kernel,
    3 gave 13.4 on the box, 1.5 8.66; without the kernel (x2 cap) 1.5 / 3 / 6 gave 16.9 / 36.7 / 68.6."""
    iterations: int = 50
    """ICPConvergenceCriteria.max_iteration (Open3D's default 30). Not tuned."""
    tukey_k_voxels: float | None = 1.0
    """Tukey robust kernel parameter in voxels (None: least squares, Open3D's default). Kept 1: at the
    x1.5 cap and 1.5-voxel distance 0.5 gave 8.86 box / 4.02 tote / 21.1 laptop, 1 8.66 / 2.17 / 10.6,
    2 10.7 box / 14.0 laptop; none (x2 cap) 16.9 / 9.48 against 10.5 / 3.81 with 1."""
    min_fitness: float = 0.3
    """A pair with a fitness (inlier fraction) below this counts as failed and keeps the
    constant-velocity step. No dev pair fell below it."""


def open3d_icp_chained(s, settings: IcpChainedSettings = IcpChainedSettings(), info: dict | None = None):
    """Point-to-plane ICP of frame i (source) to frame i-1 (target), initial guess the previous step
    (constant velocity), chained. A pair with too low a fitness (or too few points) keeps the
    predicted step and is counted in ``info['failures']``."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    st = depth_stats(s)
    z_max = _cap(st, "z_pct", settings.depth_max_percentile, settings.depth_max_median_x)
    voxel = settings.voxel_frac * _pct(st, "z_pct", 50)
    max_dist = settings.max_dist_voxels * voxel
    kernel = None if settings.tukey_k_voxels is None else reg.TukeyLoss(k=settings.tukey_k_voxels * voxel)
    est = reg.TransformationEstimationPointToPlane() if kernel is None else reg.TransformationEstimationPointToPlane(kernel)
    crit = reg.ICPConvergenceCriteria(max_iteration=settings.iterations)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=settings.normal_radius_voxels * voxel, max_nn=30)

    def cloud(i):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_cloud(s, i, settings.stride, 0.0, z_max)))
        pc = pc.voxel_down_sample(voxel)
        pc.estimate_normals(search)
        return pc

    poses, step, failures = [np.eye(4)], np.eye(4), 0
    prev = cloud(0)
    for i in range(1, len(s)):
        cur = cloud(i)
        if len(cur.points) < 100 or len(prev.points) < 100:
            failures += 1
        else:
            res = reg.registration_icp(cur, prev, max_dist, step, est, crit)
            if res.fitness >= settings.min_fitness:
                step = np.asarray(res.transformation)
            else:
                failures += 1
        poses.append(poses[-1] @ step)
        prev = cur
    sec = (time.perf_counter() - t0) / len(s)
    if info is not None:
        info.update(failures=failures, settings={**dataclasses.asdict(settings), "z_max_m": z_max, "voxel_m": voxel,
                                                 "max_dist_m": max_dist})
    return poses, sec


# ---- 3. KISS-ICP ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class KissIcpSettings:
    """KISS-ICP 1.3.0 for a depth camera. Its defaults are a lidar's (100 m range, 1 m voxels, 2 m
    initial threshold). Dev ATEs (mm; box / tote unless said) in docs/recon_baselines.md."""
    stride: int = 2
    """Back-project every n-th row and column before KISS-ICP's own voxel grid. Kept 2: 1 gave 68.4 /
    17.6 against 66.5 / 18.8 (at the 1 % voxel) for more time."""
    max_range_percentile: float = 99.5
    """data.max_range = this percentile of the point range |p| ..."""
    max_range_median_x: float | None = 1.5
    """... but at most this times the median range. Kept 1.5: the percentile alone (4.2 m) 553 / 22.4;
    x2 123 / 26.5; x1.5 68.4 / 17.6 (at the 1 % voxel); x2.5 235 on the laptop."""
    min_range_m: float = 0.0
    """data.min_range (KISS-ICP's default; the sensor drops what is too near). Not tuned."""
    voxel_per_max_range: float = 0.004
    """mapping.voxel_size = this x max_range (KISS-ICP's own rule is 0.01). Kept 0.004 (about 5 mm):
    0.01 68.4 / 17.6, 0.0075 42.3 / 10.6, 0.005 27.9 / 7.45, 0.004 24.1 / 4.60 (with the points per
    voxel below); a fixed 5 mm with 20 points per voxel 32.1 / 18.2 at 3.9 s a frame."""
    max_points_per_voxel: int = 3
    """mapping.max_points_per_voxel (KISS-ICP's default 20). Kept 3: at 0.5 % voxels 10 gave 34.7 /
    7.77, 5 gave 27.9 / 7.45; at 1 % 20 gave 68.4 / 17.6, 5 gave 62.0 / 15.0."""
    threshold_scale: str = "voxel"
    """adaptive_threshold.initial_threshold and min_motion_th: 'voxel' = KISS-ICP's 2.0 m and 0.1 m
    (for its 1 m voxel) scaled by voxel_size / 1 m, kept (the scale-free reading of its defaults);
    'default' = as shipped (tried at the 4.2 m range: 564 / 22.6, as lost as scaled)."""
    initial_threshold_motion_per_s_m: float | None = None
    """If set, initial_threshold = this / frame rate instead (to cover a 4 fps frame's motion). Tried
    0.2 m/s: box 22.0 (vs 24.1), laptop 138 (vs 131); not kept."""
    convergence_scale: str = "default"
    """registration.convergence_criterion 1e-4 as shipped ('default', kept) or scaled by voxel_size /
    1 m ('voxel': box 23.9 vs 24.1 at 3.4 s a frame, 6x slower)."""
    fixed_threshold_voxels: float | None = None
    """adaptive_threshold.fixed_threshold in voxels (None: adaptive, KISS-ICP's default, kept: a fixed
    1 or 2 voxels gave 63.1 / 18.4 and 65.9 / 18.2 against 68.4 / 17.6 at the 1 % voxel)."""
    max_num_threads: int = 0
    """registration.max_num_threads (0: KISS-ICP's default, all cores; the dev timings used 1)."""


def kiss_icp(s, settings: KissIcpSettings = KissIcpSettings(), info: dict | None = None):
    """KISS-ICP on each frame's back-projected depth (camera frame), deskew off. KISS-ICP's poses
    are of the sensor in its world, which is the first scan's frame: T_wc_i = inv(P_0) @ P_i (P_0 is
    the identity in practice; the product makes it so)."""
    from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
    from kiss_icp.config.parser import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    t0 = time.perf_counter()
    st = depth_stats(s)
    max_range = _cap(st, "range_pct", settings.max_range_percentile, settings.max_range_median_x)
    voxel = settings.voxel_per_max_range * max_range
    base = AdaptiveThresholdConfig()
    f = voxel / 1.0 if settings.threshold_scale == "voxel" else 1.0
    initial = base.initial_threshold * f
    if settings.initial_threshold_motion_per_s_m is not None:
        initial = settings.initial_threshold_motion_per_s_m / (st["fps"] or 30.0)
    # every field given explicitly: KISSConfig is a pydantic BaseSettings and would otherwise read
    # KISS_ICP_* environment variables
    cfg = KISSConfig(out_dir="", data=DataConfig(max_range=max_range, min_range=settings.min_range_m, deskew=False),
                     mapping=MappingConfig(voxel_size=voxel, max_points_per_voxel=settings.max_points_per_voxel),
                     registration=RegistrationConfig(
                         max_num_threads=settings.max_num_threads,
                         convergence_criterion=RegistrationConfig().convergence_criterion
                         * (voxel / 1.0 if settings.convergence_scale == "voxel" else 1.0)),
                     adaptive_threshold=AdaptiveThresholdConfig(
                         fixed_threshold=None if settings.fixed_threshold_voxels is None else settings.fixed_threshold_voxels * voxel,
                         initial_threshold=initial, min_motion_th=base.min_motion_th * f))
    odom = KissICP(cfg)
    no_time = np.array([])
    raw, failures = [], 0
    for i in range(len(s)):
        pts = _cloud(s, i, settings.stride, 0.0, np.inf)
        if len(pts) < 100:
            raw.append(None)
            failures += 1
            continue
        odom.register_frame(pts, no_time)
        raw.append(odom.last_pose.copy())
    first = next((P for P in raw if P is not None), np.eye(4))
    inv0 = np.linalg.inv(first)
    poses = [None if P is None else inv0 @ P for P in raw]
    sec = (time.perf_counter() - t0) / len(s)
    if info is not None:
        info.update(failures=failures, settings={**dataclasses.asdict(settings), "max_range_m": max_range,
                                                 "voxel_size_m": voxel, "deskew": False,
                                                 "initial_threshold_m": cfg.adaptive_threshold.initial_threshold,
                                                 "min_motion_th_m": cfg.adaptive_threshold.min_motion_th,
                                                 "fixed_threshold_m": cfg.adaptive_threshold.fixed_threshold,
                                                 "convergence_criterion": cfg.registration.convergence_criterion})
    return poses, sec


# ---- all of them on one session ----------------------------------------------------------------------

FUNCTIONS = {"rgbd_odometry": (open3d_rgbd_odometry, RgbdOdometrySettings),
             "icp_chained": (open3d_icp_chained, IcpChainedSettings),
             "kiss_icp": (kiss_icp, KissIcpSettings)}


def run_baselines(session_root, which=METHODS, settings: dict | None = None) -> dict:
    """Run the methods named in ``which`` on the session at ``session_root``; ``settings`` may map a
    method's name to its settings object (default: the tuned defaults). Returns, per method:
    poses (list of 4x4 T_wc or None, world = first camera), ms_per_frame, failures (pairs that
    reported failure or frames without a pose), posed (frames with a pose), frames, ate_m (RMSE
    against the session's truth over the posed frames; None without truth) and settings (the values
    used, derived ones resolved)."""
    from core.formats import Session
    from recon.evaluate import ate

    which = (which,) if isinstance(which, str) else tuple(which)
    unknown = set(which) - set(FUNCTIONS)
    if unknown:
        raise ValueError(f"unknown baseline(s) {sorted(unknown)}; choose from {list(FUNCTIONS)}")
    s = Session.load(Path(session_root))
    gt = s.gt_T_wc()
    out = {}
    for name in which:
        fn, cls = FUNCTIONS[name]
        info: dict = {}
        poses, sec = fn(s, (settings or {}).get(name, cls()), info)
        posed = sum(T is not None for T in poses)
        out[name] = {"poses": poses, "ms_per_frame": 1000 * sec, "failures": info["failures"], "posed": posed,
                     "frames": len(s), "ate_m": ate(poses, gt)[0] if gt is not None and posed >= 3 else None,
                     "settings": info["settings"]}
    return out


def _parse_set(items: list[str]) -> dict:
    """'method.field=value' -> {method: settings object with those fields replaced}."""
    import ast

    changes: dict = {}
    for it in items:
        key, val = it.split("=", 1)
        method, fld = key.split(".", 1)
        try:
            v = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            v = val
        changes.setdefault(method, {})[fld] = v
    return {m: dataclasses.replace(FUNCTIONS[m][1](), **kv) for m, kv in changes.items()}


def main() -> None:
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--which", default=",".join(METHODS))
    ap.add_argument("--set", nargs="*", default=[], help="method.field=value (Python literal)")
    a = ap.parse_args()
    settings = _parse_set(a.set)
    for root in a.sessions:
        res = run_baselines(root, tuple(a.which.split(",")), settings)
        for name, r in res.items():
            ate_mm = "-" if r["ate_m"] is None else f"{1000 * r['ate_m']:.2f}"
            print(json.dumps({"session": root.name, "method": name, "ate_mm": ate_mm,
                              "ms_per_frame": round(r["ms_per_frame"], 1), "failures": r["failures"],
                              "posed": f"{r['posed']}/{r['frames']}", "settings": r["settings"]}, default=str), flush=True)


if __name__ == "__main__":
    main()
