"""`capture import`: other RGB-D layouts as a session; their camera poses become ground_truth.T_wc.

- tsdf-fusion (Princeton; the layout of shared/data/realsense_tote): frame-XXXXXX.color.png (or
  .color.jpg, as 7-Scenes-style recordings ship it), .depth.png (mm, registered to colour), .pose.txt
  (4x4 T_wc) and camera-intrinsics.txt or intrinsics.K.txt (3x3 K). Poses written by other systems
  are orthonormal only to about 1e-4: a rotation within ``pose_orthonormal_tol`` of one is projected
  onto the nearest rotation (and counted in the import's report); anything further is refused.
- TUM RGB-D: rgb.txt, depth.txt ("timestamp path") and groundtruth.txt ("timestamp tx ty tz qx qy
  qz qw"), depth 5000 units per metre, registered to colour.

Both write through a staging folder (core.formats.staged_output): a bad file found half-way leaves OUT as
it was. Colour PNGs are re-encoded losslessly from what OpenCV reads (BGR order): pixels stay exact.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import PinholeCamera
from core.config import config_dict
from core.errors import ToolkitError
from core.se3 import RIGID_TOL, project_to_rotation, rigidity_problem
from core.formats import Session, SessionWriter, staged_output

from .rs_frames import Calibration, session_data_for

# TUM's published RGB intrinsics (fx, fy, cx, cy) and distortion (k1, k2, p1, p2, k3); the depth
# images are registered to the RGB camera, so both cameras get these.
TUM_INTRINSICS = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
    "ros": ((525.0, 525.0, 319.5, 239.5), (0.0, 0.0, 0.0, 0.0, 0.0)),  # ROS/OpenNI default
}
TUM_DEPTH_SCALE_M = 1.0 / 5000.0


def read_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR of an 8-bit colour PNG, or ToolkitError naming the file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ToolkitError(f"{path}: missing or not a readable image (re-copy it from the source)")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ToolkitError(f"{path}: colour must be 8-bit RGB, got {img.dtype} with shape {img.shape}")
    return np.ascontiguousarray(img[..., :3])


def read_depth(path: Path) -> np.ndarray:
    """(H, W) uint16 raw depth of a 16-bit single-channel PNG, or ToolkitError naming the file."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ToolkitError(f"{path}: missing or not a readable image (re-copy it from the source)")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise ToolkitError(f"{path}: depth must be a 16-bit single-channel PNG, got {img.dtype} with shape {img.shape}")
    return img


def _check_size(path: Path, img: np.ndarray, cam: PinholeCamera) -> None:
    if img.shape[:2] != (cam.height_px, cam.width_px):
        raise ToolkitError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the sequence is "
                           f"{cam.width_px}x{cam.height_px} (every frame must have the same size)")


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        M = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise ToolkitError(f"{path}: not a readable {shape[0]}x{shape[1]} matrix ({e})") from None
    if M.shape != shape:
        raise ToolkitError(f"{path}: expected a {shape[0]}x{shape[1]} matrix of numbers, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        r, c = np.argwhere(~np.isfinite(M))[0]
        raise ToolkitError(f"{path} [row {r + 1}, column {c + 1}]: the {shape[0]}x{shape[1]} matrix holds a non-finite "
                           f"value ({M[r, c]}); every entry must be a finite number (fix or re-export the file)")
    return M


def _write_frames(tmp: Path, cal: Calibration, pairs, info: dict, T_wc=None, progress=None,
                  invalid_raw: int | None = None) -> None:
    """pairs: [(color_path, depth_path, stamp_s, extra)]. Checks every size against the cameras.
    ``progress(iterable)`` wraps the frames (a bar: re-encoding the PNGs takes ~0.5 s a frame).
    ``invalid_raw``: a raw depth value that marks "no reading" in the source, written as 0 (the
    session's marker); how many pixels and frames had it goes to ``info``."""
    data = session_data_for(cal)
    data["capture"] = info
    writer = SessionWriter(tmp, data)
    invalid_px = invalid_frames = 0
    for color_path, depth_path, stamp_s, extra in (progress(pairs) if progress else pairs):
        color, depth = read_color(color_path), read_depth(depth_path)
        _check_size(color_path, color, cal.color_camera)
        _check_size(depth_path, depth, cal.depth_camera)
        if invalid_raw is not None:
            bad = depth == invalid_raw
            if bad.any():
                depth = np.where(bad, np.uint16(0), depth)
                invalid_px, invalid_frames = invalid_px + int(bad.sum()), invalid_frames + 1
        writer.add_frame(color, depth, stamp_s, extra)
    if invalid_raw is not None:
        writer.session.data["capture"].update(invalid_depth_pixels=invalid_px, invalid_depth_frames=invalid_frames)
        writer.session.save()
    if T_wc is not None:
        writer.set_ground_truth({"T_wc": [np.asarray(T).tolist() for T in T_wc], "objects": []})


# ---- tsdf-fusion ------------------------------------------------------------------------------
@dataclass(frozen=True)
class TsdfFusionSettings:
    depth_scale_m: float = 0.001  # tsdf-fusion depth PNGs are millimetres
    nominal_fps: float = 30.0  # no timestamps in the layout: stamp_s = (frame number - first) / nominal_fps
    pose_orthonormal_tol: float = 1e-2  # largest |R R^T - I| entry re-orthonormalised; beyond it: refused
    invalid_depth_raw: int | None = 65535  # raw depth meaning "no reading" (7-Scenes' Kinect frames), written
                                           # as 0; read as 65.5 m it would be fused as a far surface


_TSDF_FRAME = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$")


def rigid_pose(path: Path, T: np.ndarray, tol: float) -> tuple[np.ndarray, float]:
    """``T`` as a rigid transform and how far its rotation was from orthonormal (max |R R^T - I|):
    within ``tol`` the rotation is projected onto the nearest one (SVD); a reflection, a bad last
    row or a larger deviation is a ToolkitError naming the file."""
    R = T[:3, :3]
    dev = float(np.abs(R @ R.T - np.eye(3)).max())
    if dev > tol or np.linalg.det(R) <= 0 or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ToolkitError(f"{path}: not a rigid camera-to-world pose: {rigidity_problem(T) or 'a reflection'} "
                           f"(rotation off orthonormal by {dev:.1e}; up to {tol:g} is re-orthonormalised)")
    if rigidity_problem(T) is None:
        return T, dev
    out = T.copy()
    out[:3, :3] = project_to_rotation(R)
    return out, dev


def import_tsdf_fusion(src, out, settings: TsdfFusionSettings = TsdfFusionSettings(), overwrite: bool = False,
                       progress=None) -> Session:
    src = Path(src)
    if not src.is_dir():
        raise ToolkitError(f"{src}: source folder not found")
    colors = {int(m.group(1)): p for p in src.iterdir() if (m := _TSDF_FRAME.match(p.name))}
    numbers = sorted(colors)
    if not numbers:
        raise ToolkitError(f"{src}: no frame-XXXXXX.color.png (or .color.jpg) files (is this a tsdf-fusion folder?)")
    K_path = next((src / n for n in ("camera-intrinsics.txt", "intrinsics.K.txt") if (src / n).is_file()), None)
    if K_path is None:
        raise ToolkitError(f"{src}: no camera-intrinsics.txt or intrinsics.K.txt (the 3x3 intrinsic matrix); add one")
    K = _read_matrix(K_path, (3, 3))
    name = lambda n, kind: src / f"frame-{n:06d}.{kind}"  # noqa: E731
    first = read_color(colors[numbers[0]])
    cam = PinholeCamera(first.shape[1], first.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    if cam.problem():
        raise ToolkitError(f"{K_path}: unusable intrinsics for {cam.width_px}x{cam.height_px} images: {cam.problem()}")
    poses, fixed, worst = [], 0, 0.0
    for n in numbers:  # read every pose before writing anything: they are small
        for kind in ("depth.png", "pose.txt"):
            if not name(n, kind).is_file():
                raise ToolkitError(f"{name(n, kind)}: missing (every frame needs color, depth.png and pose.txt)")
        T, dev = rigid_pose(name(n, "pose.txt"), _read_matrix(name(n, "pose.txt"), (4, 4)), settings.pose_orthonormal_tol)
        fixed += dev > RIGID_TOL
        worst = max(worst, dev)
        poses.append(T)
    device_txt = src / "device.txt"
    device = device_txt.read_text().strip().splitlines()[0] if device_txt.is_file() else "imported (tsdf-fusion)"
    cal = Calibration(cam, cam, settings.depth_scale_m, np.eye(4), {"name": device, "serial": "", "firmware": ""})
    info = {"source": "tsdf-fusion", "path": str(src.resolve()), "intrinsics": K_path.name,
            "settings": config_dict(settings), "poses_reorthonormalised": int(fixed),
            "pose_max_orthonormal_error": worst}
    pairs = [(colors[n], name(n, "depth.png"), (n - numbers[0]) / settings.nominal_fps, {"source_frame": n})
             for n in numbers]
    with staged_output(out, overwrite) as tmp:
        _write_frames(tmp, cal, pairs, info, poses, progress, settings.invalid_depth_raw)
    return Session.load(out)


# ---- TUM RGB-D --------------------------------------------------------------------------------
@dataclass(frozen=True)
class TumSettings:
    max_dt_s: float = 0.02  # largest rgb/depth time difference to pair them (TUM's associate.py)
    pose_max_gap_s: float = 0.1  # interpolate a pose between samples at most this far apart...
    intrinsics: str = ""  # fr1|fr2|fr3|ros or "fx,fy,cx,cy"; "" = from the folder name, else ros
    # ...else take the nearest sample within max_dt_s; a depth frame with neither is left out


def read_tum_list(path: Path, columns: int) -> list[list[str]]:
    """Rows of a TUM text file ('#' comments), each with ``columns`` fields."""
    if not path.is_file():
        raise ToolkitError(f"{path}: not found (a TUM RGB-D folder has rgb.txt, depth.txt, groundtruth.txt)")
    rows = []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise ToolkitError(f"{path}:{no}: expected {columns} fields, got {len(fields)}: {line!r}")
        try:
            float(fields[0])
        except ValueError:
            raise ToolkitError(f"{path}:{no}: {fields[0]!r} is not a timestamp") from None
        rows.append(fields)
    return rows


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt_s: float) -> list[tuple[int, int]]:
    """One-to-one pairs (i, j) with |t_a[i] - t_b[j]| <= max_dt_s, closest first (greedy, as TUM's
    associate.py), returned in order of i."""
    order = np.argsort(t_b)
    tb = t_b[order]
    cands = []
    for i, t in enumerate(t_a):
        lo = np.searchsorted(tb, t - max_dt_s, side="left")
        hi = np.searchsorted(tb, t + max_dt_s, side="right")
        cands += [(abs(t - tb[k]), i, int(order[k])) for k in range(lo, hi)]
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in sorted(cands):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def pose_at(t_s: float, t_gt: np.ndarray, T_gt: np.ndarray, max_gap_s: float, max_dt_s: float) -> np.ndarray | None:
    """T_wc at time ``t_s`` from sorted samples (t_gt (N,), T_gt (N, 4, 4)): slerp/lerp between the
    two samples around it when they are at most ``max_gap_s`` apart, else the nearest sample within
    ``max_dt_s``, else None."""
    from scipy.spatial.transform import Rotation, Slerp

    k = int(np.searchsorted(t_gt, t_s))
    if 0 < k < len(t_gt) and t_gt[k] - t_gt[k - 1] <= max_gap_s:
        a, b = k - 1, k
        w = (t_s - t_gt[a]) / (t_gt[b] - t_gt[a]) if t_gt[b] > t_gt[a] else 0.0
        T = np.eye(4)
        T[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix(T_gt[[a, b], :3, :3]))([w]).as_matrix()[0]
        T[:3, 3] = (1 - w) * T_gt[a, :3, 3] + w * T_gt[b, :3, 3]
        return T
    near = [j for j in (k - 1, k) if 0 <= j < len(t_gt)]
    if near:
        j = min(near, key=lambda j: abs(t_gt[j] - t_s))
        if abs(t_gt[j] - t_s) <= max_dt_s:
            return T_gt[j].copy()
    return None


def tum_intrinsics(src: Path, choice: str) -> tuple[str, tuple, tuple]:
    """(name, (fx, fy, cx, cy), distortion) from --intrinsics or the folder name."""
    if choice:
        if choice.lower() in TUM_INTRINSICS:
            return (choice.lower(), *TUM_INTRINSICS[choice.lower()])
        try:
            vals = tuple(float(v) for v in choice.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 4:
            raise ToolkitError(f"--intrinsics {choice!r}: use fr1, fr2, fr3, ros or 'fx,fy,cx,cy'")
        return "given", vals, (0.0,) * 5
    m = re.search(r"(?:freiburg|fr)([123])", src.resolve().name.lower())
    key = f"fr{m.group(1)}" if m else "ros"
    return (key, *TUM_INTRINSICS[key])


def import_tum(src, out, settings: TumSettings = TumSettings(), overwrite: bool = False,
               progress=None) -> tuple[Session, str]:
    """Returns the session and a one-line report of what was paired and left out."""
    from scipy.spatial.transform import Rotation

    src = Path(src)
    if not src.is_dir():
        raise ToolkitError(f"{src}: source folder not found")
    rgb = read_tum_list(src / "rgb.txt", 2)
    depth = read_tum_list(src / "depth.txt", 2)
    t_rgb = np.array([float(r[0]) for r in rgb])
    t_depth = np.array([float(r[0]) for r in depth])
    pairs = associate(t_depth, t_rgb, settings.max_dt_s)
    no_colour = len(depth) - len(pairs)
    gt_path = src / "groundtruth.txt"
    poses, dropped = None, 0
    if gt_path.is_file():
        gt = read_tum_list(gt_path, 8)
        vals = np.array([[float(v) for v in r] for r in gt]).reshape(-1, 8)
        order = np.argsort(vals[:, 0])
        vals = vals[order]
        q_norm = np.linalg.norm(vals[:, 4:8], axis=1)
        if np.any(np.abs(q_norm - 1) > 1e-2):
            raise ToolkitError(f"{gt_path}: a quaternion is not unit length (expected 'timestamp tx ty tz qx qy qz qw')")
        T_gt = np.tile(np.eye(4), (len(vals), 1, 1))
        T_gt[:, :3, :3] = Rotation.from_quat(vals[:, 4:8]).as_matrix()  # scipy takes quat_xyzw, as TUM writes
        T_gt[:, :3, 3] = vals[:, 1:4]
        kept, poses = [], []
        for i, j in pairs:
            T = pose_at(t_depth[i], vals[:, 0], T_gt, settings.pose_max_gap_s, settings.max_dt_s)
            if T is not None:
                kept.append((i, j))
                poses.append(T)
        dropped = len(pairs) - len(kept)
        pairs = kept
    if not pairs:
        raise ToolkitError(f"{src}: no depth frame has a colour frame within {settings.max_dt_s} s"
                           + (" and a pose" if poses is not None else "") + " (try a larger --max-dt-s)")
    key, (fx, fy, cx, cy), coeffs = tum_intrinsics(src, settings.intrinsics)
    first = read_color(src / rgb[pairs[0][1]][1])
    cam = PinholeCamera(first.shape[1], first.shape[0], fx, fy, cx, cy)
    if cam.problem():
        raise ToolkitError(f"intrinsics {key}: {cam.problem()}")
    cal = Calibration(cam, cam, TUM_DEPTH_SCALE_M, np.eye(4), {"name": f"imported (tum, {src.resolve().name})",
                                                              "serial": "", "firmware": ""},
                      {"depth": {"model": "brown_conrady", "coeffs": list(coeffs)},
                       "color": {"model": "brown_conrady", "coeffs": list(coeffs)}})
    t0 = t_depth[pairs[0][0]]
    frames = [(src / rgb[j][1], src / depth[i][1], float(t_depth[i] - t0),
               {"depth_stamp_s": float(t_depth[i]), "color_stamp_s": float(t_rgb[j])}) for i, j in pairs]
    info = {"source": "tum", "path": str(src.resolve()), "intrinsics": key, "settings": config_dict(settings)}
    with staged_output(out, overwrite) as tmp:
        _write_frames(tmp, cal, frames, info, poses, progress)
    report = (f"{len(pairs)} of {len(depth)} depth frames ({no_colour} without colour within {settings.max_dt_s} s, "
              + (f"{dropped} without a pose)" if poses is not None else "no groundtruth.txt)")
              + f"; intrinsics {key}")
    return Session.load(out), report
