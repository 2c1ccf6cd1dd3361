"""SAFAG training throughput on 1 and 2 processes (torchrun, DistributedDataParallel, gloo on CPU), and
how far the 2-process loss curve is from the 1-process one (the same global batches).

    .venv/bin/python benchmarks/bench_ddp.py                       # the bundled model's recipe, 30 steps
    .venv/bin/python benchmarks/bench_ddp.py --steps 10 --procs 1 2 4 --config my_recipe.json

Each world size is one `torchrun --nproc_per_node N` of this script (1: the plain one-process path, no
DDP), training the bundled checkpoint's stage-1 model (safag/configs/cpu_2h.json: the paper's default
SafagConfig ran 84 s a step here) on runs/safag_data/train.npz (a generated set of random blobs
where that is missing), one torch thread per process. Steps/s counts the steps after --warmup.
Results: benchmarks/results/safag_ddp.md/.json.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, write_result  # noqa: E402

TRAIN_SET = REPO / "runs" / "safag_data" / "train.npz"
RECIPE = REPO / "safag" / "configs" / "cpu_2h.json"


def _blobs(path: Path, n: int = 96, n_points: int = 1024) -> None:
    """Random flat blobs in random poses (load_npz's layout), classes of every symmetry type."""
    import numpy as np

    from safag.data import save_npz

    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = Q, rng.normal(size=(n, 3)) * 0.05 + [0, 0, 0.6]
    pts = (rng.normal(size=(n, n_points, 3)) * [0.05, 0.02, 0.01]) @ Q.transpose(0, 2, 1) + T[:, None, :3, 3]
    save_npz(path, {"points": pts.astype(np.float32), "T_cp": T, "cls": np.arange(n) % 9})


def worker(out: Path, data: Path, recipe: Path, steps: int, batch: int, times_json: Path, reverse: bool) -> None:
    """One rank of a run (started by torchrun): train, and on rank 0 write every step's finish time.
    ``reverse``: every batch in reverse order, the same samples (the rounding-only control)."""
    from safag import train

    if reverse:
        batch_tensors = train.batch_tensors
        train.batch_tensors = lambda *a, **k: tuple(x.flip(0) for x in batch_tensors(*a, **k))
    # the hinge probe fitted after the loop is not what this measures
    train.fit_post, train._probe_set = (lambda *a, **k: None), (lambda *a, **k: None)
    stamps = []
    cfg, tcfg = train.load_recipe(recipe, steps=steps, batch_size=batch, log_every=1, ckpt_every=10 ** 9)
    t0 = time.perf_counter()
    train.run(out, data, cfg, tcfg, progress=lambda step, total, parts: stamps.append(time.perf_counter() - t0))
    if train.is_main_process():
        times_json.write_text(json.dumps(stamps))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(procs: int, data: Path, recipe: Path, steps: int, warmup: int, batch: int, tmp: Path,
            reverse: bool = False) -> dict:
    name = f"{procs}{'_reversed' if reverse else ''}"
    out, times = tmp / f"run_{name}", tmp / f"times_{name}.json"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(procs), "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(Path(__file__).resolve()), "--worker", str(out), "--data", str(data),
           "--config", str(recipe), "--steps", str(steps), "--batch", str(batch), "--times", str(times)] + (["--reverse-batch"] if reverse else [])
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - t0
    stamps = json.loads(times.read_text())
    timed = stamps[-1] - stamps[warmup - 1]
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    return {"procs": procs, "reversed_batch": reverse, "steps_per_s": (steps - warmup) / timed, "s_per_step": timed / (steps - warmup),
            "samples_per_s": batch * (steps - warmup) / timed, "wall_s": wall, "load_avg_1min_before": load,
            "loss": [r["loss"] for r in log if "loss" in r]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3, help="steps not timed (the first ones carry one-off costs)")
    ap.add_argument("--batch", type=int, default=16, help="global batch (train.batch_size), split over the processes")
    ap.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--data", type=Path, default=None, help=f"training set (default {TRAIN_SET.relative_to(REPO)})")
    ap.add_argument("--config", type=Path, default=RECIPE, help="training recipe (`model train --config`)")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--times", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--reverse-batch", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-control", action="store_true",
                    help="skip the control run (1 process, each batch reversed: what rounding alone does to the curve)")
    args = ap.parse_args()
    if args.worker is not None:
        return worker(args.worker, args.data, args.config, args.steps, args.batch, args.times, args.reverse_batch)
    if not 1 <= args.warmup < args.steps:
        ap.error("--warmup must be at least 1 and below --steps")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = args.data or (TRAIN_SET if TRAIN_SET.is_file() else None)
        if data is None:
            data = tmp / "blobs.npz"
            _blobs(data)
        rows = [measure(p, data, args.config, args.steps, args.warmup, args.batch, tmp) for p in args.procs]
        if not args.no_control:
            rows.append(measure(1, data, args.config, args.steps, args.warmup, args.batch, tmp, reverse=True))
    base = rows[0]
    for r in rows:
        r["speedup"] = r["steps_per_s"] / base["steps_per_s"]
        r["max_loss_diff_vs_first"] = max(abs(a - b) for a, b in zip(r["loss"], base["loss"]))
        r["max_loss_diff_vs_first_3_steps"] = max(abs(a - b) for a, b in zip(r["loss"][:3], base["loss"][:3]))
    from safag import train

    cfg, _ = train.load_recipe(args.config)
    shown = lambda p: p.resolve().relative_to(REPO) if p.resolve().is_relative_to(REPO) else p.name
    recipe = shown(args.config)
    md = (f"Recipe `{recipe}` (N = {cfg.n_points} points, widths {cfg.widths}, K = {cfg.n_candidates}), global batch "
          f"{args.batch} split over the processes, {args.steps} steps of which the first {args.warmup} are not timed, "
          f"one torch thread per process, gloo; data `{shown(data)}`. "
          "1 process is the plain path (no DDP). The machine's cores are shared with other work: the 1-minute load "
          "average before each run is given.\n\n"
          "| processes | steps/s | s/step | samples/s | speed-up | wall (s, incl. start-up) | load before | "
          "max loss diff vs 1 process, first 3 steps / all |\n|---|---|---|---|---|---|---|---|\n"
          + "\n".join(f"| {r['procs']}{' (batch reversed)' if r['reversed_batch'] else ''} | {r['steps_per_s']:.3f} | {r['s_per_step']:.2f} | {r['samples_per_s']:.1f} | "
                      f"{r['speedup']:.2f}x | {r['wall_s']:.0f} | {r['load_avg_1min_before']:.1f} | "
                      f"{r['max_loss_diff_vs_first_3_steps']:.1e} / {r['max_loss_diff_vs_first']:.1e} |" for r in rows)
          + "\n\nThe processes train the same global batches (batch norm over the global batch, safag/distributed.py), "
            "so the curves differ by float summation order only (each rank sums its share, then the shares are "
            "summed). Those differences start at 1e-7 and grow: the network makes discrete choices (feature-space "
            "nearest neighbours, the best of K candidates, the warm-up's best axis) that a rounding-level change can "
            "flip. The control row is one process with every batch in reverse order (the same samples, the same loss "
            "up to rounding): its difference from the first row is what rounding alone does over this many steps. It "
            "also does the first row's work, so its steps/s against the first row's shows how much timings on this "
            "shared machine vary.")
    path = write_result("safag_ddp", "SAFAG training on several processes (DDP, gloo, CPU)", md,
                        {"steps": args.steps, "warmup": args.warmup, "batch": args.batch, "data": str(data),
                         "recipe": str(recipe), "rows": rows})
    print(path.read_text())


if __name__ == "__main__":
    main()
