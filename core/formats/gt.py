"""The reconstruction's and the ground truth's files (CONVENTIONS.md, docs/recon.md, docs/gt.md):
recon/trajectory.json, meshes, gt/object.json, gt/parts/NAME.json, gt/labels/NAME.json and
gt/masks/NAME/NNNNNN.png. Every reader checks what it returns and names the file and field."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import SessionError, ToolkitError
from ..io import read_json
from ..se3 import rigidity_problem
from .session import Session

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(name: str) -> str:
    if not NAME_RE.match(name or ""):
        raise ToolkitError(f"part name {name!r}: use letters, digits, '_', '-', '.' (it becomes a file name)")
    return name


def _trajectory_frames(session) -> tuple:
    """(path, [(position, frame dict)]) of recon/trajectory.json, each frame checked to be a dict
    with an index."""
    path = session.recon_dir / "trajectory.json"
    if not path.is_file():
        raise SessionError(path, None, "no reconstruction yet", f"run `python cli.py recon {session.root}` first")
    d = read_json(path, "trajectory")
    frames = d.get("frames") if isinstance(d, dict) else None
    if not isinstance(frames, list):
        raise SessionError(path, "frames", "missing or not a list", "re-run recon")
    for i, f in enumerate(frames):
        if not isinstance(f, dict) or "index" not in f:
            raise SessionError(path, f"frames[{i}]", "needs an index", "re-run recon")
    return path, list(enumerate(frames))


def load_trajectory(session) -> dict[int, np.ndarray | None]:
    """Frame index -> T_wc (4x4) or None (untracked) from recon/trajectory.json."""
    path, frames = _trajectory_frames(session)
    out = {}
    for i, f in frames:
        T = f.get("T_wc")
        if T is not None:
            T = np.asarray(T, np.float64)
            problem = rigidity_problem(T)
            if problem:
                raise SessionError(path, f"frames[{i}].T_wc", f"not a rigid transform: {problem}", "re-run recon")
        out[int(f["index"])] = T
    if not any(T is not None for T in out.values()):
        raise SessionError(path, "frames", "no frame was tracked", "re-run recon or re-capture")
    return out


def recon_scene(session) -> str:
    """The scene profile recon ran with (recon/trajectory.json ``config.scene``): "tabletop" for
    files from before profiles and when there is no reconstruction yet (the gt stages then say so)."""
    path = session.recon_dir / "trajectory.json"
    if not path.is_file():
        return "tabletop"
    d = read_json(path, "trajectory")
    scene = (d.get("config") or {}).get("scene") if isinstance(d, dict) else None
    return scene if isinstance(scene, str) else "tabletop"


def unfused_indices(session) -> set[int]:
    """Frames recon tracked but chose not to fuse (doubtful poses): not used to localise the object."""
    d = read_json(session.recon_dir / "trajectory.json", "trajectory")
    return {int(f["index"]) for f in d["frames"] if f.get("used_for_fusion") is False}


def tracking_flags(session) -> tuple[dict, list]:
    """From recon/trajectory.json: {frame index: why its pose is doubtful} for frames recon
    re-localised (``summary.tracking``) and frames its pose check flagged (``frames[i].pose_check``,
    docs/recon.md), and the session-wide reasons when recon judged the tracking poor (every label is
    then flagged). A trajectory older than either record gives none of it."""
    d = read_json(session.recon_dir / "trajectory.json", "trajectory")
    d = d if isinstance(d, dict) else {}
    tracking = (d.get("summary") or {}).get("tracking") or {}
    per_frame = {int(i): "recon re-localised this frame: its camera pose may be wrong"
                 for i in tracking.get("relocalised_frames", [])}
    for f in d.get("frames") or []:
        check = f.get("pose_check") if isinstance(f, dict) else None
        if isinstance(check, dict) and check.get("verdict") == "flagged" and "index" in f:
            why = "; ".join(str(r) for r in check.get("reasons") or []) or "no reason recorded"
            note = f"recon's pose check flagged this frame ({why}): its camera pose may be wrong"
            i = int(f["index"])
            per_frame[i] = f"{per_frame[i]}; {note}" if i in per_frame else note
    poor = [f"recon's tracking was poor: {r}" for r in tracking.get("reasons", [])] \
        if tracking.get("verdict") == "poor" else []
    return per_frame, poor


def load_pose_covariances(session) -> dict[int, np.ndarray | None]:
    """Frame index -> S_wc (6, 6), the covariance of that frame's T_wc from recon's pose check
    (``frames[i].pose_check.T_wc_cov``; core/uncertainty.py's convention: errors in the world frame,
    rotation first, rad and m), or None for an untracked frame or a trajectory older than the check."""
    path, frames = _trajectory_frames(session)
    out = {}
    for i, f in frames:
        check = f.get("pose_check")
        S = check.get("T_wc_cov") if isinstance(check, dict) else None
        if S is not None:
            try:
                S = np.asarray(S, np.float64)
            except (TypeError, ValueError):
                S = np.zeros(0)
            if (S.shape != (6, 6) or not np.all(np.isfinite(S)) or not np.allclose(S, S.T, rtol=1e-6, atol=1e-15)
                    or np.any(np.diag(S) < 0)):
                raise SessionError(path, f"frames[{i}].pose_check.T_wc_cov",
                                   "not a 6x6 symmetric covariance of finite numbers", "re-run recon")
        out[int(f["index"])] = S
    return out


def frame_positions(session) -> dict[int, int]:
    """Frame index -> position in session.json's frames list."""
    return {int(f["index"]): i for i, f in enumerate(session.frames)}


def load_mesh(path, what: str = "mesh"):
    """A trimesh.Trimesh with at least one face, or a ToolkitError naming the file."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: {what} not found")
    try:
        m = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise ToolkitError(f"{path}: cannot read the {what} ({type(e).__name__}: {e})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ToolkitError(f"{path}: the {what} has no faces (a point cloud?); give a triangle mesh")
    return m


def rel_or_abs(path: Path, root: Path) -> str:
    """Path relative to the session if it lies inside, else absolute (stored in gt JSON)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path(root).resolve()))
    except ValueError:
        return str(path)


def resolve(path_str: str, root: Path) -> Path:
    p = Path(path_str)
    return p if p.is_absolute() else Path(root) / p


def load_object(session) -> dict:
    path = session.gt_dir / "object.json"
    if not path.is_file():
        raise SessionError(path, None, "no object pose yet",
                           f"run `python cli.py gt object {session.root} --reference MESH` first")
    d = read_json(path, "object pose")
    for k in ("reference_mesh", "T_wo"):
        if k not in d:
            raise SessionError(path, k, "missing", "re-run `gt object`")
    problem = rigidity_problem(np.asarray(d["T_wo"], np.float64))
    if problem:
        raise SessionError(path, "T_wo", f"not a rigid transform: {problem}", "re-run `gt object`")
    return d


def load_parts(s) -> list[dict]:
    pdir = s.gt_dir / "parts"
    files = sorted(pdir.glob("*.json")) if pdir.is_dir() else []
    if not files:
        raise ToolkitError(f"{pdir}: no parts defined yet; run `python cli.py gt part {s.root} --name NAME --class CLASS ...`")
    out = []
    for f in files:
        d = read_json(f, "part file")
        for k in ("name", "class", "T_op", "size_m"):
            if k not in d:
                raise ToolkitError(f"{f}: missing {k!r}; re-run `gt part`")
        out.append(d)
    return out


def load_labels(session: Session, review: bool = True) -> dict:
    """{part name: labels/NAME.json} of every labelled part, with gt/review.json's decisions applied
    (``review``; core/formats/review.py); none is an error saying what to run."""
    from .review import apply_review, load_review

    decisions = load_review(session) if review else {}
    d = session.gt_dir / "labels"
    files = sorted(d.glob("*.json")) if d.is_dir() else []
    if not files:
        raise ToolkitError(f"{d}: no labels in this session; run `gt labels {session.root}` first "
                           "(after `gt object` and `gt part`)")
    labels = {}
    for f in files:
        lab = read_json(f, "labels file")
        if not isinstance(lab, dict) or not isinstance(lab.get("frames"), list) or "class" not in lab:
            raise ToolkitError(f"{f}: not a labels file (needs \"class\" and \"frames\"); re-run `gt labels`")
        for j, fr in enumerate(lab["frames"]):
            if "index" not in fr or "T_cp" not in fr:
                raise ToolkitError(f"{f} [frames[{j}]]: needs \"index\" and \"T_cp\"; re-run `gt labels`")
        name = lab.get("part", f.stem)
        if not (session.gt_dir / "parts" / f"{name}.json").is_file():
            raise ToolkitError(f"{f}: part {name!r} has no part file in {session.gt_dir / 'parts'} (deleted?), so "
                               f"these labels are stale; re-run `gt labels {session.root}`")
        labels[name] = apply_review(lab, decisions)
    return labels


def part_size_m(session: Session, name: str, label: dict) -> np.ndarray:
    if "size_m" in label:
        return np.asarray(label["size_m"], float)
    path = session.gt_dir / "parts" / f"{name}.json"
    return np.asarray(read_json(path, f"part file of {name!r} (run `gt part`)")["size_m"], float)


def mask_path(session: Session, name: str, frame: dict) -> Path:
    if frame.get("mask"):
        return session.root / frame["mask"]
    return session.gt_dir / "masks" / name / f"{int(frame['index']):06d}.png"


def read_mask(path: Path, shape) -> np.ndarray:
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ToolkitError(f"{path}: part mask missing or unreadable; re-run `gt labels` to write the masks")
    if m.shape[:2] != tuple(shape):
        raise ToolkitError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, the depth frames are {shape[1]}x{shape[0]}")
    return (m if m.ndim == 2 else m[..., 0]) > 0
