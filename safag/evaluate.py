"""Testing SAFAG the way the paper does: a per-class table (rotation error under both protocols of
CONVENTIONS.md, translation error, accuracy at 5deg2cm .. 10deg10cm), the learned symmetry axis'
error for axis classes, and inference throughput; the OBB baseline scored on the same samples.
"""
from __future__ import annotations

import time

import numpy as np

from core.gapart import AXIS, CLASS_NAMES, CLASSES
from core.pose_errors import THRESHOLD_KEYS, pose_errors, summarize

from .baseline import obb_pose

TABLE_KEYS = ("rot_err_deg", "rot_err_safag_deg", "trans_err_cm", *THRESHOLD_KEYS)


def predict_dataset(model, data: dict, batch_size: int = 32, post: bool = True, subsets: int | None = None) -> tuple:
    """(T_cp (S, 4, 4), learned axis (S, 3) in the part frame, unit) for a dataset dict. ``post``:
    the model's inference steps (the point-subset ensemble of ``model.subsets`` draws, safag/ensemble.py,
    and the refiner, safag/refine, on all the stored points); False: the network alone on one fixed
    draw of each sample. ``subsets`` overrides the ensemble's size."""
    from .infer import ensemble_poses
    from .refine import refine_poses

    m = subsets if subsets is not None else (model.subsets if post else 1)
    T, axis = ensemble_poses(model, data["points"], data["cls"], m, batch_size)
    if post:
        T = refine_poses(T, data["points"], [CLASS_NAMES[c] for c in data["cls"]], model.refine_cfg, model.hinge_probe)
    return T, axis


def baseline_dataset(data: dict) -> np.ndarray:
    return np.stack([obb_pose(p, CLASS_NAMES[c]) for p, c in zip(data["points"], data["cls"])])


CI_KEYS = ("rot_err_deg", "rot_err_safag_deg")  # the rotation errors get 95 % bootstrap intervals


def mean_ci(samples: list, level: float = 0.95, n_resamples: int = 2000, seed: int = 0) -> list:
    """Percentile bootstrap interval [lo, hi] of the mean over groups of each group's mean: ``samples``
    a list of 1-D arrays (one per class), each resampled on its own (a class's mean, given one group;
    the table's mean row, given all)."""
    from scipy.stats import bootstrap

    samples = [np.asarray(x, float) for x in samples]
    if any(len(x) < 2 for x in samples):
        return [float("nan"), float("nan")]
    stat = lambda *xs, axis: np.mean([x.mean(axis=axis) for x in xs], axis=0)
    res = bootstrap(samples, stat, confidence_level=level, n_resamples=n_resamples, method="percentile",
                    vectorized=True, random_state=np.random.default_rng(seed))
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def score(T_pred: np.ndarray, data: dict, axis=None) -> dict:
    """The table: {"per_class": {class: row}, "mean": row}, rows holding TABLE_KEYS (+ n,
    medians, 95 % bootstrap intervals ``<key>_ci`` of CI_KEYS, and axis_err_deg for axis classes when
    ``axis`` is given). "mean" averages the classes (each class counts once, as the paper's mean row)."""
    per, errs = {}, {}
    for k, c in enumerate(CLASSES):
        sel = np.nonzero(data["cls"] == k)[0]
        if len(sel) == 0:
            continue
        errors = [pose_errors(T_pred[i], data["T_cp"][i], c) for i in sel]
        row = summarize(errors)
        errs[c.name] = {key: np.array([e[key] for e in errors]) for key in CI_KEYS}
        row.update({f"{key}_ci": mean_ci([errs[c.name][key]]) for key in CI_KEYS})
        if axis is not None and c.symmetry_type == AXIS:
            e = c.symmetry_axis
            row["axis_err_deg"] = float(np.degrees(np.arccos(np.clip(np.abs(axis[sel] @ e), 0, 1))).mean())
        per[c.name] = row
    mean = {k: float(np.mean([r[k] for r in per.values()])) for k in TABLE_KEYS}
    mean.update({f"{key}_ci": mean_ci([e[key] for e in errs.values()]) for key in CI_KEYS})
    ax = [r["axis_err_deg"] for r in per.values() if "axis_err_deg" in r]
    if ax:
        mean["axis_err_deg"] = float(np.mean(ax))
    mean["n"] = int(sum(r["n"] for r in per.values()))
    return {"per_class": per, "mean": mean}


def throughput(model, n_points: int | None = None, batch_sizes=(1, 16), seconds: float = 3.0) -> dict:
    """Parts per second at each batch size through ``safag.predict_batch`` (the ensemble's draws, the
    network, the refiner), on random part-sized clouds of ``n_points`` (default: enough for the
    model's full ensemble, ``cfg.n_points * model.subsets``), warm start."""
    from . import predict_batch

    n = n_points or model.cfg.n_points * model.subsets
    out = {}
    rng = np.random.default_rng(0)
    for b in batch_sizes:
        pts = list(rng.normal(scale=0.03, size=(b, n, 3)) + [0, 0, 0.6])
        names = [CLASS_NAMES[c] for c in rng.integers(0, len(CLASSES), b)]
        predict_batch(model, pts, names, batch_size=b * model.subsets)
        t0, k = time.perf_counter(), 0
        while time.perf_counter() - t0 < seconds or k < 2:
            predict_batch(model, pts, names, batch_size=b * model.subsets)
            k += 1
        dt = (time.perf_counter() - t0) / k
        out[f"batch_{b}"] = {"samples_per_s": b / dt, "ms_per_batch": 1000 * dt, "points_per_part": n}
    return out


def format_table(res: dict, title: str = "") -> str:
    """A markdown table of a ``score`` result."""
    head = ["class", "n", "rot (deg) [95 % CI]", "rot SAFAG (deg) [95 % CI]", "trans (cm)", "5deg2cm", "5deg5cm", "10deg5cm", "10deg10cm", "axis (deg)"]
    lines = ([f"**{title}**", ""] if title else []) + ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = list(res["per_class"].items()) + [("**mean**", res["mean"])]
    for name, r in rows:
        ax = f"{r['axis_err_deg']:.1f}" if "axis_err_deg" in r else ""
        lines.append(f"| {name} | {r['n']} | {with_ci(r, 'rot_err_deg')} | {with_ci(r, 'rot_err_safag_deg')} | {r['trans_err_cm']:.2f} | "
                     + " | ".join(f"{100 * r[k]:.1f}%" for k in THRESHOLD_KEYS) + f" | {ax} |")
    return "\n".join(lines)


def with_ci(row: dict, key: str) -> str:
    """``row[key]`` with its 95 % interval, two decimals."""
    ci = row.get(f"{key}_ci")  # tables of older cards have none
    return f"{row[key]:.2f}" if not ci or not np.isfinite(ci).all() else f"{row[key]:.2f} [{ci[0]:.1f}, {ci[1]:.1f}]"


METHODS = {"network": "SAFAG network + ensemble", "network_refiner": "SAFAG network + ensemble + refiner (rules)"}


def score_methods(model, data: dict) -> dict:
    """Both named methods of METHODS scored on ``data``: the network with its point-subset ensemble
    (the headline), and the same poses through the refiner's rules."""
    from .refine import refine_poses

    T_net, axis = predict_dataset(model, data, post=False, subsets=model.subsets)
    T_ref = refine_poses(T_net, data["points"], [CLASS_NAMES[c] for c in data["cls"]], model.refine_cfg, model.hinge_probe)
    return {"network": score(T_net, data, axis), "network_refiner": score(T_ref, data, axis)}


def run(checkpoint=None, data_path=None, split: str = "seen", baseline: bool = True, speed: bool = True,
        oblique: bool = False) -> dict:
    """Load the checkpoint and the split's test set (its oblique views with ``oblique``; or any set at
    ``data_path``, such as a val set); score both METHODS (and the OBB baseline)."""
    from .checkpoint import load_checkpoint
    from .data import default_test_path, load_npz

    path = data_path or default_test_path(split, oblique)  # a bad split fails before anything loads
    model, ck = load_checkpoint(checkpoint)  # then a bad checkpoint, before the (cached) test set
    data = load_npz(path)
    t0 = time.perf_counter()
    res = {"split": split, "data": str(path), "checkpoint": str(checkpoint or "bundled"),
           **score_methods(model, data), "predict_s": time.perf_counter() - t0, "meta": ck.get("meta", {})}
    if baseline:
        res["obb_baseline"] = score(baseline_dataset(data), data)
    if speed:
        res["throughput"] = throughput(model)
    return res
