"""The pose refiner: the network's part poses corrected by what the points measure (a plane's
normal, an outline's edges, the hinge side), one part at a time or with the other parts of its
frame. Measurements: safag/refine/measure.py; the solver and its fixed order: safag/refine/solve.py;
which rules each class uses: core/gapart.py; settings: RefineConfig.

    T = refine_poses(T_cp, points_list, class_names, cfg, hinge_probe)                # parts alone
    T, records = refine_scene(T_cp, points_list, class_names, frames, cfg, hinge_probe)  # with their frames
"""
from __future__ import annotations

import numpy as np

from core.errors import ShapeError

from .config import RefineConfig
from .measure import own_measurements, scene_measurements
from .solve import solve_part

__all__ = ["RefineConfig", "refine_poses", "refine_scene", "measure_parts", "solve_parts"]


def measure_parts(points_list, class_names, cfg: RefineConfig = RefineConfig(), hinge_probe: dict | None = None,
                  frames=None) -> list:
    """The measurements of B parts (``points_list[i]`` (N_i, 3) camera-frame metres, ``class_names[i]``);
    with ``frames`` (B,) ids, also what the other parts of each frame say."""
    if len(points_list) != len(class_names) or (frames is not None and len(frames) != len(class_names)):
        raise ShapeError(f"{len(points_list)} point sets, {len(class_names)} classes"
                         + ("" if frames is None else f", {len(frames)} frame ids"))
    table = cfg.rule_table()
    parts = [own_measurements(p, name, table[name], cfg, hinge_probe) for p, name in zip(points_list, class_names)]
    return parts if frames is None else scene_measurements(parts, list(frames), cfg)


def solve_parts(T_cp: np.ndarray, measurements: list, cfg: RefineConfig = RefineConfig()) -> tuple:
    """(refined (B, 4, 4) copy, B records) of poses ``T_cp`` (B, 4, 4) from their measurements."""
    T = np.asarray(T_cp, float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) != len(measurements):
        raise ShapeError(f"need ({len(measurements)}, 4, 4) poses, got {T.shape}")
    solved = [solve_part(T[i], m, cfg) for i, m in enumerate(measurements)]
    return (np.stack([s[0] for s in solved]) if solved else T.copy()), [s[1] for s in solved]


def refine_poses(T_cp: np.ndarray, points_list, class_names, cfg: RefineConfig = RefineConfig(),
                 hinge_probe: dict | None = None) -> np.ndarray:
    """(B, 4, 4) refined copy of B independent parts' poses (no scene rules)."""
    if len(T_cp) != len(points_list):
        raise ShapeError(f"{len(T_cp)} poses, {len(points_list)} point sets")
    return solve_parts(T_cp, measure_parts(points_list, class_names, cfg, hinge_probe), cfg)[0]


def refine_scene(T_cp: np.ndarray, points_list, class_names, frames, cfg: RefineConfig = RefineConfig(),
                 hinge_probe: dict | None = None) -> tuple:
    """(refined (B, 4, 4) copy, B records) of the parts of several frames (``frames`` (B,) ids):
    each part's own measurements and its frame's (a handle's host front, a door's handle)."""
    if len(T_cp) != len(points_list):
        raise ShapeError(f"{len(T_cp)} poses, {len(points_list)} point sets")
    return solve_parts(T_cp, measure_parts(points_list, class_names, cfg, hinge_probe, frames), cfg)
