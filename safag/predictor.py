"""SAFAG as a predictor of a scene's parts, for the evaluator (eval/): the network on every
segmented part, and the refiner (safag/refine) on any method's poses, with each part's frame so that
the scene rules (a handle's host front, a door's handle) apply. Items are {"part", "class", "index"
(the frame), "points_c" (N, 3) float32 in the depth camera, metres}; predictions are
{part: {index: T_cp (4, 4)}}."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def method_name(checkpoint=None) -> str:
    return f"SAFAG ({Path(checkpoint).name if checkpoint else 'bundled checkpoint'})"


def load_predictor(checkpoint=None, model_subsets: int = 0):
    """The model (``model_subsets`` > 0 overrides its ensemble size)."""
    from . import load_model

    model = load_model(checkpoint, device="cpu")
    if model_subsets:
        model.subsets = model_subsets
    return model


def network_predictions(model, items: list[dict], batch_size: int = 16, progress=None) -> dict:
    """The network with its point-subset ensemble on every item, no refiner."""
    from . import predict_batch

    preds: dict = {}
    batches = [items[i:i + batch_size] for i in range(0, len(items), batch_size)]
    for batch in (progress(batches, "model", len(batches)) if progress else batches):
        T = predict_batch(model, [b["points_c"] for b in batch], [b["class"] for b in batch], refine=False)
        for b, T_cp in zip(batch, np.asarray(T, float)):
            preds.setdefault(b["part"], {})[b["index"]] = T_cp
    return preds


def baseline_predictions(items: list[dict]) -> dict:
    """The box-fit baseline (safag/baseline.py: an oriented box of the points and the class rules, no
    network) on every item: the floor a learned method should clear on the same points."""
    from .baseline import obb_pose

    preds: dict = {}
    for it in items:
        preds.setdefault(it["part"], {})[it["index"]] = obb_pose(it["points_c"], it["class"])
    return preds


def refine_predictions(items: list[dict], predictions: dict, refine_cfg=None, hinge_probe: dict | None = None) -> tuple:
    """Any method's ``predictions`` refined (safag/refine.refine_scene) on the items' points, the
    parts of one frame together. Items without a prediction are left out. Returns (predictions, a new
    dict; one record per refined part-frame: {"part", "class", "index", "front_axis", "in_plane", "side",
    "turned", "partner" (the part whose measurement was used, or None)})."""
    from .refine import RefineConfig, refine_scene

    have = [it for it in items if it["index"] in predictions.get(it["part"], {})]
    out = {name: dict(per) for name, per in predictions.items()}
    if not have:
        return out, []
    T = np.stack([np.asarray(predictions[it["part"]][it["index"]], float) for it in have])
    refined, records = refine_scene(T, [np.asarray(it["points_c"], float) for it in have], [it["class"] for it in have],
                                    [it["index"] for it in have], refine_cfg or RefineConfig(), hinge_probe)
    for it, T_cp, rec in zip(have, refined, records):
        out[it["part"]][it["index"]] = T_cp
        rec["partner"] = have[rec["partner"]]["part"] if rec["partner"] is not None else None
    return out, [{"part": it["part"], "class": it["class"], "index": it["index"], **rec} for it, rec in zip(have, records)]


def predict_scene(items: list[dict], model, name: str, refine_cfg=None, batch_size: int = 16, progress=None) -> tuple:
    """({``name``: the network's predictions, ``name`` + " + refiner": refined with ``refine_cfg``
    (None: the model's own)}, the refiner's records)."""
    net = network_predictions(model, items, batch_size, progress) if items else {}
    refined, records = refine_predictions(items, net, refine_cfg or model.refine_cfg, model.hinge_probe)
    return {name: net, f"{name} + refiner": refined}, records
