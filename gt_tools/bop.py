"""The BOP dataset export, its pure part (docs/bop.md): each part's model in its canonical box frame
in millimetres, the model's ``models_info.json`` entry with the symmetries of the GAPart class table,
the colour image registered to the depth camera, the BOP figures of a pair of masks, the joint of a
part from its class, and stable scene and object ids. No file is read or written here;
``gt_tools/export.py`` does the I/O.

Frames as CONVENTIONS.md: ``p`` a part's canonical box frame (the BOP model frame), ``o`` object,
``c`` depth camera, ``k`` colour camera, ``m`` a part mesh file's own frame. BOP's units: mm.
"""
from __future__ import annotations

import hashlib

import numpy as np

from core.camera import PinholeCamera
from core.gapart import GAPartClass
from core.se3 import inv_T, transform_points

from .labels import bbox_xywh

M_TO_MM = 1000.0
MODEL_DECIMALS = 4  # model coordinates in the PLY: 0.1 um, so equal geometry gives equal bytes
MIN_VISIB_FRACT = 0.1  # BOP'19 targets: instances at least 10 % visible


def part_model_mm(T_op: np.ndarray, size_m, mesh_m=None, T_o_m: np.ndarray | None = None):
    """The part's BOP model: a trimesh in frame p, millimetres, vertices rounded to MODEL_DECIMALS.

    ``mesh_m`` (a trimesh in its file frame m, metres) is mapped by ``T_pm = inv(T_op) @ T_o_m``;
    without one the model is the part's box (``size_m``, centred on p's origin, along its axes)."""
    import trimesh

    if mesh_m is None:
        box = trimesh.creation.box(extents=np.asarray(size_m, np.float64))
        v_p, faces = box.vertices, box.faces
    else:
        T_pm = inv_T(np.asarray(T_op, np.float64)) @ np.asarray(np.eye(4) if T_o_m is None else T_o_m, np.float64)
        v_p, faces = transform_points(T_pm, np.asarray(mesh_m.vertices)), np.asarray(mesh_m.faces)
    v_mm = np.round(np.asarray(v_p, np.float64) * M_TO_MM, MODEL_DECIMALS) + 0.0  # + 0.0: no "-0.0000"
    return trimesh.Trimesh(v_mm, np.asarray(faces, np.int64), process=False)


def ply_ascii(model) -> bytes:
    """ASCII PLY of a trimesh with vertex normals (the format BOP's models use and its
    ``inout.load_ply`` reads): x y z (mm), nx ny nz, triangles as ``uchar int vertex_indices``."""
    v = np.asarray(model.vertices, np.float64)
    n = np.round(np.asarray(model.vertex_normals, np.float64), 6) + 0.0
    f = np.asarray(model.faces, np.int64)
    head = ["ply", "format ascii 1.0", "comment gapart-toolkit part model: canonical box frame, millimetres",
            f"element vertex {len(v)}", *[f"property float {a}" for a in ("x", "y", "z", "nx", "ny", "nz")],
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    fmt = f"%.{MODEL_DECIMALS}f %.{MODEL_DECIMALS}f %.{MODEL_DECIMALS}f %.6f %.6f %.6f"
    rows = [fmt % tuple(r) for r in np.concatenate([v, n], axis=1)] + [f"3 {a} {b} {c}" for a, b, c in f]
    return ("\n".join(head + rows) + "\n").encode()


def digest(data: bytes) -> str:
    """First 16 hex digits of SHA-256: the content digests in gapart_ids.json."""
    return hashlib.sha256(data).hexdigest()[:16]


def diameter_mm(vertices_mm: np.ndarray) -> float:
    """Largest distance between two (N, 3) vertices (BOP's diameter): over the convex hull's vertices."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices_mm, np.float64)
    try:
        v = v[ConvexHull(v, qhull_options="QJ").vertices]
    except (QhullError, ValueError):  # fewer than 4 points: all pairs
        pass
    return float(pdist(v).max()) if len(v) > 1 else 0.0


def bop_symmetries(cls: GAPartClass) -> dict:
    """The class table's symmetry group as models_info fields, about the model frame's origin (the
    box centre, so every translation is 0 mm): ``symmetries_discrete`` (row-major 4x4, identity left
    out as BOP does) and ``symmetries_continuous`` ([{"axis", "offset" (mm)}]); a class with
    ``axis_flip`` adds a 180-degree turn about the first in-plane axis (with the continuous axis it
    generates every in-plane flip). A field with no entry is left out, as in BOP's datasets."""
    rots = [np.asarray(R, np.float64) for R in cls.discrete_syms if not np.allclose(R, np.eye(3))]
    out = {}
    if cls.continuous_axis is not None:
        out["symmetries_continuous"] = [{"axis": np.eye(3)[cls.continuous_axis].tolist(), "offset": [0.0, 0.0, 0.0]}]
        if cls.axis_flip:
            k = next(i for i in range(3) if i != cls.continuous_axis)
            rots.append(np.diag([1.0 if i == k else -1.0 for i in range(3)]))
    if rots:
        out["symmetries_discrete"] = [np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
                                      .reshape(-1).tolist() for R in rots]
    return out


def models_info_entry(vertices_mm: np.ndarray, cls: GAPartClass) -> dict:
    """A models_info.json entry: diameter, min_x/y/z and size_x/y/z of the (N, 3) model vertices (mm),
    and the class's symmetries (``bop_symmetries``)."""
    v = np.asarray(vertices_mm, np.float64)
    lo, size = v.min(0), np.ptp(v, 0)
    e = {"diameter": diameter_mm(v), **{f"min_{a}": float(x) for a, x in zip("xyz", lo)},
         **{f"size_{a}": float(x) for a, x in zip("xyz", size)}}
    e.update(bop_symmetries(cls))
    return e


# joint of each class in its canonical box frame (CONVENTIONS.md): type, axis direction, and the
# axis' point as a fraction of size_m (a hinge edge at y = -sy/2); None where the class leaves it open
_JOINTS = {
    "line_fixed_handle": ("fixed", None, None),
    "round_fixed_handle": ("fixed", None, None),
    "slider_button": ("prismatic", (0, 0, 1), (0, 0, 0)),
    "hinge_door": ("revolute", (1, 0, 0), (0, -0.5, 0)),
    "slider_drawer": ("prismatic", (1, 0, 0), (0, 0, 0)),
    "slider_lid": ("prismatic", (0, 0, 1), (0, 0, 0)),
    "hinge_lid": ("revolute", (1, 0, 0), (0, -0.5, 0)),
    "hinge_knob": ("revolute", (0, 0, 1), (0, 0, 0)),
    "hinge_handle": ("revolute", None, None),
}


def joint_entry(cls: GAPartClass, size_m) -> dict:
    """The part's joint from its class: {"type", "axis", "origin_mm"} in the model frame (origin: a
    point on the axis, mm); axis and origin null where the class does not define them."""
    kind, axis, at = _JOINTS[cls.name]
    origin = None if at is None else (np.asarray(at, np.float64) * np.asarray(size_m, np.float64) * M_TO_MM + 0.0).tolist()
    return {"type": kind, "axis": None if axis is None else [float(a) for a in axis], "origin_mm": origin}


def register_color_to_depth(depth_m: np.ndarray, color_bgr: np.ndarray, cam_c: PinholeCamera, cam_k: PinholeCamera,
                            T_kc: np.ndarray, occlusion_tol_m: float = 0.01) -> np.ndarray:
    """(H_c, W_c, 3) uint8: the colour seen by each depth pixel. Each pixel with depth (``depth_m``
    (H_c, W_c), metres, 0 = none) is back-projected in c, mapped into k by ``T_kc`` and takes the
    colour of the nearest colour pixel (``color_bgr`` (H_k, W_k, 3)). Black: no depth, outside the
    colour image, or hidden from the colour camera: farther than ``occlusion_tol_m`` behind the
    nearest depth point landing within one colour pixel of it (a z-buffer of the depth points, its
    3x3 minimum, so a colour image sharper than the depth leaves no holes; a background pixel at a
    foreground's rim may turn black). Without a baseline (T_kc a pure rotation) nothing is hidden."""
    out = np.zeros((cam_c.height_px, cam_c.width_px, 3), np.uint8)
    pts_c, pix = cam_c.back_project(depth_m)
    if not len(pts_c):
        return out
    pts_k = transform_points(T_kc, pts_c)
    uv, z_k = cam_k.project(pts_k)
    with np.errstate(invalid="ignore"):
        iu, iv = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    ok = (z_k > 0) & (iu >= 0) & (iu < cam_k.width_px) & (iv >= 0) & (iv < cam_k.height_px)
    iu, iv, z_k, pix = iu[ok].astype(np.int64), iv[ok].astype(np.int64), z_k[ok], pix[ok]
    seen = np.ones(len(z_k), bool)
    if np.linalg.norm(T_kc[:3, 3]) > 0:  # a baseline: a point may hide behind another from the colour camera
        import cv2

        zbuf = np.full((cam_k.height_px, cam_k.width_px), np.inf, np.float32)
        np.minimum.at(zbuf, (iv, iu), z_k.astype(np.float32))
        zbuf = cv2.erode(zbuf, np.ones((3, 3), np.uint8))  # a 3x3 minimum closes the holes between the points
        seen = z_k <= zbuf[iv, iu] + occlusion_tol_m
    out[pix[seen, 1], pix[seen, 0]] = color_bgr[iv[seen], iu[seen]]
    return out


def gt_info_entry(mask_all: np.ndarray, mask_visib: np.ndarray, depth_valid: np.ndarray) -> dict:
    """scene_gt_info.json entry from (H, W) bool images: the full silhouette, its visible pixels, the
    pixels with a depth reading (BOP's fields; visib_fract = visib / all, 0 for an empty silhouette)."""
    n_all, n_vis = int(mask_all.sum()), int(mask_visib.sum())
    return {"bbox_obj": bbox_xywh(mask_all), "bbox_visib": bbox_xywh(mask_visib), "px_count_all": n_all,
            "px_count_valid": int((mask_all & depth_valid).sum()), "px_count_visib": n_vis,
            "visib_fract": (n_vis / n_all) if n_all else 0.0}


def stable_ids(previous: dict[int, dict], wanted: list[dict], match: tuple[tuple[str, ...], ...]) -> list[int]:
    """An id for each record in ``wanted``: a previous record (``previous``: id -> record) that agrees
    on every field of ``match[0]`` keeps its id, then ``match[1]`` for the records still without one,
    and so on; each previous id goes to one record at most. The rest get new ids after the largest
    ever given (from 1), in their order. Equal records in ``wanted`` must be given once."""
    ids: list[int | None] = [None] * len(wanted)
    free = dict(sorted(previous.items()))
    for fields in match:
        for j, rec in enumerate(wanted):
            if ids[j] is None:
                hit = next((k for k, old in free.items() if all(old.get(f) == rec.get(f) for f in fields)), None)
                if hit is not None:
                    ids[j] = hit
                    del free[hit]
    nxt = max(previous, default=0) + 1
    for j in range(len(wanted)):
        if ids[j] is None:
            ids[j], nxt = nxt, nxt + 1
    return ids


def id_map(previous: dict[int, dict], wanted: list[dict], ids: list[int]) -> dict[str, dict]:
    """The ids file's map: every id ever given (so none is reused), this export's records with
    ``in_dataset: true``, the others kept as they were with ``in_dataset: false``."""
    out = {k: {**v, "in_dataset": False} for k, v in previous.items()}
    out.update({i: {**rec, "in_dataset": True} for i, rec in zip(ids, wanted)})
    return {str(k): out[k] for k in sorted(out)}


def bop19_targets(scenes: dict[int, tuple[dict, dict]], min_visib_fract: float = MIN_VISIB_FRACT) -> list[dict]:
    """BOP'19 targets: per scene id, image and object id, how many instances are at least
    ``min_visib_fract`` visible. ``scenes``: id -> (scene_gt, scene_gt_info) as written."""
    out = []
    for sid in sorted(scenes):
        gt, info = scenes[sid]
        for im in sorted(gt, key=int):
            count: dict[int, int] = {}
            for e, inf in zip(gt[im], info[im]):
                if inf["visib_fract"] >= min_visib_fract:
                    count[e["obj_id"]] = count.get(e["obj_id"], 0) + 1
            out += [{"im_id": int(im), "inst_count": n, "obj_id": o, "scene_id": sid} for o, n in sorted(count.items())]
    return out
