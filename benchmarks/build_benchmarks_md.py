"""Assemble BENCHMARKS.md from benchmarks/results/*.md (each written by a benchmark script).

It opens with one table of the headline figures against their targets, each with its date and
commit (older results did not record one). A section is marked stale when the code it measures
changed after it was measured (git log of the folders in ``MEASURES``).
"""
from __future__ import annotations

import datetime as dt
import json
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
ORDER = ["recon", "gt", "gt_uncertainty", "safag", "eval", "batch"]

# result file -> the code whose change makes it stale
MEASURES = {
    "recon": ["recon", "synth", "core/camera.py", "core/se3.py"],
    "gt": ["gt_tools", "recon", "synth"],
    "gt_uncertainty": ["gt_tools", "recon", "synth", "core/uncertainty.py"],
    "safag": ["safag", "synth", "core/gapart.py", "core/segment.py"],
    "eval": ["eval", "safag", "gt_tools", "recon", "synth", "pipeline", "core/gapart.py"],
    "batch": ["pipeline", "recon", "gt_tools", "eval", "safag", "core"],
    "recon_long": ["recon", "synth", "core/camera.py", "core/se3.py"],
    "recon_insitu": ["recon", "synth", "core/camera.py", "core/se3.py", "benchmarks/recon_baselines.py"],
    "recon_insitu_tune": ["recon", "synth", "core/camera.py", "core/se3.py"],
    "safag_ddp": ["safag"],
    **{f"safag_{k}": ["safag", "synth", "core/gapart.py", "core/segment.py"]
       for k in ("losses", "refine", "compare", "curve", "diagnose", "ablations")},
    "capture": ["capture"],
    "synth": ["synth"],
}


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None and not str(r.get("session", "")).startswith("tote")]
    return sum(vals) / len(vals) if vals else None


# (result file, figure, value from its JSON, unit, target, met(value))
HEADLINES = [
    ("recon", "recon: ATE after refinement, synthetic mean", lambda d: 1000 * _mean(d["rows"], "ate_refined_m"),
     "mm", "<= 3", lambda v: v <= 3),
    ("recon", "recon: mesh Chamfer, synthetic mean", lambda d: 1000 * _mean(d["rows"], "chamfer_m"), "mm", "<= 3",
     lambda v: v <= 3),
    ("recon", "recon: time per frame, synthetic mean",
     lambda d: _mean([{**r, "t": r["ms_per_frame"]["total"]} for r in d["rows"]], "t"), "ms", "<= 250",
     lambda v: v <= 250),
    ("recon_long", "recon: 1000 frames, cost of the last 100 over the first 100 (CPU time)",
     lambda d: d["rows"][0]["frame_cpu_ratio"], "x", "<= 1.2", lambda v: v <= 1.2),
    ("recon_long", "recon: 1000 frames, peak memory", lambda d: d["rows"][0]["peak_rss_mb"], "MB", "<= 2048",
     lambda v: v <= 2048),
    ("recon_insitu", "recon: in-situ synthetic ATE (--scene in-situ)",
     lambda d: 1000 * next(r for r in d["rows"] if r["session"] == "synthetic" and r["method"].startswith("ours"))["ate_m"],
     "mm", "<= 10", lambda v: v <= 10),
    ("recon_insitu", "recon: real 1000-frame in-situ ATE (7-Scenes redkitchen, --scene in-situ)",
     lambda d: 1000 * next(r for r in d["rows"] if r["session"] == "real" and r["method"].startswith("ours"))["ate_m"],
     "mm", "<= 20", lambda v: v <= 20),
    ("gt", "gt: object registrations correct", lambda d: 100 * d["success"] / d["n"], "%", "100", lambda v: v >= 100),
    ("gt", "gt: picks, rotation error median", lambda d: d["picks_rot_median_deg"], "deg", "<= 0.5", lambda v: v <= 0.5),
    ("gt_uncertainty", "gt: labels inside their 95 % bound (held-out seeds, picks), rotation",
     lambda d: 100 * d["modes"]["picks"]["overall"]["rot_0.95"], "%", "90-98", lambda v: 90 <= v <= 98),
    ("gt_uncertainty", "gt: labels inside their 95 % bound (held-out seeds, picks), translation",
     lambda d: 100 * d["modes"]["picks"]["overall"]["trans_0.95"], "%", "90-98", lambda v: 90 <= v <= 98),
    *[("safag", f"SAFAG {name}, test_{split}, mean rot ({proto})",
       lambda d, split=split, key=key, col=col: d[split][key]["mean"][col], "deg", target, lambda v, lim=lim: v <= lim)
      for key, name, cases in (
          ("network", "network + ensemble", (("strict", "rot_err_deg", "<= 12", 12, "<= 18", 18),
                                             ("SAFAG protocol", "rot_err_safag_deg", "paper 3.23", 3.23, "paper 10.83", 10.83))),
          ("network_refiner", "network + ensemble + refiner (rules)", (("strict", "rot_err_deg", "<= 8", 8, "<= 14", 14),)))
      for proto, col, t_seen, l_seen, t_unseen, l_unseen in cases
      for split, target, lim in (("seen", t_seen, l_seen), ("unseen", t_unseen, l_unseen))],
    ("safag", "SAFAG inference, batch 16, parts/s (ensemble + refiner, 1 thread)",
     lambda d: d["throughput_cpu"]["batch_16"]["samples_per_s"], "/s", ">= 74", lambda v: v >= 74),
    ("safag", "SAFAG inference, batch 1, parts/s (ensemble + refiner, 1 thread)",
     lambda d: d["throughput_cpu"]["batch_1"]["samples_per_s"], "/s", ">= 30", lambda v: v >= 30),
    ("eval", "eval: SAFAG + refiner (rules) on pipeline labels, mean rot",
     lambda d: d["pooled_vs_labels"]["mean_over_classes"]["rot_err_deg"], "deg", "none set", None),
    ("eval", "demo: total time", lambda d: d["demo"]["total_s"], "s", "none set", None),
    ("batch", "batch: sessions per hour, 2 workers on 2 cores",
     lambda d: next(r for r in d["rows"] if r["workers"] == 2)["sessions_per_hour"], "/h", "none set", None),
    ("batch", "batch: largest worker peak memory", lambda d: max(m for r in d["rows"] for m in r["worker_peak_rss_mb"]),
     "MB", "none set", None),
    ("safag_ddp", "DDP training: 2 processes vs 1, steps/s ratio (gloo, CPU)",
     lambda d: next(r for r in d["rows"] if r["procs"] == 2 and not r["reversed_batch"])["speedup"], "x", "none set",
     None),
]


def _last_change(paths) -> dt.datetime | None:
    out = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%cI", "--", *paths],
                         capture_output=True, text=True).stdout.strip()
    return dt.datetime.fromisoformat(out) if out else None


def _measured(d: dict) -> dt.datetime | None:
    try:
        return dt.datetime.strptime(d["date"], "%Y-%m-%d %H:%M UTC").replace(tzinfo=dt.timezone.utc)
    except (KeyError, ValueError):
        return None


CODE_SUFFIXES = (".py", ".pt")  # what a result measures: source and model weights, not docs or cards


def program_of(source: str) -> str | None:
    """``source`` (Python) as its code alone: ast.dump of the parsed file with docstrings dropped
    (comments never reach the tree); None when it does not parse."""
    import ast

    try:
        tree = ast.parse(source)
    except SyntaxError:
        return None
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(getattr(body[0], "value", None), ast.Constant) and isinstance(body[0].value.value, str):
            node.body = body[1:]
    return ast.dump(tree)


def _program(commit: str, path: str) -> str | None:
    """``program_of`` a .py file at ``commit``; None when it is absent there or does not parse."""
    out = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:{path}"], capture_output=True, text=True)
    return program_of(out.stdout) if out.returncode == 0 else None


def _code_changed_since(commit: str, paths) -> list:
    """The code files under ``paths`` that differ between ``commit`` and HEAD (None: unknown commit);
    a .py file whose change is only to comments or docstrings does not count."""
    out = subprocess.run(["git", "-C", str(REPO), "diff", "--name-only", commit, "HEAD", "--", *paths],
                         capture_output=True, text=True)
    if out.returncode != 0:
        return None
    changed = [f for f in out.stdout.split() if f.endswith(CODE_SUFFIXES)]
    return [f for f in changed if not f.endswith(".py") or _program(commit, f) is None
            or _program(commit, f) != _program("HEAD", f)]


def staleness(name: str, d: dict) -> str | None:
    """Why result ``name`` is stale, or None: by the code files changed since its commit where it
    records one, else by the date of the last change to its folders."""
    if d.get("commit"):
        changed = _code_changed_since(d["commit"], MEASURES.get(name, []))
        if changed is not None:
            return (f"stale: the code it measures changed after it was measured ({', '.join(changed[:3])}"
                    + (f" and {len(changed) - 3} more" if len(changed) > 3 else "") + ")") if changed else None
    changed, measured = _last_change(MEASURES.get(name, [])), _measured(d)
    if changed and measured and changed > measured:
        return f"stale: the code it measures changed on {changed:%Y-%m-%d %H:%M} UTC, after it was measured"
    return None


def headline_table(data: dict) -> str:
    lines = ["| figure | value | target | met | measured | commit |", "|---|---|---|---|---|---|"]
    for name, figure, get, unit, target, met in HEADLINES:
        d = data.get(name)
        if d is None:
            continue
        try:
            v = get(d)
        except (KeyError, TypeError, ZeroDivisionError, StopIteration):
            continue
        ok = "-" if met is None else ("yes" if met(v) else "**no**")
        commit = d.get("commit") or "not recorded"
        if d.get("commit") and not d.get("clean", True):
            commit += " (uncommitted changes)"
        when = d.get("date", "?") + (" (stale)" if staleness(name, d) else "")
        lines.append(f"| {figure} | {v:.2f} {unit} | {target} | {ok} | {when} | {commit} |")
    return "\n".join(lines)


def main() -> None:
    results = sorted(RESULTS.glob("*.md"))
    key = lambda p: (next((i for i, o in enumerate(ORDER) if p.stem.startswith(o)), len(ORDER)), p.stem)
    data = {p.stem: json.loads(p.read_text()) for p in RESULTS.glob("*.json")}
    parts = ["# Benchmarks\n\nEvery section below was written by the script named in its command line "
             "(`benchmarks/bench_*.py`); this file is assembled by `.venv/bin/python benchmarks/build_benchmarks_md.py`.\n",
             "## Headline figures\n\n" + headline_table(data) + "\n\n'stale': the code the figure measures (the .py "
             "files and model weights of its folders; comments and docstrings aside) changed after the commit it was "
             "measured at; re-run its script.\n"]
    for p in sorted(results, key=key):
        text = p.read_text()
        why = staleness(p.stem, data.get(p.stem, {})) if p.stem in MEASURES else None
        if why:
            head, _, rest = text.partition("\n")
            text = f"{head}\n\n> **{why}.**\n{rest}"
        parts.append(text)
    (REPO / "BENCHMARKS.md").write_text("\n".join(parts))
    print(f"BENCHMARKS.md: {len(results)} sections")


if __name__ == "__main__":
    main()
