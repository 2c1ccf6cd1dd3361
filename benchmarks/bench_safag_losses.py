"""SAFAG loss ablation: the paper's candidate loss (mean over K) and rotation distance (the angle)
against the first checkpoints' (winner-takes-all, (1 - cos) / 2), each variant fine-tuned from the
bundled checkpoint for the same steps on `train` and scored on the validation sets only (val_seen,
val_unseen: network + ensemble, the headline method). The bundled checkpoint itself is the 0-step row.

    .venv/bin/python benchmarks/bench_safag_losses.py --steps 300 [--variants 0,3] [--jobs 2]

Needs `python cli.py model data --set train --set val_seen --set val_unseen`. Results:
benchmarks/results/safag_losses.md/.json.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from benchmarks.common import RESULTS, write_result

VARIANTS = [  # (name, TrainConfig overrides)
    ("winner-takes-all, chordal (the bundled checkpoint's)", {"candidate_loss": "min", "rot_distance": "chordal"}),
    ("mean over K, chordal", {"candidate_loss": "mean", "rot_distance": "chordal"}),
    ("winner-takes-all, angle", {"candidate_loss": "min", "rot_distance": "angle"}),
    ("mean over K, angle (the paper's)", {"candidate_loss": "mean", "rot_distance": "angle"}),
]
# the fine-tuning recipe every variant shares: the bundled checkpoint's last stage, uniform classes
RECIPE = {"batch_size": 16, "lr": 2e-4, "warmup_axis_steps": 0, "w_score": 1.0, "ckpt_every": 10 ** 9, "log_every": 10}


def _train_variant(args) -> dict:
    """One variant's fine-tuning run (its own process, one torch thread) -> where its weights are."""
    import torch

    from safag import train
    from safag.checkpoint import DEFAULT_CHECKPOINT, read_checkpoint, saved_config
    from safag.config import TrainConfig

    name, over, steps, train_path, out = args
    torch.set_num_threads(1)
    cfg = saved_config(read_checkpoint(DEFAULT_CHECKPOINT)["config"])
    t0 = time.perf_counter()
    train.run(out, train_path, cfg, TrainConfig(steps=steps, **RECIPE, **over), init=DEFAULT_CHECKPOINT)
    return {"name": name, "checkpoint": str(Path(out) / "safag.pt"), "train_s": time.perf_counter() - t0}


def _score(model, sets: dict, subsets: int) -> dict:
    from safag import evaluate

    out = {}
    for split, data in sets.items():
        T, axis = evaluate.predict_dataset(model, data, post=False, subsets=subsets)
        out[split] = evaluate.score(T, data, axis)["mean"]
    return out


def run(steps: int, variants, jobs: int) -> tuple:
    from concurrent.futures import ProcessPoolExecutor

    import torch

    from safag.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint
    from safag.data import DATA_DIR, load_npz, val_set_paths

    torch.set_num_threads(1)
    sets = {split: load_npz(path) for split, path in val_set_paths().items()}
    bundled, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    subsets = bundled.subsets
    rows = [{"name": "bundled checkpoint, not fine-tuned", "steps": 0, "train_s": 0.0, "val": _score(bundled, sets, subsets)}]
    with tempfile.TemporaryDirectory() as tmp:
        work = [(VARIANTS[i][0], VARIANTS[i][1], steps, DATA_DIR / "train.npz", Path(tmp) / f"v{i}") for i in variants]
        with ProcessPoolExecutor(jobs) as pool:
            runs = list(pool.map(_train_variant, work))
        for r, (_, over, *_rest) in zip(runs, work):
            model, _ = load_checkpoint(r["checkpoint"])
            rows.append({"name": r["name"], "override": over, "steps": steps, "train_s": r["train_s"],
                         "val": _score(model, sets, subsets)})
            print(r["name"], {k: round(v["rot_err_deg"], 2) for k, v in rows[-1]["val"].items()}, flush=True)
    n = {split: len(d["cls"]) for split, d in sets.items()}

    def cell(m, key):
        lo, hi = m[f"{key}_ci"]
        return f"{m[key]:.2f} [{lo:.1f}, {hi:.1f}]"
    md = (f"Each variant fine-tuned from the bundled checkpoint for {steps} steps x batch 16 on `train` "
          f"(recipe {RECIPE}, {jobs} runs side by side, one torch thread each), scored on val_seen ({n['seen']} parts) "
          f"and val_unseen ({n['unseen']}, the validation family) with the network + its {subsets}-draw ensemble "
          "(no refiner). Mean rotation error over the classes with its 95 % bootstrap interval.\n\n"
          "| variant | steps | val_seen strict (deg) | val_seen SAFAG (deg) | val_unseen strict (deg) | val_unseen SAFAG (deg) | train (s) |\n"
          "|---|---|---|---|---|---|---|\n"
          + "\n".join(f"| {r['name']} | {r['steps']} | {cell(r['val']['seen'], 'rot_err_deg')} | "
                      f"{cell(r['val']['seen'], 'rot_err_safag_deg')} | {cell(r['val']['unseen'], 'rot_err_deg')} | "
                      f"{cell(r['val']['unseen'], 'rot_err_safag_deg')} | {r['train_s']:.0f} |" for r in rows))
    return md, {"steps": steps, "recipe": RECIPE, "rows": rows}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300, help="fine-tuning steps per variant")
    ap.add_argument("--variants", type=str, default="", help="comma-separated indices into VARIANTS (default all)")
    ap.add_argument("--jobs", type=int, default=2, help="variants trained side by side")
    a = ap.parse_args()
    variants = [int(v) for v in a.variants.split(",")] if a.variants else list(range(len(VARIANTS)))
    md, data = run(a.steps, variants, a.jobs)
    print(md)
    write_result("safag_losses", "SAFAG: the paper's losses against the first checkpoints' (validation sets)", md, data)
    print(f"wrote {RESULTS / 'safag_losses.md'}")


if __name__ == "__main__":
    main()
