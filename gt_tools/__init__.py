"""Ground truth: the object's pose in the reconstruction, part boxes, per-frame part labels.

``run_object`` -> gt/object.json, ``run_part`` -> gt/parts/NAME.json, ``run_labels`` ->
gt/labels/NAME.json, gt/masks/NAME/*.png, gt/bop/. Formats: docs/gt.md. ``export_bop``: one BOP
dataset of many labelled sessions (docs/bop.md).
"""
from .export import export_bop
from .stage import run_labels, run_object, run_part

__all__ = ["run_object", "run_part", "run_labels", "export_bop"]
