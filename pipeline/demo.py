"""`demo`: a synthetic capture of the default scene, then every stage (`run`), then the report.

The parts are read from the capture's reference/ files (its GAPartNet link annotation), as a user
would define them; the synthetic truth is used only to print how far the labels are from it.
"""
from __future__ import annotations

import time
from pathlib import Path

from core.errors import ToolkitError
from core.io import read_json, write_text_atomic
from core.formats import Session
from core import formats

from . import run as pipeline
from .stamps import Stage, run_stages

DEFAULT_SCENE = "drawer_cabinet"
DEFAULT_FRAMES = 120
DEFAULT_SCALE = 0.5  # half the L515's resolution: the whole demo in minutes on 2 cores (1.0: full size)
ANNOTATION = Path("reference") / "link_annotation_gapartnet.json"
REFERENCE = Path("reference") / "object.ply"


def capture_stage(out: Path, scene: str, frames: int, seed: int, scale: float = 1.0, progress=None) -> Stage:
    import synth

    marker = out / ".demo-session"  # written before capturing: an interrupted demo capture is redone
    if (out / "session.json").exists() and not marker.exists() and not (out / ".stamp-capture.json").exists():
        raise ToolkitError(f"{out} already holds a session that `demo` did not make; give another folder "
                           "(python cli.py demo OUT)")

    def capture():
        write_text_atomic(marker, "made by `python cli.py demo`; it may overwrite this folder\n")
        # synth calls back once a frame, the pipeline's ``progress`` wraps an iterable: step through one,
        # taking its first item now (a bar counts an item when the next is asked for)
        steps = None
        if progress:
            steps = iter(progress(range(frames), "capture", frames))
            next(steps, None)
        s = synth.run(out, scene=scene, frames=frames, seed=seed, overwrite=True,
                      cfg=synth.SynthConfig(resolution_scale=scale),
                      progress=(lambda i, n: next(steps, None)) if steps else None)
        for _ in steps or ():  # run it out: a bar closes when its iteration ends
            pass
        return s
    return Stage("capture synth", out / ".stamp-capture.json", capture,
                 inputs=[], outputs=[out / "session.json", out / REFERENCE, out / ANNOTATION],
                 params={"scene": scene, "frames": frames, "seed": seed, "resolution_scale": scale})


def run_demo(out: Path, scene: str = DEFAULT_SCENE, frames: int = DEFAULT_FRAMES, seed: int = 0,
             scale: float = DEFAULT_SCALE,
             checkpoint=None, force: bool = False, progress=None, on_start=None, skip_eval: bool = False) -> dict:
    """Capture (if not current), then `run` with the scene's parts. Returns {"stages": per-stage
    results, "total_s", "label_errors": labels vs truth, "scores", "report"}."""
    from eval.truth import label_errors, scores_against_truth

    out = Path(out)
    t0 = time.perf_counter()
    stages = run_stages([capture_stage(out, scene, frames, seed, scale, progress)], force=force, on_start=on_start)
    parts = pipeline.parts_from_annotation(out)
    stages += pipeline.run(out, out / REFERENCE, parts, checkpoint=checkpoint, force=force, progress=progress,
                           on_start=on_start, skip_eval=skip_eval)
    total = time.perf_counter() - t0
    if skip_eval:
        return {"stages": stages, "total_s": total}
    session = Session.load(out)
    labels = formats.load_labels(session)
    scores = read_json(out / "eval" / "scores.json", "scores")
    preds = formats.read_predictions(out / "eval" / "predictions.json")[1]
    return {"stages": stages, "total_s": total, "parts": [p.name for p in parts],
            "label_errors": label_errors(session, labels), "scores": scores,
            "scores_vs_truth": scores_against_truth(session, labels, preds), "report": out / "eval" / "report.html"}
