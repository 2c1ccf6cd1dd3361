"""The ground-truth stage's three runs: read the session, call the algorithms, write gt/ atomically."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from core.config import config_dict
from core.errors import ToolkitError
from core.formats import (Session, check_name, frame_positions, load_mesh, load_object, load_parts, load_pose_covariances,
                          load_trajectory, load_review, rel_or_abs, resolve, tracking_flags, unfused_indices)
from core.gapart import get_class
from core.io import StagedOutputs, read_json, write_json_atomic, write_png_atomic
from core.lock import writes_session
from core.repeatable import repeatable
from core.se3 import inv_T, transform_points

from . import labels as L
from . import localize, parts, picks as P, register, uncertainty as UG
from .config import LabelConfig, ObjectConfig, PartConfig

PICKS_HINT = ("define picks: `python cli.py gt pick SESSION --reference MESH` (or write the JSON by hand, "
              "docs/gt.md) and re-run with --picks PICKS.json")


@writes_session
@repeatable  # Open3D on one thread: its RANSAC planes and ICP sums vary with thread timing (core/repeatable.py)
def run_object(session_dir, reference: Path, picks_path: Path | None = None, cfg: ObjectConfig = ObjectConfig(),
               progress=None) -> dict:
    """Register the reference mesh in the reconstruction: writes gt/object.json and returns it."""
    t0 = time.perf_counter()
    s = Session.load(session_dir)
    traj = load_trajectory(s)
    mesh = load_mesh(reference, "reference mesh")
    pairs = P.load_picks(picks_path) if picks_path is not None else None  # fail fast, before the heavy work
    pos = frame_positions(s)
    skip = unfused_indices(s)
    tracked = [i for i in sorted(traj) if traj[i] is not None and i in pos and i not in skip][::cfg.frame_stride]
    if not tracked:
        raise ToolkitError(f"{s.recon_dir / 'trajectory.json'}: no tracked frame matches session.json's frames")
    cam = s.depth_camera
    depths = (s.read_depth_m(pos[i]) for i in (progress(tracked) if progress else tracked))
    chunks = localize.frame_clouds(depths, [traj[i] for i in tracked], cam, cfg)
    T_all = np.stack([traj[i] for i in tracked])
    union = localize.voxel_down(np.concatenate(chunks), cfg.accum_voxel_m)
    ref = register.sample_mesh(mesh, cfg.reference_points, cfg.seed)
    if pairs is not None:
        ref_o, scene_w = P.resolve_world(pairs, picks_path, cam, traj, lambda k: s.read_depth_m(pos[k]))
    if pairs is not None and cfg.picks_crop_m is not None:  # in-situ: the picks find the object, no support plane
        T_wo0 = register.picks_pose(ref_o, scene_w, cfg.pick_min_spread_m)
        near = localize.near_reference(union, transform_points(T_wo0, ref.pts), cfg.picks_crop_m)
        loc = localize.Localisation(None, near, union)
    else:
        loc = localize.localise(union, -T_all[:, :3, 1].mean(0), T_all[:, :3, 3], cfg)
    obs_w = loc.object_pts_w  # the automatic search's ranking and checks are calibrated on the voxel union
    if pairs is not None and cfg.picks_frame_weighted:
        obs_w = localize.frame_weighted_points(np.concatenate(chunks), loc.object_pts_w, cfg.accum_voxel_m)
    del chunks
    dist = register.SurfaceDistance(mesh)
    if pairs is not None:
        res = register.register_from_picks(ref_o, scene_w, obs_w, ref, dist, cfg, cfg.picks_frame_weighted)
    else:
        res = register.register_automatic(obs_w, loc.plane_w, ref, dist, cfg, T_all[:, :3, 3])
    # the voxel union (each surface once), not the frame-weighted points: those repeat a surface per frame
    S_wo, cov_details = UG.registration_covariance(
        loc.object_pts_w, transform_points(res.T_wo, ref.pts), ref.normals @ res.T_wo[:3, :3].T, res.T_wo[:3, 3],
        cfg.icp_max_dist_m[-1])
    out = {"reference_mesh": rel_or_abs(reference, s.root), "T_wo": res.T_wo, "method": res.method,
           "T_wo_cov": S_wo, "T_wo_cov_details": cov_details,
           "fitness": res.quality.fitness, "inlier_rmse_m": res.quality.inlier_rmse_m,
           "median_dist_m": res.quality.median_dist_m, "suspect": res.suspect, "reasons": res.reasons,
           "hint": PICKS_HINT if res.suspect else None,
           "picks": None if picks_path is None else str(Path(picks_path).resolve()),
           "table_plane_w": loc.plane_w, "object_points": int(len(loc.object_pts_w)),
           "frames_used": len(tracked), "details": res.details,
           "runner_up": None if res.runner_up is None else {"T_wo": res.runner_up.T_wo, **res.runner_up.quality.to_dict()},
           "time_s": time.perf_counter() - t0, "config": config_dict(cfg)}
    write_json_atomic(s.gt_dir / "object.json", out)
    return out


def _load_hints(hints) -> dict | None:
    if hints is None or isinstance(hints, dict):
        return hints
    d = read_json(hints, "hints file")
    if not isinstance(d, dict):
        raise ToolkitError(f'{hints}: a hints file holds {{"outward": [dx, dy, dz], "hinge": [[x, y, z], [x, y, z]]}}')
    return d


def align_part_mesh(part_mesh, ref_mesh, pairs, picks_path, cfg: PartConfig):
    """(method, T_o_m (part mesh frame -> object frame), its fit quality, its covariance or None):
    SVD from picks then ICP, or without picks the better of identity and FPFH + RANSAC, each refined
    by ICP."""
    ref = register.sample_mesh(ref_mesh, cfg.reference_points * 4, 0)
    obs = register.sample_mesh(part_mesh, cfg.reference_points, 1).pts
    dist = register.SurfaceDistance(ref_mesh)
    icp = dict(voxels_m=cfg.icp_voxels_m, max_dist_m=cfg.icp_max_dist_m, iterations=cfg.icp_iterations)
    if pairs is not None:
        src, dst = P.resolve_object(pairs, picks_path)
        starts = [("picks_svd+icp", register.picks_pose(src, dst, cfg.pick_min_spread_m, "part picks",
                                                        ("part side", "object side")))]
    else:
        voxel = max(0.005, float(np.linalg.norm(np.ptp(obs, 0))) / 15)
        starts = [("identity+icp", np.eye(4)),
                  ("fpfh_ransac+icp", register.fpfh_ransac(obs, ref, voxel, seed=0))]
    best = None
    for method, T0 in starts:
        T = register.icp_point_to_plane(obs, ref, T0, **icp)
        q = register.fit_quality(dist, obs, T, cfg.inlier_dist_m)
        if best is None or q.fitness > best[2].fitness:
            best = (method, T, q)
    method, T, q = best
    S_om, _ = UG.registration_covariance(transform_points(T, obs), ref.pts, ref.normals, T[:3, 3], cfg.icp_max_dist_m[-1])
    return method, T, q, S_om


@writes_session
@repeatable  # Open3D on one thread: ICP sums vary with thread timing (core/repeatable.py)
def run_part(session_dir, name: str, cls_name: str, gapartnet: Path | None = None, link: str | None = None,
             mesh_path: Path | None = None, picks_path: Path | None = None, extract: Path | None = None,
             hints=None, cfg: PartConfig = PartConfig()) -> dict:
    """Define one part: writes gt/parts/NAME.json and returns it."""
    check_name(name)
    cls = get_class(cls_name)
    ways = sum(x is not None for x in (gapartnet, mesh_path, extract))
    if ways != 1:
        raise ToolkitError("give exactly one of --gapartnet-annotation (with --link), --mesh or --extract")
    s = Session.load(session_dir, check_files=False)
    hints = _load_hints(hints)
    out = {"name": name, "class": cls.name, "class_id": cls.id}
    if gapartnet is not None:
        if not link:
            raise ToolkitError("--gapartnet-annotation needs --link LINK_NAME")
        entry = parts.find_link(read_json(gapartnet, "GAPartNet annotation"), link, gapartnet)
        cat = entry.get("category")
        if cat is not None and cat != cls.name:
            raise ToolkitError(f"{gapartnet}: link {link!r} is a {cat!r}, not a {cls.name!r}; fix --class")
        T_op, size = parts.box_from_gapartnet(entry["bbox"])
        out.update({"T_op": T_op, "size_m": size, "mesh": None, "method": "gapartnet_annotation",
                    "T_op_cov": np.zeros((6, 6)), "T_op_cov_source": "annotation, taken as exact",
                    "source": {"annotation": str(Path(gapartnet).resolve()), "link": link}})
    else:
        obj = load_object(s)
        ref_mesh = load_mesh(resolve(obj["reference_mesh"], s.root), "reference mesh")
        if mesh_path is not None:
            part_mesh = load_mesh(mesh_path, "part mesh")
            pairs = P.load_picks(picks_path) if picks_path is not None else None
            method, T_om, q, S_om = align_part_mesh(part_mesh, ref_mesh, pairs, picks_path, cfg)
            pts_o = transform_points(T_om, np.asarray(part_mesh.vertices))
            T_op, size = parts.canonical_box(pts_o, cls, hints, ref_mesh, np.asarray(part_mesh.faces))
            suspect = q.fitness < cfg.min_fitness
            out.update({"T_op": T_op, "size_m": size, "mesh": str(Path(mesh_path).resolve()), "T_o_mesh": T_om,
                        "T_op_cov": None if S_om is None else UG.moved_covariance(T_om, S_om, T_op),
                        "T_op_cov_source": "part-mesh registration (point-to-plane fit)",
                        "method": method, "fitness": q.fitness, "inlier_rmse_m": q.inlier_rmse_m,
                        "suspect": bool(suspect),
                        "reasons": [f"part mesh fits the reference poorly (fitness {q.fitness:.2f}); give --picks"] if suspect else []})
        else:
            ex = read_json(extract, "extract file")
            if not isinstance(ex, dict) or "points" not in ex:
                raise ToolkitError(f'{extract}: an extract file holds {{"points": [[x, y, z], ...], ...}} (docs/gt.md)')
            try:
                pts = np.asarray(ex["points"], np.float64).reshape(-1, 3)
            except (TypeError, ValueError):
                raise ToolkitError(f'{extract}: "points" must be a list of [x, y, z]') from None
            margin = float(ex.get("margin_m", cfg.extract_margin_m))
            band = float(ex.get("depth_band_m", cfg.extract_depth_band_m))
            tol = float(ex.get("normal_tol_deg", cfg.extract_normal_tol_deg))
            faces, n = parts.extract_faces(ref_mesh, pts, margin, band, tol)
            if len(faces) == 0:
                raise ToolkitError(f"{extract}: no reference-mesh face falls in the picked region; pick points "
                                   "on the part's surface, or widen margin_m / depth_band_m / normal_tol_deg")
            sub = parts.submesh(ref_mesh, faces)
            hints = {**(ex.get("hints") or {}), **(hints or {})}
            hints.setdefault("outward", n.tolist())
            T_op, size = parts.canonical_box(np.asarray(sub.vertices), cls, hints, ref_mesh, np.asarray(sub.faces))
            thick = float(ex.get("thickness_m", 0.0))
            if thick > 0:  # the surface is the front; the box extends behind it
                k = int(np.argmax(np.abs(T_op[:3, :3].T @ n)))
                T_op[:3, 3] -= n * thick / 2
                size[k] += thick
            mesh_out = s.gt_dir / "parts" / f"{name}.ply"
            from core.io import write_bytes_atomic

            write_bytes_atomic(mesh_out, sub.export(file_type="ply"))
            out.update({"T_op": T_op, "size_m": size, "mesh": rel_or_abs(mesh_out, s.root), "T_o_mesh": np.eye(4),
                        "T_op_cov": UG.extract_covariance(T_op, size, margin, cfg.extract_plane_sd_m),
                        "T_op_cov_source": "extraction margin and plane (coarse, not calibrated)",
                        "method": "extract", "faces": int(len(faces)), "plane_normal_o": n,
                        "source": {"extract": str(Path(extract).resolve())}})
        out["hints"] = hints
    out["config"] = config_dict(cfg)
    write_json_atomic(s.gt_dir / "parts" / f"{name}.json", out)
    return out


def _covariance(value) -> np.ndarray | None:
    """A stored 6x6 covariance, or None when the file predates it (or the fit had too few points)."""
    return None if value is None else np.asarray(value, np.float64).reshape(6, 6)


def _part_faces(part: dict, ref_mesh, root, cfg: LabelConfig) -> np.ndarray:
    if part.get("mesh"):
        pm = load_mesh(resolve(part["mesh"], root), "part mesh")
        pm.apply_transform(np.asarray(part.get("T_o_mesh", np.eye(4)), np.float64))
        return L.faces_near_mesh(ref_mesh, pm, cfg.mesh_dist_m)
    return L.faces_in_box(ref_mesh, np.asarray(part["T_op"], np.float64), part["size_m"], cfg.box_margin_m)


LABEL_OUTPUTS = ("gt/labels", "gt/masks", "gt/bop")


@writes_session  # ray casts only, each ray on its own: repeatable on any number of threads
def run_labels(session_dir, cfg: LabelConfig = LabelConfig(), progress=None) -> dict:
    """Labels of every part in every frame: gt/labels/NAME.json, gt/masks/NAME/*.png, gt/bop/.

    Holds the session lock; the three folders are staged and swapped in together, so they always
    hold one run's labels, of exactly the parts in gt/parts/ (a deleted part's labels go too)."""
    s = Session.load(session_dir)
    with StagedOutputs(s.root, "labels", list(LABEL_OUTPUTS)) as staged:
        out = _run_labels(s, cfg, progress, staged)
        staged.commit()
    return out


def _render_and_fit(T_wc, T_wo, depth, whole, face_normals_o, cam, cfg: LabelConfig):
    """The posed reference mesh rendered from ``T_wc`` (depth, face ids) and fitted to the frame's
    ``depth`` (labels.depth_fit; None with too few agreeing pixels)."""
    rd, rf = whole.render(cam, T_wc)
    return rd, rf, L.depth_fit(depth, rd, rf, face_normals_o @ (inv_T(T_wc) @ T_wo)[:3, :3].T, cam,
                               cfg.agree_tol_m, cfg.depth_fit_min_px)


def _refine_to_depth(T_wc, T_wo, fit, depth, whole, face_normals_o, cam, cfg: LabelConfig):
    """The frame's camera moved until the posed reference mesh lies on its depth: up to
    ``refine_iterations`` depth fits (each from a new rendering: one step under-corrects a lateral
    slide, the pixels pair up along rays), stopped once a step moves the object's centre less than
    0.05 mm. Returns (T_wc, the last fit, None) or, past the limits (``refine_max_mm`` /
    ``refine_max_deg`` in all), (the recon T_wc, the first fit, the reason)."""
    T, first, total = T_wc, fit, np.eye(4)
    for _ in range(cfg.refine_iterations):
        D = fit.delta_T()
        total = D @ total
        T = T @ inv_T(D)  # the camera that sees the mesh moved by D
        if np.linalg.norm(fit.x[3:]) < 5e-5:
            break
        _, _, nxt = _render_and_fit(T, T_wo, depth, whole, face_normals_o, cam, cfg)
        if nxt is None:
            break
        fit = nxt
    c = first.centre
    move_mm = 1000 * np.linalg.norm(total[:3, :3] @ c + total[:3, 3] - c)
    turn_deg = np.degrees(np.arccos(np.clip((np.trace(total[:3, :3]) - 1) / 2, -1.0, 1.0)))
    if move_mm > cfg.refine_max_mm or turn_deg > cfg.refine_max_deg:
        return T_wc, first, (f"the frame's depth asks to move the object {move_mm:.1f} mm / {turn_deg:.2f} deg "
                             f"(limits {cfg.refine_max_mm:g} mm / {cfg.refine_max_deg:g} deg): not refined")
    return T, fit, None


def _run_labels(s: Session, cfg: LabelConfig, progress, staged: StagedOutputs) -> dict:
    t0 = time.perf_counter()
    traj = load_trajectory(s)
    doubtful, poor = tracking_flags(s)
    obj = load_object(s)
    part_list = load_parts(s)
    ref_mesh = load_mesh(resolve(obj["reference_mesh"], s.root), "reference mesh")
    T_wo = np.asarray(obj["T_wo"], np.float64)
    S_wc_by_frame = load_pose_covariances(s)
    S_wo = _covariance(obj.get("T_wo_cov"))
    verts_w = transform_points(T_wo, np.asarray(ref_mesh.vertices))
    whole = L.Renderer(verts_w, ref_mesh.faces)
    face_normals_o = np.asarray(ref_mesh.face_normals, np.float64)
    info = []
    for k, p in enumerate(part_list, start=1):
        faces = _part_faces(p, ref_mesh, s.root, cfg)
        if not faces.any():
            raise ToolkitError(f"part {p['name']}: no reference-mesh face lies in its box/mesh; check gt/parts/{p['name']}.json")
        info.append({"part": p, "obj_id": k, "faces": faces, "alone": L.Renderer(verts_w, ref_mesh.faces[faces]),
                     "frames": [], "cls": get_class(p["class"]), "S_op": _covariance(p.get("T_op_cov"))})
    cam, pos = s.depth_camera, frame_positions(s)
    scene_camera, scene_gt, scene_info = {}, {}, {}
    indices = [i for i in sorted(pos) if i in traj][::max(1, int(cfg.frame_stride))]
    for i in (progress(indices) if progress else indices):
        T_wc = traj[i]
        if T_wc is None:
            for it in info:
                it["frames"].append({"index": i, "T_cp": None, "visible_px": 0, "depth_residual_mm": None,
                                     "tracked": False, "flagged": False})
            continue
        depth = s.read_depth_m(pos[i]).astype(np.float64)
        rd, rf, fit = _render_and_fit(T_wc, T_wo, depth, whole, face_normals_o, cam, cfg)
        T_wc_recon, refined, refine_reason = T_wc, False, None
        if cfg.refine_to_depth and fit is not None:
            T_wc, fit, refine_reason = _refine_to_depth(T_wc, T_wo, fit, depth, whole, face_normals_o, cam, cfg)
            refined = refine_reason is None
            if refined:  # the labels and masks of the moved camera
                rd, rf = whole.render(cam, T_wc)
        scene_camera[str(i)] = L.bop_camera_entry(cam, s.depth_scale_m, T_wc)
        scene_gt[str(i)], scene_info[str(i)] = [], []
        for it in info:
            p = it["part"]
            T_op = np.asarray(p["T_op"], np.float64)
            T_cp = inv_T(T_wc) @ T_wo @ T_op
            u = None if it["S_op"] is None else UG.label_uncertainty(
                T_wc_recon, S_wc_by_frame.get(i), T_wo, S_wo, T_op, it["S_op"], cfg.uncertainty_scales,
                cfg.uncertainty_floor, cfg.uncertainty_inflation, fit, cfg.uncertainty_depth_scale, refined)
            ad, _ = it["alone"].render(cam, T_wc)
            lab = L.label_frame(depth, rd, rf, it["faces"], ad, cfg.agree_tol_m)
            n_vis = int(lab.visible.sum())
            reasons = list(poor) + ([doubtful[i]] if i in doubtful else []) + ([refine_reason] if refine_reason else [])
            if n_vis >= cfg.min_visible_px and lab.depth_residual_mm > cfg.residual_flag_mm:
                reasons.append(f"depth residual {lab.depth_residual_mm:.1f} mm > {cfg.residual_flag_mm} mm")
            if lab.rendered_px >= cfg.min_visible_px and lab.agree_fract is not None and lab.agree_fract < 0.5:
                reasons.append(f"only {lab.agree_fract:.0%} of the part's pixels agree with the measured depth")
            reasons += UG.uncertainty_reasons(u, cfg.uncertainty_flag_deg, cfg.uncertainty_flag_mm)
            it["frames"].append({"index": i, "T_cp": T_cp, "visible_px": n_vis, "depth_residual_mm": lab.depth_residual_mm,
                                 "depth_bias_mm": lab.depth_bias_mm, "rendered_px": lab.rendered_px,
                                 "agree_fract": lab.agree_fract, "px_count_all": int(lab.all_mask.sum()),
                                 "tracked": True, "flagged": bool(reasons), "reasons": reasons, "uncertainty": u,
                                 "refined_to_depth": refined})
            if cfg.write_masks:
                write_png_atomic(staged.staged(f"gt/masks/{p['name']}/{i:06d}.png"), lab.visible.astype(np.uint8) * 255)
            scene_gt[str(i)].append(L.bop_gt_entry(T_cp, it["obj_id"]))
            scene_info[str(i)].append(L.bop_info_entry(lab))
    summary = {}
    for it in info:
        p, fr = it["part"], it["frames"]
        res = [f["depth_residual_mm"] for f in fr if f.get("depth_residual_mm") is not None and f["visible_px"] >= cfg.min_visible_px]
        bounds = [(f["uncertainty"]["rot_bound95_deg"], f["uncertainty"]["trans_bound95_mm"])
                  for f in fr if f.get("uncertainty") and f["visible_px"] >= cfg.min_visible_px]
        summ = {"frames": len(fr), "visible_frames": sum(f["visible_px"] > 0 for f in fr),
                "median_rot_bound95_deg": float(np.median([b[0] for b in bounds])) if bounds else None,
                "median_trans_bound95_mm": float(np.median([b[1] for b in bounds])) if bounds else None,
                "flagged_frames": [f["index"] for f in fr if f["flagged"]],
                "median_depth_residual_mm": float(np.median(res)) if res else None}
        summary[p["name"]] = summ
        write_json_atomic(staged.staged(f"gt/labels/{p['name']}.json"),
                          {"part": p["name"], "class": p["class"], "class_id": it["cls"].id, "obj_id": it["obj_id"],
                           "size_m": p["size_m"], "T_op": p["T_op"], "T_wo": T_wo, "object_suspect": obj.get("suspect", False),
                           "frames": fr, "summary": summ, "config": config_dict(cfg)})
    if cfg.write_bop:  # frames a person rejected (gt/review.json) are left out of the BOP files
        rejected = {str(i) for i, r in load_review(s).items() if r["decision"] == "reject"}
        keep = lambda d: {k: v for k, v in d.items() if k not in rejected}  # noqa: E731
        bop = staged.staged("gt/bop")
        write_json_atomic(bop / "scene_camera.json", keep(scene_camera))
        write_json_atomic(bop / "scene_gt.json", keep(scene_gt))
        write_json_atomic(bop / "scene_gt_info.json", keep(scene_info))
        write_json_atomic(bop / "obj_ids.json", {str(it["obj_id"]): {"part": it["part"]["name"], "class": it["part"]["class"],
                                                                     "class_id": it["cls"].id,
                                                                     "size_mm": (np.asarray(it["part"]["size_m"]) * 1000).tolist()}
                                                 for it in info})
    return {"parts": summary, "time_s": time.perf_counter() - t0, "frames": len(indices), "tracking_poor": poor}
