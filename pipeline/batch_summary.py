"""The batch summary (docs/batch.md): per session its status, stage times and label quality; per
method and class the model's accuracy pooled over sessions with the per-session spread; failures.

Written as OUT/summary.json and OUT/summary.html. Pooled figures are over every scored (session,
part, frame) of the method, as if the sessions were one; the spread is over the sessions' own
per-class means.
"""
from __future__ import annotations

import html
import time
from pathlib import Path

import numpy as np

from core.errors import ToolkitError

from .manifest import BatchItem
from .run import GROUPS

SPREAD_KEYS = ("rot_err_deg", "trans_err_cm", "acc_10deg10cm")


def label_quality(session_dir: Path) -> dict:
    """Per part of gt/labels/: visible frames, flagged frames, median depth residual (mm)."""
    from core import formats

    labels = formats.load_labels(formats.Session.load(session_dir))
    parts = {}
    for name, lab in sorted(labels.items()):
        s = lab.get("summary") or {}
        parts[name] = {"class": lab["class"], "visible_frames": s.get("visible_frames"),
                       "flagged_frames": len(s.get("flagged_frames") or []),
                       "median_depth_residual_mm": s.get("median_depth_residual_mm")}
    resid = [p["median_depth_residual_mm"] for p in parts.values() if p["median_depth_residual_mm"] is not None]
    return {"parts": parts, "flagged_frames": sum(p["flagged_frames"] for p in parts.values()),
            "median_depth_residual_mm": float(np.median(resid)) if resid else None}


def session_scores(session_dir: Path) -> list[dict]:
    """The methods of eval/scores.json: [{"name", "summary", "frames", "missing"}]."""
    from core.io import read_json

    path = Path(session_dir) / "eval" / "scores.json"
    doc = read_json(path, "scores")
    methods = doc.get("methods") if isinstance(doc, dict) else None
    if not isinstance(methods, list) or not all(isinstance(m, dict) and {"name", "summary", "frames"} <= set(m)
                                                for m in methods):
        raise ToolkitError(f"{path}: no \"methods\" list (written by an older eval); re-run `eval`")
    return methods


def pool_methods(scored: dict[str, list[dict]]) -> dict:
    """Per method name: the scores of every session's frames pooled (``summarize_scores``), and per
    class the spread of the sessions' own means. ``scored``: {session name: its methods}."""
    from eval.scoring import summarize_scores

    names = list(dict.fromkeys(m["name"] for methods in scored.values() for m in methods))
    pooled = {}
    for name in names:
        rows, missing, per_session = [], [], {}
        for session, methods in scored.items():
            for m in (m for m in methods if m["name"] == name):
                rows += [{**r, "part": f"{session}/{r['part']}"} for r in m["frames"]]
                missing += [{**r, "part": f"{session}/{r['part']}"} for r in m.get("missing", [])]
                per_session[session] = m["summary"]["per_class"]
        summary = summarize_scores(rows, missing)
        spread = {}
        for cls in summary["per_class"]:
            own = {s: pc[cls] for s, pc in per_session.items() if cls in pc and pc[cls].get("n")}
            spread[cls] = {"sessions": len(own), **{
                k: {"min": float(min(v[k] for v in own.values())), "median": float(np.median([v[k] for v in own.values()])),
                    "max": float(max(v[k] for v in own.values()))} for k in SPREAD_KEYS if own}}
        pooled[name] = {"sessions": sorted(per_session), "per_class": summary["per_class"],
                        "mean_over_classes": summary["mean_over_classes"], "overall": summary["overall"],
                        "spread": spread}
    return pooled


def summarize_batch(items: list[BatchItem], steps: list[dict], wall_s: float, cluster: dict) -> dict:
    """The summary document from the items and every task's result."""
    from core.config import config_dict

    by = {(s["session"], s["group"]): s for s in steps}
    sessions, scored, failed = [], {}, []
    for it in items:
        chain = [by.get((it.name, g)) or {"group": g, "ok": False, "error": "no result", "stages": []} for g in GROUPS]
        bad = next((c for c in chain if not c["ok"]), None)
        entry = {"name": it.name, "session": str(it.session), "ok": bad is None,
                 "failed_stage": bad and bad["group"], "error": bad and bad["error"],
                 "stages": [s for c in chain for s in c["stages"]],
                 "time_s": round(sum(c.get("time_s", 0.0) for c in chain), 2),
                 "parts": [p.name for p in it.parts], "configs": {k: config_dict(v) for k, v in it.configs.items()}}
        if bad is not None:
            failed.append({"name": it.name, "stage": bad["group"], "error": bad["error"]})
        else:
            try:
                entry["labels"] = label_quality(it.session)
                methods = session_scores(it.session)
                scored[it.name] = methods
                entry["methods"] = {m["name"]: m["summary"]["mean_over_classes"] for m in methods}
            except ToolkitError as e:
                entry.update(ok=False, failed_stage="summary", error=str(e).splitlines()[0])
                failed.append({"name": it.name, "stage": "summary", "error": entry["error"]})
        sessions.append(entry)
    rss = {}
    for s in steps:  # a worker's peak is its process's: the largest any of its tasks saw
        if "worker_pid" in s:
            rss[s["worker_pid"]] = max(rss.get(s["worker_pid"], 0.0), s.get("peak_rss_mb", 0.0))
    return {"written": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "wall_s": round(wall_s, 2),
            "cluster": cluster, "n_sessions": len(items), "n_failed": len(failed),
            "ran_stages": sum(1 for e in sessions for s in e["stages"] if s["ran"]),
            "worker_peak_rss_mb": sorted(rss.values(), reverse=True),
            "sessions": sessions, "methods": pool_methods(scored), "failed": failed}


def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def summary_html(summary: dict) -> str:
    """A self-contained page of the summary (no script, no external file)."""
    e = html.escape
    out = ["<!doctype html><meta charset='utf-8'><title>batch summary</title>",
           "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
           "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
           ".bad{color:#b00}</style>",
           f"<h1>Batch: {summary['n_sessions']} sessions, {summary['n_failed']} failed</h1>",
           f"<p>{e(summary['written'])}; {summary['wall_s']:.0f} s on {summary['cluster']['workers']} worker(s) "
           f"({e(str(summary['cluster']['scheduler']))}); stages run: {summary['ran_stages']}; worker peak memory "
           f"{', '.join(f'{m:.0f}' for m in summary['worker_peak_rss_mb']) or '-'} MB.</p>"]
    if summary["failed"]:
        out.append("<h2>Failures</h2><table><tr><th>session</th><th>stage</th><th>error</th></tr>")
        out += [f"<tr class='bad'><td>{e(f['name'])}</td><td>{e(f['stage'])}</td><td style='text-align:left'>"
                f"{e(f['error'] or '')}</td></tr>" for f in summary["failed"]]
        out.append("</table>")
    out.append("<h2>Sessions</h2><p>Label quality: frames the depth check flagged, and the median of the "
               "parts' median depth residuals. Model: each method's mean over classes (rotation error).</p>"
               "<table><tr><th>session</th><th>status</th><th>time s</th><th>stages run</th><th>flagged frames</th>"
               "<th>depth residual mm</th><th>methods (mean rot deg)</th></tr>")
    for s in summary["sessions"]:
        lab = s.get("labels") or {}
        meth = "; ".join(f"{e(k)}: {_f(v.get('rot_err_deg'))}" for k, v in (s.get("methods") or {}).items())
        status = "ok" if s["ok"] else f"<span class='bad'>failed at {e(str(s['failed_stage']))}</span>"
        out.append(f"<tr><td>{e(s['name'])}</td><td>{status}</td><td>{s['time_s']:.1f}</td>"
                   f"<td>{sum(1 for st in s['stages'] if st['ran'])}/{len(s['stages'])}</td>"
                   f"<td>{_f(lab.get('flagged_frames'), '{}')}</td><td>{_f(lab.get('median_depth_residual_mm'))}</td>"
                   f"<td style='text-align:left'>{meth}</td></tr>")
    out.append("</table>")
    for name, m in summary["methods"].items():
        out.append(f"<h2>{e(name)}: pooled over {len(m['sessions'])} session(s)</h2>"
                   "<p>Pooled: every scored part-frame of every session together. Spread: min / median / max "
                   "of the sessions' own class means.</p><table><tr><th>class</th><th>n</th><th>rot deg</th>"
                   "<th>trans cm</th><th>10deg10cm %</th><th>sessions</th><th>rot deg per session</th></tr>")
        for cls, v in m["per_class"].items():
            sp = m["spread"].get(cls, {})
            r = sp.get("rot_err_deg")
            per_session = "-" if r is None else f"{r['min']:.1f} / {r['median']:.1f} / {r['max']:.1f}"
            out.append(f"<tr><td>{e(cls)}</td><td>{v['n']}</td><td>{_f(v.get('rot_err_deg'))}</td>"
                       f"<td>{_f(v.get('trans_err_cm'))}</td><td>{_f(100 * v['acc_10deg10cm'], '{:.1f}')}</td>"
                       f"<td>{sp.get('sessions', 0)}</td><td>{per_session}</td></tr>")
        mo = m["mean_over_classes"]
        out.append(f"<tr><th>mean over classes</th><td></td><td>{_f(mo.get('rot_err_deg'))}</td>"
                   f"<td>{_f(mo.get('trans_err_cm'))}</td><td>{_f(100 * mo['acc_10deg10cm'], '{:.1f}') if 'acc_10deg10cm' in mo else '-'}</td>"
                   "<td></td><td></td></tr></table>")
    return "\n".join(out) + "\n"


def write_summary(out_dir: Path, summary: dict) -> None:
    from core.io import write_json_atomic, write_text_atomic

    write_json_atomic(Path(out_dir) / "summary.json", summary)
    write_text_atomic(Path(out_dir) / "summary.html", summary_html(summary))
