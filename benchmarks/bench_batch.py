"""Batch throughput: sessions per hour through recon -> gt -> eval on a LocalCluster of 1 and 2
workers, and each worker's peak memory (docs/batch.md).

    .venv/bin/python benchmarks/bench_batch.py [--sessions 4] [--frames 40] [--scale 0.5] [--workers 1 2]

Each worker count gets fresh copies of the same captured sessions (every stage runs), so the runs
differ only in the cluster.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.common import peak_rss_mb, write_result

SCENES = ["drawer_cabinet", "storage_box", "laptop", "bucket", "button_panel"]


def capture(base: Path, n: int, frames: int, scale: float) -> list[Path]:
    import synth

    out = []
    for i in range(n):
        scene = SCENES[i % len(SCENES)]
        root = base / f"{scene}_s{200 + i}"
        synth.run(root, scene=scene, frames=frames, seed=200 + i, cfg=synth.SynthConfig(resolution_scale=scale))
        out.append(root)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--scale", type=float, default=0.5, help="render resolution, fraction of the L515's")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    a = ap.parse_args()

    from pipeline.batch import run_batch
    from pipeline.manifest import build_item

    work = a.work or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    t0 = time.perf_counter()
    captured = capture(work / "captured", a.sessions, a.frames, a.scale)
    capture_s = time.perf_counter() - t0
    rows = []
    for n in a.workers:
        copy = work / f"w{n}"
        shutil.rmtree(copy, ignore_errors=True)
        items = []
        for i, src in enumerate(captured):
            shutil.copytree(src, copy / src.name)
            items.append(build_item({"session": src.name}, {}, copy, f"session {i + 1}"))
        summary = run_batch(items, copy / "out", n_workers=n)
        rows.append({"workers": n, "wall_s": summary["wall_s"], "failed": summary["n_failed"],
                     "sessions_per_hour": 3600 * (a.sessions - summary["n_failed"]) / summary["wall_s"],
                     "worker_peak_rss_mb": summary["worker_peak_rss_mb"],
                     "stage_s": {g: sum(st["time_s"] for s in summary["sessions"] for st in s["stages"]
                                        if (st["name"] == g if g in ("recon", "eval") else st["name"].startswith(g)))
                                 for g in ("recon", "gt", "eval")}})
        print(rows[-1], flush=True)
    base = rows[0]
    table = ["| workers | wall s | sessions / hour | speed-up | failed | worker peak memory MB | stage time s (recon / gt / eval, summed over sessions) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        st = r["stage_s"]
        table.append(f"| {r['workers']} | {r['wall_s']:.1f} | {r['sessions_per_hour']:.1f} | "
                     f"{base['wall_s'] / r['wall_s']:.2f}x | {r['failed']} | "
                     f"{', '.join(f'{m:.0f}' for m in r['worker_peak_rss_mb'])} | "
                     f"{st['recon']:.1f} / {st['gt']:.1f} / {st['eval']:.1f} |")
    body = (f"{a.sessions} synthetic sessions ({', '.join(SCENES[:a.sessions])}; {a.frames} frames each at "
            f"{a.scale:g} of the L515's resolution), captured once ({capture_s:.0f} s, not counted); each worker "
            "count runs every stage of fresh copies (`pipeline.batch.run_batch`, one single-threaded worker "
            "process per slot; wall time includes starting the cluster). Worker peak memory: each worker "
            "process's peak resident set (ru_maxrss) over all its tasks. Client process peak: "
            f"{peak_rss_mb():.0f} MB.\n\n" + "\n".join(table))
    write_result("batch", "Batch: sessions per hour and memory per worker", body,
                 {"rows": rows, "sessions": a.sessions, "frames": a.frames, "scale": a.scale})
    print(body)
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
