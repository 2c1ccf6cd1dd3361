"""The synthetic camera: ray-cast L515-like RGB-D scans of articulated objects with full truth.

``run`` writes a session (CONVENTIONS.md) frame by frame, with ``ground_truth`` in session.json and
user-side reference inputs under SESSION/reference/ (see docs/synthetic.md).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from core.errors import ToolkitError
from core.io import write_bytes_atomic, write_json_atomic, write_png_atomic
from core.se3 import inv_T, transform_points
from core.formats import Session, new_session_data

from .render import IN_SITU, SynthConfig, make_world, place_object, render_view, scan_trajectory, wall_plane
from .scenes import IN_SITU_SCALE, SCENE_NAMES, SynthScene, build_scene, scale_scene

__all__ = ["run", "SynthConfig", "SCENE_NAMES", "IN_SITU_SCALE", "build_scene", "gapartnet_annotation", "box_corners",
           "object_scale"]

DEVICE = {"name": "synthetic L515", "serial": "synthetic", "firmware": ""}
# GAPartNet bbox vertex order (CONVENTIONS.md), as signs of (x, y, z) in the part frame
BOX_SIGNS = np.array([[-1, 1, 1], [1, 1, 1], [1, -1, 1], [-1, -1, 1],
                      [-1, 1, -1], [1, 1, -1], [1, -1, -1], [-1, -1, -1]], float)


def box_corners(T_op: np.ndarray, size_m) -> np.ndarray:
    """(8, 3) corners of a part box in the object frame, GAPartNet vertex order."""
    return transform_points(T_op, BOX_SIGNS * np.asarray(size_m, float) / 2)


def gapartnet_annotation(scene: SynthScene) -> list:
    """link_annotation_gapartnet.json content: one entry per part plus the body (captured state)."""
    out = [{"link_name": p.name, "is_gapart": True, "category": p.cls,
            "bbox": box_corners(p.T_op, p.size_m).tolist()} for p in scene.parts]
    body = scene.object_mesh.vertices[np.unique(scene.object_mesh.faces[scene.face_part < 0])]
    lo, hi = body.min(0), body.max(0)
    T = np.eye(4)
    T[:3, 3] = (lo + hi) / 2
    out.append({"link_name": "body", "is_gapart": False, "category": "others",
                "bbox": box_corners(T, hi - lo).tolist()})
    return out


def _ply_bytes(mesh) -> bytes:
    """Binary PLY with per-vertex colours (what Open3D reads; each closed component is one colour)."""
    import trimesh

    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=mesh.visual.vertex_colors)
    return m.export(file_type="ply")


def _write_reference(root: Path, scene: SynthScene) -> None:
    ref = root / "reference"
    if ref.is_dir():  # a previous run's part meshes must not linger
        shutil.rmtree(ref)
    write_bytes_atomic(ref / "object.ply", _ply_bytes(scene.object_mesh))
    for p in scene.parts:
        m = p.mesh.copy()
        m.apply_transform(inv_T(p.T_op))  # the part in its own canonical frame
        write_bytes_atomic(ref / "parts" / f"{p.name}.ply", _ply_bytes(m))
    write_json_atomic(ref / "link_annotation_gapartnet.json", gapartnet_annotation(scene))


def _check_replaceable(root: Path) -> None:
    """reference/ and truth/ are rewritten from scratch: refuse if they hold someone else's files
    (a folder without a synthetic session in it)."""
    mine = False
    try:
        mine = "synthetic" in json.loads((root / "session.json").read_text())
    except (OSError, ValueError):
        pass
    for sub in ("reference", "truth"):
        if (root / sub).exists() and not mine:
            raise ToolkitError(f"{root / sub}: exists and was not written by `capture synth` (no synthetic "
                               "session here); move it away or choose a new output folder")


def ground_truth_object(scene: SynthScene, T_wo: np.ndarray) -> dict:
    return {"name": scene.name, "mesh": "reference/object.ply", "T_wo": T_wo.tolist(), "host": scene.host,
            "parts": [{"name": p.name, "class": p.cls, "T_op": p.T_op.tolist(), "size_m": p.size_m.tolist(),
                       "family": p.family} for p in scene.parts]}


def object_scale(cfg: SynthConfig, scene: str) -> float:
    """The size factor of ``scene`` under ``cfg``: ``cfg.object_scale``, or by default 1 on the
    table and ``IN_SITU_SCALE[scene]`` in-situ."""
    if cfg.object_scale is not None:
        return float(cfg.object_scale)
    return IN_SITU_SCALE.get(scene, 1.0) if cfg.setting == IN_SITU else 1.0


def run(out_dir, scene: str = "drawer_cabinet", frames: int | None = None, seed: int = 0,
        cfg: SynthConfig | None = None, overwrite: bool = False, progress=None) -> Session:
    """Render a synthetic scan of ``scene`` into the session folder ``out_dir``.

    ``frames`` overrides ``cfg.frames``. Frames are written as they are rendered; after each one
    session.json is valid and its ground_truth.T_wc lists exactly the frames on disk, so an
    interrupted run leaves a usable session. ``progress(i, n)`` is called after each frame."""
    from core.formats import open_writer

    cfg = cfg or SynthConfig()
    n = int(cfg.frames if frames is None else frames)
    if n < 1:
        raise ToolkitError(f"frames must be at least 1, got {n}")
    if scene not in SCENE_NAMES:
        raise ToolkitError(f"unknown synthetic scene {scene!r}; choose one of: {', '.join(SCENE_NAMES)}")
    bad = cfg.problem()
    if bad:
        raise ToolkitError(f"synthetic camera settings: {bad}")
    if cfg.setting == IN_SITU and scene not in IN_SITU_SCALE:
        raise ToolkitError(f"scene {scene!r} is a tabletop object; the in-situ setting (a cabinet on the floor against "
                           f"a wall) takes: {', '.join(IN_SITU_SCALE)}")
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise ToolkitError(f"{root}: exists and is not a folder; choose a new output folder")
    _check_replaceable(root)
    rng = np.random.default_rng(seed)
    # independent streams: the object and trajectory do not change with the rendering settings
    rng_scene, rng_place, rng_traj, rng_render = (np.random.default_rng(s) for s in rng.integers(1 << 63, size=4))
    sc = build_scene(scene, rng_scene)
    scale = object_scale(cfg, scene)
    if scale != 1.0:  # meshes, part poses and boxes together: the reference and truth below follow
        sc = scale_scene(sc, scale)
    T_wo = place_object(rng_place, cfg)
    verts_w = transform_points(T_wo, sc.object_mesh.vertices)
    lo, hi = verts_w.min(0), verts_w.max(0)
    centre = (lo + hi) / 2
    T_wc = scan_trajectory(n, rng_traj, cfg, target_w=centre, object_radius_m=float(np.linalg.norm(hi - lo) / 2),
                           front_w=T_wo[:3, 0])
    world = make_world(sc, T_wo, rng_render, cfg)

    data = new_session_data(cfg.depth_cam, cfg.depth_scale_m, cfg.color_cam, np.asarray(cfg.T_kc), DEVICE)
    data["synthetic"] = {"scene": scene, "seed": int(seed), "frames": n, "host": sc.host, "config": cfg.to_dict(),
                         "part_ids": "truth/part_ids/NNNNNN.png: 0 none/floor, 1 table, 2 body, 10+k part k"}
    if cfg.setting == IN_SITU:
        n_w, d_w = wall_plane(sc, T_wo)
        data["synthetic"].update({
            "setting": IN_SITU, "object_scale": scale,
            "part_ids": "truth/part_ids/NNNNNN.png: 0 none/floor/wall, 2 body, 10+k part k (no table)",
            "room": {"floor": "z = 0 (world)", "wall_normal_w": n_w.tolist(), "wall_offset_m": d_w,
                     "wall": "points p of the wall's face: wall_normal_w . p = wall_offset_m; the normal points into the room"}})
    elif scale != 1.0:
        data["synthetic"]["object_scale"] = scale
    writer = open_writer(root, data, overwrite)
    truth = root / "truth" / "part_ids"
    if truth.is_dir():
        shutil.rmtree(truth)
    _write_reference(root, sc)
    gt = {"T_wc": [], "objects": [ground_truth_object(sc, T_wo)]}
    writer.set_ground_truth(gt)
    gt = writer.session.data["ground_truth"]
    for i in range(n):
        view = render_view(world, T_wc[i], rng_render, cfg)
        write_png_atomic(truth / f"{i:06d}.png", view["part_ids"])
        gt["T_wc"].append(T_wc[i].tolist())  # saved together with the frame by add_frame
        try:
            writer.add_frame(view["color_bgr"], view["depth_raw"], i / cfg.fps)
        except BaseException:
            gt["T_wc"].pop()
            raise
        if progress is not None:
            progress(i + 1, n)
    return writer.session
