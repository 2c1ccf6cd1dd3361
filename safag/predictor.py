"""SAFAG as a predictor of a scene's parts: the network on every segmented part of a frame, then
the scene rules that look at several parts of one frame together (safag/scene.py): the handle
mount rule and the door handle rule. The evaluator (eval/) calls ``predict_scene``; it changes no
pose itself."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .scene import (DOOR_CLASS, DRAWER_CLASS, HANDLE_CLASSES, HOST_CLASSES, MountRule, door_side_from_handles,
                    drawer_on_front, front_at_handle, handle_on_front)


def predict_scene(items: list[dict], checkpoint=None, model_subsets: int = 0, batch_size: int = 16,
                  mount_rule: bool = True, handle_rule: bool = True, progress=None) -> tuple[dict, str, dict]:
    """Predictions for every item, the method's name, and what each rule decided.

    Returns ({part: {index: T_cp (4, 4)}}, method name, {"checkpoint", "mount_rule": [...],
    "handle_rule": [...]})."""
    preds = predict_items(items, checkpoint, model_subsets, batch_size, progress) if items else {}
    method = f"SAFAG ({Path(checkpoint).name if checkpoint else 'bundled checkpoint'})"
    source: dict = {"checkpoint": str(checkpoint) if checkpoint else "bundled"}
    if mount_rule:
        preds, source["mount_rule"] = apply_mount_rule(items, preds)
        method += " + handle mount rule"
    if handle_rule:
        preds, source["handle_rule"] = handle_side_rule(items, preds)
        method += " + door handle rule"
    return preds, method, source


def predict_items(items: list[dict], checkpoint=None, model_subsets: int = 0, batch_size: int = 16,
                  progress=None) -> dict:
    """The network (with its ensemble and post-steps) on every item. ``items`` are {"part", "class",
    "index", "points_c" (N, 3) float32 in the depth camera, metres}; ``model_subsets`` > 0 overrides
    the checkpoint's ensemble size. Returns {part: {index: T_cp (4, 4)}}."""
    from . import load_model, predict_batch

    model = load_model(checkpoint, device="cpu")
    if model_subsets:
        model.post_cfg = replace(model.post_cfg, subsets=model_subsets)
    preds: dict = {}
    batches = [items[i:i + batch_size] for i in range(0, len(items), batch_size)]
    for batch in (progress(batches, "model", len(batches)) if progress else batches):
        T = predict_batch(model, [b["points_c"] for b in batch], [b["class"] for b in batch])
        for b, T_cp in zip(batch, np.asarray(T, float)):
            preds.setdefault(b["part"], {})[b["index"]] = T_cp
    return preds


def _by_frame(items: list[dict]) -> dict[int, list[dict]]:
    by_frame: dict[int, list] = {}
    for it in items:
        by_frame.setdefault(it["index"], []).append(it)
    return by_frame


def apply_mount_rule(items: list[dict], predictions: dict, rule=None) -> tuple[dict, list[dict]]:
    """Each fixed handle's z, and its drawer's axes, from the front the handle stands on
    (safag/scene.py). A handle takes the host whose front around it has the most points; a drawer
    takes the handle most of its points surround. Returns the predictions (a new dict) and one record
    per handle-frame on a front: {"part" (the handle), "host", "index", "drawer_set"}. ``rule``: a
    ``safag.scene.MountRule`` (None: its defaults)."""

    rule = rule or MountRule()
    out = {name: dict(per) for name, per in predictions.items()}
    decisions = []
    for idx, its in sorted(_by_frame(items).items()):
        hosts = [it for it in its if it["class"] in HOST_CLASSES]
        on: list[tuple] = []  # (handle, host, front)
        for h in (it for it in its if it["class"] in HANDLE_CLASSES):
            fronts = [(host, front_at_handle(host["points_c"], h["points_c"].mean(0), rule)) for host in hosts]
            fronts = [(host, f) for host, f in fronts if f is not None]
            if fronts:
                host, f = max(fronts, key=lambda hf: hf[1].n_points)
                on.append((h, host, f))
                out[h["part"]][idx] = handle_on_front(out[h["part"]][idx], h["points_c"], f.normal_c, h["class"])
        set_by = {}  # drawer part -> the handle that set it
        for host in (it for it in hosts if it["class"] == DRAWER_CLASS):
            mine = [(h, f) for h, hh, f in on if hh is host]
            if mine:
                h, f = max(mine, key=lambda hf: hf[1].n_points)
                out[host["part"]][idx] = drawer_on_front(out[host["part"]][idx], host["points_c"], f.normal_c, f.offset_m,
                                                         rule)
                set_by[host["part"]] = h["part"]
        decisions += [{"part": h["part"], "host": host["part"], "index": idx,
                       "drawer_set": set_by.get(host["part"]) == h["part"]} for h, host, _ in on]
    return out, decisions


def handle_side_rule(items: list[dict], predictions: dict) -> tuple[dict, list[dict]]:
    """Each door's hinge side from the handles segmented in the same frame (safag/scene.py).
    Returns the predictions (a new dict) and one record per decided door-frame:
    {"part", "index", "handle", "turned"}."""
    out = {name: dict(per) for name, per in predictions.items()}
    decisions = []
    for idx, its in sorted(_by_frame(items).items()):
        handles = [it for it in its if it["class"] in HANDLE_CLASSES]
        if not handles:
            continue
        centroids = np.array([h["points_c"].mean(0) for h in handles])
        for door in (it for it in its if it["class"] == DOOR_CLASS):
            T, k, turned = door_side_from_handles(out[door["part"]][idx], door["points_c"], centroids)
            if k is not None:
                out[door["part"]][idx] = T
                decisions.append({"part": door["part"], "index": idx, "handle": handles[k]["part"], "turned": turned})
    return out, decisions
