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


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    app()
