"""Calibration of the labels' uncertainty (docs/uncertainty.md) against the synthetic truth.

For every session (capture synth -> recon -> gt object with and without picks -> gt labels) and
every labelled (part, frame) with the part visible, this records the label's true error vector
(core.uncertainty.pose_error of the label against inv(T_wc) T_wo T_op of the truth) and the three
links' raw covariances carried into the label (T_wc from recon's pose check, T_wo from the object
registration, T_op from the part definition) and the error the frame's own depth measures
(gt_tools.labels.depth_fit, carried to the label; its outer product plus its own covariance is a
fourth share). Part boxes fitted from part meshes give T_op's own
errors and covariances.

The calibrated model's parameters (LabelConfig.uncertainty_scales / _floor / _inflation /
_depth_scale, docs/
uncertainty.md) are fitted on the calibration seeds only (shape by maximum likelihood, inflation
split-conformal at 95 %); the coverage table (share of labels whose true error lies inside the
predicted 68 % / 95 % ellipsoids, per class and overall) and the calibration curve are reported on
the other seeds, with and without picks.

    .venv/bin/python benchmarks/bench_uncertainty.py                  # fit on 7404,7505,7606; report on 7101,7202,7909
    .venv/bin/python benchmarks/bench_uncertainty.py --reuse          # from the kept per-session records

Sessions are kept in --work (bench_gt's layout, shared with it) and reused.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.stats import chi2

from benchmarks.bench_gt import SCENES, define_parts, part_from_mesh, prepare_session, simulated_object_picks
from benchmarks.common import peak_rss_mb, write_result
from core import uncertainty as U
from core.errors import ToolkitError
from core.io import write_json_atomic
from core.se3 import inv_T

CALIB_SEEDS = (7404, 7505, 7606)  # the model is fitted here ...
REPORT_SEEDS = (7101, 7202, 7909)  # ... and the coverage is reported here
FRESH_SEEDS = (7909,)  # added with the depth term: no fit or design choice saw it before its one report
LABEL_STRIDE = 3
MIN_VISIBLE_PX = 50
QUANTILES = (0.1, 0.25, 0.5, 0.68, 0.8, 0.9, 0.95, 0.99)


def collect_labels(root: Path, gt: dict) -> list[dict]:
    """Per visible (part, frame): class, true error (6,), the links' raw shares in the label (4, 6, 6):
    T_wc, T_wo, T_op, and the depth's (zero where the frame had no depth fit)."""
    from core.formats import Session, load_object, load_parts, load_pose_covariances, load_trajectory

    s = Session.load(root)
    traj = load_trajectory(s)
    S_wc = load_pose_covariances(s)
    obj = load_object(s)
    T_wo, S_wo = np.asarray(obj["T_wo"]), obj.get("T_wo_cov")
    parts = {p["name"]: p for p in load_parts(s)}
    T_wc_true = np.asarray(gt["T_wc"])
    truth = gt["objects"][0]
    out = []
    for p in truth["parts"]:
        lab = json.loads((root / "gt" / "labels" / f"{p['name']}.json").read_text())
        mine = parts[p["name"]]
        T_op, S_op = np.asarray(mine["T_op"]), mine.get("T_op_cov")
        for f in lab["frames"]:
            i = f["index"]
            if f["T_cp"] is None or f["visible_px"] < MIN_VISIBLE_PX or S_wc.get(i) is None or S_wo is None:
                continue
            T_true = inv_T(T_wc_true[i]) @ np.asarray(truth["T_wo"]) @ np.asarray(p["T_op"])
            _, links = U.label_covariance(traj[i], S_wc[i], T_wo, np.asarray(S_wo), T_op, np.asarray(S_op))
            u = f.get("uncertainty") or {}
            d = np.zeros((6, 6)) if u.get("depth_error") is None else (
                np.outer(u["depth_error"], u["depth_error"]) + np.asarray(u["depth_error_cov"]))
            out.append({"class": p["class"], "part": p["name"], "index": i, "object_suspect": bool(lab.get("object_suspect")),
                        "error": U.pose_error(np.asarray(f["T_cp"]), T_true).tolist(),
                        "links": [links[k].tolist() for k in ("T_wc", "T_wo", "T_op")] + [d.tolist()],
                        "cov": u.get("T_cp_cov"), "refined": bool(f.get("refined_to_depth"))})
    return out


def collect_part_meshes(root: Path, gt: dict, rng) -> list[dict]:
    """T_op from each part mesh (simulated picks + ICP, bench_gt.part_from_mesh): error and raw covariance."""
    out = []
    for p in gt["objects"][0]["parts"]:
        try:
            d = part_from_mesh(root, p, rng)
        except ToolkitError:
            continue
        if d is None or d.get("T_op_cov") is None:
            continue
        out.append({"class": p["class"], "error": U.pose_error(np.asarray(d["T_op"]), np.asarray(p["T_op"])).tolist(),
                    "cov": np.asarray(d["T_op_cov"]).tolist()})
    return out


def run_session(scene: str, seed: int, work: Path, scale: float) -> dict:
    import trimesh

    import gt_tools
    from core.formats import Session
    from gt_tools.config import LabelConfig

    t0 = time.perf_counter()
    root, _ = prepare_session(scene, seed, work, None, scale)
    gt = Session.load(root).ground_truth
    ref = root / "reference" / "object.ply"
    define_parts(root, gt)
    cfg = LabelConfig(frame_stride=LABEL_STRIDE, write_masks=False, write_bop=False)
    rec = {"scene": scene, "seed": seed}
    gt_tools.run_object(root, ref)
    gt_tools.run_labels(root, cfg)
    rec["auto"] = collect_labels(root, gt)
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    i0, T0 = next((f["index"], np.asarray(f["T_wc"])) for f in traj["frames"] if f["T_wc"] is not None)
    T_wo_true = T0 @ inv_T(np.asarray(gt["T_wc"][i0])) @ np.asarray(gt["objects"][0]["T_wo"])
    rng = np.random.default_rng(seed)
    mesh = trimesh.load(ref, force="mesh", process=False)
    write_json_atomic(root / "picks_sim.json", simulated_object_picks(mesh, T_wo_true, rng))
    gt_tools.run_object(root, ref, root / "picks_sim.json")
    gt_tools.run_labels(root, cfg)
    rec["picks"] = collect_labels(root, gt)
    gt_tools.run_labels(root, LabelConfig(frame_stride=LABEL_STRIDE, write_masks=False, write_bop=False,
                                          refine_to_depth=True))
    rec["picks_refined"] = collect_labels(root, gt)
    rec["part_mesh"] = collect_part_meshes(root, gt, np.random.default_rng([seed, 3]))
    rec["time_s"] = time.perf_counter() - t0
    return rec


def _arrays(labels: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([x["error"] for x in labels]), np.array([x["links"] for x in labels])


def covariances(links: np.ndarray, model: dict) -> np.ndarray:
    """(N, 6, 6) label covariances from (N, 4, 6, 6) raw shares under the shipped model
    (gt_tools.uncertainty.calibrated_covariance; ``model``: scales, floor (deg, mm), inflation,
    depth_scale)."""
    from gt_tools.uncertainty import calibrated_covariance

    shares = {"T_wc": links[:, 0], "T_wo": links[:, 1], "T_op": links[:, 2], "depth": links[:, 3]}  # (N, 6, 6) each
    return calibrated_covariance(shares, model["scales"], model["floor"], model["inflation"], model["depth_scale"])[0]


def block_d2(e: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) Mahalanobis distances squared of the rotation and translation blocks."""
    return (np.array([U.mahalanobis_sq(x[:3], s[:3, :3]) for x, s in zip(e, S)]),
            np.array([U.mahalanobis_sq(x[3:], s[3:, 3:]) for x, s in zip(e, S)]))


def fit_model(labels: list[dict]) -> dict:
    """The calibrated model, in three steps on the calibration labels:
    1. the links' shape by maximum likelihood (errors as independent zero-mean Gaussians): the sd
       factors of T_wc and T_wo and the floor's rotation and translation sd, without the depth's
       share (T_op's factor stays 1: the annotation parts here are exact, so the labels cannot tell
       it);
    2. the depth share's factor by maximum likelihood with the links' shape held: the depth measures
       what the links miss in the directions a view holds, and only there, so it is added to the
       links rather than fitted with them (fitted jointly it drove every link factor and the floor
       to zero on these well-held views, leaving no bound at all along a slide the depth cannot see);
    3. the inflation of each block so that 95 % of the calibration labels lie inside their 95 %
       ellipsoid (split-conformal: the errors are correlated within a session and heavier-tailed
       than a Gaussian, so the likelihood fit alone covers less)."""
    e, links = _arrays(labels)

    def shape(log_p, log_d=-np.inf):
        p = np.exp(log_p)
        return {"scales": (p[0], p[1], 1.0), "floor": (np.degrees(p[2]), 1000 * p[3]), "inflation": (1.0, 1.0),
                "depth_scale": float(np.exp(log_d))}

    def nll(model):
        S = covariances(links, model)
        return float(np.sum(np.linalg.slogdet(S)[1] + np.einsum("ni,nij,nj->n", e, np.linalg.inv(S), e)))

    opts = {"xatol": 1e-4, "fatol": 1e-4, "maxiter": 4000}
    links_fit = minimize(lambda x: nll(shape(x)), np.log([1.0, 1.0, 1e-3, 1e-3]), method="Nelder-Mead", options=opts)
    depth_fit = minimize(lambda x: nll(shape(links_fit.x, x[0])), [0.0], method="Nelder-Mead", options=opts)
    model = shape(links_fit.x, depth_fit.x[0])
    d_rot, d_t = block_d2(e, covariances(links, model))
    lim = chi2.ppf(0.95, 3)
    model["inflation"] = (float(np.sqrt(max(np.quantile(d_rot, 0.95) / lim, 1e-6))),
                          float(np.sqrt(max(np.quantile(d_t, 0.95) / lim, 1e-6))))
    return model


def coverage(labels: list[dict], model: dict | None) -> dict:
    """Shares inside the q ellipsoids (rotation and translation blocks, chi2(3)) for QUANTILES, and
    the median predicted vs true error sizes; ``model`` None: each label's own written covariance
    (the shipped LabelConfig's)."""
    e, links = _arrays(labels)
    S = np.array([x["cov"] for x in labels]) if model is None else covariances(links, model)
    d_rot, d_t = block_d2(e, S)
    out = {"n": len(e)}
    for q in QUANTILES:
        lim = chi2.ppf(q, 3)
        out[f"rot_{q:g}"] = float(np.mean(d_rot <= lim))
        out[f"trans_{q:g}"] = float(np.mean(d_t <= lim))
    out["pred_rot_median_deg"] = float(np.degrees(np.median([U.norm_quantile(s[:3, :3], 0.5) for s in S])))
    out["true_rot_median_deg"] = float(np.degrees(np.median(np.linalg.norm(e[:, :3], axis=1))))
    out["pred_trans_median_mm"] = float(1000 * np.median([U.norm_quantile(s[3:, 3:], 0.5) for s in S]))
    out["true_trans_median_mm"] = float(1000 * np.median(np.linalg.norm(e[:, 3:], axis=1)))
    return out


def _row(name: str, c: dict) -> str:
    return (f"| {name} | {c['n']} | {100 * c['rot_0.68']:.0f} / {100 * c['rot_0.95']:.0f} | "
            f"{100 * c['trans_0.68']:.0f} / {100 * c['trans_0.95']:.0f} | {c['pred_rot_median_deg']:.3f} / "
            f"{c['true_rot_median_deg']:.3f} | {c['pred_trans_median_mm']:.2f} / {c['true_trans_median_mm']:.2f} |")


def _good(labels: list[dict]) -> list[dict]:
    return [x for x in labels if not x.get("object_suspect")]


def report(calib: list[dict], test: list[dict]) -> tuple[str, dict]:
    model = fit_model(_good([x for r in calib for mode in ("auto", "picks") for x in r[mode]]))
    k_wc, k_wo, _ = model["scales"]
    k_d = model["depth_scale"]
    s_r, s_t = model["inflation"]
    n_suspect = sum(1 for r in test for m in ("auto", "picks") if any(x.get("object_suspect") for x in r[m]))
    lines = [f"Fitted on seeds {', '.join(map(str, CALIB_SEEDS))} ({len(calib)} sessions, with and without picks; "
             f"labels of suspect registrations left out): sd factors T_wc {k_wc:.2f}, T_wo {k_wo:.2f} (T_op: 1, "
             f"the annotation parts are exact), the depth's measured error {k_d:.2f}, floor {model['floor'][0]:.3f} deg / {model['floor'][1]:.3f} mm, "
             f"inflation rotation {s_r:.2f} / translation {s_t:.2f}; shipped as `LabelConfig.uncertainty_*`. "
             f"Reported on seeds {', '.join(map(str, REPORT_SEEDS))} ({len(test)} sessions), which the fit never saw (see the history below). "
             "Coverage: the share of (part, frame) labels whose true rotation (translation) error lies inside the "
             "predicted 68 % / 95 % ellipsoid of its 3x3 block. Target at 95 %: 90-98 %. Median predicted: the "
             "median over labels of each label's predicted median error size. "
             f"Registrations the tool itself calls suspect ({n_suspect} of the reported runs) are left out: their "
             "labels are flagged anyway, and no error bar covers a wrong registration. History, for honesty: a first "
             "fit on seeds 7404 and 7505 alone covered 89 % (rotation) / 87 % (translation) of these reported "
             "labels at 95 %; seed 7606 was then added to the calibration set, so seeds 7101 and 7202 were seen "
             "once before that fit, and that model (without the depth term) covered 92 % / 86 % of them; seed "
             f"{', '.join(map(str, FRESH_SEEDS))} was added with the depth term. Its first report was of a joint fit "
             "of all factors (92 % / 92 % with picks, 92 % / 94 % without, seed 7909 alone 94 / 94 and 96 / 99 %), "
             "which set every link factor and the floor to zero; the staged fit below replaced it for that "
             "reason (no bound left along a slide the depth cannot see), not for its coverage, and is its "
             "second look at these seeds.\n"]
    data = {"model": model, "calibration_seeds": CALIB_SEEDS, "report_seeds": REPORT_SEEDS, "modes": {}}
    for mode, title in (("picks", "With picks"), ("auto", "Without picks (automatic registration)")):
        labels = _good([x for r in test for x in r[mode]])
        lines += [f"### {title}\n", "| class | labels | rotation inside 68 / 95 % | translation inside 68 / 95 % | "
                  "rotation median predicted / true (deg) | translation median predicted / true (mm) |",
                  "|---|---|---|---|---|---|"]
        per = {}
        for cls in sorted({x["class"] for x in labels}):
            per[cls] = coverage([x for x in labels if x["class"] == cls], model)
            lines.append(_row(cls, per[cls]))
        overall = coverage(labels, model)
        lines += [_row("**all**", overall), ""]
        data["modes"][mode] = {"overall": overall, "per_class": per}
    o, a = data["modes"]["picks"]["overall"], data["modes"]["auto"]["overall"]
    lines += ["### Calibration curve (all labels of the reported seeds)\n",
              "| predicted quantile | " + " | ".join(f"{q:g}" for q in QUANTILES) + " |", "|---" * (len(QUANTILES) + 1) + "|",
              "| picks: rotation inside | " + " | ".join(f"{o[f'rot_{q:g}']:.2f}" for q in QUANTILES) + " |",
              "| picks: translation inside | " + " | ".join(f"{o[f'trans_{q:g}']:.2f}" for q in QUANTILES) + " |",
              "| automatic: rotation inside | " + " | ".join(f"{a[f'rot_{q:g}']:.2f}" for q in QUANTILES) + " |",
              "| automatic: translation inside | " + " | ".join(f"{a[f'trans_{q:g}']:.2f}" for q in QUANTILES) + " |", ""]
    per = data["modes"]["picks"]["per_class"]
    lines += ["Per class, with picks: share inside each predicted quantile's ellipsoid, rotation / translation\n",
              "| class | " + " | ".join(f"{q:g}" for q in QUANTILES) + " |", "|---" * (len(QUANTILES) + 1) + "|"]
    lines += [f"| {c} | " + " | ".join(f"{v[f'rot_{q:g}']:.2f} / {v[f'trans_{q:g}']:.2f}" for q in QUANTILES) + " |"
              for c, v in per.items()]
    lines.append("")
    by_session = []
    for r in test:
        lab = _good(r["picks"])
        if lab:
            c = coverage(lab, model)
            by_session.append(f"{r['scene']} {r['seed']} {100 * c['rot_0.95']:.0f} / {100 * c['trans_0.95']:.0f} %")
    for mode in ("picks", "auto"):
        fresh = _good([x for r in test if r["seed"] in FRESH_SEEDS for x in r[mode]])
        if fresh:
            c = coverage(fresh, model)
            data["modes"][mode]["fresh"] = c
            lines.append(f"Seed {', '.join(map(str, FRESH_SEEDS))} alone ({mode}, {c['n']} labels): inside the 95 % "
                         f"ellipsoid rotation {100 * c['rot_0.95']:.0f} %, translation {100 * c['trans_0.95']:.0f} %.")
    lines.append("")
    keyed = [((x["part"], x["index"], r["scene"], r["seed"]), x) for r in test
             for x in _good(r.get("picks_refined", [])) if x.get("refined") and x.get("cov")]
    refined = [x for _, x in keyed]
    if refined:
        lines += ["### Labels refined to their own depth (`LabelConfig.refine_to_depth`, with picks)\n",
                  "Each frame's labels moved until the posed reference mesh lies on the frame's depth (docs/"
                  "uncertainty.md); bounds from each label's written covariance (the shipped factors, not fitted on "
                  "refined labels). Beside it the same (part, frame) labels unrefined.\n",
                  "| class | labels | rotation inside 68 / 95 % | translation inside 68 / 95 % | "
                  "rotation median predicted / true (deg) | translation median predicted / true (mm) | "
                  "unrefined true median rotation (deg) / translation (mm) |", "|---|---|---|---|---|---|---|"]
        plain = {(x["part"], x["index"], r["scene"], r["seed"]): x for r in test for x in _good(r["picks"])}
        data["refined"] = {}
        for cls in sorted({x["class"] for x in refined}) + ["**all**"]:
            rows = [(k, x) for k, x in keyed if cls == "**all**" or x["class"] == cls]
            c = coverage([x for _, x in rows], None)
            old = np.array([plain[k]["error"] for k, _ in rows if k in plain])
            c["unrefined_rot_median_deg"] = float(np.degrees(np.median(np.linalg.norm(old[:, :3], axis=1))))
            c["unrefined_trans_median_mm"] = float(1000 * np.median(np.linalg.norm(old[:, 3:], axis=1)))
            data["refined"][cls] = c
            lines.append(_row(cls, c) + f" {c['unrefined_rot_median_deg']:.3f} / {c['unrefined_trans_median_mm']:.2f} |")
        n_all = sum(len(r.get("picks_refined", [])) for r in test)
        lines += ["", f"{len(refined)} of {n_all} labels were refined (the others: too few pixels agree with the depth, "
                  "or the move was past the limits).", ""]
    lines.append("Per reported session, with picks, inside the 95 % ellipsoid (rotation / translation): "
                 + "; ".join(by_session) + ". The errors are shared within a session, so a session is mostly in or out.")
    pm = [p for r in test for p in r["part_mesh"]]
    if pm:
        inside = [U.within_bound(np.asarray(p["error"]), np.asarray(p["cov"]), 0.95)[1] for p in pm]
        lines.append(f"\nPart boxes from part meshes (`T_op_cov` alone, raw, {len(pm)} parts of the reported seeds): "
                     f"translation inside its 95 % ellipsoid for {np.mean(inside):.0%}. Not calibrated: their rotation "
                     "errors are dominated by the class rules' symmetric frame choices (180 deg flips), which no "
                     "covariance describes.")
    lines += ["", f"Peak memory {peak_rss_mb():.0f} MB."]
    return "\n".join(lines), data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/gt_bench"), help="sessions are kept here and reused")
    ap.add_argument("--scale", type=float, default=0.5, help="synth resolution scale")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--reuse", action="store_true", help="report from the kept per-session records")
    args = ap.parse_args()
    recs = {}
    for seed in CALIB_SEEDS + REPORT_SEEDS:
        for scene in args.scenes.split(","):
            cache = args.work / f"{scene}_{seed}" / "bench_uncertainty_record.json"
            if args.reuse and cache.is_file():
                recs[(scene, seed)] = json.loads(cache.read_text())
                continue
            try:
                recs[(scene, seed)] = rec = run_session(scene, seed, args.work, args.scale)
            except ToolkitError as e:
                print(f"{scene} {seed}: refused: {e}", flush=True)
                continue
            write_json_atomic(cache, rec)
            print(f"{scene} {seed}: {len(rec['auto'])} + {len(rec['picks'])} labels ({rec['time_s']:.0f} s)", flush=True)
    calib = [r for (_, seed), r in recs.items() if seed in CALIB_SEEDS]
    test = [r for (_, seed), r in recs.items() if seed in REPORT_SEEDS]
    md, data = report(calib, test)
    print(md)
    write_result("gt_uncertainty", "Ground truth: calibration of the labels' uncertainty", md, data)


if __name__ == "__main__":
    main()
