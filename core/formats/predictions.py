"""The predictions JSON (docs/eval.md): per part, per frame, a predicted ``T_cp``.

    {"format": "gapart-predictions", "version": 1, "method": "my-net",
     "parts": {"drawer_0": [{"index": 3, "T_cp": [[...4x4...]]}, ...], ...}}

``index`` is a session frame index, ``T_cp`` maps the part's canonical frame into the depth camera
(metres), exactly like the labels. The eval stage writes its own model's predictions in this format.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ToolkitError
from ..io import read_json, write_json_atomic
from ..se3 import rigidity_problem

FORMAT = "gapart-predictions"
VERSION = 1
# A part's median predicted distance |t| of T_cp beyond this is refused as a unit error. No depth camera
# measures that far (L515 up to 9 m, D400s about 10 m at most, Azure Kinect about 5.5 m), so a labelled part
# cannot be 20 m away; predictions written in millimetres put a part 0.2-5 m away at 200-5000 "m" (far past
# the limit), while real outliers of a model in metres only move single frames, not a part's median.
MAX_MEDIAN_TRANSLATION_M = 20.0


def predictions_doc(method: str, predictions: dict) -> dict:
    """The JSON document for {part: {index: T_cp (4, 4)}}."""
    return {"format": FORMAT, "version": VERSION, "method": method,
            "parts": {name: [{"index": int(i), "T_cp": np.asarray(T).tolist()} for i, T in sorted(per.items())]
                      for name, per in sorted(predictions.items())}}


def write_predictions(path, method: str, predictions: dict) -> None:
    write_json_atomic(path, predictions_doc(method, predictions))


def read_predictions(path) -> tuple[str, dict]:
    """Read and check a predictions file. Returns (method, {part: {index: T_cp (4, 4)}})."""
    path = Path(path)
    doc = read_json(path, "predictions file")
    fix = "see docs/eval.md for the predictions format"
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ToolkitError(f"{path}: not a predictions file (expected \"format\": \"{FORMAT}\"; {fix})")
    if doc.get("version") != VERSION:
        raise ToolkitError(f"{path}: predictions version {doc.get('version')!r}, this toolkit reads {VERSION}")
    parts = doc.get("parts")
    if not isinstance(parts, dict):
        raise ToolkitError(f"{path} [parts]: missing or not an object of part name -> list ({fix})")
    out = {}
    for name, frames in parts.items():
        if not isinstance(frames, list):
            raise ToolkitError(f"{path} [parts.{name}]: must be a list of {{\"index\", \"T_cp\"}} ({fix})")
        per = {}
        for j, f in enumerate(frames):
            where = f"{path} [parts.{name}[{j}]]"
            if not isinstance(f, dict) or "index" not in f or "T_cp" not in f:
                raise ToolkitError(f"{where}: needs \"index\" and \"T_cp\" ({fix})")
            if not isinstance(f["index"], int) or isinstance(f["index"], bool):
                raise ToolkitError(f"{where}.index: must be an integer frame index, got {f['index']!r}")
            try:
                T = np.asarray(f["T_cp"], dtype=np.float64)
            except (TypeError, ValueError):
                raise ToolkitError(f"{where}.T_cp: not a 4x4 numeric matrix") from None
            problem = rigidity_problem(T)
            if problem:
                raise ToolkitError(f"{where}.T_cp: not a rigid transform: {problem}")
            if f["index"] in per:
                raise ToolkitError(f"{where}: a second prediction for frame {f['index']}")
            per[f["index"]] = T
        _check_translation_scale(path, name, per)
        out[name] = per
    method = doc.get("method")
    return (str(method) if method else path.stem), out


def _check_translation_scale(path, name: str, per: dict) -> None:
    """Refuse a part whose median predicted |t| is beyond any depth camera's range (millimetres, not metres)."""
    if not per:
        return
    median_m = float(np.median([np.linalg.norm(T[:3, 3]) for T in per.values()]))
    if median_m > MAX_MEDIAN_TRANSLATION_M:
        raise ToolkitError(f"{path} [parts.{name}]: the predicted translations look like millimetres: median |t| "
                           f"of T_cp is {median_m:.1f} m over {len(per)} frame(s), more than "
                           f"{MAX_MEDIAN_TRANSLATION_M:g} m, beyond any depth camera's range (T_cp is in metres, "
                           "docs/eval.md; divide the translations by 1000)")


def check_against_labels(path, predictions: dict, labels: dict, session_indices) -> None:
    """Refuse predictions for parts that have no labels or frames the session or labels lack."""
    session_indices = set(session_indices)
    for name, per in predictions.items():
        if name not in labels:
            raise ToolkitError(f"{path}: predictions for part {name!r}, which has no labels in this session "
                               f"(labelled parts: {', '.join(sorted(labels)) or 'none'})")
        labelled = {int(f["index"]) for f in labels[name]["frames"]}
        for i in sorted(per):
            if i not in session_indices:
                raise ToolkitError(f"{path}: prediction for part {name!r} at frame {i}, which this session "
                                   f"does not have (frames {min(session_indices)}..{max(session_indices)})")
            if i not in labelled:
                raise ToolkitError(f"{path}: prediction for part {name!r} at frame {i}, which its labels "
                                   f"do not cover")
