"""Point picks (CONVENTIONS.md, "Point picks"): read, validate and resolve to 3-D pairs.

``{"pairs": [{"reference": [x, y, z], "scene": {"world": [x, y, z]} | {"frame": i, "pixel": [u, v]}
| {"object": [x, y, z]}}]}``. "world" and "frame"/"pixel" are for the object (reference mesh ->
reconstruction world); "object" is for a part mesh (``reference`` on the part mesh, ``object`` on the
object's reference mesh). See docs/gt.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import ToolkitError
from core.io import read_json


def _numbers(path, where, v, n: int, names: str) -> np.ndarray:
    """``v`` as n finite floats; anything else (strings, bools, NaN, inf, nesting) names the field."""
    ok = isinstance(v, (list, tuple)) and len(v) == n and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    a = np.asarray(v, dtype=np.float64) if ok else None
    if a is None or not np.all(np.isfinite(a)):
        problem = "holds a non-finite value (NaN or inf)" if a is not None else f"must be {n} numbers {names}"
        raise ToolkitError(f"{path} [{where}]: {problem}, got {v!r} (see docs/gt.md, point picks)")
    return a


def _vec3(path, where, v) -> np.ndarray:
    return _numbers(path, where, v, 3, "[x, y, z]")


def load_picks(path) -> list[dict]:
    """Parse and check a picks file; returns pairs with numpy 'reference' and a checked 'scene' dict."""
    path = Path(path)
    d = read_json(path, "picks file")
    if not isinstance(d, dict) or not isinstance(d.get("pairs"), list):
        raise ToolkitError(f'{path}: a picks file holds {{"pairs": [...]}} (see docs/gt.md)')
    pairs = []
    for i, p in enumerate(d["pairs"]):
        if not isinstance(p, dict) or "reference" not in p or not isinstance(p.get("scene"), dict):
            raise ToolkitError(f'{path}: pairs[{i}] needs "reference" [x, y, z] and "scene" {{...}}')
        s = p["scene"]
        if "world" in s:
            scene = {"world": _vec3(path, f"pairs[{i}].scene.world", s["world"])}
        elif "object" in s:
            scene = {"object": _vec3(path, f"pairs[{i}].scene.object", s["object"])}
        elif "frame" in s and "pixel" in s:
            k = s["frame"]
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise ToolkitError(f'{path} [pairs[{i}].scene.frame]: must be an integer frame index '
                                   f'(frames[].index in session.json), got {k!r} (see docs/gt.md, point picks)')
            u, v = _numbers(path, f"pairs[{i}].scene.pixel", s["pixel"], 2, "[u, v] (pixel column, row)")
            scene = {"frame": int(k), "pixel": [float(u), float(v)]}
        else:
            raise ToolkitError(f'{path}: pairs[{i}].scene must be {{"world": [x, y, z]}}, '
                               f'{{"frame": i, "pixel": [u, v]}} or {{"object": [x, y, z]}}')
        pairs.append({"reference": _vec3(path, f"pairs[{i}].reference", p["reference"]), "scene": scene})
    if len(pairs) < 3:
        raise ToolkitError(f"{path}: {len(pairs)} pair(s); at least 3 are needed for a rigid alignment "
                           "(pick 4-6 well-spread points)")
    return pairs


def depth_at(depth_m: np.ndarray, u: float, v: float, radius_px: int = 2) -> float:
    """Median valid depth in a small window around pixel (u, v); 0 if there is none."""
    h, w = depth_m.shape
    ui, vi = int(round(u)), int(round(v))
    if not (0 <= ui < w and 0 <= vi < h):
        return 0.0
    win = depth_m[max(0, vi - radius_px):vi + radius_px + 1, max(0, ui - radius_px):ui + radius_px + 1]
    win = win[win > 0]
    return float(np.median(win)) if win.size else 0.0


def resolve_world(pairs: list[dict], path, camera=None, T_wc_by_index=None, read_depth_m=None):
    """(reference (N, 3) in the object frame, scene (N, 3) in the world) for object picks.

    Pixel picks are back-projected with that frame's depth (``read_depth_m(index)``) and ``T_wc``."""
    from core.se3 import transform_points

    ref, scene = [], []
    for i, p in enumerate(pairs):
        s = p["scene"]
        if "world" in s:
            pt = s["world"]
        elif "frame" in s:
            k = s["frame"]
            T = None if T_wc_by_index is None else T_wc_by_index.get(k)
            if T is None:
                raise ToolkitError(f"{path}: pairs[{i}] picks frame {k}, which has no tracked pose in "
                                   "recon/trajectory.json; pick in another frame")
            depth_m = read_depth_m(k)
            h, w = depth_m.shape
            ui, vi = (int(round(c)) for c in s["pixel"])
            if not (0 <= ui < w and 0 <= vi < h):
                raise ToolkitError(f"{path} [pairs[{i}].scene.pixel]: pixel {s['pixel']} is outside the {w}x{h} "
                                   f"depth image of frame {k} (u in 0..{w - 1}, v in 0..{h - 1}; pick a pixel on "
                                   "the object's surface)")
            z = depth_at(depth_m, *s["pixel"])
            if z <= 0:
                raise ToolkitError(f"{path}: pairs[{i}]: no depth reading at pixel {s['pixel']} of frame {k}; "
                                   "pick a pixel on the object's surface")
            pt = transform_points(T, camera.back_project_pixels(np.array([s["pixel"]]), np.array([z])))[0]
        else:
            raise ToolkitError(f'{path}: pairs[{i}] is a part pick ("object"); object picks use "world" or "frame"/"pixel"')
        ref.append(p["reference"])
        scene.append(pt)
    return np.array(ref), np.array(scene)


def resolve_object(pairs: list[dict], path):
    """(part mesh points (N, 3) in its own frame, object points (N, 3)) for part-mesh picks."""
    if any("object" not in p["scene"] for p in pairs):
        raise ToolkitError(f'{path}: part picks pair a point on the part mesh ("reference") with a point '
                           'on the object\'s reference mesh ("scene": {"object": [x, y, z]})')
    return np.array([p["reference"] for p in pairs]), np.array([p["scene"]["object"] for p in pairs])
