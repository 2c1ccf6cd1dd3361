"""The session folder (CONVENTIONS.md): read, validate, write atomically, keep unknown keys.

A session is one capture of one object::

    SESSION/session.json, color/NNNNNN.png (8-bit BGR), depth/NNNNNN.png (16-bit raw units),
    recon/, gt/, eval/ written by the later stages.
"""
from __future__ import annotations

import copy
import json
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..camera import PinholeCamera
from ..errors import SessionError, ToolkitError
from ..io import is_finite_number, loads_strict, write_json_atomic, write_png_atomic
from ..se3 import rigidity_problem

FORMAT = "gapart-session"
VERSION = 1
CAMERA_FIELDS = ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px")


def _check_camera(path, name: str, d) -> PinholeCamera:
    if not isinstance(d, dict):
        raise SessionError(path, name, "missing or not an object", "see CONVENTIONS.md, session.json")
    for f in CAMERA_FIELDS:
        if f not in d:
            raise SessionError(path, f"{name}.{f}", "missing")
        if not is_finite_number(d[f]):
            raise SessionError(path, f"{name}.{f}", f"must be a finite number, got {d[f]!r}")
    cam = PinholeCamera.from_dict(d)
    problem = cam.problem()
    if problem:
        raise SessionError(path, name, f"bad intrinsics: {problem}")
    return cam


def _check_T(path, field: str, value) -> np.ndarray:
    try:
        if value is None or isinstance(value, (str, bytes)):
            raise TypeError
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SessionError(path, field, "not a 4x4 numeric matrix") from None
    problem = rigidity_problem(T)
    if problem:
        raise SessionError(path, field, f"not a rigid transform: {problem}")
    return T


class Session:
    """A session folder. ``data`` is the parsed session.json (unknown keys kept)."""

    def __init__(self, root, data: dict):
        self.root = Path(root)
        self.data = data

    # ---- paths ---------------------------------------------------------------------------
    @property
    def json_path(self) -> Path:
        return self.root / "session.json"

    @property
    def recon_dir(self) -> Path:
        return self.root / "recon"

    @property
    def gt_dir(self) -> Path:
        return self.root / "gt"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    # ---- reading -------------------------------------------------------------------------
    @classmethod
    def load(cls, root, check_files: bool = True) -> "Session":
        """Read and validate ``root/session.json``. ``check_files`` also checks every image exists."""
        root = Path(root)
        path = root / "session.json"
        if not root.is_dir():
            raise SessionError(root, None, "session folder not found", "run `capture` first or check the path")
        if not path.is_file():
            raise SessionError(path, None, "not found", "this folder is not a session; run `capture` into it")
        try:
            data = loads_strict(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
            raise SessionError(path, None, f"not valid JSON ({e})") from None
        s = cls(root, data)
        s.validate(check_files=check_files)
        return s

    def validate(self, check_files: bool = True) -> None:
        p, d = self.json_path, self.data
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise SessionError(p, "format", f"expected {FORMAT!r}, got {d.get('format') if isinstance(d, dict) else d!r}")
        if d.get("version") != VERSION:
            raise SessionError(p, "version", f"expected {VERSION}, got {d.get('version')!r}")
        _check_camera(p, "depth_camera", d.get("depth_camera"))
        scale = d["depth_camera"].get("depth_scale_m")
        if not is_finite_number(scale) or not (0 < scale < 1):
            raise SessionError(p, "depth_camera.depth_scale_m", f"must be metres per raw unit in (0, 1), got {scale!r}")
        _check_camera(p, "color_camera", d.get("color_camera"))
        _check_T(p, "T_kc", d.get("T_kc"))
        frames = d.get("frames")
        if not isinstance(frames, list):
            raise SessionError(p, "frames", "missing or not a list")
        seen = {}
        for i, f in enumerate(frames):
            if not isinstance(f, dict):
                raise SessionError(p, f"frames[{i}]", f"must be an object {{\"index\", \"color\", \"depth\"}}, got {f!r:.40}")
            for key in ("index", "color", "depth"):
                if key not in f:
                    raise SessionError(p, f"frames[{i}].{key}", "missing")
            k = f["index"]
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise SessionError(p, f"frames[{i}].index", f"must be a non-negative integer, got {k!r}")
            if k in seen:
                raise SessionError(p, f"frames[{i}].index", f"frame index {k} is also frames[{seen[k]}]'s",
                                   "every frame needs its own index")
            seen[k] = i
            for key in ("color", "depth"):
                if not isinstance(f[key], str) or not f[key]:
                    raise SessionError(p, f"frames[{i}].{key}", f"must be a path relative to the session, got {f[key]!r}")
            stamp = f.get("stamp_s")
            if stamp is not None and not is_finite_number(stamp):
                raise SessionError(p, f"frames[{i}].stamp_s", f"must be a number of seconds, got {stamp!r}")
            if check_files:
                for key in ("color", "depth"):
                    if not (self.root / f[key]).is_file():
                        raise SessionError(self.root / f[key], None, f"image of frames[{i}] not found",
                                           "re-capture or remove the frame from session.json")
        gt = d.get("ground_truth")
        if gt is not None:
            if not isinstance(gt, dict):
                raise SessionError(p, "ground_truth", f"must be null or an object {{\"T_wc\", \"objects\"}}, got {type(gt).__name__}")
            T_wc = gt.get("T_wc", [])
            if not isinstance(T_wc, list):
                raise SessionError(p, "ground_truth.T_wc", "must be a list of 4x4 matrices, one per frame")
            if len(T_wc) != len(frames):
                raise SessionError(p, "ground_truth.T_wc", f"{len(T_wc)} poses for {len(frames)} frames")
            for i, T in enumerate(T_wc):
                _check_T(p, f"ground_truth.T_wc[{i}]", T)
            objects = gt.get("objects", [])
            if not isinstance(objects, list) or not all(isinstance(o, dict) for o in objects):
                raise SessionError(p, "ground_truth.objects", "must be a list of objects")

    @property
    def depth_camera(self) -> PinholeCamera:
        return PinholeCamera.from_dict(self.data["depth_camera"])

    @property
    def color_camera(self) -> PinholeCamera:
        return PinholeCamera.from_dict(self.data["color_camera"])

    @property
    def depth_scale_m(self) -> float:
        return float(self.data["depth_camera"]["depth_scale_m"])

    @property
    def T_kc(self) -> np.ndarray:
        return np.asarray(self.data["T_kc"], dtype=np.float64)

    @property
    def frames(self) -> list[dict]:
        return self.data["frames"]

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def ground_truth(self) -> dict | None:
        """Only for reporting errors against the truth (no stage may use it to compute)."""
        return self.data.get("ground_truth")

    def read_depth_raw(self, i: int) -> np.ndarray:
        """(H, W) uint16 raw depth units of frame list position ``i``."""
        import cv2

        path = self.root / self.frames[i]["depth"]
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SessionError(path, None, "missing or not a readable PNG")
        cam = self.depth_camera
        if img.dtype != np.uint16 or img.ndim != 2:
            raise SessionError(path, None, f"depth must be a 16-bit single-channel PNG, got {img.dtype} with shape {img.shape}")
        if img.shape != (cam.height_px, cam.width_px):
            raise SessionError(path, None, f"depth is {img.shape[1]}x{img.shape[0]}, depth_camera says {cam.width_px}x{cam.height_px}")
        return img

    def read_depth_m(self, i: int) -> np.ndarray:
        """(H, W) float32 depth in metres, 0 = no reading."""
        return self.read_depth_raw(i).astype(np.float32) * np.float32(self.depth_scale_m)

    def read_color(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 BGR colour image of frame list position ``i``."""
        import cv2

        path = self.root / self.frames[i]["color"]
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SessionError(path, None, "missing or not a readable PNG")
        cam = self.color_camera
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise SessionError(path, None, f"colour must be an 8-bit 3-channel PNG, got {img.dtype} with shape {img.shape}")
        if img.shape[:2] != (cam.height_px, cam.width_px):
            raise SessionError(path, None, f"colour is {img.shape[1]}x{img.shape[0]}, color_camera says {cam.width_px}x{cam.height_px}")
        return img

    def gt_T_wc(self) -> np.ndarray | None:
        gt = self.ground_truth
        return None if gt is None else np.asarray(gt["T_wc"], dtype=np.float64)

    # ---- writing -------------------------------------------------------------------------
    def save(self) -> None:
        """Rewrite session.json atomically. Unknown keys in ``data`` are kept as they are."""
        write_json_atomic(self.json_path, self.data)


def new_session_data(depth_camera: PinholeCamera, depth_scale_m: float, color_camera: PinholeCamera,
                     T_kc: np.ndarray | None = None, device: dict | None = None) -> dict:
    d = {"format": FORMAT, "version": VERSION,
         "device": device or {"name": "unknown", "serial": "", "firmware": ""},
         "depth_camera": {**depth_camera.to_dict(), "depth_scale_m": float(depth_scale_m)},
         "color_camera": color_camera.to_dict(),
         "T_kc": (np.eye(4) if T_kc is None else np.asarray(T_kc)).tolist(),
         "frames": [], "ground_truth": None}
    return d


class SessionWriter:
    """Writes a session frame by frame: after every frame session.json is valid and lists exactly
    the frames on disk, so an interrupted capture loses nothing already captured.

    Refuses to overwrite a folder that already holds a session unless ``overwrite``.
    """

    def __init__(self, root, data: dict, overwrite: bool = False):
        self.root = Path(root)
        if (self.root / "session.json").exists() and not overwrite:
            raise SessionError(self.root / "session.json", None, "a session already exists here",
                               "choose a new output folder or pass --overwrite")
        (self.root / "color").mkdir(parents=True, exist_ok=True)
        (self.root / "depth").mkdir(parents=True, exist_ok=True)
        self.session = Session(self.root, copy.deepcopy(data))
        self.session.data["frames"] = []
        self.session.save()

    def add_frame(self, color_bgr: np.ndarray, depth_raw: np.ndarray, stamp_s: float, extra: dict | None = None) -> int:
        s = self.session
        cam_d, cam_k = s.depth_camera, s.color_camera
        if depth_raw.dtype != np.uint16 or depth_raw.shape != (cam_d.height_px, cam_d.width_px):
            raise SessionError(self.root, "depth", f"frame depth {depth_raw.dtype} {depth_raw.shape} does not match depth_camera")
        if color_bgr.dtype != np.uint8 or color_bgr.shape != (cam_k.height_px, cam_k.width_px, 3):
            raise SessionError(self.root, "color", f"frame colour {color_bgr.dtype} {color_bgr.shape} does not match color_camera")
        index = len(s.frames)
        name = f"{index:06d}.png"
        write_png_atomic(self.root / "color" / name, color_bgr)
        write_png_atomic(self.root / "depth" / name, depth_raw)
        frame = {"index": index, "color": f"color/{name}", "depth": f"depth/{name}", "stamp_s": float(stamp_s)}
        if extra:
            frame.update(extra)
        s.frames.append(frame)
        s.save()
        return index

    def set_ground_truth(self, gt: dict) -> None:
        self.session.data["ground_truth"] = gt
        self.session.save()


# ---- a capture's output session ---------------------------------------------------------
_FRAME_PNG = re.compile(r"^\d{6}\.png$")


def open_writer(out, data: dict, overwrite: bool) -> SessionWriter:
    """A SessionWriter on ``out``. With ``overwrite`` the previous run's frame images are removed
    first (only color/NNNNNN.png and depth/NNNNNN.png), so a shorter re-run leaves no stale frames.
    Call it only once the source is open: a source that fails to open must leave the old session."""
    out = Path(out)
    writer_probe = out / "session.json"
    if overwrite and writer_probe.exists():
        for sub in ("color", "depth"):
            folder = out / sub
            if folder.is_dir():
                for p in folder.iterdir():
                    if _FRAME_PNG.match(p.name):
                        p.unlink()
    return SessionWriter(out, data, overwrite=overwrite)


def finish(writer: SessionWriter, capture_info: dict) -> None:
    """Record how the capture went (source, resolved settings, why it stopped) in session.json."""
    writer.session.data["capture"] = capture_info
    writer.session.save()


@contextmanager
def staged_output(out, overwrite: bool):
    """Write a whole session into a hidden sibling folder and move it to ``out`` only once it is
    complete: an import that fails half-way (a corrupt PNG) leaves ``out`` as it was.
    Yields the staging folder. ``overwrite`` replaces an existing session in ``out`` (entirely)."""
    out = Path(out)
    if out.exists():
        if (out / "session.json").exists():
            if not overwrite:
                raise SessionError(out / "session.json", None, "a session already exists here",
                                   "choose a new output folder or pass --overwrite")
        elif not out.is_dir() or any(out.iterdir()):
            raise ToolkitError(f"{out}: exists and is not a session folder; choose a new output folder")
    tmp = out.parent / f".{out.name}.importing"
    if tmp.exists():
        shutil.rmtree(tmp)  # left by an earlier import that was killed
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
