"""Evaluation: named methods' part poses scored against the labels side by side, and a report.

``run(session_dir, cfg, checkpoint=None, predictions=(), model=None)`` reads gt/labels/ (and, to
segment the parts, gt/parts/ and gt/masks/); each method is the box-fit baseline (safag/baseline.py:
class rules, no network), the SAFAG network (with its ensemble), SAFAG + refiner, or a predictions
file (optionally + refiner), and all go through one path: poses, then ``score_frames``. Writes eval/scores.json, eval/report.html and the model's poses
(eval/predictions.json, eval/predictions_network.json). Formats: docs/eval.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.config import config_dict
from core.errors import ToolkitError
from core.formats import (Session, check_against_labels, load_labels, mask_path, part_size_m, read_mask,
                          read_predictions, write_predictions)
from core.io import StagedOutputs, read_json, write_json_atomic, write_text_atomic
from core.lock import writes_session
from core.repeatable import repeatable

from .scoring import is_flagged, label_uncertainty_summary, score_frames, summarize_scores, visible_frames
from core.segment import BOX_GROW_M, DEPTH_MARGIN_M, part_points_from_mask, sample_points


@dataclass(frozen=True)
class EvalConfig:
    n_points: int = 1024  # points per part sent to the model (the SAFAG/GAPartNet input size)
    depth_margin_m: float = DEPTH_MARGIN_M  # measured depth this far in front of or behind the label's box still belongs (noise)
    box_grow_m: float = BOX_GROW_M  # the box is grown by this for the pixel test (label and mask edges are not exact)
    min_points: int = 32  # fewer segmented points than this: the frame is skipped, not guessed at
    seed: int = 0  # point sampling
    batch_size: int = 32  # parts per model call
    model_subsets: int = 0  # the model's point-subset ensemble (safag/ensemble.py): 0 keeps the checkpoint's own
                            # (4 draws); 1 is about 3x faster and some degrees less accurate (BENCHMARKS.md)
    refine_predictions: bool = False  # also score each predictions file with the refiner (safag/refine) as "NAME + refiner"
    baseline: bool = True  # also score the box-fit baseline (safag/baseline.py, rules, no network) wherever the
                           # oracle segmentation runs: the floor a learned method has to beat, on the same points
    resolve_fraction: float = 0.5  # an accuracy's limits must be >= 1 / this times the labels' 95 % bounds
                                   # (their 95th percentile per class) to count as resolved (docs/uncertainty.md)
    n_gallery: int = 8  # frames drawn in the report
    gallery_width_px: int = 640  # the drawn frames are scaled to this width


SEGMENTATION = "oracle: each label's own mask and box pick the part's points"


def oracle_segmentation(session: Session, labels: dict, cfg: EvalConfig, progress=None):
    """Segmented, sampled points of every visible (part, frame), taken with the label's own mask and
    box: an oracle segmentation, so the scores measure pose estimation alone, not detection.
    Returns (items, skipped): items are {"part", "class", "index", "points_c" (n_points, 3) float32
    in the depth camera, metres, "n_segmented"}."""
    pos = {int(f["index"]): i for i, f in enumerate(session.frames)}
    cam = session.depth_camera
    rng = np.random.default_rng(cfg.seed)
    by_frame: dict[int, list] = {}
    for name, lab in labels.items():
        size = part_size_m(session, name, lab)
        for f in visible_frames(lab):
            by_frame.setdefault(int(f["index"]), []).append((name, lab["class"], f, size))
    items, skipped = [], []
    it = sorted(by_frame.items())
    for idx, entries in (progress(it, "segment", len(it)) if progress else it):
        if idx not in pos:
            raise ToolkitError(f"{session.gt_dir / 'labels'}: labels name frame {idx}, which session.json lacks; "
                               "re-run `gt labels`")
        depth = session.read_depth_m(pos[idx])
        for name, cls, f, size in entries:
            mask = read_mask(mask_path(session, name, f), depth.shape)
            pts, _ = part_points_from_mask(depth, mask, cam, np.asarray(f["T_cp"], float), size,
                                            cfg.depth_margin_m, cfg.box_grow_m)
            if len(pts) < cfg.min_points:
                skipped.append({"part": name, "class": cls, "index": idx, "n_segmented": int(len(pts)),
                                "reason": f"{len(pts)} segmented points < min_points {cfg.min_points}"})
                continue
            items.append({"part": name, "class": cls, "index": idx, "n_segmented": int(len(pts)),
                          "points_c": sample_points(pts, cfg.n_points, rng)})
    return items, skipped


def select_gallery(rows: list[dict], n: int) -> list[int]:
    """Up to ``n`` frame indices spread over the scored frames, with flagged frames given up to half."""
    idx = sorted({r["index"] for r in rows})
    flagged = sorted({r["index"] for r in rows if r["flagged"]})
    if not idx or n <= 0:
        return []
    pick = set(flagged[:: max(1, int(np.ceil(len(flagged) / max(1, n // 2))))][: n // 2])
    rest = [i for i in idx if i not in pick]
    k = n - len(pick)
    if rest and k > 0:
        pick |= {rest[int(j)] for j in np.unique(np.linspace(0, len(rest) - 1, min(k, len(rest))).round())}
    return sorted(pick)


def render_gallery(session: Session, labels: dict, predictions: dict, rows: list[dict], cfg: EvalConfig) -> list[dict]:
    import cv2

    from .draw import overlay

    pos = {int(f["index"]): i for i, f in enumerate(session.frames)}
    err = {(r["part"], r["index"]): r for r in rows}
    out = []
    for idx in select_gallery(rows, cfg.n_gallery):
        parts, caption, flagged = [], [f"<b>frame {idx}</b>"], False
        for name, lab in labels.items():
            f = next((f for f in visible_frames(lab) if int(f["index"]) == idx), None)
            if f is None:
                continue
            pred = predictions.get(name, {}).get(idx)
            parts.append({"name": name, "T_cp_label": np.asarray(f["T_cp"], float), "T_cp_pred": pred,
                          "size_m": part_size_m(session, name, lab)})
            flagged |= is_flagged(f)
            e = err.get((name, idx))
            caption.append(f"{name}: {e['rot_err_deg']:.1f}&deg; / {100 * e['trans_err_m']:.1f} cm" if e
                           else f"{name}: no prediction")
        img = overlay(session.read_color(pos[idx]), session.color_camera, session.T_kc, parts)
        scale = cfg.gallery_width_px / img.shape[1]
        if scale < 1:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        out.append({"index": idx, "jpeg": jpg.tobytes(), "flagged": flagged, "caption": " &middot; ".join(caption)})
    return out


def _check_out_dir(out: Path, option: str | None) -> None:
    """Refuse an output folder that is an existing file, or lies under one (nothing could be written)."""
    where = f"{out} [{option}]" if option else str(out)
    fix = "give the path of a folder; a missing one is created" if option else "move that file out of the session"
    if out.exists() and not out.is_dir():
        raise ToolkitError(f"{where}: is an existing file, not a folder ({fix})")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ToolkitError(f"{where}: {parent} is an existing file, not a folder ({fix})")
            break


EVAL_OUTPUTS = ("predictions.json", "predictions_network.json", "scores.json", "report.html")
REFINED = " + refiner"
BASELINE = "box-fit baseline (rules)"  # the name says it: class rules on an oriented box, not a network


def _refine_overrides(path) -> dict:
    """The refiner settings a JSON file overrides, checked against RefineConfig before any model runs."""
    if path is None:
        return {}
    from core.config import checked_config
    from safag.refine import RefineConfig

    raw = read_json(path, "refiner config")
    if not isinstance(raw, dict):
        raise ToolkitError(f"{path}: a refiner config must hold a JSON object of setting -> value")
    checked = checked_config(RefineConfig, raw, str(path))  # every key and value checked, naming the file
    return {k: getattr(checked, k) for k in raw}


def _refine_settings(predictor, overrides: dict, path):
    """The checkpoint's refiner settings with ``overrides`` applied."""
    if not overrides:
        return predictor.refine_cfg
    from core.config import checked_config
    from safag.refine import RefineConfig

    return checked_config(RefineConfig, {**config_dict(predictor.refine_cfg), **overrides}, str(path))


def _method_scores(name: str, source: dict, labels: dict, preds: dict) -> dict:
    rows, missing = score_frames(labels, preds)
    return {"name": name, **source, "summary": summarize_scores(rows, missing), "frames": rows, "missing": missing,
            "predictions": preds}


def _review_counts(labels: dict) -> dict:
    """Part-frames a person accepted or rejected (gt/review.json); rejected ones are not scored."""
    states = [f.get("review") for lab in labels.values() for f in lab["frames"] if (f.get("visible_px") or 0) > 0]
    return {"accepted": states.count("accepted"), "rejected": states.count("rejected")}


@writes_session
@repeatable  # the refiner's plane RANSAC (Open3D) repeats only on one thread (core/repeatable.py)
def run(session_dir, cfg: EvalConfig = EvalConfig(), checkpoint=None, predictions=(), model: bool | None = None,
        out_dir=None, refine_config=None, progress=None) -> dict:
    """Score named methods against the labels: the bundled model (or ``checkpoint``) as "SAFAG (...)"
    and "SAFAG (...) + refiner" when ``model`` (None: when no ``predictions`` file is given), and each
    ``predictions`` file (a path or several) under its own method name; first, wherever the oracle
    segmentation runs (the model, or ``cfg.refine_predictions``), the box-fit baseline as BASELINE
    (``cfg.baseline`` False: not).

    Writes OUT/scores.json (every method; its top-level "method", "summary", "frames" and "missing"
    are the last method's, the headline), OUT/report.html (OUT = ``out_dir`` or SESSION/eval) and,
    for the model, OUT/predictions.json (refined) and OUT/predictions_network.json. Every input is
    checked before anything is written; the outputs are staged and swapped in together, under the
    session lock. ``refine_config``: a JSON file overriding the checkpoint's refiner settings
    (safag/refine RefineConfig). Returns the scores."""
    from .report import build_report_html

    files = [predictions] if isinstance(predictions, (str, Path)) else list(predictions or ())
    model = not files if model is None else model
    session = Session.load(session_dir)
    labels = load_labels(session)
    out = Path(out_dir) if out_dir else session.eval_dir
    _check_out_dir(out, "--out" if out_dir else None)  # before the model runs: its work would be lost at the write
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise ToolkitError(f"{checkpoint}: checkpoint not found (leave --checkpoint out for the bundled model)")
    overrides = _refine_overrides(refine_config)
    indices = [int(f["index"]) for f in session.frames]
    loaded = []
    for path in files:  # all checked before the model runs
        name, preds = read_predictions(path)
        check_against_labels(path, preds, labels, indices)
        loaded.append((name, preds, {"predictions": str(path)}))
    from safag.predictor import method_name

    model_names = [method_name(checkpoint), method_name(checkpoint) + REFINED] if model else []
    segmented = bool(model or (cfg.refine_predictions and files))  # the oracle segmentation runs
    base_names = [BASELINE] if cfg.baseline and segmented else []
    names = (base_names + model_names + [n for n, _, _ in loaded]
             + ([n + REFINED for n, _, _ in loaded] if cfg.refine_predictions else []))
    clash = next((n for n in names if names.count(n) > 1), None)
    if clash is not None:  # before the model runs: every method needs its own name in scores.json
        owner = next(str(path) for path, (n, _, _) in zip(files, loaded) if clash in (n, n + REFINED))
        raise ToolkitError(f"{owner}: method name {clash!r} is already another method's (the model's, the baseline's "
                           "or another predictions file's); give each file its own \"method\"")
    items, skipped, refiner, methods, model_preds = [], [], None, [], {}
    predictor = refine_cfg = None
    if segmented:
        from safag.predictor import load_predictor

        items, skipped = oracle_segmentation(session, labels, cfg, progress)
        predictor = load_predictor(checkpoint, cfg.model_subsets)
        refine_cfg = _refine_settings(predictor, overrides, refine_config)
        refiner = {"config": config_dict(refine_cfg), "records": []}
    if base_names:  # first, so the headline (the last method) stays the model's or a file's
        from safag.predictor import baseline_predictions

        methods.append(_method_scores(BASELINE, {"rules": "safag/baseline.py"}, labels, baseline_predictions(items)))
    if model:
        from safag.predictor import predict_scene

        model_preds, refiner["records"] = predict_scene(items, predictor, model_names[0], refine_cfg, cfg.batch_size,
                                                        progress)
        src = {"checkpoint": str(checkpoint) if checkpoint else "bundled"}
        methods += [_method_scores(n, src, labels, p) for n, p in model_preds.items()]
    for name, preds, src in loaded:
        methods.append(_method_scores(name, src, labels, preds))
        if cfg.refine_predictions:
            from safag.predictor import refine_predictions

            refined, records = refine_predictions(items, preds, refine_cfg, predictor.hinge_probe)
            methods.append(_method_scores(name + REFINED, src, labels, refined))
            refiner.setdefault("records_by_method", {})[name + REFINED] = records
    head = methods[-1]
    gallery = render_gallery(session, labels, head["predictions"], head["frames"], cfg)
    methods = [{k: v for k, v in m.items() if k != "predictions"} for m in methods]
    scores = {"session": str(session.root), "method": head["name"], "config": config_dict(cfg),
              "segmentation": SEGMENTATION if items else "the predictions files' own",
              "summary": head["summary"], "frames": head["frames"], "missing": head["missing"],
              "methods": methods, "refiner": refiner, "skipped": skipped, "review": _review_counts(labels),
              "label_uncertainty": label_uncertainty_summary(labels, head["frames"], cfg.resolve_fraction)}
    html = build_report_html(scores, gallery, f"GAPart pose evaluation: {session.root.resolve().name}")
    with StagedOutputs(out.parent, f"eval-{out.name}", [f"{out.name}/{n}" for n in EVAL_OUTPUTS]) as staged:
        if model:
            (net_name, net), (ref_name, ref) = model_preds.items()
            write_predictions(staged.staged(f"{out.name}/predictions.json"), ref_name, ref)
            write_predictions(staged.staged(f"{out.name}/predictions_network.json"), net_name, net)
        write_json_atomic(staged.staged(f"{out.name}/scores.json"), scores)
        write_text_atomic(staged.staged(f"{out.name}/report.html"), html)
        staged.commit()
    return scores
