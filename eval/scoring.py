"""Score predicted part poses against the labels (CONVENTIONS.md, "Errors"): per frame, part, class.

``labels``: {part name: labels/NAME.json content}; ``predictions``: {part name: {frame index: T_cp
(4, 4)}}. A frame is scored where the label says the part is visible (``visible_px`` > 0). A visible
frame without a prediction counts as a miss: it is listed, and it lowers the accuracies (it is
within no threshold) but not the mean errors, which are over the predicted frames only.
"""
from __future__ import annotations

import numpy as np

from core.gapart import CLASS_NAMES, get_class
from core.pose_errors import THRESHOLD_KEYS, pose_errors, summarize

FLAG_KEYS = ("flagged", "flag", "quality_flag")  # the quality check's key in a labels frame


def is_flagged(frame: dict) -> bool:
    """Whether the labelling's quality check flagged this frame (a bool, or a non-empty reason list)."""
    for k in FLAG_KEYS:
        v = frame.get(k)
        if v:
            return True
    return False


def visible_frames(label: dict) -> list[dict]:
    """The frames scored: the part visible, a pose, and not rejected in review (gt/review.json)."""
    return [f for f in label["frames"] if (f.get("visible_px") or 0) > 0 and f.get("T_cp") is not None
            and f.get("review") != "rejected"]


def score_frames(labels: dict, predictions: dict) -> tuple[list[dict], list[dict]]:
    """Errors of every prediction against its label. Returns (rows, missing): a row per scored
    (part, frame) with the ``pose_errors`` keys plus part/class/index/flagged; ``missing`` lists the
    visible (part, frame) pairs that have no prediction."""
    rows, missing = [], []
    for name in sorted(labels):
        label = labels[name]
        cls = get_class(label["class"])
        preds = predictions.get(name, {})
        for f in visible_frames(label):
            idx = int(f["index"])
            if idx not in preds:
                missing.append({"part": name, "class": cls.name, "index": idx})
                continue
            e = pose_errors(np.asarray(preds[idx], float), np.asarray(f["T_cp"], float), cls)
            rows.append({"part": name, "class": cls.name, "index": idx, "flagged": is_flagged(f), **e})
    return rows, missing


def _summary(rows: list[dict], n_missing: int) -> dict:
    s = summarize(rows)
    s["n_missing"] = n_missing
    if n_missing and rows:  # a miss is within no threshold
        for k in THRESHOLD_KEYS:
            s[k] = s[k] * len(rows) / (len(rows) + n_missing)
    elif n_missing:
        s.update({k: 0.0 for k in THRESHOLD_KEYS})
    s["n_flagged"] = sum(1 for r in rows if r["flagged"])
    return s


def summarize_scores(rows: list[dict], missing: list[dict]) -> dict:
    """Per part, per class (in GAPart id order), the mean over classes (the paper's "mean" row) and
    over all frames pooled."""
    def pick(key, value):
        return [r for r in rows if r[key] == value], sum(1 for m in missing if m[key] == value)

    parts = sorted({r["part"] for r in rows} | {m["part"] for m in missing})
    per_part = {}
    for p in parts:
        rs, nm = pick("part", p)
        per_part[p] = {"class": (rs or [m for m in missing if m["part"] == p])[0]["class"], **_summary(rs, nm)}
    classes = [c for c in CLASS_NAMES if any(v["class"] == c for v in per_part.values())]
    per_class = {c: _summary(*pick("class", c)) for c in classes}
    keys = ["rot_err_deg", "rot_err_safag_deg", "trans_err_cm", *THRESHOLD_KEYS]
    scored = [v for v in per_class.values() if v["n"] > 0]
    mean = {k: float(np.mean([v[k] for v in scored])) for k in keys} if scored else {}
    mean["n_classes"] = len(scored)
    return {"per_part": per_part, "per_class": per_class, "mean_over_classes": mean,
            "overall": _summary(rows, len(missing))}


def label_uncertainty_summary(labels: dict, rows: list[dict], resolve_fraction: float) -> dict:
    """Per class, the labels' own 95 % bounds (gt labels' ``uncertainty``, docs/uncertainty.md) over the
    scored frames ``rows``, beside the method's errors there, and which accuracies the labels can
    resolve: a threshold (d deg, m metres) is resolved when the 95th percentile of the labels'
    rotation bound is at most ``resolve_fraction`` * d and that of the translation bound at most
    ``resolve_fraction`` * m (a label error up to that moves no frame across the threshold unless
    the frame's own error is already within that margin of it). Classes whose labels carry no
    uncertainty (written before it was recorded) get ``n_with_uncertainty`` 0 and no verdicts."""
    from core.pose_errors import THRESHOLDS

    frames = {(n, int(f["index"])): f for n, lab in labels.items() for f in visible_frames(lab)}
    out = {}
    for cls in dict.fromkeys(r["class"] for r in rows):
        rs = [r for r in rows if r["class"] == cls]
        us = [frames[(r["part"], r["index"])].get("uncertainty") for r in rs]
        us = [u for u in us if u]
        entry = {"n": len(rs), "n_with_uncertainty": len(us),
                 "model_rot_err_median_deg": float(np.median([r["rot_err_deg"] for r in rs])),
                 "model_trans_err_median_mm": float(np.median([r["trans_err_m"] for r in rs]) * 1000)}
        if us:
            rot = np.array([u["rot_bound95_deg"] for u in us])
            trans = np.array([u["trans_bound95_mm"] for u in us])
            entry.update({"label_rot_bound95_median_deg": float(np.median(rot)),
                          "label_rot_bound95_p95_deg": float(np.percentile(rot, 95)),
                          "label_trans_bound95_median_mm": float(np.median(trans)),
                          "label_trans_bound95_p95_mm": float(np.percentile(trans, 95))})
            entry["resolves"] = {k: bool(entry["label_rot_bound95_p95_deg"] <= resolve_fraction * d
                                         and entry["label_trans_bound95_p95_mm"] <= resolve_fraction * m * 1000)
                                 for k, (d, m) in zip(THRESHOLD_KEYS, THRESHOLDS)}
        out[cls] = entry
    return {"resolve_fraction": resolve_fraction, "per_class": out}
