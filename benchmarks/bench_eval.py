"""Evaluation benchmark: the scorer's check, the model on pipeline labels vs true poses, demo time.

    .venv/bin/python benchmarks/bench_eval.py            # 5 scenes x seeds 0,1 x 60 frames, half resolution, + demo
    .venv/bin/python benchmarks/bench_eval.py --quick    # seed 0 only
    .venv/bin/python benchmarks/bench_eval.py --frames 120 --scale 1   # full-size scans (hours on 2 cores)
    .venv/bin/python benchmarks/bench_eval.py --prepare --work runs/bench_eval_dev --seeds 2,3,4 --scenes drawer_cabinet,storage_box
    .venv/bin/python benchmarks/bench_eval.py --mount-grid --work runs/bench_eval_dev --seeds 2,3,4 --scenes drawer_cabinet,storage_box
                     # how the handle mount rule's settings were chosen: on dev scans, not the benchmark's

Sessions are kept under runs/bench_eval/ (gitignored); a re-run skips the stages that are current
(`--fresh` deletes them first). The demo is always timed from scratch in its own folder.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, peak_rss_mb, write_result  # noqa: E402

from core.errors import ToolkitError  # noqa: E402
from core.pose_errors import THRESHOLD_KEYS  # noqa: E402
from core.se3 import make_T, rot_axis_angle  # noqa: E402
from core import formats  # noqa: E402

SCENES = ("drawer_cabinet", "storage_box", "laptop", "bucket", "button_panel")
# (deg, m) applied exactly to every label, each clear of the thresholds (a value on a threshold would
# test float rounding), with the accuracies that must come out at 5deg2cm, 5deg5cm, 10deg5cm, 10deg10cm
NOISE = (((0.0, 0.0), (1, 1, 1, 1)), ((3.0, 0.015), (1, 1, 1, 1)), ((4.0, 0.03), (0, 1, 1, 1)),
         ((8.0, 0.04), (0, 0, 1, 1)), ((8.0, 0.07), (0, 0, 0, 1)), ((15.0, 0.12), (0, 0, 0, 0)))


def scorer_check(labels: dict, rng) -> list[dict]:
    """Score the labels themselves, then the labels turned by exactly ``deg`` about an axis
    perpendicular to the part's z axis (so the error is ``deg`` for every symmetry type) and moved
    by exactly ``m`` in a random direction."""
    from eval.scoring import score_frames, summarize_scores, visible_frames

    out = []
    for (deg, m), expected in NOISE:
        preds = {}
        for name, lab in labels.items():
            per = {}
            for f in visible_frames(lab):
                phi = rng.uniform(0, 2 * np.pi)
                d = rng.normal(size=3)
                T = np.asarray(f["T_cp"], float) @ make_T(rot_axis_angle([np.cos(phi), np.sin(phi), 0.0], np.radians(deg))) \
                    if deg else np.asarray(f["T_cp"], float).copy()
                T[:3, 3] += m * d / np.linalg.norm(d)
                per[int(f["index"])] = T
            preds[name] = per
        rows, missing = score_frames(labels, preds)
        s = summarize_scores(rows, missing)
        r = np.array([x["rot_err_deg"] for x in rows])
        t = np.array([x["trans_err_m"] for x in rows])
        out.append({"deg": deg, "m": m, "n": len(rows), "classes": sorted({x["class"] for x in rows}),
                    "expected": dict(zip(THRESHOLD_KEYS, map(float, expected))), "rot_err_min_deg": float(r.min()), "rot_err_max_deg": float(r.max()),
                    "trans_err_min_m": float(t.min()), "trans_err_max_m": float(t.max()),
                    **{k: s["overall"][k] for k in THRESHOLD_KEYS}})
    return out


def pooled(results: list[dict], key: str) -> dict:
    """Per-class summary of the frames of every session pooled (scores vs labels or vs truth)."""
    from eval.scoring import summarize_scores

    rows, missing = [], []
    for r in results:
        src = r["scores"] if key == "labels" else r["scores_vs_truth"]
        if src is None:
            continue
        rows += [{**x, "part": f"{r['tag']}/{x['part']}"} for x in src["frames"]]
        miss = src["missing"] if "missing" in src else []
        missing += [{**x, "part": f"{r['tag']}/{x['part']}"} for x in miss]
    return summarize_scores(rows, missing)


def _deg(v) -> str:
    return "" if v is None else f"{v:.2f}"


FRONT_VIEW_DEG = 65.0  # the first training stages' view range (safag/data.py)


def view_angle_split(results: list[dict], labels: dict) -> dict:
    """Per class: the median view angle of the scored part-frames (between the label's outward axis,
    safag.data.outward_axis, and the direction to the camera) and the mean rotation error vs labels
    of the frames within FRONT_VIEW_DEG and beyond it. ``labels``: {"TAG/PART": labels file}."""
    from safag.data import outward_axis

    T = {(name, int(f["index"])): np.asarray(f["T_cp"], float) for name, lab in labels.items() for f in lab["frames"]}
    per: dict = {}
    for r in results:
        for x in r["scores"]["frames"]:
            G = T[f"{r['tag']}/{x['part']}", x["index"]]
            cos = G[:3, outward_axis(x["class"])] @ -G[:3, 3] / np.linalg.norm(G[:3, 3])
            per.setdefault(x["class"], []).append((np.degrees(np.arccos(np.clip(cos, -1, 1))), x["rot_err_deg"]))
    out = {}
    for cls, v in per.items():
        ang, err = np.array(v).T
        front = ang <= FRONT_VIEW_DEG
        out[cls] = {"median_view_deg": float(np.median(ang)), "n_front": int(front.sum()), "n_oblique": int((~front).sum()),
                    "rot_err_front_deg": float(err[front].mean()) if front.any() else None,
                    "rot_err_oblique_deg": float(err[~front].mean()) if (~front).any() else None}
    return out


def methods_side_by_side(results: list[dict]) -> dict:
    """{method: the mean over classes pooled over the sessions, + "n" part-frames}, in eval's order."""
    from eval.scoring import summarize_scores

    names = list(results[0].get("methods", {})) if results else []
    out = {}
    for n in names:
        rows = [{**x, "part": f"{r['tag']}/{x['part']}"} for r in results for x in r["methods"][n]["frames"]]
        miss = [{**x, "part": f"{r['tag']}/{x['part']}"} for r in results for x in r["methods"][n]["missing"]]
        s = summarize_scores(rows, miss)
        out[n] = {**s["mean_over_classes"], "n": s["overall"].get("n", 0)}
    return out


def scene_rules_effect(results: list[dict]) -> dict | None:
    """The classes the refiner's scene rules touch, scored with and without them, over the sessions
    where one acted; and how often each decided."""
    from core.gapart import CLASSES
    from eval.scoring import summarize_scores

    runs = [r for r in results if r.get("no_scene_rules")]
    if not runs:
        return None
    classes = [c.name for c in CLASSES if set(c.refine) & set(SCENE_RULES)]

    def tagged(r, rows):
        return [{**x, "part": f"{r['tag']}/{x['part']}"} for x in rows if x["class"] in classes]

    out = {}
    for name, key in (("with", "scores"), ("without", "no_scene_rules")):
        s = summarize_scores([x for r in runs for x in tagged(r, r[key]["frames"])],
                             [x for r in runs for x in tagged(r, r[key]["missing"])])
        out[name] = {c: v for c, v in s["per_class"].items() if v.get("n")}
    records = [d for r in runs for d in r["no_scene_rules"]["records"]]
    door = [d for d in records if d["side"] == "handle"]
    mount = [d for d in records if d["front_axis"] == "mount"]
    out.update(sessions=[r["tag"] for r in runs], door_decided=len(door), door_turned=sum(d["turned"] for d in door),
               handles_on_front=sum(d["class"] != "slider_drawer" for d in mount), drawers_set=sum(d["class"] == "slider_drawer" for d in mount),
               n_doors=out["without"].get("hinge_door", {}).get("n", 0))
    return out


MOUNT_GRID = {"mount_radius_m": (0.05, 0.07, 0.08, 0.10, 0.12), "mount_min_points": (20, 40)}  # < 20: too few for a plane


def mount_grid(sessions: list[Path]) -> tuple[str, dict]:
    """The shipped refiner (safag/refine) over MOUNT_GRID on ``sessions``, and with the mount rules
    ("mounted", "handle_front") off: the mean of the rotation errors of the classes they set, each
    class once."""
    from dataclasses import replace

    import eval as evaluation
    from core.formats import Session
    from core.gapart import CLASSES
    from eval.scoring import score_frames
    from safag.predictor import load_predictor, network_predictions, refine_predictions
    from safag.refine.config import rules_override

    classes = [c.name for c in CLASSES if set(c.refine) & {"mounted", "handle_front"}]
    cfg = evaluation.EvalConfig()
    model = load_predictor()
    runs = []
    for d in sessions:
        print(f"[bench_eval] mount grid: the model on {d.name}", flush=True)
        s = Session.load(d)
        labels = formats.load_labels(s)
        items, _ = evaluation.oracle_segmentation(s, labels, cfg)
        runs.append((labels, items, network_predictions(model, items, cfg.batch_size)))

    def score(refine_cfg):
        err: dict = {c: [] for c in classes}
        for labels, items, preds in runs:
            for r in score_frames(labels, refine_predictions(items, preds, refine_cfg, model.hinge_probe)[0])[0]:
                if r["class"] in classes:
                    err[r["class"]].append(r["rot_err_deg"])
        per = {c: float(np.mean(v)) for c, v in err.items() if v}
        return {**per, "mean": float(np.mean(list(per.values())))}

    base = model.refine_cfg
    off = {c: r - {"mounted", "handle_front"} for c, r in base.rule_table().items()}
    rows = [{"rule": "off", **score(replace(base, rules=rules_override(off)))}]
    for rad in MOUNT_GRID["mount_radius_m"]:
        for mp in MOUNT_GRID["mount_min_points"]:
            rows.append({"mount_radius_m": rad, "mount_min_points": mp,
                         **score(replace(base, mount_radius_m=rad, mount_min_points=mp))})
    best = min(rows[1:], key=lambda r: r["mean"])
    md = [f"The refiner's mount rules (safag/refine, \"mounted\" and \"handle_front\") on {len(sessions)} dev scans "
          f"({', '.join(d.name for d in sessions)}; not the benchmark's seeds): the mean rotation error vs labels of each "
          "class they set (deg; the shipped refiner, everything else as bundled), by the radius of the host points "
          f"around the handle and the fewest of them. Lowest mean: radius {best['mount_radius_m']:g} m, "
          f"{best['mount_min_points']} points; the bundled settings: {base.mount_radius_m:g} m, {base.mount_min_points}.", "",
          "| radius (m) | min points | " + " | ".join(classes) + " | mean |", "|---" * (len(classes) + 3) + "|"]
    for r in rows:
        head = "| off | |" if "rule" in r else f"| {r['mount_radius_m']:g} | {r['mount_min_points']} |"
        mark = " **lowest**" if r is best else ""
        md.append(head + " " + " | ".join(f"{r.get(c, float('nan')):.2f}" for c in classes) + f" | {r['mean']:.2f}{mark} |")
    return "\n".join(md), {"sessions": [d.name for d in sessions], "rows": rows, "lowest": best}


SCENE_RULES = ("mounted", "handle_front", "handle_side")


def without_scene_rules(session_dir: Path, scores: dict) -> dict:
    """The session's network poses (eval/predictions_network.json) refined by the shipped refiner
    with the scene rules left out of every class: {"frames", "missing"} vs the labels."""
    from dataclasses import replace

    import eval as evaluation
    from core.formats import Session
    from eval.scoring import score_frames
    from safag.predictor import load_predictor, refine_predictions
    from safag.refine.config import rules_override

    s = Session.load(session_dir)
    labels = formats.load_labels(s)
    items, _ = evaluation.oracle_segmentation(s, labels, evaluation.EvalConfig(**scores["config"]))
    net = formats.read_predictions(session_dir / "eval" / "predictions_network.json")[1]
    model = load_predictor()
    table = {c: r - set(SCENE_RULES) for c, r in model.refine_cfg.rule_table().items()}
    refined, _ = refine_predictions(items, net, replace(model.refine_cfg, rules=rules_override(table)), model.hinge_probe)
    rows, missing = score_frames(labels, refined)
    return {"frames": rows, "missing": missing}


def one_session(work: Path, scene: str, seed: int, frames: int, scale: float, checkpoint=None) -> dict:
    from pipeline.demo import run_demo
    from eval.scoring import score_frames
    from eval.truth import truth_labels

    tag = f"{scene}-s{seed}-f{frames}-x{scale:g}"
    t0 = time.perf_counter()
    try:
        res = run_demo(work / tag, scene=scene, frames=frames, seed=seed, scale=scale, checkpoint=checkpoint)
    except ToolkitError as e:
        return {"tag": tag, "scene": scene, "seed": seed, "error": str(e), "time_s": time.perf_counter() - t0}
    vt = res["scores_vs_truth"]
    if vt is not None:  # the same misses (skipped frames) as against the labels
        from core.formats import Session

        s = Session.load(work / tag)
        tl = truth_labels(s, formats.load_labels(s))
        preds = formats.read_predictions(work / tag / "eval" / "predictions.json")[1]
        vt["missing"] = score_frames(tl, preds)[1]
    no_rules = None
    records = (res["scores"].get("refiner") or {}).get("records", [])
    if any(r["front_axis"] == "mount" or r["side"] == "handle" for r in records):  # a scene rule acted: the refiner without
        no_rules = {**without_scene_rules(work / tag, res["scores"]), "records": records}
    methods = {m["name"]: {"frames": m["frames"], "missing": m["missing"]} for m in res["scores"]["methods"]}
    return {"no_scene_rules": no_rules, "methods": methods, "tag": tag, "scene": scene, "seed": seed, "time_s": time.perf_counter() - t0,
            "stages": [{k: v for k, v in st.items() if k != "result"} for st in res["stages"]],
            "label_errors": {k: v for k, v in (res["label_errors"] or {}).items() if k != "frames"},
            "scores": {"frames": res["scores"]["frames"], "missing": res["scores"]["missing"],
                       "summary": res["scores"]["summary"]},
            "scores_vs_truth": vt}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="seed 0 only")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--seeds", default=None, help="comma-separated (default 0,1; --quick 0)")
    ap.add_argument("--frames", type=int, default=60, help="frames per scan")
    ap.add_argument("--scale", type=float, default=0.5, help="synthetic camera resolution (1: the L515's full size)")
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "bench_eval")
    ap.add_argument("--fresh", action="store_true", help="delete the kept sessions first")
    ap.add_argument("--no-demo", action="store_true", help="skip timing the demo")
    ap.add_argument("--checkpoint", type=Path, default=None, help="a SAFAG checkpoint (default: the bundled one)")
    ap.add_argument("--prepare", action="store_true", help="only bring the sessions up to their labels (no model), then stop")
    ap.add_argument("--mount-grid", action="store_true", help="how the handle mount rule's settings were chosen (on prepared sessions)")
    a = ap.parse_args()
    seeds = [int(s) for s in (a.seeds or ("0" if a.quick else "0,1")).split(",")]
    frames, scale = a.frames, a.scale
    if a.fresh and a.work.exists():
        shutil.rmtree(a.work)
    t_all = time.perf_counter()

    if a.prepare:
        from pipeline.demo import run_demo

        for seed in seeds:  # every scene once first
            for scene in a.scenes.split(","):
                tag = f"{scene}-s{seed}-f{frames}-x{scale:g}"
                print(f"[bench_eval] preparing {tag}", flush=True)
                try:
                    run_demo(a.work / tag, scene=scene, frames=frames, seed=seed, scale=scale, skip_eval=True)
                except ToolkitError as e:
                    print(f"[bench_eval] {tag} failed: {e}", flush=True)
        return

    if a.mount_grid:
        dirs = [a.work / f"{sc}-s{seed}-f{frames}-x{scale:g}" for seed in seeds for sc in a.scenes.split(",")]
        missing = [str(d) for d in dirs if not (d / "gt" / "labels").is_dir()]
        if missing:
            sys.exit(f"bench_eval --mount-grid: no labels in {', '.join(missing)}; run the same command with --prepare first")
        md, data = mount_grid(dirs)
        print(write_result("eval_mount", "Evaluation: how the handle mount rule's settings were chosen", md, data))
        return

    results = []
    for seed in seeds:
        for scene in a.scenes.split(","):
            print(f"[bench_eval] {scene} seed {seed} ({frames} frames, scale {scale:g})", flush=True)
            try:
                results.append(one_session(a.work, scene, seed, frames, scale, a.checkpoint))
            except Exception:  # a crash in one session is reported, not hidden, and the rest still run
                results.append({"tag": f"{scene}-s{seed}", "scene": scene, "seed": seed, "error": traceback.format_exc(limit=3)})
    ok = [r for r in results if "error" not in r]

    check, all_labels = [], {}
    if ok:
        from core.formats import Session

        all_labels = {f"{r['tag']}/{n}": lab for r in ok
                      for n, lab in formats.load_labels(Session.load(a.work / r["tag"])).items()}
        check = scorer_check(all_labels, np.random.default_rng(0))

    demo = None
    if not a.no_demo:
        from pipeline.demo import run_demo

        d = a.work / "demo_timing"
        if d.exists():
            shutil.rmtree(d)
        t0 = time.perf_counter()
        try:
            r = run_demo(d, checkpoint=a.checkpoint)
            demo = {"total_s": time.perf_counter() - t0, "stages": [{k: v for k, v in s.items() if k != "result"} for s in r["stages"]]}
        except ToolkitError as e:
            demo = {"error": str(e), "total_s": time.perf_counter() - t0}

    md = [f"{'SAFAG checkpoint ' + str(a.checkpoint) if a.checkpoint else 'Bundled SAFAG checkpoint'}; synthetic scans ({frames} frames at {scale:g}x the L515's resolution, seeds {seeds}) "
          "of every scene type, each "
          "through the whole pipeline (recon, gt object from the reference mesh, gt parts from the scan's GAPartNet "
          "annotation, gt labels, eval). The same predictions are scored against the pipeline's labels and against "
          "the true poses of the same frames: the difference is what the labelling pipeline costs the evaluation.", ""]
    lab, tru = pooled(ok, "labels"), pooled(ok, "truth")
    md += ["| class | part-frames | Re vs labels (deg) | Re vs truth (deg) | Te vs labels (cm) | Te vs truth (cm) | "
           "10deg10cm vs labels | 10deg10cm vs truth | 5deg5cm vs labels | 5deg5cm vs truth |", "|---" * 10 + "|"]
    for cls, s in lab["per_class"].items():
        t = tru["per_class"].get(cls, {})
        if not s.get("n"):
            continue
        md.append(f"| {cls} | {s['n']} | {s['rot_err_deg']:.2f} | {t.get('rot_err_deg', float('nan')):.2f} | "
                  f"{s['trans_err_cm']:.2f} | {t.get('trans_err_cm', float('nan')):.2f} | {100 * s['acc_10deg10cm']:.1f}% | "
                  f"{100 * t.get('acc_10deg10cm', float('nan')):.1f}% | {100 * s['acc_5deg5cm']:.1f}% | {100 * t.get('acc_5deg5cm', float('nan')):.1f}% |")
    for name, s, t in (("mean over classes", lab["mean_over_classes"], tru["mean_over_classes"]),):
        if s.get("n_classes"):
            md.append(f"| **{name}** | | {s['rot_err_deg']:.2f} | {t['rot_err_deg']:.2f} | {s['trans_err_cm']:.2f} | "
                      f"{t['trans_err_cm']:.2f} | {100 * s['acc_10deg10cm']:.1f}% | {100 * t['acc_10deg10cm']:.1f}% | "
                      f"{100 * s['acc_5deg5cm']:.1f}% | {100 * t['acc_5deg5cm']:.1f}% |")
    views = view_angle_split(ok, all_labels)
    md += ["", f"By view angle (between the label's outward axis, z or a drawer's x, and the direction to the camera): "
           f"the model's mean rotation error vs labels for the part-frames within {FRONT_VIEW_DEG:g} deg (the first "
           "training stages' range) and beyond it.", "",
           "| class | median view angle (deg) | part-frames within / beyond | Re within (deg) | Re beyond (deg) |",
           "|---|---|---|---|---|"]
    md += [f"| {c} | {v['median_view_deg']:.0f} | {v['n_front']} / {v['n_oblique']} | {_deg(v['rot_err_front_deg'])} | "
           f"{_deg(v['rot_err_oblique_deg'])} |" for c, v in views.items()]
    methods = methods_side_by_side(ok)
    if methods:
        md += ["", "Every method eval scores, side by side (one run, the same labels and oracle segmentation; pooled over "
               "the sessions, vs labels; mean over classes):", "",
               "| method | part-frames | Re (deg) | Te (cm) | 5deg5cm | 10deg10cm |", "|---|---|---|---|---|---|"]
        md += [f"| {n} | {v['n']} | {v['rot_err_deg']:.2f} | {v['trans_err_cm']:.2f} | {100 * v['acc_5deg5cm']:.1f}% | "
               f"{100 * v['acc_10deg10cm']:.1f}% |" for n, v in methods.items()]
    rule = scene_rules_effect(ok)
    if rule:
        md += ["", "The refiner's scene rules (docs/model.md), over the sessions where one acted "
               f"({', '.join(rule['sessions'])}): {rule['handles_on_front']} handle part-frames were found on their "
               f"host's front (the handle mount rule), which also set {rule['drawers_set']} drawer part-frames; the door "
               f"handle rule set the hinge side in {rule['door_decided']} of {rule['n_doors']} door part-frames and "
               f"turned {rule['door_turned']}. The classes they touch, vs labels, without and with the rules:", "",
               "| class | part-frames | Re without (deg) | Re with (deg) | median without / with (deg) | 10deg10cm without / with |",
               "|---|---|---|---|---|---|"]
        for c, wo in rule["without"].items():
            w = rule["with"][c]
            md.append(f"| {c} | {wo['n']} | {wo['rot_err_deg']:.2f} | {w['rot_err_deg']:.2f} | "
                      f"{wo['rot_err_median_deg']:.1f} / {w['rot_err_median_deg']:.1f} | "
                      f"{100 * wo['acc_10deg10cm']:.1f}% / {100 * w['acc_10deg10cm']:.1f}% |")
    md += ["", "Labels against the truth, per session (median rotation / translation error over visible frames):", "",
           "| session | parts | label rot median (deg) | label trans median (mm) | flagged part-frames | stages run now (s) |",
           "|---|---|---|---|---|---|"]
    for r in results:
        if "error" in r:
            md.append(f"| {r['tag']} | failed: {r['error'].splitlines()[-1][:160]} | | | | {r.get('time_s', 0):.0f} |")
            continue
        o = r["label_errors"].get("overall", {})
        md.append(f"| {r['tag']} | {len(r['label_errors'].get('per_part', {}))} | {o.get('rot_err_median_deg', float('nan')):.2f} | "
                  f"{10 * o.get('trans_err_median_cm', float('nan')):.1f} | {r['scores']['summary']['overall'].get('n_flagged', 0)} | {r['time_s']:.0f} |")
    if check:
        md += ["", f"Scorer check on the labels of every session above ({', '.join(check[0]['classes'])}): the labels "
               "scored as predictions, then turned by exactly the angle (about an axis perpendicular to the part's z, "
               "so every symmetry type sees the full angle) and moved by exactly the distance. Accuracies as measured "
               "(expected in brackets):", "",
               "| applied | part-frames | rot err min..max (deg) | trans err min..max (mm) | 5deg2cm | 5deg5cm | 10deg5cm | 10deg10cm |",
               "|---|---|---|---|---|---|---|---|"]
        for c in check:
            md.append(f"| {c['deg']:g} deg, {100 * c['m']:g} cm | {c['n']} | {c['rot_err_min_deg']:.4f}..{c['rot_err_max_deg']:.4f} | "
                      f"{1000 * c['trans_err_min_m']:.4f}..{1000 * c['trans_err_max_m']:.4f} | "
                      + " | ".join(f"{100 * c[k]:.0f}% ({100 * c['expected'][k]:.0f}%)" for k in THRESHOLD_KEYS) + " |")
    if demo:
        from pipeline.demo import DEFAULT_SCALE

        md += ["", f"`python cli.py demo` from scratch (drawer_cabinet, 120 frames at {DEFAULT_SCALE:g}x the L515's "
               "resolution, the demo's defaults; under 5 minutes is the target):", ""]
        if "error" in demo:
            md.append(f"failed after {demo['total_s']:.0f} s: {demo['error']}")
        else:
            md += ["| stage | time (s) |", "|---|---|"] + [f"| {s['name']} | {s['time_s']:.1f} |" for s in demo["stages"]]
            md.append(f"| **total** | **{demo['total_s']:.1f}** |")
    md += ["", f"Benchmark run time {time.perf_counter() - t_all:.0f} s, peak memory {peak_rss_mb():.0f} MB."]
    data = {"frames": frames, "scale": scale, "seeds": seeds, "scene_rules": rule, "by_view_angle": views,
            "sessions": [{k: v for k, v in r.items() if k not in ("scores", "scores_vs_truth", "no_scene_rules", "methods")}
                                                          for r in results],
            "pooled_vs_labels": {k: v for k, v in lab.items() if k != "per_part"},
            "pooled_vs_truth": {k: v for k, v in tru.items() if k != "per_part"}, "scorer_check": check, "demo": demo}
    print(write_result("eval", "Evaluation: bundled model on pipeline labels vs true poses; scorer check; demo time",
                       "\n".join(md), data))


if __name__ == "__main__":
    main()
