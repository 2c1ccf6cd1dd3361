"""Reading what the ground-truth stage needs from a session: trajectory, meshes, earlier gt files."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from core.errors import SessionError, ToolkitError
from core.io import read_json
from core.se3 import rigidity_problem

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(name: str) -> str:
    if not NAME_RE.match(name or ""):
        raise ToolkitError(f"part name {name!r}: use letters, digits, '_', '-', '.' (it becomes a file name)")
    return name


def load_trajectory(session) -> dict[int, np.ndarray | None]:
    """Frame index -> T_wc (4x4) or None (untracked) from recon/trajectory.json."""
    path = session.recon_dir / "trajectory.json"
    if not path.is_file():
        raise SessionError(path, None, "no reconstruction yet", f"run `python cli.py recon {session.root}` first")
    d = read_json(path, "trajectory")
    frames = d.get("frames") if isinstance(d, dict) else None
    if not isinstance(frames, list):
        raise SessionError(path, "frames", "missing or not a list", "re-run recon")
    out = {}
    for i, f in enumerate(frames):
        if not isinstance(f, dict) or "index" not in f:
            raise SessionError(path, f"frames[{i}]", "needs an index", "re-run recon")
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


def unfused_indices(session) -> set[int]:
    """Frames recon tracked but chose not to fuse (doubtful poses): not used to localise the object."""
    d = read_json(session.recon_dir / "trajectory.json", "trajectory")
    return {int(f["index"]) for f in d["frames"] if f.get("used_for_fusion") is False}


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
