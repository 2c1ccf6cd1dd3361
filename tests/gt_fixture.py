"""A small synthetic session with known truth for the gt tests: a cabinet (body, door, handle, knob)
on a table, seen by a ring of cameras; depth by ray casting plus noise; a "perfect recon"
trajectory (the true T_wc relative to frame 0, as recon would express it)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from core.camera import PinholeCamera
from core.io import write_json_atomic
from core.se3 import inv_T, look_at_T_wc, make_T, rot_axis_angle, transform_points
from core.formats import SessionWriter, new_session_data

CAM = PinholeCamera(320, 240, 280.0, 280.0, 159.5, 119.5)
DEPTH_SCALE_M = 0.00025


def _box(size, T):
    m = trimesh.creation.box(extents=size)
    m.apply_transform(T)
    return m


def cabinet():
    """(object mesh, face -> part name list, parts [(name, class, T_op, size_m, mesh in part frame)])."""
    body = _box([0.36, 0.28, 0.30], make_T(t=[0, 0, 0.15]))
    # door: x along the hinge (vertical), z outward (-y of the object), hinge edge at y = -sy/2 (object +x)
    R_door = np.stack([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], axis=1).astype(float)
    door_size = np.array([0.24, 0.30, 0.015])
    T_door = make_T(R_door, [0.0, -0.14 - 0.0075, 0.15])
    # handle: x along the bar (object x), z outward (-y), y up
    R_h = np.stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]], axis=1).astype(float)
    h_size = np.array([0.10, 0.015, 0.025])
    T_h = make_T(R_h, [-0.06, -0.155 - 0.0125, 0.22])
    # knob on top: z up
    k_size = np.array([0.05, 0.05, 0.02])
    T_k = make_T(np.eye(3), [0.09, 0.05, 0.31])
    knob_local = trimesh.creation.cylinder(radius=0.025, height=0.02, sections=48)
    parts = [("door", "hinge_door", T_door, door_size, trimesh.creation.box(extents=door_size)),
             ("handle", "line_fixed_handle", T_h, h_size, trimesh.creation.box(extents=h_size)),
             ("knob", "hinge_knob", T_k, k_size, knob_local)]
    meshes, labels = [body], ["body"] * len(body.faces)
    for name, _, T, _, m in parts:
        mm = m.copy()
        mm.apply_transform(T)
        meshes.append(mm)
        labels += [name] * len(mm.faces)
    return trimesh.util.concatenate(meshes), np.array(labels), parts


def gapartnet_bbox(T_op, size):
    """8 box vertices in GAPartNet order (CONVENTIONS.md)."""
    sx, sy, sz = np.asarray(size) / 2
    local = np.array([[-sx, sy, sz], [sx, sy, sz], [sx, -sy, sz], [-sx, -sy, sz],
                      [-sx, sy, -sz], [sx, sy, -sz], [sx, -sy, -sz], [-sx, -sy, -sz]])
    return transform_points(T_op, local)


def render_depth(verts_w, faces, T_wc):
    from gt_tools.labels import Renderer

    d, _ = Renderer(verts_w, faces).render(CAM, T_wc)
    return d


def in_situ_world(T_wo: np.ndarray) -> trimesh.Trimesh:
    """A floor (4 x 4 m, top at z = 0) and a wall (4 m wide, 2.5 m high) touching the cabinet's
    back (object +y), in the world."""
    floor = _box([4.0, 4.0, 0.02], make_T(t=[0, 0, -0.01]))
    wall = _box([4.0, 0.02, 2.5], T_wo @ make_T(t=[0, 0.14 + 0.01, 1.25]))
    return trimesh.util.concatenate([floor, wall])


def in_situ_eye(centre: np.ndarray, T_wo: np.ndarray, i: int, frames: int) -> np.ndarray:
    """Camera centre of frame i of an arc in front of the cabinet (object -y), +-60 deg, 1.3-1.8 m
    away, 0.5-0.9 m above the cabinet's centre."""
    a = np.radians(-60 + 120 * i / max(frames - 1, 1))
    r, h = 1.3 + 0.5 * (i % 3) / 2, 0.5 + 0.4 * (i % 2)
    d_o = np.array([np.sin(a), -np.cos(a), 0.0])  # from the object's front
    return centre + T_wo[:3, :3] @ (r * d_o) + [0, 0, h]


def make_session(root: Path, frames: int = 12, seed: int = 0, yaw_deg: float = 35.0, noise_m: float = 0.001,
                 write_recon: bool = True, in_situ: bool = False) -> dict:
    """Write a session at ``root``; returns the truth {T_wo, T_wc (world), parts, mesh}. ``in_situ``:
    the cabinet stands on a floor against a wall (no table), seen from an arc 1.3-1.8 m in front,
    and the perfect recon says it ran with the in-situ scene profile."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    mesh, labels, parts = cabinet()
    (root / "reference" / "parts").mkdir(parents=True, exist_ok=True)
    mesh.export(root / "reference" / "object.ply")
    for name, _, _, _, m in parts:
        m.export(root / "reference" / "parts" / f"{name}.ply")
    write_json_atomic(root / "reference" / "link_annotation_gapartnet.json",
                      [{"link_name": "base", "is_gapart": False, "category": None, "bbox": None}] +
                      [{"link_name": f"link_{n}", "is_gapart": True, "category": c, "bbox": gapartnet_bbox(T, s)}
                       for n, c, T, s, _ in parts])
    T_wo = make_T(rot_axis_angle([0, 0, 1], np.radians(yaw_deg)), [0.05, -0.03, 0.0])
    table = trimesh.creation.box(extents=[1.6, 1.6, 0.02])
    table.apply_transform(make_T(t=[0, 0, -0.01]))
    if in_situ:
        table = in_situ_world(T_wo)
    verts = np.concatenate([transform_points(T_wo, mesh.vertices), table.vertices])
    faces = np.concatenate([mesh.faces, table.faces + len(mesh.vertices)])
    centre = T_wo[:3, 3] + [0, 0, 0.15]
    w = SessionWriter(root, new_session_data(CAM, DEPTH_SCALE_M, CAM))
    T_wcs = []
    for i in range(frames):
        a = 2 * np.pi * i / frames
        eye = centre + [0.75 * np.cos(a), 0.75 * np.sin(a), 0.25 + 0.15 * (i % 2)]
        if in_situ:
            eye = in_situ_eye(centre, T_wo, i, frames)
        T_wc = look_at_T_wc(eye, centre)
        d = render_depth(verts, faces, T_wc)
        d = np.where(d > 0, d + rng.normal(0, noise_m, d.shape), 0)
        raw = np.clip(np.round(d / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)
        gray = np.full((CAM.height_px, CAM.width_px, 3), 128, np.uint8)
        w.add_frame(gray, raw, i / 30.0)
        T_wcs.append(T_wc)
    gt = {"T_wc": [T.tolist() for T in T_wcs],
          "objects": [{"name": "cabinet", "mesh": "reference/object.ply", "T_wo": T_wo.tolist(),
                       "parts": [{"name": n, "class": c, "T_op": T.tolist(), "size_m": list(s)} for n, c, T, s, _ in parts]}]}
    w.set_ground_truth(gt)
    if write_recon:
        write_perfect_recon(root, T_wcs, "in-situ" if in_situ else None)
    return {"T_wo": T_wo, "T_wc": np.array(T_wcs), "parts": parts, "mesh": mesh, "labels": labels}


def write_perfect_recon(root: Path, T_wcs, scene: str | None = None) -> None:
    """recon/trajectory.json from the true poses, relative to frame 0 (the recon world); ``scene``:
    the scene profile it says recon ran with (None: none, as files from before profiles)."""
    T0_inv = inv_T(T_wcs[0])
    config = {"source": "test fixture: true poses", **({"scene": scene} if scene else {})}
    write_json_atomic(Path(root) / "recon" / "trajectory.json",
                      {"frames": [{"index": i, "T_wc": (T0_inv @ T).tolist(), "used_for_fusion": True,
                                   "fitness": 1.0, "inlier_rmse_m": 0.0} for i, T in enumerate(T_wcs)],
                       "config": config})


def recon_T_wo(truth) -> np.ndarray:
    """The true object pose in the recon world (frame 0's camera)."""
    return inv_T(truth["T_wc"][0]) @ truth["T_wo"]


def simulated_picks(truth, n: int = 5, noise_m: float = 0.003, seed: int = 0) -> dict:
    """Picks as a person clicks them: n distinctive vertices (box corners) on the reference mesh,
    the same points in the recon world, each with ~noise_m of error."""
    rng = np.random.default_rng(seed)
    mesh = truth["mesh"]
    v = np.asarray(mesh.vertices)
    corners = [v[np.argmax(v @ d)] for d in ([1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1], [1, -1, 0.01], [-1, 1, 0.01])]
    ref = np.array(corners[:n])
    scene = transform_points(recon_T_wo(truth), ref) + rng.normal(0, noise_m / np.sqrt(3), ref.shape)
    return {"pairs": [{"reference": r.tolist(), "scene": {"world": s.tolist()}} for r, s in zip(ref, scene)]}
