"""gt/review.json: a person's accept / reject decision per frame (docs/gt.md, "Review").

    {"format": "gapart-review", "version": 1,
     "frames": {"12": {"decision": "reject", "note": "handle box off the handle", "time": "2026-12-17 08:10:02"}}}

A decision covers every part's label in that frame. ``load_labels`` applies it, so every reader
(eval, the BOP export) sees the same: a rejected frame is flagged with the reason "rejected in
review" and is not scored; an accepted frame is not flagged (its quality check's reasons are kept).
"""
from __future__ import annotations

import time

from ..errors import ToolkitError
from ..io import read_json, write_json_atomic

FORMAT = "gapart-review"
DECISIONS = ("accept", "reject")
REJECTED_REASON = "rejected in review"


def review_path(session):
    return session.gt_dir / "review.json"


def load_review(session) -> dict[int, dict]:
    """Frame index -> {"decision", "note", "time"}; {} when the session has no review."""
    path = review_path(session)
    if not path.is_file():
        return {}
    d = read_json(path, "review file")
    if not isinstance(d, dict) or d.get("format") != FORMAT or not isinstance(d.get("frames"), dict):
        raise ToolkitError(f"{path}: not a {FORMAT} file ({{\"format\", \"version\", \"frames\"}}); fix it or delete "
                           "it and review again (`gt review`)")
    known = {int(f["index"]) for f in session.frames}
    out = {}
    for key, v in d["frames"].items():
        where = f"{path} [frames.{key}]"
        if not str(key).isdigit() or int(key) not in known:
            raise ToolkitError(f"{where}: not a frame index of this session")
        if not isinstance(v, dict) or v.get("decision") not in DECISIONS:
            raise ToolkitError(f"{where}: needs \"decision\": \"accept\" or \"reject\", got {v!r}")
        if not isinstance(v.get("note", ""), str):
            raise ToolkitError(f"{where} [note]: must be text")
        out[int(key)] = {"decision": v["decision"], "note": v.get("note", ""), "time": str(v.get("time", ""))}
    return out


def write_review(session, decisions: dict[int, dict]) -> None:
    """Write gt/review.json (atomic); each decision {"decision", "note"?, "time"?} (time: now if absent)."""
    frames = {}
    for idx, v in sorted(decisions.items()):
        if v.get("decision") not in DECISIONS:
            raise ValueError(f"frame {idx}: decision must be one of {DECISIONS}, got {v.get('decision')!r}")
        frames[str(int(idx))] = {"decision": v["decision"], "note": v.get("note", ""),
                                 "time": v.get("time") or time.strftime("%Y-%m-%d %H:%M:%S")}
    write_json_atomic(review_path(session), {"format": FORMAT, "version": 1, "frames": frames})


def apply_review(label: dict, review: dict[int, dict]) -> dict:
    """The labels document with each reviewed frame's "review" ("accepted" / "rejected") and flag set."""
    if not review:
        return label
    frames = []
    for f in label["frames"]:
        r = review.get(int(f["index"]))
        if r is None:
            frames.append(f)
        elif r["decision"] == "reject":
            frames.append({**f, "review": "rejected", "flagged": True,
                           "reasons": [*f.get("reasons", []), REJECTED_REASON]})
        else:
            frames.append({**f, "review": "accepted", "flagged": False})
    return {**label, "frames": frames}
