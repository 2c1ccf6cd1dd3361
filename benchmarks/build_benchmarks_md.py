"""Assemble BENCHMARKS.md from benchmarks/results/*.md (each written by a benchmark script)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ORDER = ["recon", "gt", "safag", "eval"]


def main() -> None:
    results = sorted((REPO / "benchmarks" / "results").glob("*.md"))
    key = lambda p: (next((i for i, o in enumerate(ORDER) if p.stem.startswith(o)), len(ORDER)), p.stem)
    parts = ["# Benchmarks\n\nEvery section below was written by the script named in its command line "
             "(`benchmarks/bench_*.py`); this file is assembled by `.venv/bin/python benchmarks/build_benchmarks_md.py`.\n"]
    parts += [p.read_text() for p in sorted(results, key=key)]
    (REPO / "BENCHMARKS.md").write_text("\n".join(parts))
    print(f"BENCHMARKS.md: {len(results)} sections")


if __name__ == "__main__":
    main()
