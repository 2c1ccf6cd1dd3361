"""SAFAG benchmark: the bundled checkpoint against the OBB baseline on the synthetic seen/unseen test
splits (per class + mean), inference throughput at batch 1 and 16, and the paper's ablations as
short equal-budget training runs.

    .venv/bin/python benchmarks/bench_safag.py                  # tables + throughput (~2-4 min)
    .venv/bin/python benchmarks/bench_safag.py --ablations 150  # + ablations, 150 steps each
    .venv/bin/python benchmarks/bench_safag.py --quick          # 10 samples per class, 1 s timing
    .venv/bin/python benchmarks/bench_safag.py --skip-tables --diagnose A.pt B.pt   # losing classes (~1 min)

Needs the test sets (`python cli.py model data`). Results: benchmarks/results/safag.md/.json
(ablations: safag_ablations.md/.json; diagnosis of the classes that lose to the baseline: safag_diagnose.md/.json).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


from benchmarks.common import REPO, peak_rss_mb, write_result  # noqa: E402
from safag.data import per_class_subset, subset

ABLATIONS = [  # (name, model overrides, what the paper compares)
    ("full (HyperS3, symmetry-aware, K=64, N_eq=36)", {}),
    ("no symmetry-aware design (plain angle loss)", {"symmetry_aware": False}),
    ("plain HS layer instead of HyperS3", {"layer": "hs"}),
    ("K = 32", {"n_candidates": 32}),
    ("K = 128", {"n_candidates": 128}),
    ("N_eq = 18", {"n_eq": 18}),
    ("N_eq = 72", {"n_eq": 72}),
]
# the small network the ablations train (equal budget each; the bundled model is larger)
ABLATION_MODEL = {"n_points": 128, "widths": (32, 32, 64, 64, 128), "head_dim": 128, "support_num": 3}



def main_tables(seconds: float) -> tuple:
    """The bundled checkpoint's test tables as `model release` scored them (the test sets are scored
    once per release, never here) and its inference throughput, measured here."""
    import json

    import numpy as np

    from core.errors import ToolkitError
    from core.gapart import CLASS_NAMES
    from safag import evaluate
    from safag.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from safag.data import load_npz, val_set_paths

    card = json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())
    if "network" not in next(iter(card["tables"].values())):
        raise ToolkitError(f"{DEFAULT_CHECKPOINT.with_suffix('.json')}: a card from before the named methods; "
                           "re-release the checkpoint (`python cli.py model release`)")
    model, ck = load_checkpoint()
    md = [f"Test tables of the bundled checkpoint, scored once by `model release` ({card['meta'].get('command', '')}); "
          "class means with 95 % bootstrap intervals. The headline method is the network with its "
          f"{model.subsets}-draw ensemble; the refiner's rules come second."]
    out = {"checkpoint_meta": ck.get("meta", {}), "config": ck["config"]}
    for split, res in card["tables"].items():
        net, ref, base = res["network"], res["network_refiner"], res["obb_baseline"]
        out[split] = res
        md += [evaluate.format_table(net, f"{evaluate.METHODS['network']}, test_{split}"),
               evaluate.format_table(ref, f"{evaluate.METHODS['network_refiner']}, test_{split}"),
               evaluate.format_table(base, f"OBB baseline (class rules), test_{split}, same samples")]
        for key in ("network", "network_refiner"):
            beats = [c for c in res[key]["per_class"] if res[key]["per_class"][c]["rot_err_deg"] < base["per_class"][c]["rot_err_deg"]]
            losers = [c for c in CLASS_NAMES if c in res[key]["per_class"] and c not in beats]
            md.append(f"{evaluate.METHODS[key]} beats the baseline on {len(beats)}/{len(res[key]['per_class'])} classes"
                      + (f" ({', '.join(losers)} not)." if losers else "."))
    tp = evaluate.throughput(model, seconds=seconds)
    out["throughput_cpu"] = tp
    full_subsets = model.subsets
    model.subsets = 1  # what a user who needs speed gives up
    tp1 = evaluate.throughput(model, n_points=full_subsets * model.cfg.n_points, seconds=seconds)
    model.subsets = full_subsets
    out["throughput_cpu_one_draw"] = tp1
    from safag.refine import refine_poses

    data = load_npz(val_set_paths()["seen"])
    t0 = time.perf_counter()
    refine_poses(np.tile(np.eye(4), (len(data["cls"]), 1, 1)), data["points"], [CLASS_NAMES[c] for c in data["cls"]],
                 model.refine_cfg, model.hinge_probe)
    out["post_ms_per_part"] = 1000 * (time.perf_counter() - t0) / len(data["cls"])
    md.append(f"Refiner alone: {out['post_ms_per_part']:.2f} ms per part ({data['points'].shape[1]} points, the "
              f"{len(data['cls'])} val_seen parts).")
    md.append(f"**Inference throughput, `safag.predict_batch` on parts of {tp['batch_1']['points_per_part']} points (this CPU, "
              "1 thread per process as trained; no GPU in this session)**: the bundled settings "
              f"({full_subsets}-draw ensemble + refiner), and with one draw (`subsets = 1`)\n\n"
              "| batch | parts/s | ms per batch | parts/s, one draw | ms per batch, one draw |\n|---|---|---|---|---|\n"
              + "\n".join(f"| {k.split('_')[1]} | {v['samples_per_s']:.1f} | {v['ms_per_batch']:.1f} | "
                           f"{tp1[k]['samples_per_s']:.1f} | {tp1[k]['ms_per_batch']:.1f} |" for k, v in tp.items()))
    return "\n\n".join(md), out


def ablations(steps: int, per_class: int, variants=None, merge: bool = False) -> tuple:
    """Train each variant for ``steps`` steps (equal budget) and score it on the val_seen subset.
    ``merge`` keeps earlier results of the same budget from benchmarks/results/safag_ablations.json
    (each row says which command measured it), so the set can be completed over several runs."""
    import json

    from benchmarks.common import RESULTS, command_line
    from safag import evaluate, train
    from safag.checkpoint import load_checkpoint
    from safag.config import SafagConfig, TrainConfig
    from safag.data import DATA_DIR, load_npz, val_set_paths

    test = per_class_subset(load_npz(val_set_paths()["seen"]), per_class)
    budget = {"steps": steps, "model": {k: list(v) if isinstance(v, tuple) else v for k, v in ABLATION_MODEL.items()},
              "test_per_class": per_class}
    data = {}
    prev = RESULTS / "safag_ablations.json"
    if merge and prev.is_file():
        old = json.loads(prev.read_text())
        if old.get("budget") == budget:
            data = old["variants"]
    tcfg = TrainConfig(steps=steps, batch_size=16, warmup_axis_steps=max(1, steps // 8), ckpt_every=10 ** 9)
    for i, (name, over) in enumerate(ABLATIONS):
        if variants is not None and i not in variants:
            continue
        cfg = SafagConfig(**{**ABLATION_MODEL, **over})
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            train.run(Path(tmp) / "run", DATA_DIR / "train.npz", cfg, tcfg)
            secs = time.perf_counter() - t0
            model, _ = load_checkpoint(Path(tmp) / "run" / "safag.pt")
        T, axis = evaluate.predict_dataset(model, test, post=False)
        data[name] = {"override": over, "mean": evaluate.score(T, test, axis)["mean"], "train_s": secs,
                      "command": command_line()}
        print(name, data[name]["mean"]["rot_err_deg"], flush=True)
    rows = []
    for name, _ in ABLATIONS:
        if name in data:
            m, secs = data[name]["mean"], data[name]["train_s"]
            rows.append(f"| {name} | {m['rot_err_deg']:.2f} | {m['rot_err_safag_deg']:.2f} | {m['trans_err_cm']:.2f} | "
                        f"{100 * m['acc_10deg10cm']:.1f}% | {secs:.0f} |")
    md = (f"Equal budget: {steps} steps x batch 16 each, model {ABLATION_MODEL}, trained on train, scored on "
          f"{per_class} val_seen samples per class. At this budget differences of a few degrees are within "
          "run-to-run noise.\n\n"
          "| variant | rot (deg) | rot SAFAG (deg) | trans (cm) | 10deg10cm | train (s) |\n|---|---|---|---|---|---|\n"
          + "\n".join(rows))
    if ABLATIONS[0][0] in data and ABLATIONS[1][0] in data:
        full, plain = data[ABLATIONS[0][0]]["mean"]["rot_err_deg"], data[ABLATIONS[1][0]]["mean"]["rot_err_deg"]
        md += (f"\n\nSymmetry-aware design vs plain loss: mean rotation error {full:.2f} vs {plain:.2f} deg "
               f"({100 * (full - plain) / plain:+.1f}%; the paper: -79.9% on seen).")
    missing = [n for n, _ in ABLATIONS if n not in data]
    if missing:
        md += "\n\nNot run yet (the script runs them with --variants): " + "; ".join(missing) + "."
    cmds = sorted({v.get("command", "") for v in data.values()} - {""})
    if len(cmds) > 1:
        md += "\n\nRows measured by: " + "; ".join(f"`{c}`" for c in cmds) + "."
    return md, {"budget": budget, "variants": data}


def curve(paths, per_class: int) -> tuple:
    """Mean validation errors of intermediate training checkpoints (how much more training helps); the network alone."""
    from safag import evaluate
    from safag.checkpoint import read_checkpoint, load_checkpoint
    from safag.data import load_npz, val_set_paths

    rows, data = [], []
    for p in paths:
        ck = read_checkpoint(p)
        step = ck.get("train", {}).get("step", ck.get("meta", {}).get("steps"))
        secs = ck.get("train", {}).get("elapsed_s", ck.get("meta", {}).get("train_time_s"))
        model, _ = load_checkpoint(p)
        r = {}
        for split in ("seen", "unseen"):
            d = per_class_subset(load_npz(val_set_paths()[split]), per_class)
            T, axis = evaluate.predict_dataset(model, d, post=False)
            r[split] = evaluate.score(T, d, axis)["mean"]
        data.append({"checkpoint": str(p), "step": step, "train_s": secs, **r})
        rows.append(f"| `{p}` | {step} | {secs / 3600:.2f} | {r['seen']['rot_err_deg']:.2f} | {r['unseen']['rot_err_deg']:.2f} | "
                    f"{r['seen']['trans_err_cm']:.2f} | {r['unseen']['trans_err_cm']:.2f} |")
    md = (f"Intermediate checkpoints of the bundled run, {per_class} validation samples per class and split (val_seen, "
          "val_unseen). Steps and hours count from the start of each checkpoint's own training run (a fine-tuning "
          "run started with `--init` counts from 0; safag/MODEL_CARD.md gives the stages).\n\n"
          "| checkpoint | step | train (h) | rot seen (deg) | rot unseen (deg) | trans seen (cm) | trans unseen (cm) |\n"
          "|---|---|---|---|---|---|---|\n" + "\n".join(rows))
    return md, {"points": data}


def compare(paths) -> tuple:
    """The bundled checkpoint and each of ``paths``, every one with its own inference steps (ensemble,
    refiner, hinge probe), on the validation sets (in full): rotation error per class of both methods
    (evaluate.METHODS), with the mean's 95 % interval."""
    from core.gapart import CLASS_NAMES
    from safag import evaluate
    from safag.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint, read_checkpoint
    from safag.data import load_npz, val_set_paths

    paths = [DEFAULT_CHECKPOINT, *(Path(p).resolve() for p in paths)]
    sets = {f"val_{name}": load_npz(path) for name, path in val_set_paths().items()}
    res, meta = {}, {}
    for p in paths:
        model, _ = load_checkpoint(p)
        m = read_checkpoint(p).get("meta", {})
        p = p.relative_to(REPO) if p.is_relative_to(REPO) else p  # shown repo-relative
        meta[str(p)] = {"data": m.get("data"), "steps": m.get("steps"), "total_train_time_s": m.get("total_train_time_s")}
        res[str(p)] = {}
        for k, d in sets.items():
            for method, r in evaluate.score_methods(model, d).items():
                res[str(p)][f"{k}, {evaluate.METHODS[method]}"] = r
    md = ["Each checkpoint with its own inference steps; strict rotation error (deg) per class, full validation sets. "
          "Checkpoints: " + "; ".join(f"`{p}` (last stage trained on {Path(v['data'] or '?').stem}, {v['steps']} steps)"
                                       for p, v in meta.items()) + "."]
    for k in next(iter(res.values())):
        head = "| class | " + " | ".join(f"`{Path(p).parent.name}/{Path(p).name}`" for p in res) + " |"
        rows = [f"| {c} | " + " | ".join(f"{res[p][k]['per_class'][c]['rot_err_deg']:.2f}" for p in res) + " |"
                for c in CLASS_NAMES if c in next(iter(res.values()))[k]["per_class"]]
        rows.append("| **mean** | " + " | ".join(evaluate.with_ci(res[p][k]["mean"], "rot_err_deg") for p in res) + " |")
        md.append(f"**{k}**\n\n{head}\n|---|" + "---|" * len(res) + "\n" + "\n".join(rows))
    return "\n\n".join(md), {"meta": meta, "rot_err_deg": {p: {k: {c: v["rot_err_deg"] for c, v in r["per_class"].items()}
                                                                   | {"mean": r["mean"]["rot_err_deg"]} for k, r in rs.items()}
                                                               for p, rs in res.items()}}


_MIRROR_SYMS = {"I": (1, 1, 1), "Rx(pi)": (1, -1, -1), "Ry(pi)": (-1, 1, -1), "Rz(pi)": (-1, -1, 1)}


def _door_modes(R_pred, R_gt) -> dict:
    """hinge_door error modes: the fraction of samples within 30 deg of truth @ S for S in I, Rx, Ry,
    Rz (Rz(pi) and Rx(pi) put the hinge on the wrong side; Ry(pi) is the class's own symmetry), of
    an x/y swap (truth @ Rz(+-90), either Ry), and the rest."""
    import numpy as np

    from core.se3 import geodesic_angle_deg

    rz90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    out = {k: 0 for k in (*_MIRROR_SYMS, "x/y swap", "other")}
    for Rp, Rg in zip(R_pred, R_gt):
        d = {k: geodesic_angle_deg(Rp, Rg @ np.diag(v).astype(float)) for k, v in _MIRROR_SYMS.items()}
        k = min(d, key=d.get)
        if d[k] < 30:
            out[k] += 1
        elif min(geodesic_angle_deg(Rp, Rg @ np.diag(v).astype(float) @ r) for v in ((1, 1, 1), (-1, 1, -1)) for r in (rz90, rz90.T)) < 30:
            out["x/y swap"] += 1
        else:
            out["other"] += 1
    return {k: v / len(R_pred) for k, v in out.items()}


def _hinge_features(points):
    """Per door sample: safag.refine.hinge.hinge_features (a 10 x 3 point-density histogram in the frame the
    points and camera-up give, + the view direction in it; no truth used) -> (X (S, 33), frames (S, 3, 3))."""
    import numpy as np

    from safag.refine.hinge import hinge_features

    X, frames = zip(*[hinge_features(p) for p in points])
    return np.array(X), np.array(frames)


def _logreg(Xtr, ytr, Xte, C: float = 1.0):
    """safag.refine.hinge.logistic_regression fitted on (Xtr, ytr) -> predicted labels of Xte."""
    from safag.refine.hinge import logistic_regression

    mu, sd, w, b = logistic_regression(Xtr, ytr == 1, C)
    return ((Xte - mu) / sd) @ w + b > 0


def diagnose(paths) -> tuple:
    """Why SAFAG loses to the OBB baseline on hinge_door, slider_lid and slider_button (unseen):
    error modes, whether the data show the hinge side at all (a linear probe on point density),
    what the mirror loss charges for the wrong hinge side, and where the axis error of the round
    classes comes from (candidates vs aggregation vs the canonical frame). The network alone (no post-steps)."""
    import numpy as np
    import torch

    from core.gapart import CLASS_NAMES
    from core.pose_errors import rotation_error_deg
    from safag import evaluate
    from safag.baseline import obb_pose
    from safag.checkpoint import load_checkpoint
    from safag.data import DATA_DIR, load_npz, val_set_paths
    from safag.geometry import rot_angle_deg
    from safag.losses import mirror_axes, mirror_chamfer, pair_scores_from_chamfer

    door, out, md = CLASS_NAMES.index("hinge_door"), {"probe": {}, "checkpoints": {}}, []
    sets = {s: load_npz(p) for s, p in val_set_paths().items()}
    train = load_npz(DATA_DIR / "train.npz")

    def class_subset(d, k):
        return subset(d, np.nonzero(d["cls"] == k)[0])

    # 1. is the hinge side in the data? label: is the true free edge (+y) on the +y side of the frame
    # the points and camera give; a 50/50 coin by construction (hinge_plus_y) when nothing shows it
    def probe_xy(d):
        d = class_subset(d, door)
        X, F = _hinge_features(d["points"])
        y = np.array([float(R[:, 1] @ f[:, 1] > 0) for R, f in zip(d["T_cp"][:, :3, :3], F)])
        return X, y
    Xtr, ytr = probe_xy(train)
    rows = []
    for split, d in sets.items():
        Xte, yte = probe_xy(d)
        acc = float(np.mean(_logreg(Xtr, ytr, Xte) == (yte == 1)))
        acc_view = float(np.mean(_logreg(Xtr[:, -3:], ytr, Xte[:, -3:]) == (yte == 1)))
        out["probe"][split] = {"density_acc": acc, "view_only_acc": acc_view, "n": int(len(yte)), "train_n": int(len(ytr))}
        rows.append(f"| {split} | {len(yte)} | {100 * acc:.0f}% | {100 * acc_view:.0f}% |")
    md.append("**Is the door's hinge side in the data?** A linear probe (logistic regression, trained on the "
              f"{len(ytr)} training doors) on a 10 x 3 point-density histogram in the frame the points and the "
              "camera's up give (no truth), predicting which side the hinge is on (a coin flip by construction "
              "unless something shows it: the handle's shadow and dropped depth-edge pixels near the free edge). "
              "Control: the view direction alone.\n\n| split | doors | density probe | view direction only |\n|---|---|---|---|\n"
              + "\n".join(rows))
    # every checkpoint against the baseline, per class, on the full test sets
    base = {split: evaluate.score(evaluate.baseline_dataset(d), d) for split, d in sets.items()}
    models = {str(p): load_checkpoint(p)[0] for p in paths}
    scores = {}
    for p in paths:
        model = models[str(p)]
        scores[str(p)] = {split: evaluate.score(evaluate.predict_dataset(model, d, post=False)[0], d) for split, d in sets.items()}
    head = "| class | split | OBB | " + " | ".join(f"`{p}`" for p in paths) + " |\n|---|---|---|" + "---|" * len(paths)
    trows = []
    for split in sets:
        for c in list(base[split]["per_class"]) + ["mean"]:
            b = base[split]["mean"] if c == "mean" else base[split]["per_class"][c]
            cells = []
            for p in paths:
                r = scores[str(p)][split]["mean"] if c == "mean" else scores[str(p)][split]["per_class"][c]
                mark = "" if c == "mean" or r["rot_err_deg"] < b["rot_err_deg"] else " (loses)"
                cells.append(f"{r['rot_err_deg']:.2f}{mark}")
            trows.append(f"| {'**mean**' if c == 'mean' else c} | {split} | {b['rot_err_deg']:.2f} | " + " | ".join(cells) + " |")
    out["per_class_rot_err_deg"] = {p: {split: {c: r["rot_err_deg"] for c, r in sc[split]["per_class"].items()} | {"mean": sc[split]["mean"]["rot_err_deg"]}
                                        for split in sets} for p, sc in scores.items()}
    out["obb_rot_err_deg"] = {split: {c: r["rot_err_deg"] for c, r in base[split]["per_class"].items()} | {"mean": base[split]["mean"]["rot_err_deg"]}
                              for split in sets}
    md.append("**Rotation error (deg, CONVENTIONS.md protocol) per class, each checkpoint vs the OBB baseline** "
              "(full validation sets)\n\n" + head + "\n" + "\n".join(trows))
    for p in paths:
        model = models[str(p)]
        rec, lines = {}, []
        for split, d in sets.items():
            dd = class_subset(d, door)
            T, _ = evaluate.predict_dataset(model, dd, post=False)
            Tb = np.stack([obb_pose(x, "hinge_door") for x in dd["points"]])
            for who, TT in (("SAFAG", T), ("OBB", Tb)):
                e = np.mean([rotation_error_deg(a[:3, :3], b[:3, :3], "hinge_door") for a, b in zip(TT, dd["T_cp"])])
                m = _door_modes(TT[:, :3, :3], dd["T_cp"][:, :3, :3])
                rec[f"hinge_door_{split}_{who}"] = {"rot_err_deg": float(e), "modes": m}
                lines.append(f"| hinge_door | {split} | {who} | {e:.1f} | " + " | ".join(f"{100 * v:.0f}%" for v in m.values()) + " |")
        # what the annotation-free mirror loss charges at each equivalent (train doors, the model's planes)
        dd = class_subset(train, door)
        sel = np.random.default_rng(0).choice(dd["points"].shape[1], model.cfg.n_points, replace=False)
        pts = torch.tensor(dd["points"][:64][:, sel])
        R = torch.tensor(dd["T_cp"][:64, :3, :3], dtype=torch.float32)
        t = torch.tensor(dd["T_cp"][:64, :3, 3], dtype=torch.float32)
        with torch.no_grad():
            o = model(pts, torch.full((len(pts),), door))
            pp = (pts - t[:, None]) @ R / o["scale"][:, None, None]
            pairs = pair_scores_from_chamfer(mirror_chamfer(pp, mirror_axes(o["n1"], o["n2"])), model.cfg.chamfer_tau)
            axes = mirror_axes(o["n1"], o["n2"]).abs().argmax(1)  # part axis nearest each normal
        # how the candidates and their scores split between the two hinge sides (seen test doors)
        dd = class_subset(sets["seen"], door)
        with torch.no_grad():
            o = model(torch.tensor(dd["points"][:, sel]), torch.tensor(dd["cls"]))
        Rg = torch.tensor(dd["T_cp"][:, :3, :3], dtype=torch.float32)
        near_t = rot_angle_deg(o["R_cand"], Rg[:, None]) < 30
        near_f = rot_angle_deg(o["R_cand"], (Rg @ torch.diag(torch.tensor([-1.0, -1.0, 1.0])))[:, None]) < 30
        split_c = {"cands_true_side": float(near_t.sum(1).float().mean()), "cands_flipped": float(near_f.sum(1).float().mean()),
                   "score_mass_true_side": float((o["weights"] * near_t).sum(1).mean()),
                   "score_mass_flipped": float((o["weights"] * near_f).sum(1).mean())}
        rec["door_candidates"] = split_c
        cost = {}
        for k in range(3):
            ax = int(torch.mode(axes[:, k]).values)
            cost["xyz"[ax]] = float((-torch.log(pairs[:, k].clamp(min=1e-6)) / model.cfg.beta).mean())
        rec["door_mirror_cost"] = cost
        # round classes: axis error of the final pose, the top-scored and the best candidate, the PCA normal
        arows = []
        for split, d in sets.items():
            for cname in ("slider_lid", "slider_button"):
                dd = class_subset(d, CLASS_NAMES.index(cname))
                sel = np.random.default_rng(0).choice(dd["points"].shape[1], model.cfg.n_points, replace=dd["points"].shape[1] < model.cfg.n_points)
                with torch.no_grad():
                    o = model(torch.tensor(dd["points"][:, sel]), torch.tensor(dd["cls"]))
                zg = torch.tensor(dd["T_cp"][:, :3, 2], dtype=torch.float32)
                ang = lambda z: torch.rad2deg(torch.arccos((z * zg).sum(-1).clamp(-1, 1)))
                ec = ang(o["R_cand"][..., 2].transpose(0, 1)).T
                r = {"final": float(ang(o["R_cp"][:, :, 2]).mean()),
                     "top_scored": float(ec[torch.arange(len(ec)), o["scores"].argmax(1)].mean()),
                     "best_candidate": float(ec.min(1).values.mean()), "pca_normal": float(ang(o["R_ca"][:, :, 2]).mean()),
                     "obb": float(np.mean([rotation_error_deg(obb_pose(x, cname)[:3, :3], T[:3, :3], cname)
                                           for x, T in zip(dd["points"], dd["T_cp"])]))}
                rec[f"{cname}_{split}_axis"] = r
                arows.append(f"| {cname} | {split} | " + " | ".join(f"{v:.2f}" for v in r.values()) + " |")
                if cname == "slider_button" and split == "unseen":
                    T, _ = evaluate.predict_dataset(model, dd, post=False)
                    e = np.array([rotation_error_deg(a[:3, :3], b[:3, :3], cname) for a, b in zip(T, dd["T_cp"])])
                    eb = np.array([rotation_error_deg(obb_pose(x, cname)[:3, :3], b[:3, :3], cname) for x, b in zip(dd["points"], dd["T_cp"])])
                    fam, host = np.array(dd["family"]), np.array(dd["host"])
                    groups = {f"{f} on {h}": ((fam == f) & (host == h)) for f, h in sorted(set(zip(fam, host)))}
                    rec["slider_button_unseen_groups"] = {g: {"n": int(m.sum()), "safag": float(e[m].mean()), "obb": float(eb[m].mean())}
                                                          for g, m in groups.items()}
        out["checkpoints"][str(p)] = rec
        grp = rec["slider_button_unseen_groups"]
        md.append(f"### `{p}`\n\n"
                  "**hinge_door error modes** (share of samples within 30 deg of truth @ S; Rz(pi) = wrong hinge side)\n\n"
                  "| class | split | who | rot (deg) | " + " | ".join(_MIRROR_SYMS) + " | x/y swap | other |\n"
                  "|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(lines)
                  + "\n\nWhat the annotation-free mirror loss charges at each door equivalent (train doors, the model's own "
                  "planes; -1/beta log pair score, 0 = free, 1 = a 180 deg error in the plain loss): "
                  + ", ".join(f"rotation by pi about {k}: {v:.2f}" for k, v in sorted(cost.items()))
                  + f". Of the {model.cfg.n_candidates} candidates (val_seen doors), within 30 deg of the truth: "
                  f"{split_c['cands_true_side']:.1f} holding score mass {split_c['score_mass_true_side']:.2f}; of the hinge-flipped "
                  f"truth: {split_c['cands_flipped']:.1f} holding {split_c['score_mass_flipped']:.2f}"
                  + "\n\n**Axis classes: z-axis error (deg)** of the final pose, the top-scored candidate, the best of the K "
                  "candidates, the PCA frame's normal (the canonical frame the heads start from) and the OBB baseline\n\n"
                  "| class | split | final | top-scored | best candidate | PCA normal | OBB |\n|---|---|---|---|---|---|---|\n"
                  + "\n".join(arows)
                  + "\n\nslider_button unseen by family and host (rot deg, SAFAG / OBB): "
                  + "; ".join(f"{g} (n {v['n']}): {v['safag']:.1f} / {v['obb']:.1f}" for g, v in grp.items()))
    return "\n\n".join(md), out


def _class_balanced_diff(err_a, err_b, cls) -> tuple:
    """(mean over classes of the per-class mean of err_a - err_b, its standard error) for paired
    per-sample errors (S,) of two settings on the same samples of class indices ``cls`` (S,)."""
    import numpy as np

    d = np.asarray(err_a) - np.asarray(err_b)
    ks = np.unique(cls)
    means = [d[cls == k].mean() for k in ks]
    var = [d[cls == k].var(ddof=1) / np.count_nonzero(cls == k) for k in ks]
    return float(np.mean(means)), float(np.sqrt(np.sum(var)) / len(ks))


def _rot_errors(T, data) -> list:
    from core.gapart import CLASSES
    from core.pose_errors import pose_errors

    return [pose_errors(T[i], data["T_cp"][i], CLASSES[c])["rot_err_deg"] for i, c in enumerate(data["cls"])]


SUBSETS_GRID = (1, 3, 4)  # a stored sample of 1024 points holds 4 disjoint draws of 256; a medoid of 2 is the first
SOLVER_GRID = (  # (what, {setting: values}) searched in this order, each on the choices before it
    ("plane blend", {"flatness_scale": (0.15, 0.25, 0.4, 0.6, 1.0), "flatness_power": (1.0, 2.0), "max_angle_deg": (30.0, 45.0, 60.0)}),
    ("face snap", {"face_flatness": (0.0, 0.1, 0.2, 0.3, 0.5)}),
    ("drawer front", {"front_guard_deg": (30.0, 45.0, 60.0), "front_min_inliers": (0.3, 0.5, 0.7)}),
    ("outline", {"edge_max_turn_deg": (10.0, 20.0, 45.0)}),
)
PART_RULES = ("plane", "face", "front", "outline", "hinge")  # the rules a lone part's points can feed


def refine_grid(per_class_train: int = 250) -> tuple:
    """How the refiner's settings (safag/refine RefineConfig) and each class's rules (core/gapart.py)
    were chosen: by running the shipped refiner, its measurements (``measure_parts``, once per
    measurement setting, with every part rule on) and its solver (``solve_parts``, per setting, on
    those measurements restricted to the rules in force: the same as ``refine_poses``). Each choice
    by its selection score, the average of the mean errors over the classes on the validation sets
    (val_seen and val_unseen, views 0-88 deg); the test sets are not used. Order: the ensemble size; the plane fit's weighting (area unless plain is better by
    two standard errors of the paired class-balanced difference); each SOLVER_GRID group, the lowest
    score; each class's part rules, toggled one at a time, kept where the class's score is lower;
    the hinge probe's C by 5-fold cross-validation on the doors it is fitted on."""
    import itertools
    from dataclasses import replace

    import numpy as np

    from core.gapart import CLASS_NAMES, get_class
    from safag import evaluate
    from safag.checkpoint import load_checkpoint
    from safag.data import DATA_DIR, load_npz, val_set_paths
    from safag.ensemble import disjoint_samples, medoid_pose
    from safag.infer import network_poses
    from safag.refine import measure_parts, solve_parts
    from safag.refine.config import rules_override
    from safag.refine.hinge import hinge_features, logistic_regression

    model, ck = load_checkpoint()
    train_path = DATA_DIR / "train.npz"  # the hinge probe's doors
    sets = {f"val_{name}": per_class_subset(load_npz(path), per_class_train) for name, path in val_set_paths().items()}
    select = tuple(sets)
    cols_md = " | ".join(sets) + " | score"
    names = {k: [CLASS_NAMES[c] for c in d["cls"]] for k, d in sets.items()}
    kmax, n = max(SUBSETS_GRID), model.cfg.n_points
    draws = {}
    for k, d in sets.items():  # the network on the largest ensemble's draws once; a smaller one is a prefix
        dr = np.stack([disjoint_samples(p, n, kmax) for p in d["points"]], 1)  # (kmax, S, n, 3)
        T, _ = network_poses(model, dr.reshape(-1, n, 3), np.tile(d["cls"], len(dr)))
        draws[k] = T.reshape(len(dr), -1, 4, 4)
    ens = {m: {k: np.stack([medoid_pose(draws[k][:m, i], names[k][i])[0] for i in range(len(names[k]))]) for k in sets}
           for m in SUBSETS_GRID}

    def errors(T, k):
        return np.array(_rot_errors(T, sets[k]))

    def means(T):  # {set: mean over classes}
        return {k: evaluate.score(T[k], sets[k])["mean"]["rot_err_deg"] for k in sets}

    def pick(sc):
        return float(np.mean([sc[k] for k in select]))

    def paired(Ta, Tb):  # the selection score's paired class-balanced difference a - b and its standard error
        (d1, s1), (d2, s2) = (_class_balanced_diff(errors(Ta[k], k), errors(Tb[k], k), sets[k]["cls"]) for k in select)
        return (d1 + d2) / 2, float(np.hypot(s1, s2) / 2)

    ens_means = {m: means(ens[m]) for m in SUBSETS_GRID}
    subsets = min(SUBSETS_GRID, key=lambda m: pick(ens_means[m]))
    raw = ens[subsets]
    out = {"subsets": {str(m): {**ens_means[m], "score": pick(ens_means[m])} for m in SUBSETS_GRID}, "chosen": {"subsets": subsets}}
    md = ["Every choice by its **selection score**: the average of the mean rotation errors over the 9 classes on "
          "val_seen (seen families, other scenes) and val_unseen (the validation family), views 0 to 88 deg off the "
          "part's axis. The test sets are not used. Every figure is the shipped refiner's "
          "(safag.refine: measure_parts, then solve_parts).",
          f"**Ensemble size** (network poses, no refiner; deg). Chosen: {subsets}.\n\n"
          f"| subsets | {cols_md} |\n" + "|---" * (len(sets) + 2) + "|\n"
          + "\n".join(f"| {m} | " + " | ".join(f"{v:.2f}" for v in (*[ens_means[m][k] for k in sets], pick(ens_means[m]))) + " |"
                       for m in SUBSETS_GRID)]
    # measurements with every part rule on (the scene rules need a frame: not here), once per weighting
    everything = tuple(f"{c}:{'+'.join(sorted(set(PART_RULES) | set(get_class(c).refine)))}" for c in CLASS_NAMES)
    base = replace(model.refine_cfg, rules=())
    measured = {}
    for w in ("area", "none"):
        cfg = replace(base, normal_weighting=w, rules=everything)
        measured[w] = {k: measure_parts(d["points"], names[k], cfg, model.hinge_probe) for k, d in sets.items()}

    def solve(cfg, table=None):
        table = table or cfg.rule_table()
        T = {}
        for k in sets:
            ms = [replace(m, rules=table[m.cls], plane=m.plane if "plane" in table[m.cls] else None,
                          front=m.front if "front" in table[m.cls] else None, hinge=m.hinge if "hinge" in table[m.cls] else None)
                  for m in measured[cfg.normal_weighting][k]]
            T[k] = solve_parts(raw[k], ms, cfg)[0]
        return T

    chosen = base
    before = means(solve(chosen))
    out["bundled"] = {**before, "score": pick(before)}
    area, plain = solve(replace(chosen, normal_weighting="area")), solve(replace(chosen, normal_weighting="none"))
    diff, se = paired(area, plain)
    chosen = replace(chosen, normal_weighting="none" if diff > 2 * se else "area")
    out["weighting"] = {"area_minus_none_deg": diff, "standard_error_deg": se, "chosen": chosen.normal_weighting}
    md.append(f"**Plane fit weighting**, the bundled solver settings: area-weighted minus plain, selection score "
              f"{diff:+.3f} deg (standard error {se:.3f}); chosen: {chosen.normal_weighting} (area unless plain is better by "
              "two standard errors: pixel sampling does not bias the area-weighted fit).")
    for what, grid in SOLVER_GRID:
        rows = []
        for values in itertools.product(*grid.values()):
            cfg = replace(chosen, **dict(zip(grid, values)))
            sc = means(solve(cfg))
            rows.append({**dict(zip(grid, values)), **sc, "score": pick(sc)})
        best = min(rows, key=lambda r: r["score"])
        chosen = replace(chosen, **{k: best[k] for k in grid})
        out.setdefault("grids", {})[what] = rows
        cols = list(grid)
        md.append(f"**{what}** ({', '.join(cols)}; deg). Chosen: " + ", ".join(f"{k} = {best[k]:g}" for k in cols) + ".\n\n"
                  "| " + " | ".join(cols) + f" | {cols_md} |\n"
                  + "|---" * (len(cols) + len(sets) + 1) + "|\n"
                  + "\n".join("| " + " | ".join(f"{r[c]:g}" for c in cols) + " | "
                               + " | ".join(f"{r[k]:.2f}" for k in (*sets, "score"))
                               + (" **chosen**" if r is best else "") + " |" for r in sorted(rows, key=lambda r: r["score"])[:12]))
    table = {c: set(r) for c, r in chosen.rule_table().items()}
    rule_rows = []
    for c in CLASS_NAMES:
        k_cls = CLASS_NAMES.index(c)
        for rule in PART_RULES:
            if rule == "face" and "plane" not in table[c]:
                continue
            def class_score(tab):
                T = solve(chosen, {x: frozenset(v) for x, v in tab.items()})
                return {k: float(errors(T[k], k)[sets[k]["cls"] == k_cls].mean()) for k in sets}
            now = class_score(table)
            alt = {x: set(v) for x, v in table.items()}
            alt[c] ^= {rule}
            other = class_score(alt)
            keep_alt = pick(other) < pick(now)
            rule_rows.append({"class": c, "rule": rule, "in_table": rule in table[c], "with": other if rule in alt[c] else now,
                              "without": now if rule in alt[c] else other, "used": (rule in alt[c]) if keep_alt else (rule in table[c])})
            if keep_alt:
                table = alt
    chosen = replace(chosen, rules=rules_override(table))
    out["rules"] = rule_rows
    md.append("**Rules per class** (core/gapart.py; each part rule toggled once, in order, on the choices so far; the class's "
              "mean rotation error without / with it, deg). Used where the class's score is lower with it.\n\n"
              f"| class | rule | {cols_md} | used |\n" + "|---" * (len(sets) + 4) + "|\n"
              + "\n".join(f"| {r['class']} | {r['rule']} | "
                           + " | ".join(f"{r['without'][k]:.2f} / {r['with'][k]:.2f}" for k in sets)
                           + f" | {pick(r['without']):.2f} / {pick(r['with']):.2f} | {'yes' if r['used'] else 'no'} |" for r in rule_rows))
    final = means(solve(chosen))
    out["chosen"].update({f: getattr(chosen, f) for f in ("normal_weighting", *[k for _, g in SOLVER_GRID for k in g], "rules")})
    out["final"] = {**final, "score": pick(final)}
    same = chosen == base
    md.append("**Result.** " + ("The search returns the bundled settings and rules." if same else
                                f"The search differs from the bundled settings: {out['chosen']}.")
              + " Mean rotation error (deg), bundled / chosen: "
              + ", ".join(f"{k} {before[k]:.2f} / {final[k]:.2f}" for k in sets) + ".")
    # hinge probe: C by 5-fold cross-validation on the doors it is fitted on (the training set's)
    from safag.train import _probe_set, hinge_samples

    pts, R = hinge_samples(load_npz(train_path), _probe_set(train_path))
    X, F = (np.array(v) for v in zip(*[hinge_features(p) for p in pts]))
    y = np.einsum("si,si->s", R[:, :, 1], F[:, :, 1]) > 0
    fold = np.arange(len(y)) % 5

    def cv_accuracy(C):
        hits = []
        for f in range(5):
            mu, sd, w, b = logistic_regression(X[fold != f], y[fold != f], C)
            hits.append(((((X[fold == f] - mu) / sd) @ w + b) > 0) == y[fold == f])
        return float(np.mean(np.concatenate(hits)))

    cv = {C: cv_accuracy(C) for C in (0.1, 1.0, 10.0)}
    out["hinge_probe_cv"] = cv
    md.append(f"**Hinge probe** (logistic regression on safag.refine.hinge.hinge_features): 5-fold cross-validated "
              f"hinge-side accuracy on the {len(y)} doors it is fitted on by L2 strength C: "
              + ", ".join(f"C = {C:g}: {100 * a:.1f}%" for C, a in cv.items()) + f". Chosen: C = {max(cv, key=cv.get):g}.")
    return "\n\n".join(md), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10 samples per class, 1 s timing")
    ap.add_argument("--ablations", type=int, default=0, help="steps per ablation run (0: skip)")
    ap.add_argument("--ablation-test-per-class", type=int, default=20)
    ap.add_argument("--variants", type=str, default="", help="comma-separated ablation indices (default all): "
                    + ", ".join(f"{i} = {n}" for i, (n, _) in enumerate(ABLATIONS)))
    ap.add_argument("--merge", action="store_true", help="keep earlier ablation rows of the same budget")
    ap.add_argument("--curve", nargs="*", default=[], help="training checkpoints to score (error vs steps)")
    ap.add_argument("--compare", nargs="*", default=[], help="checkpoints to score beside the bundled one on the validation sets")
    ap.add_argument("--skip-tables", action="store_true")
    ap.add_argument("--diagnose", nargs="*", default=[], help="checkpoints to diagnose on the classes losing to the baseline")
    ap.add_argument("--refine-grid", action="store_true", help="how the refiner's settings and rules were chosen (validation sets)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if not args.skip_tables:
        md, data = main_tables(1.0 if args.quick else 5.0)
        md += f"\n\nBenchmark runtime {time.perf_counter() - t0:.0f} s, peak RSS {peak_rss_mb():.0f} MB."
        print(write_result("safag", "SAFAG part pose model (synthetic test splits, scored at release)", md, data))
    if args.curve:
        md, data = curve(args.curve, 10)
        print(write_result("safag_curve", "SAFAG bundled run: error vs training steps", md, data))
    if args.compare:
        t1 = time.perf_counter()
        md, data = compare(args.compare)
        md += f"\n\nComparison runtime {time.perf_counter() - t1:.0f} s."
        print(write_result("safag_compare", "SAFAG: other checkpoints against the bundled one (front and oblique views)", md, data))
    if args.diagnose:
        t1 = time.perf_counter()
        md, data = diagnose(args.diagnose)
        md += f"\n\nDiagnosis runtime {time.perf_counter() - t1:.0f} s."
        print(write_result("safag_diagnose", "SAFAG: why it loses to the OBB baseline on some classes", md, data))
    if args.refine_grid:
        t1 = time.perf_counter()
        md, data = refine_grid(10 if args.quick else 250)
        md += f"\n\nGrid runtime {time.perf_counter() - t1:.0f} s."
        print(write_result("safag_refine", "SAFAG refiner: how its settings and rules were chosen", md, data))
    if args.ablations:
        t1 = time.perf_counter()
        variants = [int(v) for v in args.variants.split(",")] if args.variants else None
        md, data = ablations(args.ablations, args.ablation_test_per_class, variants, args.merge)
        md += f"\n\nAblation runtime {time.perf_counter() - t1:.0f} s."
        print(write_result("safag_ablations", "SAFAG ablations (short equal-budget runs)", md, data))


if __name__ == "__main__":
    main()
