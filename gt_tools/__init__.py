"""Ground truth: the object's pose in the reconstruction, part boxes, per-frame part labels.

``run_object`` -> gt/object.json, ``run_part`` -> gt/parts/NAME.json, ``run_labels`` ->
gt/labels/NAME.json, gt/masks/NAME/*.png, gt/bop/. Formats: docs/gt.md.
"""
from .stage import run_labels, run_object, run_part

__all__ = ["run_object", "run_part", "run_labels"]
