"""Shared bits of the benchmark scripts: machine description and the results file.

Each ``benchmarks/bench_*.py`` writes ``benchmarks/results/NAME.md`` (and ``NAME.json``) through
``write_result``; ``python benchmarks/build_benchmarks_md.py`` assembles BENCHMARKS.md from them, so
no figure in BENCHMARKS.md is typed by hand.
"""
from __future__ import annotations

import datetime as _dt
import shlex
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"

from core.provenance import code_commit, machine_info, peak_rss_mb  # noqa: E402,F401 (peak_rss_mb: for the scripts)


def command_line() -> str:
    return " ".join([".venv/bin/python"] + [shlex.quote(a) for a in sys.argv])


def write_result(name: str, title: str, body_md: str, data: dict | None = None) -> Path:
    """Write benchmarks/results/NAME.md with the command, machine and date, plus NAME.json."""
    from core.io import write_json_atomic, write_text_atomic

    RESULTS.mkdir(parents=True, exist_ok=True)
    code = code_commit()  # before this call writes anything
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    md = (f"## {title}\n\n- Command: `{command_line()}`\n- Machine: {machine_info()}\n- Date: {stamp}\n"
          f"- Commit: {code['commit']} ({'clean tree' if code['clean'] else 'with uncommitted changes'})\n\n"
          f"{body_md.strip()}\n")
    path = RESULTS / f"{name}.md"
    write_text_atomic(path, md)
    if data is not None:
        write_json_atomic(RESULTS / f"{name}.json", {"command": command_line(), "machine": machine_info(),
                                                     "date": stamp, **code, **data})
    return path
