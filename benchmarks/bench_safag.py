"""SAFAG benchmark: the bundled checkpoint against the OBB baseline on the synthetic seen/unseen test
splits (per class + mean), inference throughput at batch 1 and 16, and the paper's ablations as
short equal-budget training runs.

    .venv/bin/python benchmarks/bench_safag.py                  # tables + throughput (~2-4 min)
    .venv/bin/python benchmarks/bench_safag.py --ablations 150  # + ablations, 150 steps each
    .venv/bin/python benchmarks/bench_safag.py --quick          # 10 samples per class, 1 s timing

Needs the test sets (`python cli.py model data`). Results: benchmarks/results/safag.md/.json
(ablations: safag_ablations.md/.json).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import peak_rss_mb, write_result  # noqa: E402

ABLATIONS = [  # (name, model overrides, what the paper compares)
    ("full (HyperS3, symmetry-aware, K=64, N_eq=36)", {}),
    ("no symmetry-aware design (plain angle loss)", {"symmetry_aware": False}),
    ("plain HS layer instead of HyperS3", {"layer": "hs"}),
    ("K = 32", {"n_candidates": 32}),
    ("K = 128", {"n_candidates": 128}),
    ("N_eq = 18", {"n_eq": 18}),
    ("N_eq = 72", {"n_eq": 72}),
]
# the small network the ablations train (equal budget each; the bundled model is larger)
ABLATION_MODEL = {"n_points": 128, "widths": (32, 32, 64, 64, 128), "head_dim": 128, "support_num": 3}


def _subset(data: dict, per_class: int) -> dict:
    import numpy as np

    idx = np.concatenate([np.nonzero(data["cls"] == c)[0][:per_class] for c in np.unique(data["cls"])])
    return {k: (v[idx] if hasattr(v, "shape") else [v[i] for i in idx]) for k, v in data.items()}


def main_tables(per_class: int, seconds: float) -> tuple:
    from core.gapart import CLASS_NAMES
    from safag import evaluate
    from safag.checkpoint import load_checkpoint
    from safag.data import default_test_path, load_npz

    model, ck = load_checkpoint()
    md, out = [], {"checkpoint_meta": ck.get("meta", {}), "config": ck["config"]}
    for split in ("seen", "unseen"):
        data = _subset(load_npz(default_test_path(split)), per_class)
        t0 = time.perf_counter()
        T, axis = evaluate.predict_dataset(model, data)
        res = evaluate.score(T, data, axis)
        base = evaluate.score(evaluate.baseline_dataset(data), data)
        out[split] = {"safag": res, "obb_baseline": base, "predict_s": time.perf_counter() - t0}
        md.append(evaluate.format_table(res, f"SAFAG (bundled checkpoint), {split} split"))
        md.append(evaluate.format_table(base, f"OBB baseline (class rules), {split} split, same samples"))
        beats = [c for c in res["per_class"] if res["per_class"][c]["rot_err_deg"] < base["per_class"][c]["rot_err_deg"]]
        md.append(f"SAFAG's rotation error beats the baseline on {len(beats)}/{len(res['per_class'])} classes "
                  f"({', '.join(c for c in CLASS_NAMES if c not in beats) or 'all'} not).")
    tp = evaluate.throughput(model, seconds=seconds)
    out["throughput_cpu"] = tp
    md.append("**Inference throughput (this CPU, 1 thread per process as trained; no GPU in this session)**\n\n"
              "| batch | samples/s | ms per batch |\n|---|---|---|\n"
              + "\n".join(f"| {k.split('_')[1]} | {v['samples_per_s']:.1f} | {v['ms_per_batch']:.1f} |" for k, v in tp.items()))
    return "\n\n".join(md), out


def ablations(steps: int, per_class: int, variants=None, merge: bool = False) -> tuple:
    """Train each variant for ``steps`` steps (equal budget) and score it on the seen test subset.
    ``merge`` keeps earlier results of the same budget from benchmarks/results/safag_ablations.json
    (each row says which command measured it), so the set can be completed over several runs."""
    import json

    from benchmarks.common import RESULTS, command_line
    from safag import evaluate, train
    from safag.checkpoint import load_checkpoint
    from safag.config import SafagConfig, TrainConfig
    from safag.data import DATA_DIR, default_test_path, load_npz

    test = _subset(load_npz(default_test_path("seen")), per_class)
    budget = {"steps": steps, "model": {k: list(v) if isinstance(v, tuple) else v for k, v in ABLATION_MODEL.items()},
              "test_per_class": per_class}
    data = {}
    prev = RESULTS / "safag_ablations.json"
    if merge and prev.is_file():
        old = json.loads(prev.read_text())
        if old.get("budget") == budget:
            data = old["variants"]
    tcfg = TrainConfig(steps=steps, batch_size=16, warmup_axis_steps=max(1, steps // 8), ckpt_every=10 ** 9)
    for i, (name, over) in enumerate(ABLATIONS):
        if variants is not None and i not in variants:
            continue
        cfg = SafagConfig(**{**ABLATION_MODEL, **over})
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            train.run(Path(tmp) / "run", DATA_DIR / "train_seen.npz", cfg, tcfg)
            secs = time.perf_counter() - t0
            model, _ = load_checkpoint(Path(tmp) / "run" / "safag.pt")
        T, axis = evaluate.predict_dataset(model, test)
        data[name] = {"override": over, "mean": evaluate.score(T, test, axis)["mean"], "train_s": secs,
                      "command": command_line()}
        print(name, data[name]["mean"]["rot_err_deg"], flush=True)
    rows = []
    for name, _ in ABLATIONS:
        if name in data:
            m, secs = data[name]["mean"], data[name]["train_s"]
            rows.append(f"| {name} | {m['rot_err_deg']:.2f} | {m['rot_err_safag_deg']:.2f} | {m['trans_err_cm']:.2f} | "
                        f"{100 * m['acc_10deg10cm']:.1f}% | {secs:.0f} |")
    md = (f"Equal budget: {steps} steps x batch 16 each, model {ABLATION_MODEL}, trained on train_seen, scored on "
          f"{per_class} seen test samples per class. At this budget differences of a few degrees are within "
          "run-to-run noise.\n\n"
          "| variant | rot (deg) | rot SAFAG (deg) | trans (cm) | 10deg10cm | train (s) |\n|---|---|---|---|---|---|\n"
          + "\n".join(rows))
    if ABLATIONS[0][0] in data and ABLATIONS[1][0] in data:
        full, plain = data[ABLATIONS[0][0]]["mean"]["rot_err_deg"], data[ABLATIONS[1][0]]["mean"]["rot_err_deg"]
        md += (f"\n\nSymmetry-aware design vs plain loss: mean rotation error {full:.2f} vs {plain:.2f} deg "
               f"({100 * (full - plain) / plain:+.1f}%; the paper: -79.9% on seen).")
    missing = [n for n, _ in ABLATIONS if n not in data]
    if missing:
        md += "\n\nNot run yet (the script runs them with --variants): " + "; ".join(missing) + "."
    cmds = sorted({v.get("command", "") for v in data.values()} - {""})
    if len(cmds) > 1:
        md += "\n\nRows measured by: " + "; ".join(f"`{c}`" for c in cmds) + "."
    return md, {"budget": budget, "variants": data}


def curve(paths, per_class: int) -> tuple:
    """Mean test errors of intermediate training checkpoints (how much more training helps)."""
    from safag import evaluate
    from safag.checkpoint import read_checkpoint, load_checkpoint
    from safag.data import default_test_path, load_npz

    rows, data = [], []
    for p in paths:
        ck = read_checkpoint(p)
        step = ck.get("train", {}).get("step", ck.get("meta", {}).get("steps"))
        secs = ck.get("train", {}).get("elapsed_s", ck.get("meta", {}).get("train_time_s"))
        model, _ = load_checkpoint(p)
        r = {}
        for split in ("seen", "unseen"):
            d = _subset(load_npz(default_test_path(split)), per_class)
            T, axis = evaluate.predict_dataset(model, d)
            r[split] = evaluate.score(T, d, axis)["mean"]
        data.append({"checkpoint": str(p), "step": step, "train_s": secs, **r})
        rows.append(f"| `{p}` | {step} | {secs / 3600:.2f} | {r['seen']['rot_err_deg']:.2f} | {r['unseen']['rot_err_deg']:.2f} | "
                    f"{r['seen']['trans_err_cm']:.2f} | {r['unseen']['trans_err_cm']:.2f} |")
    md = (f"Intermediate checkpoints of the bundled run, {per_class} test samples per class and split, on the current "
          "test sets. Steps and hours count from the start of each checkpoint's own training run (a fine-tuning "
          "run started with `--init` counts from 0; safag/MODEL_CARD.md gives the stages).\n\n"
          "| checkpoint | step | train (h) | rot seen (deg) | rot unseen (deg) | trans seen (cm) | trans unseen (cm) |\n"
          "|---|---|---|---|---|---|---|\n" + "\n".join(rows))
    return md, {"points": data}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="10 samples per class, 1 s timing")
    ap.add_argument("--ablations", type=int, default=0, help="steps per ablation run (0: skip)")
    ap.add_argument("--ablation-test-per-class", type=int, default=20)
    ap.add_argument("--variants", type=str, default="", help="comma-separated ablation indices (default all): "
                    + ", ".join(f"{i} = {n}" for i, (n, _) in enumerate(ABLATIONS)))
    ap.add_argument("--merge", action="store_true", help="keep earlier ablation rows of the same budget")
    ap.add_argument("--curve", nargs="*", default=[], help="training checkpoints to score (error vs steps)")
    ap.add_argument("--skip-tables", action="store_true")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if not args.skip_tables:
        md, data = main_tables(10 if args.quick else 10 ** 6, 1.0 if args.quick else 5.0)
        md += f"\n\nBenchmark runtime {time.perf_counter() - t0:.0f} s, peak RSS {peak_rss_mb():.0f} MB."
        print(write_result("safag", "SAFAG part pose model (synthetic test splits)", md, data))
    if args.curve:
        md, data = curve(args.curve, 10)
        print(write_result("safag_curve", "SAFAG bundled run: error vs training steps", md, data))
    if args.ablations:
        t1 = time.perf_counter()
        variants = [int(v) for v in args.variants.split(",")] if args.variants else None
        md, data = ablations(args.ablations, args.ablation_test_per_class, variants, args.merge)
        md += f"\n\nAblation runtime {time.perf_counter() - t1:.0f} s."
        print(write_result("safag_ablations", "SAFAG ablations (short equal-budget runs)", md, data))


if __name__ == "__main__":
    main()
