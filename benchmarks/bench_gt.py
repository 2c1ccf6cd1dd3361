"""Ground-truth labels against the truth on synthetic scans: capture synth -> recon -> gt.

For every scene type and a few seeds the tests never use:
- automatic registration (no picks): per-scene success (median label error <= 2 deg and 5 mm) and
  whether the tool flagged each failure itself;
- with simulated picks (4-6 corners of the reference mesh, ~3 mm error each, as a person clicks);
- the depth residual against deliberate errors of T_wo (1, 2, 5 deg; 2, 5, 10 mm);
- part boxes from a part mesh (SVD from simulated picks + ICP, class rules) against the truth;
- time per session.
Parts are defined from the GAPartNet annotation for the label errors, so these measure the object
registration and the trajectory; the part-mesh figures measure the part definition on its own.

    .venv/bin/python benchmarks/bench_gt.py            # 5 scenes x 2 seeds
    .venv/bin/python benchmarks/bench_gt.py --quick    # 5 scenes x 1 seed

Sessions (synth capture + recon) are kept in --work (default /tmp/gt_bench) and reused: a session
is captured only when its scan is missing and reconstructed only when recon/ is missing or with
--rerun-recon (e.g. after a recon change: all sections are then measured on the new trajectory).
Each session's record is kept beside it (bench_gt_record.json); --reuse reports from those, and
--reuse --redo auto,part_mesh measures only those sections again (after a gt change). Runs can be
split across processes with --seed-list and --out-json, then reported together with --merge.

    .venv/bin/python benchmarks/bench_gt.py --rerun-recon                       # new recon, everything anew
    .venv/bin/python benchmarks/bench_gt.py --reuse --redo auto,part_mesh       # gt object / part changes only
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.common import peak_rss_mb, write_result

from core.errors import ToolkitError
from core.io import write_json_atomic
from core.pose_errors import pose_errors
from core.se3 import inv_T, make_T, rot_axis_angle, transform_points
from core.formats import Session

SCENES = ("drawer_cabinet", "storage_box", "laptop", "bucket", "button_panel")
SEEDS = (7101, 7202, 7303)  # not used by any test
PERTURB_DEG = (1.0, 2.0, 5.0)
PERTURB_MM = (2.0, 5.0, 10.0)
LABEL_STRIDE = 3    # label every 3rd frame (40 of 120): the errors are per frame, the cost per frame
PERTURB_STRIDE = 6  # the perturbation runs label every 6th frame


def simulated_object_picks(mesh, T_wo_true, rng, noise_m=0.003):
    """4-6 distinctive vertices (extreme corners) on the reference mesh, their true places in the
    recon world plus ~noise_m of error: what a person clicking corners in two viewers produces."""
    v = np.asarray(mesh.vertices)
    dirs = [(sx, sy, sz) for sz in (1.0, 0.05) for sx in (1, -1) for sy in (1, -1)]
    corners = np.unique(np.array([v[np.argmax(v @ np.array(d))] for d in dirs]), axis=0)
    n = int(rng.integers(4, 7))
    ref = corners[rng.permutation(len(corners))[:min(n, len(corners))]]
    err = rng.normal(size=ref.shape)
    err *= noise_m / np.linalg.norm(err, axis=1, keepdims=True)  # each point off by noise_m
    scene = transform_points(T_wo_true, ref) + err
    return {"pairs": [{"reference": r.tolist(), "scene": {"world": s.tolist()}} for r, s in zip(ref, scene)]}


def simulated_part_picks(part_mesh, T_op, rng, noise_m=0.002):
    v = np.asarray(part_mesh.vertices)
    dirs = [(1, 1, 1), (-1, 1, 1), (1, -1, 1), (1, 1, -1), (-1, -1, -1), (-1, -1, 1)]
    ref = np.unique(np.array([v[np.argmax(v @ np.array(d))] for d in dirs]), axis=0)
    err = rng.normal(size=ref.shape)
    err *= noise_m / np.linalg.norm(err, axis=1, keepdims=True)
    obj = transform_points(T_op, ref) + err
    return {"pairs": [{"reference": r.tolist(), "scene": {"object": o.tolist()}} for r, o in zip(ref, obj)]}


def label_errors(root: Path, gt: dict) -> list[dict]:
    """Per (part, tracked frame): errors of gt/labels against inv(T_wc) T_wo T_op of the truth."""
    T_wc = np.asarray(gt["T_wc"])
    obj = gt["objects"][0]
    T_wo = np.asarray(obj["T_wo"])
    out = []
    for p in obj["parts"]:
        lab = json.loads((root / "gt" / "labels" / f"{p['name']}.json").read_text())
        for f in lab["frames"]:
            if f["T_cp"] is None:
                continue
            T_gt = inv_T(T_wc[f["index"]]) @ T_wo @ np.asarray(p["T_op"])
            e = pose_errors(np.asarray(f["T_cp"]), T_gt, p["class"])
            out.append({**e, "part": p["name"], "visible_px": f["visible_px"], "flagged": f["flagged"],
                        "residual_mm": f["depth_residual_mm"]})
    return out


def define_parts(root: Path, gt: dict):
    import gt_tools

    for p in gt["objects"][0]["parts"]:
        gt_tools.run_part(root, p["name"], p["class"], gapartnet=root / "reference" / "link_annotation_gapartnet.json",
                          link=p["name"])


def perturbed_residuals(root: Path, T_wo: np.ndarray, centre_o: np.ndarray, rng) -> dict:
    """Median depth residual over visible part frames with T_wo perturbed (rotation about the
    object's centre about a random axis, or translation along a random direction)."""
    import gt_tools
    from gt_tools.config import LabelConfig

    obj_path = root / "gt" / "object.json"
    saved = obj_path.read_bytes()
    cfg = LabelConfig(write_masks=False, write_bop=False, frame_stride=PERTURB_STRIDE)
    out = {}
    try:
        for kind, levels in (("deg", (0.0,) + PERTURB_DEG), ("mm", PERTURB_MM)):
            for lv in levels:
                axis = rng.normal(size=3)
                axis /= np.linalg.norm(axis)
                if kind == "deg":
                    R = rot_axis_angle(axis, np.radians(lv)) if lv else np.eye(3)
                    dT = make_T(t=centre_o) @ make_T(R) @ make_T(t=-centre_o)
                    T = T_wo @ dT
                else:
                    T = make_T(t=axis * lv / 1000) @ T_wo
                write_json_atomic(obj_path, {**json.loads(saved), "T_wo": T.tolist()})
                gt_tools.run_labels(root, cfg)
                res, flg = [], []
                for f in (root / "gt" / "labels").glob("*.json"):
                    for fr in json.loads(f.read_text())["frames"]:
                        if fr["visible_px"] >= cfg.min_visible_px:
                            res.append(fr["depth_residual_mm"])
                            flg.append(fr["flagged"])
                out[f"{lv:g} {kind}" if lv else "0"] = {"median_residual_mm": float(np.median(res)),
                                                        "flagged_fract": float(np.mean(flg))}
    finally:
        obj_path.write_bytes(saved)
    return out


def prepare_session(scene: str, seed: int, work: Path, frames: int | None, scale: float,
                    rerun_recon: bool = False) -> tuple[Path, dict]:
    """capture synth + recon into work/SCENE_SEED unless already there (then no times);
    ``rerun_recon``: keep a captured scan but reconstruct it again (after a recon change)."""
    import recon
    import synth
    from synth.render import SynthConfig

    root = work / f"{scene}_{seed}"
    times = {}
    if not ((root / "session.json").is_file() and (root / "reference" / "object.ply").is_file()):
        t = time.perf_counter()
        synth.run(root, scene, frames=frames, seed=seed, cfg=SynthConfig(resolution_scale=scale), overwrite=True)
        times["synth_s"] = time.perf_counter() - t
    if rerun_recon or not (root / "recon" / "trajectory.json").is_file():
        t = time.perf_counter()
        recon.run(root)
        times["recon_s"] = time.perf_counter() - t
    return root, times


SECTIONS = ("auto", "picks", "part_mesh")  # "picks" includes the perturbation runs (from the picks pose)


def run_session(scene: str, seed: int, work: Path, frames: int | None, scale: float, redo=SECTIONS,
                cached: dict | None = None, rerun_recon: bool = False) -> dict:
    """One session's record; only the sections in ``redo`` are measured, the others come from
    ``cached`` (an earlier record of the same session, same capture and recon)."""
    import trimesh

    import gt_tools

    root, times = prepare_session(scene, seed, work, frames, scale, rerun_recon)
    s = Session.load(root)
    gt = s.ground_truth
    ref_path = root / "reference" / "object.ply"
    mesh = trimesh.load(ref_path, force="mesh", process=False)
    rec = {"scene": scene, "seed": seed, "frames": len(s)}
    if cached is not None:
        keys = {"auto": ("auto",), "picks": ("picks", "perturb"), "part_mesh": ("part_mesh",)}
        rec.update({k: cached[k] for sec in SECTIONS if sec not in redo for k in keys[sec]})
        times = {**cached.get("times", {}), **times}
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    T0 = next(np.asarray(f["T_wc"]) for f in traj["frames"] if f["T_wc"] is not None)
    i0 = next(f["index"] for f in traj["frames"] if f["T_wc"] is not None)
    # the recon world is the first tracked camera: the truth expressed there
    T_wo_true_recon = T0 @ inv_T(np.asarray(gt["T_wc"][i0])) @ np.asarray(gt["objects"][0]["T_wo"])
    from gt_tools.config import LabelConfig

    if "auto" in redo or "picks" in redo:
        define_parts(root, gt)
    if "auto" in redo:
        t = time.perf_counter()
        auto = gt_tools.run_object(root, ref_path)
        times["object_auto_s"] = time.perf_counter() - t
        t = time.perf_counter()
        gt_tools.run_labels(root, LabelConfig(frame_stride=LABEL_STRIDE))
        times["labels_s"] = time.perf_counter() - t
        errs = label_errors(root, gt)
        vis = [e for e in errs if e["visible_px"] >= 50]
        rec["auto"] = {"object": pose_errors(np.asarray(auto["T_wo"]), T_wo_true_recon, "slider_drawer"),
                       "suspect": auto["suspect"], "reasons": auto["reasons"], "fitness": auto["fitness"],
                       "reseat": (auto["details"].get("reseat") or {}).get("kept"),
                       "table_gap_before_mm": None if not auto["details"].get("reseat") else
                       auto["details"]["reseat"]["table_gap_before_m"] * 1000,
                       "rot_med_deg": float(np.median([e["rot_err_deg"] for e in errs])),
                       "trans_med_mm": float(np.median([e["trans_err_m"] for e in errs]) * 1000),
                       "flagged_fract": float(np.mean([e["flagged"] for e in vis])) if vis else 1.0}
    if "picks" in redo:
        rng = np.random.default_rng(seed)
        picks = simulated_object_picks(mesh, T_wo_true_recon, rng)
        write_json_atomic(root / "picks_sim.json", picks)
        t = time.perf_counter()
        pk = gt_tools.run_object(root, ref_path, root / "picks_sim.json")
        times["object_picks_s"] = time.perf_counter() - t
        gt_tools.run_labels(root, LabelConfig(frame_stride=LABEL_STRIDE))
        errs_p = label_errors(root, gt)
        rec["picks"] = {"n_picks": len(picks["pairs"]), "suspect": pk["suspect"], "reasons": pk["reasons"],
                        "object": pose_errors(np.asarray(pk["T_wo"]), T_wo_true_recon, "slider_drawer"),
                        "rot_deg": [e["rot_err_deg"] for e in errs_p], "trans_mm": [e["trans_err_m"] * 1000 for e in errs_p],
                        "flagged_fract": float(np.mean([e["flagged"] for e in errs_p if e["visible_px"] >= 50] or [1.0]))}
        # --- residual vs deliberate error (from the picks pose) ---
        rec["perturb"] = perturbed_residuals(root, np.asarray(pk["T_wo"]), mesh.bounds.mean(0), rng)
    if "part_mesh" in redo:
        rec["part_mesh"] = part_mesh_errors(root, gt, np.random.default_rng([seed, 3]))
    rec["times"] = times
    return rec


def part_from_mesh(root: Path, part: dict, rng) -> dict | None:
    """``gt part --mesh --picks`` for one true part from its part mesh and simulated picks (hinged
    classes with their hinge clicked), the part file removed again so the labels' part set stays the
    truth's. Returns the part definition, None without a part mesh; raises the tool's refusal."""
    import trimesh

    import gt_tools

    pm_path = root / "reference" / "parts" / f"{part['name']}.ply"
    if not pm_path.is_file():
        return None
    pm = trimesh.load(pm_path, force="mesh", process=False)
    T_op, size = np.asarray(part["T_op"]), np.asarray(part["size_m"])
    write_json_atomic(root / "part_picks_sim.json", simulated_part_picks(pm, T_op, rng))
    hints = None
    if part["class"] in ("hinge_door", "hinge_lid"):  # a person clicks both ends of the hinge
        hints = {"hinge": transform_points(T_op, np.array([[-size[0] / 2, -size[1] / 2, 0],
                                                          [size[0] / 2, -size[1] / 2, 0]])).tolist()}
    name = f"{part['name']}__mesh"
    d = gt_tools.run_part(root, name, part["class"], mesh_path=pm_path, picks_path=root / "part_picks_sim.json",
                          hints=hints)
    (root / "gt" / "parts" / f"{name}.json").unlink()
    return d


def part_mesh_errors(root: Path, gt: dict, rng) -> list[dict]:
    """Part boxes from the part meshes (SVD from simulated picks + ICP, class rules) against the truth."""
    parts_res = []
    for p in gt["objects"][0]["parts"]:
        try:
            d = part_from_mesh(root, p, rng)
        except ToolkitError as e:  # recorded, not fatal: one part's refusal is a result too
            parts_res.append({"part": p["name"], "class": p["class"], "error": str(e)})
            continue
        if d is None:
            continue
        e = pose_errors(np.asarray(d["T_op"]), np.asarray(p["T_op"]), p["class"])
        parts_res.append({"part": p["name"], "class": p["class"], **e,
                          "size_err_mm": float(np.abs(np.asarray(d["size_m"]) - np.asarray(p["size_m"])).max() * 1000)})
    return parts_res


def _pct(x, q):
    return float(np.percentile(np.asarray(x, float), q)) if len(x) else float("nan")


def report(all_recs: list[dict], args) -> tuple[str, dict]:
    errors = [r for r in all_recs if "error" in r]
    recs = [r for r in all_recs if "error" not in r]
    lines = [f"Synthetic scans (`capture synth`, resolution scale {args.scale}, "
             f"{recs[0]['frames']} frames each), real `recon`, then `gt object` / `gt part` / `gt labels` "
             f"(labels of every {LABEL_STRIDE}rd frame; the perturbation runs every {PERTURB_STRIDE}th). "
             "Label errors: every (part, tracked frame) against inv(T_wc) T_wo T_op of the truth, "
             "symmetry-aware rotation error (CONVENTIONS.md). Parts from the GAPartNet annotation.\n"]
    rot = [r for x in recs for r in x["picks"]["rot_deg"]]
    tr = [t for x in recs for t in x["picks"]["trans_mm"]]
    lines += ["### With picks (4-6 simulated clicks, 3 mm error each)\n",
              "| | median | 95th percentile | target (median / p95) |", "|---|---|---|---|",
              f"| rotation (deg) | {np.median(rot):.3f} | {_pct(rot, 95):.3f} | 0.5 / 1.5 |",
              f"| translation (mm) | {np.median(tr):.2f} | {_pct(tr, 95):.2f} | 2 / 5 |", "",
              "The label error adds the reconstruction's trajectory error to the object registration's. The "
              "registration alone (`T_wo` in the recon world against the truth expressed there, per session):\n",
              "| | median | max |", "|---|---|---|",
              f"| picks: T_wo rotation (deg) | {np.median([x['picks']['object']['rot_err_deg'] for x in recs]):.3f} | "
              f"{max(x['picks']['object']['rot_err_deg'] for x in recs):.3f} |",
              f"| picks: T_wo translation (mm) | {np.median([x['picks']['object']['trans_err_m'] for x in recs]) * 1000:.2f} | "
              f"{max(x['picks']['object']['trans_err_m'] for x in recs) * 1000:.2f} |",
              f"| automatic: T_wo rotation (deg) | {np.median([x['auto']['object']['rot_err_deg'] for x in recs]):.3f} | "
              f"{max(x['auto']['object']['rot_err_deg'] for x in recs):.3f} |",
              f"| automatic: T_wo translation (mm) | {np.median([x['auto']['object']['trans_err_m'] for x in recs]) * 1000:.2f} | "
              f"{max(x['auto']['object']['trans_err_m'] for x in recs) * 1000:.2f} |", ""]
    lines += ["### Per session\n",
              "| scene | seed | auto: median rot (deg) / trans (mm) | auto success | flagged by the tool | picks: median rot / trans | picks p95 rot / trans |",
              "|---|---|---|---|---|---|---|"]
    n_ok = n_fail_flagged = n_fail = n_false_flag = n_reseat = 0
    for x in recs:
        a = x["auto"]
        ok = a["rot_med_deg"] <= 2.0 and a["trans_med_mm"] <= 5.0
        flagged = a["suspect"] or a["flagged_fract"] >= 0.5
        n_ok += ok
        n_fail += not ok
        n_fail_flagged += (not ok) and flagged
        n_false_flag += ok and flagged
        n_reseat += bool(a.get("reseat"))
        pr, pt = x["picks"]["rot_deg"], x["picks"]["trans_mm"]
        flag_txt = ("suspect: " + "; ".join(a["reasons"])) if a["suspect"] else f"{a['flagged_fract']:.0%} of label frames flagged"
        if a.get("table_gap_before_mm") is not None:
            flag_txt += (f" (first pose {a['table_gap_before_mm']:.0f} mm above the table: "
                         + ("re-seated on it)" if a.get("reseat") else "re-seating did not settle)"))
        lines.append(f"| {x['scene']} | {x['seed']} | {a['rot_med_deg']:.2f} / {a['trans_med_mm']:.1f} | "
                     f"{'yes' if ok else 'NO'} | {flag_txt} | {np.median(pr):.2f} / {np.median(pt):.1f} | "
                     f"{_pct(pr, 95):.2f} / {_pct(pt, 95):.1f} |")
    for r in errors:
        lines.append(f"| {r['scene']} | {r['seed']} | refused: {r['error']} | NO | yes (error) | | |")
    n_fail += len(errors)
    n_fail_flagged += len(errors)
    lines += ["", f"Automatic registration: success on {n_ok}/{len(all_recs)} sessions "
              f"({n_ok / len(all_recs):.0%}); failures flagged by the tool: {n_fail_flagged}/{n_fail}; "
              f"successes flagged (false flags): {n_false_flag}/{n_ok}; poses re-seated on the table "
              f"(off-table check): {n_reseat}.", ""]
    keys = list(recs[0]["perturb"])
    lines += ["### Depth residual against a deliberate error of T_wo (from the picks pose)\n",
              "Median over sessions of the per-session median `depth_residual_mm` (visible part frames), "
              "and the fraction of those frames the tool flags (threshold 4 mm).\n",
              "| error | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|",
              "| residual (mm) | " + " | ".join(f"{np.median([x['perturb'][k]['median_residual_mm'] for x in recs]):.2f}" for k in keys) + " |",
              "| flagged | " + " | ".join(f"{np.mean([x['perturb'][k]['flagged_fract'] for x in recs]):.0%}" for k in keys) + " |", ""]
    pm = [p for x in recs for p in x["part_mesh"] if "error" not in p]
    refused = [p for x in recs for p in x["part_mesh"] if "error" in p]
    if pm:
        lines += ["### Part boxes from a part mesh (`gt part --mesh --picks`, 2 mm pick error) against the truth\n",
                  "| class | parts | median rot (deg) | max rot (deg) | median trans (mm) | max size error (mm) |",
                  "|---|---|---|---|---|---|"]
        for c in sorted({p["class"] for p in pm}):
            q = [p for p in pm if p["class"] == c]
            lines.append(f"| {c} | {len(q)} | {np.median([p['rot_err_deg'] for p in q]):.3f} | "
                         f"{max(p['rot_err_deg'] for p in q):.3f} | {np.median([p['trans_err_m'] for p in q]) * 1000:.2f} | "
                         f"{max(p['size_err_mm'] for p in q):.2f} |")
        if refused:
            lines.append(f"\nRefused ({len(refused)}): " + "; ".join(f"{p['part']}: {p['error']}" for p in refused))
        lines.append("")
    tk = ["object_auto_s", "object_picks_s", "labels_s", "synth_s", "recon_s"]
    lines += [f"### Time per session (seconds, this machine, shared with other jobs; labels: every {LABEL_STRIDE}rd frame)\n",
              "| " + " | ".join(tk) + " |", "|---" * len(tk) + "|",
              "| " + " | ".join(f"{np.median([x['times'][k] for x in recs if k in x['times']]):.1f}"
                                if any(k in x["times"] for x in recs) else "cached" for k in tk) + " |", "",
              f"Peak memory {peak_rss_mb():.0f} MB."]
    data = {"sessions": all_recs, "success": n_ok, "n": len(all_recs), "failures_flagged": n_fail_flagged, "failures": n_fail,
            "false_flags": n_false_flag, "reseated": n_reseat,
            "picks_rot_median_deg": float(np.median(rot)), "picks_rot_p95_deg": _pct(rot, 95),
            "picks_trans_median_mm": float(np.median(tr)), "picks_trans_p95_mm": _pct(tr, 95)}
    return "\n".join(lines), data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one seed per scene")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per scene (full run)")
    ap.add_argument("--frames", type=int, default=None, help="frames per scan (default: synth's 120)")
    ap.add_argument("--scale", type=float, default=0.5, help="synth resolution scale")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--work", type=Path, default=Path("/tmp/gt_bench"), help="sessions are kept here and reused")
    ap.add_argument("--seed-list", default=None, help="comma-separated seeds (overrides --quick/--seeds)")
    ap.add_argument("--prepare", action="store_true", help="only capture + recon the sessions (for a later run)")
    ap.add_argument("--rerun-recon", action="store_true",
                    help="keep the captured scans in --work but run recon on them again (after a recon change); "
                         "then every section is measured anew (not with --reuse)")
    ap.add_argument("--reuse", action="store_true",
                    help="take each session's record from its earlier run (WORK/SCENE_SEED/bench_gt_record.json) "
                         "instead of measuring it; with --redo only the named sections are measured again")
    ap.add_argument("--redo", default=None,
                    help=f"with --reuse: comma-separated sections to measure again on the kept sessions "
                         f"({', '.join(SECTIONS)}; picks includes the perturbation runs), e.g. auto,part_mesh")
    ap.add_argument("--out-json", type=Path, default=None,
                    help="write the sessions' records here instead of benchmarks/results (for --merge)")
    ap.add_argument("--merge", nargs="+", type=Path, default=None,
                    help="report on the sessions of earlier runs' results JSON files (runs split across processes)")
    args = ap.parse_args()
    if args.merge:
        recs = [r for f in args.merge for r in json.loads(f.read_text())["sessions"]]
        md, data = report(recs, args)
        print(md)
        write_result("gt", "Ground truth: labels against the truth (gt object / part / labels)", md, data)
        return
    seeds = SEEDS[:1] if args.quick else SEEDS[:args.seeds]
    if args.seed_list:
        seeds = tuple(int(x) for x in args.seed_list.split(","))
    redo = SECTIONS if args.redo is None else tuple(x for x in args.redo.split(",") if x)
    if set(redo) - set(SECTIONS) or (args.redo is not None and not args.reuse):
        ap.error(f"--redo needs --reuse and takes sections of {SECTIONS}")
    if args.rerun_recon and args.reuse:
        ap.error("--rerun-recon changes the sessions: their earlier records cannot be reused")
    if args.prepare:
        for seed in seeds:
            for scene in args.scenes.split(","):
                prepare_session(scene, seed, args.work, args.frames, args.scale, args.rerun_recon)
        return
    recs = []
    for seed in seeds:
        for scene in args.scenes.split(","):
            t = time.perf_counter()
            cache = args.work / f"{scene}_{seed}" / "bench_gt_record.json"
            cached = json.loads(cache.read_text()) if args.reuse and cache.is_file() else None
            if cached is not None and (args.redo is None or "error" in cached):
                recs.append(cached)
            else:
                try:
                    recs.append(run_session(scene, seed, args.work, args.frames, args.scale,
                                            redo if cached is not None else SECTIONS, cached, args.rerun_recon))
                except ToolkitError as e:  # the tool refused the session: reported as such
                    recs.append({"scene": scene, "seed": seed, "error": str(e)})
                    print(f"{scene} {seed}: error: {e}", flush=True)
                    continue
                write_json_atomic(cache, recs[-1])
            print(f"{scene} {seed}: auto {recs[-1]['auto']['rot_med_deg']:.2f} deg {recs[-1]['auto']['trans_med_mm']:.1f} mm, "
                  f"picks {np.median(recs[-1]['picks']['rot_deg']):.2f} deg {np.median(recs[-1]['picks']['trans_mm']):.1f} mm "
                  f"({time.perf_counter() - t:.0f} s)", flush=True)
    if args.out_json:
        write_json_atomic(args.out_json, {"sessions": recs})
        return
    md, data = report(recs, args)
    print(md)
    write_result("gt", "Ground truth: labels against the truth (gt object / part / labels)", md, data)


if __name__ == "__main__":
    main()
