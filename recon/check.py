"""`recon-check`: recon's estimated camera trajectory against the poses the session already has
(session.json's ``ground_truth.T_wc``, from `capture synth` or an importer); docs/recon.md.

Frames (CONVENTIONS.md): ``T_wc`` is a 4x4 camera pose in a world (maps camera points into it).
The estimate's world ``w`` is recon's (the first tracked camera); the truth's world ``g`` is the one
its capture or importer used (`capture synth`: the table top at z = 0). ``T_gw`` maps recon-world
points into the truth's world: the rigid alignment the ATE is taken after.

The functions above the ``run`` banner are pure: arrays in, arrays or strings out, no files, no
printing. Internally metres and radians; the figures the command reports are in mm and deg.
"""
from __future__ import annotations

import hashlib

import numpy as np
from scipy.spatial.transform import Rotation

from core.errors import SessionError, ToolkitError
from core.formats import Session, load_trajectory
from core.io import StagedOutputs, write_json_atomic, write_text_atomic
from core.lock import session_lock
from core.se3 import inv_T

from .evaluate import ate

FORMAT = "gapart-recon-check"
VERSION = 1
CHECK_DIR = "recon/check"
ALIGNMENT = ("rigid SE(3), no scale: the Umeyama/Horn least-squares fit of the estimated camera positions "
             "onto the true ones (as evo_ape --align)")


# ---- figures ------------------------------------------------------------------------------
def error_stats(values) -> dict:
    """RMSE, mean, median and max of a 1-D array of non-negative errors (any unit), and their
    count ``n``. An empty array gives ``n`` 0 and None for the figures."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return {"rmse": None, "mean": None, "median": None, "max": None, "n": 0}
    return {"rmse": float(np.sqrt(np.mean(v ** 2))), "mean": float(v.mean()), "median": float(np.median(v)),
            "max": float(v.max()), "n": int(v.size)}


def absolute_trajectory_error(T_wc_est: np.ndarray, T_gc_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ATE of M matched frames: (M, 4, 4) estimated poses in the recon world w and (M, 4, 4) true
    poses in the truth's world g, row i the same frame. The camera positions are aligned rigidly
    (rotation and translation, no scale; ``recon.evaluate.ate``, i.e. ``core.se3.kabsch``: the
    least-squares SE(3) that evo_ape --align computes) and compared; orientations do not enter.

    Returns (``T_gw`` (4, 4), per-frame translation errors in metres (M,)): the distance between
    each true camera position and the aligned estimated one. Needs M >= 3 (positions all on one
    line leave the rotation about it free; the errors are minimal for any of those rotations)."""
    _, T_gw, err_m = ate(list(np.asarray(T_wc_est, dtype=np.float64)), np.asarray(T_gc_true, dtype=np.float64))
    return T_gw, err_m


def frame_pairs(has_pose, delta: int = 1) -> tuple[np.ndarray, int]:
    """Frame pairs (i, i + delta) for the RPE, by position in the session's frame list (capture
    order). ``has_pose`` (N,) bool: both trajectories have frame i. Returns ((K, 2) int positions
    of the pairs whose two frames both have poses, how many of the N - delta pairs were skipped
    because one of their frames has none). evo, given trajectories without those frames, would pair
    the frames either side of a gap instead (a longer step); here a pair is always ``delta`` frames."""
    if delta < 1:
        raise ValueError(f"delta must be >= 1 frame, got {delta}")
    ok = np.asarray(has_pose, dtype=bool).reshape(-1)
    first = np.arange(max(ok.size - delta, 0))
    keep = ok[first] & ok[first + delta]
    pairs = np.stack([first[keep], first[keep] + delta], axis=1) if first.size else np.zeros((0, 2), int)
    return pairs.astype(int), int((~keep).sum())


def relative_pose_error(T_wc_est: np.ndarray, T_gc_true: np.ndarray, pairs) -> tuple[np.ndarray, np.ndarray]:
    """RPE over frame pairs, as evo_rpe: for a pair (i, j) with estimated poses P (world w) and true
    poses Q (world g), ``E = inv(inv(Q_i) @ Q_j) @ (inv(P_i) @ P_j)``, the estimate's motion from
    camera i to camera j against the true one, both in camera i's frame. Independent of either
    world, so no alignment is needed.

    ``T_wc_est``, ``T_gc_true``: (N, 4, 4) by frame position (rows not named in ``pairs`` are
    ignored; they may be NaN). ``pairs``: (K, 2) int positions. Returns (translation errors in
    metres ``|t(E)|`` (K,), rotation errors in radians, the angle of ``R(E)`` (K,))."""
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    if pairs.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    P = np.asarray(T_wc_est, dtype=np.float64)
    Q = np.asarray(T_gc_true, dtype=np.float64)
    i, j = pairs[:, 0], pairs[:, 1]
    P_rel = inv_T(P[i]) @ P[j]  # T_ci_cj of the estimate
    Q_rel = inv_T(Q[i]) @ Q[j]  # T_ci_cj of the truth
    E = inv_T(Q_rel) @ P_rel
    trans_m = np.linalg.norm(E[:, :3, 3], axis=1)
    rot_rad = Rotation.from_matrix(E[:, :3, :3]).magnitude()  # accurate near 0, unlike arccos of the trace
    return trans_m, np.asarray(rot_rad, dtype=np.float64).reshape(-1)


# ---- frames and time stamps -----------------------------------------------------------------
def match_frames(session_indices, trajectory: dict) -> dict:
    """Which session frames the estimate covers. ``session_indices``: the ``index`` of each session
    frame in session.json's order; ``trajectory``: frame index -> T_wc (4x4) or None (recon lost
    the frame), as ``core.formats.load_trajectory`` returns it.

    Returns {"has_pose": (N,) bool by position, "dropped": indices recon gave no pose,
    "missing": indices trajectory.json does not list, "unknown": trajectory indices that are no
    session frame (a trajectory of another capture)}."""
    idx = [int(k) for k in session_indices]
    has_pose = np.array([trajectory.get(k) is not None for k in idx], dtype=bool)
    known = set(idx)
    return {"has_pose": has_pose,
            "dropped": [k for k in idx if k in trajectory and trajectory[k] is None],
            "missing": [k for k in idx if k not in trajectory],
            "unknown": sorted(k for k in trajectory if k not in known)}


def choose_stamps(frames: list[dict]) -> tuple[np.ndarray, str, str | None]:
    """Time stamps (seconds) for the TUM files, one per session frame (session.json's ``frames``).

    The frames' ``stamp_s`` when every frame has one and they strictly increase (TUM readers such as
    evo need sorted, distinct stamps to associate poses); else each frame's ``index``. Returns
    (stamps (N,), "stamp_s" or "frame index", why the index was used or None)."""
    stamps = [f.get("stamp_s") for f in frames]
    index = np.array([float(f["index"]) for f in frames])
    if not frames:
        return index, "frame index", "the session has no frames"
    if any(s is None for s in stamps):
        n = sum(s is None for s in stamps)
        return index, "frame index", f"{n} of {len(frames)} frames have no stamp_s"
    t = np.asarray(stamps, dtype=np.float64)
    if np.any(np.diff(t) <= 0):
        n = int(np.sum(np.diff(t) <= 0))
        return index, "frame index", f"stamp_s does not increase {n} times (frames out of capture order or repeated)"
    return t, "stamp_s", None


def tum_line(stamp_s: float, T_wc: np.ndarray) -> str:
    """One TUM trajectory line, ``timestamp tx ty tz qx qy qz qw``: the camera's position in the
    world (t of T_wc, metres) and its orientation (R of T_wc) as a unit quaternion, scalar last
    (scipy's order), sign chosen with qw >= 0. 9 decimals: 1 nm, far below any pose error here."""
    T = np.asarray(T_wc, dtype=np.float64)
    qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat(canonical=True)
    tx, ty, tz = T[:3, 3]
    return f"{stamp_s:.6f} {tx:.9f} {ty:.9f} {tz:.9f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}"


def tum_text(stamps_s, T_wc, header: str = "") -> str:
    """A TUM trajectory file: ``#`` comment lines from ``header``, the column names, then one
    ``tum_line`` per pose, in the order given. ``stamps_s`` (M,), ``T_wc`` (M, 4, 4)."""
    lines = [f"# {h}" for h in header.splitlines() if h.strip()]
    lines.append("# timestamp tx ty tz qx qy qz qw")
    lines += [tum_line(float(t), T) for t, T in zip(stamps_s, T_wc)]
    return "\n".join(lines) + "\n"


# ==== run: the command's reading and writing ================================================
def _mm(stats: dict) -> dict:
    return {("n" if k == "n" else f"{k}_mm"): (v if k == "n" or v is None else v * 1000.0) for k, v in stats.items()}


def _deg(stats: dict) -> dict:
    return {("n" if k == "n" else f"{k}_deg"): (v if k == "n" or v is None else float(np.degrees(v)))
            for k, v in stats.items()}


def _check_figures(s: Session, trajectory: dict, delta_frames: int) -> tuple[dict, str, str]:
    """The figures for session ``s`` (a Session with ground truth) and its loaded trajectory.
    Returns (check.json's content, estimate.tum's text, groundtruth.tum's text)."""
    traj_path = s.recon_dir / "trajectory.json"
    idx = [int(f["index"]) for f in s.frames]
    m = match_frames(idx, trajectory)
    if m["unknown"]:
        shown = ", ".join(map(str, m["unknown"][:8])) + (" ..." if len(m["unknown"]) > 8 else "")
        raise SessionError(traj_path, "frames", f"frames {shown} are not in {s.json_path} (a trajectory of another "
                           "capture?)", f"re-run `python cli.py recon {s.root}`")
    has = m["has_pose"]
    n_common = int(has.sum())
    if n_common < 3:
        raise SessionError(traj_path, "frames", f"only {n_common} frames have both an estimated and a true pose; "
                           "the alignment needs at least 3", "re-run recon, or re-capture")
    if delta_frames >= len(idx):
        raise ToolkitError(f"--delta {delta_frames}: the session has only {len(idx)} frames; give a delta below that")
    T_true = s.gt_T_wc()
    T_est = np.full((len(idx), 4, 4), np.nan)
    for p, k in enumerate(idx):
        if has[p]:
            T_est[p] = trajectory[k]
    pos = np.flatnonzero(has)
    T_gw, ate_m = absolute_trajectory_error(T_est[pos], T_true[pos])
    pairs, skipped = frame_pairs(has, delta_frames)
    rpe_t_m, rpe_r_rad = relative_pose_error(T_est, T_true, pairs)
    stamps, stamp_source, stamp_note = choose_stamps(s.frames)

    ate_of = dict(zip(pos.tolist(), ate_m.tolist()))
    status = {k: "dropped" for k in m["dropped"]} | {k: "missing" for k in m["missing"]}
    doc = {
        "format": FORMAT, "version": VERSION,
        "session": str(s.root), "trajectory": str(traj_path),
        "trajectory_sha256": hashlib.sha256(traj_path.read_bytes()).hexdigest(),
        "settings": {"delta_frames": int(delta_frames), "alignment": ALIGNMENT, "stamps": stamp_source,
                     "stamps_note": stamp_note, "rpe_pairs": "frames (i, i + delta) by position in session.json's "
                     "frames, both with a pose; a pair with a lost frame is skipped, not bridged"},
        "frames": {"session": len(idx), "compared": n_common, "dropped": m["dropped"], "missing": m["missing"]},
        "ate": _mm(error_stats(ate_m)),
        "T_gw": T_gw.tolist(),
        "rpe": {"delta_frames": int(delta_frames), "pairs": int(len(pairs)), "skipped_pairs": skipped,
                "translation": _mm(error_stats(rpe_t_m)), "rotation": _deg(error_stats(rpe_r_rad))},
        "per_frame": [{"index": k, "stamp_s": float(stamps[p]), "status": status.get(k, "compared"),
                       "ate_mm": None if p not in ate_of else ate_of[p] * 1000.0} for p, k in enumerate(idx)],
        "per_pair": [{"from": idx[a], "to": idx[b], "translation_mm": float(t) * 1000.0,
                      "rotation_deg": float(np.degrees(r))} for (a, b), t, r in zip(pairs, rpe_t_m, rpe_r_rad)],
        "files": {"estimate": f"{CHECK_DIR}/estimate.tum", "groundtruth": f"{CHECK_DIR}/groundtruth.tum"},
    }
    stamp_words = "session.json frames' stamp_s" if stamp_note is None else f"frame index ({stamp_note})"
    est_txt = tum_text(stamps[pos], T_est[pos],
                       f"recon-check: recon's estimate T_wc in the recon world (not aligned; T_gw in check.json)\n"
                       f"{n_common} of {len(idx)} frames; timestamps: {stamp_words}")
    true_txt = tum_text(stamps, T_true, f"recon-check: ground_truth.T_wc of session.json, every frame\n"
                                        f"{len(idx)} frames; timestamps: {stamp_words}")
    return doc, est_txt, true_txt


def run(session_dir, delta_frames: int = 1) -> dict:
    """Compare ``session_dir``'s recon/trajectory.json with its ground_truth.T_wc and write
    recon/check/{estimate.tum, groundtruth.tum, check.json} together (staged, under the session
    lock). Returns check.json's content plus ``out`` (the folder). Raises SessionError naming
    session.json when the session has no ground-truth poses, and naming trajectory.json when recon
    has not run."""
    with session_lock(session_dir):
        s = Session.load(session_dir, check_files=False)  # poses only: the images are not read
        gt = s.ground_truth
        if not gt or not gt.get("T_wc"):
            raise SessionError(s.json_path, "ground_truth.T_wc", "the session has no ground-truth camera poses",
                               "recon-check needs imported or synthetic ground-truth poses: a session from "
                               "`capture synth` or `capture import tum|tsdf-fusion` with poses")
        trajectory = load_trajectory(s)  # names trajectory.json and says to run recon first
        doc, est_txt, true_txt = _check_figures(s, trajectory, delta_frames)
        with StagedOutputs(s.root, "recon-check", [CHECK_DIR]) as staged:
            write_text_atomic(staged.staged(f"{CHECK_DIR}/estimate.tum"), est_txt)
            write_text_atomic(staged.staged(f"{CHECK_DIR}/groundtruth.tum"), true_txt)
            write_json_atomic(staged.staged(f"{CHECK_DIR}/check.json"), doc)
            staged.commit()
    return {**doc, "out": str(s.root / CHECK_DIR)}
