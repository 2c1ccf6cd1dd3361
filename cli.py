"""gapart-toolkit command line: capture -> recon -> gt -> eval, plus the SAFAG model.

Thin by design: parse, validate paths, call the stage's ``run``, print a short summary.
Heavy imports (Open3D, torch) happen inside the commands so ``--help`` is instant.
Each stage owns one section below, marked by a banner comment.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Real-world ground truth and evaluation for GAPart 6D pose estimation.")
capture_app = typer.Typer(no_args_is_help=True, help="Capture RGB-D sessions (RealSense, .bag, importers, synthetic).")
import_app = typer.Typer(no_args_is_help=True, help="Import other RGB-D layouts as a session.")
gt_app = typer.Typer(no_args_is_help=True, help="Ground truth: object pose, parts, per-frame labels.")
model_app = typer.Typer(no_args_is_help=True, help="The SAFAG pose model: train and test.")
app.add_typer(capture_app, name="capture")
capture_app.add_typer(import_app, name="import")
app.add_typer(gt_app, name="gt")
app.add_typer(model_app, name="model")


def user_errors(fn):
    """Turn a ToolkitError into 'error: ...' and exit code 1; Ctrl-C into exit 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from core.errors import ToolkitError

        try:
            return fn(*args, **kwargs)
        except ToolkitError as e:
            typer.secho(f"error: {e}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1)
        except KeyboardInterrupt:
            typer.secho("interrupted", fg=typer.colors.YELLOW, err=True)
            raise typer.Exit(130)

    return wrapper


def _load_config(stage_config_cls, path: Optional[Path]):
    from core.config import load_config

    return load_config(stage_config_cls, path)


# ==== capture ==============================================================================


# ==== recon ================================================================================


# ==== gt ===================================================================================


# ==== model ================================================================================


# ==== eval, run, demo ======================================================================
def _tqdm_progress(iterable, desc: str, total: int):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False, disable=total < 2)


def _print_scores(scores: dict) -> None:
    s = scores["summary"]
    typer.echo(f"{scores['method']}: {s['overall'].get('n', 0)} part-frames scored, "
               f"{s['overall'].get('n_missing', 0)} missing, {len(scores['skipped'])} skipped")
    typer.echo(f"{'class':<20}{'n':>5}{'Re deg':>9}{'Te cm':>8}  5d2cm 5d5cm 10d5cm 10d10cm")
    for name, c in list(s["per_class"].items()) + [("mean over classes", s["mean_over_classes"])]:
        if "rot_err_deg" not in c:
            continue
        typer.echo(f"{name:<20}{c.get('n', ''):>5}{c['rot_err_deg']:>9.2f}{c['trans_err_cm']:>8.2f}  "
                   + " ".join(f"{100 * c[k]:5.1f}" for k in ("acc_5deg2cm", "acc_5deg5cm", "acc_10deg5cm", "acc_10deg10cm")))


@app.command("eval")
@user_errors
def eval_cmd(session: Path = typer.Argument(..., help="Session folder with gt/labels/"),
             checkpoint: Optional[Path] = typer.Option(None, help="SAFAG checkpoint (default: the bundled one)"),
             predictions: Optional[Path] = typer.Option(None, help="Score this predictions JSON (docs/eval.md) instead of the model"),
             out: Optional[Path] = typer.Option(None, help="Output folder (default: SESSION/eval)"),
             config: Optional[Path] = typer.Option(None, help="JSON overriding EvalConfig settings")):
    """Segment every labelled part, run SAFAG (or read --predictions), score against the labels,
    write scores.json and report.html."""
    import eval as evaluation

    cfg = _load_config(evaluation.EvalConfig, config)
    scores = evaluation.run(session, cfg, checkpoint=checkpoint, predictions=predictions, out_dir=out,
                            progress=_tqdm_progress)
    _print_scores(scores)
    typer.echo(f"report: {(out or session / 'eval') / 'report.html'}")



if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    app()
