"""`gt export bop`: one BOP dataset from any number of labelled sessions, one BOP scene per session
(layout and every field: docs/bop.md; the pure parts: gt_tools/bop.py).

Every session is read through core/formats and checked before anything is written; nothing in a
session changes. The dataset is written aside and swapped in whole (``StagedOutputs`` on OUT's
parent, under that folder's lock), so a failed or interrupted export leaves the previous one as it
was. Scene and object ids are kept in OUT/gapart_ids.json and reused by the next export into OUT.
"""
from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import ToolkitError
from core.formats import (Session, frame_positions, load_labels, load_mesh, load_object, load_parts, load_trajectory,
                          mask_path, read_mask, resolve)
from core.gapart import get_class
from core.io import StagedOutputs, read_json, write_bytes_atomic, write_json_atomic, write_png_atomic
from core.lock import session_lock
from core.se3 import inv_T

from . import bop as B
from . import labels as L

IDS_FILE = "gapart_ids.json"
IDS_FORMAT = "gapart-bop-ids"
QUALITY_FIELDS = ("tracked", "flagged", "review", "reasons", "visible_px", "rendered_px", "depth_residual_mm", "depth_bias_mm",
                  "agree_fract")
_SPLIT_RE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")
_NOT_SPLITS = {"models", "models_eval"}


@dataclass
class _Scene:
    """One session, read and checked: the part files (name order), their labels, the trajectory."""
    session: Session
    traj: dict
    obj: dict
    parts: list
    labels: dict
    digest: str
    models: list  # per part: (object record, trimesh model in mm)


def _session_digest(s: Session) -> str:
    """Digest of the files that decide a scene's labels (images and masks are named by them)."""
    h = hashlib.sha256()
    files = [s.json_path, s.recon_dir / "trajectory.json", s.gt_dir / "object.json",
             *sorted((s.gt_dir / "parts").glob("*.json")), *sorted((s.gt_dir / "labels").glob("*.json"))]
    for f in files:
        h.update(str(f.relative_to(s.root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _read_scene(path) -> _Scene:
    s = Session.load(path)
    labels = load_labels(s)
    parts = load_parts(s)
    for p in parts:
        lab = labels.get(p["name"])
        if lab is None:
            raise ToolkitError(f"{s.gt_dir / 'parts' / (p['name'] + '.json')}: part {p['name']!r} has no labels yet; "
                               f"run `gt labels {s.root}`")
        if "T_op" in lab and not np.allclose(lab["T_op"], p["T_op"], atol=1e-9):
            raise ToolkitError(f"{s.gt_dir / 'labels' / (p['name'] + '.json')}: made for another box than "
                               f"gt/parts/{p['name']}.json (the part changed since); re-run `gt labels {s.root}`")
    traj, obj = load_trajectory(s), load_object(s)
    models = []
    for p in parts:
        cls = get_class(p["class"])
        mesh = load_mesh(resolve(p["mesh"], s.root), "part mesh") if p.get("mesh") else None
        model = B.part_model_mm(p["T_op"], p["size_m"], mesh, p.get("T_o_mesh"))
        rec = {"class": cls.name, "class_id": cls.id, "geometry": B.digest(B.ply_ascii(model)),
               "model": "box" if mesh is None else "mesh"}
        models.append((rec, model))
    return _Scene(s, traj, obj, parts, labels, _session_digest(s), models)


def _check_out(out: Path, roots: list[Path]) -> dict:
    """The previous export's ids ({"scenes": {id: rec}, "objects": {id: rec}}), empty for a new OUT."""
    if out.exists() and not out.is_dir():
        raise ToolkitError(f"{out}: is a file, not a folder (give a new or earlier export folder)")
    o = out.resolve()
    for r in roots:
        r = r.resolve()
        if o == r or r in o.parents or o in r.parents:
            raise ToolkitError(f"{out}: overlaps the session {r} (the export replaces OUT whole); choose a folder "
                               "outside every session")
    ids_path = out / IDS_FILE
    if not ids_path.is_file():
        if out.is_dir() and any(out.iterdir()):
            raise ToolkitError(f"{out}: is not empty and holds no {IDS_FILE}, so it is no export of this toolkit "
                               "(the export replaces OUT whole); choose a new or empty folder")
        return {"scenes": {}, "objects": {}}
    d = read_json(ids_path, "ids file")
    try:
        if d["format"] != IDS_FORMAT:
            raise ValueError
        return {k: {int(i): dict(v) for i, v in d[k].items()} for k in ("scenes", "objects")}
    except (KeyError, TypeError, ValueError, AttributeError):
        raise ToolkitError(f"{ids_path}: not a {IDS_FORMAT} file (format, scenes, objects); restore it from the "
                           "export, or export into a new folder") from None


def export_bop(out_dir, sessions, split: str = "test", progress=None) -> dict:
    """Write the BOP dataset of ``sessions`` (folders) into ``out_dir``; returns a summary."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    if not _SPLIT_RE.match(split or "") or split in _NOT_SPLITS:
        raise ToolkitError(f"--split {split!r}: use a BOP split name (test, val, train, test_real: lower-case "
                           "letters and digits, '_' between words)")
    roots = [Path(p) for p in sessions]
    if not roots:
        raise ToolkitError("give at least one session folder")
    seen = {}
    for r in roots:
        key = r.resolve()
        if key in seen:
            raise ToolkitError(f"{r}: given twice (also as {seen[key]}); give each session once")
        seen[key] = r
    prev = _check_out(out, roots)
    scenes = [_read_scene(r) for r in roots]  # every session checked before anything is written
    wanted = [{"session": str(sc.session.root.resolve()), "digest": sc.digest} for sc in scenes]
    scene_ids = B.stable_ids(prev["scenes"], wanted, (("session",), ("digest",)))
    by_id = dict(sorted(zip(scene_ids, scenes), key=lambda t: t[0]))
    objects = {}  # (class, geometry) -> (record, model); first seen in scene id order
    for sc in by_id.values():
        for rec, model in sc.models:
            objects.setdefault((rec["class"], rec["geometry"]), (rec, model))
    obj_recs = [rec for rec, _ in objects.values()]
    obj_ids = B.stable_ids(prev["objects"], obj_recs, (("class", "geometry"),))
    obj_of = {(r["class"], r["geometry"]): i for r, i in zip(obj_recs, obj_ids)}
    models = {obj_of[k]: v for k, v in objects.items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    with session_lock(out.parent), StagedOutputs(out.parent, f"bop-{out.name}", [out.name]) as staged:
        new = staged.staged(out.name)
        written = _write_dataset(new, split, by_id, models, obj_of, progress)
        write_json_atomic(new / IDS_FILE, {"format": IDS_FORMAT, "version": 1,
                                           "scenes": B.id_map(prev["scenes"], wanted, scene_ids),
                                           "objects": B.id_map(prev["objects"], obj_recs, obj_ids)})
        staged.commit()
    return {"out": str(out), "split": split, "scenes": written["scenes"], "objects": len(models),
            "box_models": written["box_models"], "time_s": time.perf_counter() - t0}


def _write_dataset(new: Path, split: str, by_id: dict, models: dict, obj_of: dict, progress) -> dict:
    info, renderers, box_models = {}, {}, {}
    for oid in sorted(models):
        rec, model = models[oid]
        ply = B.ply_ascii(model)
        for folder in ("models", "models_eval"):  # BOP evaluates on models_eval: the same models here
            write_bytes_atomic(new / folder / f"obj_{oid:06d}.ply", ply)
        info[str(oid)] = B.models_info_entry(model.vertices, get_class(rec["class"]))
        renderers[oid] = L.Renderer(np.asarray(model.vertices) / B.M_TO_MM, model.faces)
        if rec["model"] == "box":
            box_models[str(oid)] = "the part has no mesh of its own: its model is its box (size_m of the part file)"
    for folder in ("models", "models_eval"):
        write_json_atomic(new / folder / "models_info.json", info)
    artic, written, gt_all, flagged_ims, rejected_ims = {}, [], {}, set(), set()
    for sid, sc in by_id.items():
        part_oids = [obj_of[(rec["class"], rec["geometry"])] for rec, _ in sc.models]
        scene_gt, scene_info, quality = _write_scene(new / split / f"{sid:06d}", sc, part_oids, renderers, progress)
        gt_all[sid] = (scene_gt, scene_info)
        flagged = [int(im) for im, q in quality.items() if any(e["flagged"] for e in q)]
        flagged_ims.update((sid, im) for im in flagged)
        rejected_ims.update((sid, int(im)) for im, q in quality.items() if any(e.get("review") == "rejected" for e in q))
        artic[str(sid)] = _artic_entry(sc, part_oids)
        written.append({"scene_id": sid, "session": str(sc.session.root), "images": len(scene_gt),
                        "instances": sum(map(len, scene_gt.values())), "flagged_images": len(flagged)})
    first = by_id[min(by_id)].session
    cam = first.depth_camera
    write_json_atomic(new / "camera.json", {"cx": cam.cx_px, "cy": cam.cy_px, "fx": cam.fx_px, "fy": cam.fy_px,
                                            "depth_scale": first.depth_scale_m * B.M_TO_MM,
                                            "height": cam.height_px, "width": cam.width_px})
    write_json_atomic(new / "artic_info.json", artic)
    targets = [t for t in B.bop19_targets(gt_all) if (t["scene_id"], t["im_id"]) not in rejected_ims]
    write_json_atomic(new / f"{split}_targets_bop19.json", targets)
    write_json_atomic(new / f"{split}_targets_bop19_unflagged.json",
                      [t for t in targets if (t["scene_id"], t["im_id"]) not in flagged_ims])
    symmetric = [int(k) for k, e in info.items() if "symmetries_discrete" in e or "symmetries_continuous" in e]
    write_json_atomic(new / "dataset_info.json", {
        "format": "gapart-bop", "version": 1, "split": split, "docs": "docs/bop.md of gapart-toolkit",
        "scene_ids": sorted(by_id), "obj_ids": sorted(models), "symmetric_obj_ids": symmetric,
        "im_size": {str(sid): [sc.session.depth_camera.width_px, sc.session.depth_camera.height_px]
                    for sid, sc in by_id.items()},
        "camera_json": f"the depth camera of scene {min(by_id)} (each image's own cam_K is in scene_camera.json)",
        "rgb": "the colour image registered to the depth camera through T_kc (nearest colour pixel; black: no "
               "depth, outside the colour image, or hidden from the colour camera)",
        "box_models": box_models})
    return {"scenes": written, "box_models": box_models}


def _write_scene(dst: Path, sc: _Scene, part_oids: list, renderers: dict, progress) -> tuple[dict, dict, dict]:
    """One scene's images, masks and JSON files; returns its scene_gt, scene_gt_info and quality."""
    s, cam = sc.session, sc.session.depth_camera
    pos = frame_positions(s)
    frames = {p["name"]: {int(f["index"]): f for f in sc.labels[p["name"]]["frames"]} for p in sc.parts}
    ims = sorted({i for fr in frames.values() for i, f in fr.items() if f.get("T_cp") is not None})
    scene_camera, scene_gt, scene_info, quality = {}, {}, {}, {}
    for i in (progress(ims) if progress else ims):
        T_wc = sc.traj.get(i)
        if T_wc is None or i not in pos:
            raise ToolkitError(f"{s.gt_dir / 'labels'}: frame {i} is labelled but has no recon pose or no image now "
                               f"(recon or capture changed since); re-run `gt labels {s.root}`")
        raw = s.read_depth_raw(pos[i])
        depth_m = raw.astype(np.float64) * s.depth_scale_m
        write_png_atomic(dst / "depth" / f"{i:06d}.png", raw)
        rgb = B.register_color_to_depth(depth_m, s.read_color(pos[i]), cam, s.color_camera, s.T_kc)
        write_png_atomic(dst / "rgb" / f"{i:06d}.png", rgb)
        scene_camera[str(i)] = L.bop_camera_entry(cam, s.depth_scale_m, T_wc)
        gts, infos, quals = [], [], []
        for p, oid in zip(sc.parts, part_oids):
            f = frames[p["name"]].get(i)
            if f is None or f.get("T_cp") is None:
                continue
            T_cp = np.asarray(f["T_cp"], np.float64)
            mask_all = renderers[oid].render(cam, inv_T(T_cp))[0] > 0  # the model alone, posed in c
            mask_vis = read_mask(mask_path(s, p["name"], f), raw.shape)
            name = f"{i:06d}_{len(gts):06d}.png"
            write_png_atomic(dst / "mask" / name, mask_all.astype(np.uint8) * 255)
            write_png_atomic(dst / "mask_visib" / name, mask_vis.astype(np.uint8) * 255)
            gts.append(L.bop_gt_entry(T_cp, oid))
            infos.append(B.gt_info_entry(mask_all, mask_vis, raw > 0))
            quals.append({"obj_id": oid, "part": p["name"], **{k: f.get(k) for k in QUALITY_FIELDS},
                          "object_suspect": bool(sc.labels[p["name"]].get("object_suspect", False))})
        scene_gt[str(i)], scene_info[str(i)], quality[str(i)] = gts, infos, quals
    for name, doc in (("scene_camera", scene_camera), ("scene_gt", scene_gt), ("scene_gt_info", scene_info),
                      ("scene_gt_quality", quality)):
        write_json_atomic(dst / f"{name}.json", doc)
    return scene_gt, scene_info, quality


def _artic_entry(sc: _Scene, part_oids: list) -> dict:
    """Which parts make up the scene's object, with their class, joint and pose in the object frame."""
    parts = []
    for p, oid in zip(sc.parts, part_oids):
        cls = get_class(p["class"])
        T_op = np.asarray(p["T_op"], np.float64)
        parts.append({"part": p["name"], "obj_id": oid, "class": cls.name, "class_id": cls.id,
                      "R_m2o": T_op[:3, :3].reshape(-1).tolist(), "t_m2o": (T_op[:3, 3] * B.M_TO_MM).tolist(),
                      "joint": B.joint_entry(cls, p["size_m"])})
    return {"session": str(sc.session.root.resolve()), "reference_mesh": sc.obj["reference_mesh"],
            "object_suspect": bool(sc.obj.get("suspect", False)), "parts": parts}
