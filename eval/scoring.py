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
