"""Errors against the synthetic truth (session.json's ground_truth), for reporting only.

CONVENTIONS.md: no stage may compute from ground_truth; these functions only measure how far the
labels (or a model's scores) are from what the truth would give.
"""
from __future__ import annotations

import numpy as np

from core.se3 import inv_T
from core.formats import Session

from .scoring import score_frames, summarize_scores, visible_frames


def truth_part_poses(session: Session) -> dict:
    """{part name: (class, {frame index: true T_cp (4, 4)})} from ground_truth, or {} without one."""
    gt = session.ground_truth
    if not gt or not gt.get("objects"):
        return {}
    T_wc = np.asarray(gt["T_wc"], float)
    out = {}
    for obj in gt["objects"]:
        T_wo = np.asarray(obj["T_wo"], float)
        for p in obj.get("parts", []):
            T_op = np.asarray(p["T_op"], float)
            per = {int(f["index"]): inv_T(T_wc[pos]) @ T_wo @ T_op for pos, f in enumerate(session.frames)}
            out[p["name"]] = (p["class"], per)
    return out


def truth_labels(session: Session, labels: dict) -> dict:
    """The labels with every visible frame's T_cp replaced by the true one (parts the truth lacks
    are left out), so anything scored against the labels can be scored against the truth."""
    truth = truth_part_poses(session)
    out = {}
    for name, lab in labels.items():
        if name not in truth:
            continue
        _, per = truth[name]
        frames = [{**f, "T_cp": per[int(f["index"])].tolist()} for f in visible_frames(lab) if int(f["index"]) in per]
        out[name] = {**lab, "frames": frames}
    return out


def label_errors(session: Session, labels: dict) -> dict | None:
    """The labels scored as predictions against the truth (per part/class summary), or None."""
    tl = truth_labels(session, labels)
    if not tl:
        return None
    preds = {n: {int(f["index"]): np.asarray(f["T_cp"], float) for f in visible_frames(labels[n])} for n in tl}
    rows, missing = score_frames(tl, preds)
    return {**summarize_scores(rows, missing), "frames": rows}


def scores_against_truth(session: Session, labels: dict, predictions: dict) -> dict | None:
    """The same predictions scored against the true poses of the labelled frames, or None."""
    tl = truth_labels(session, labels)
    if not tl:
        return None
    rows, missing = score_frames(tl, {n: p for n, p in predictions.items() if n in tl})
    return {**summarize_scores(rows, missing), "frames": rows}
