"""Interactive picking with Open3D's editing viewer (shift + left click picks, Q closes).

Without a display it says so and points to the JSON formats (docs/gt.md), which can be written by
hand or with any mesh viewer that shows coordinates.
"""
from __future__ import annotations

import os

import numpy as np

from core.errors import ToolkitError

FORMATS_HELP = ('write the JSON by hand (docs/gt.md): picks {"pairs": [{"reference": [x, y, z], '
                '"scene": {"world": [x, y, z]}}, ...]} (>= 3 pairs, not collinear); extract '
                '{"points": [[x, y, z], ...], "margin_m": 0.005}')


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def pick_points(mesh_path, title: str) -> np.ndarray:
    """Open ``mesh_path`` in VisualizerWithEditing; return the picked vertices (N, 3) in its frame."""
    import open3d as o3d

    if not has_display():
        raise ToolkitError(f"no display (DISPLAY is not set): cannot open the picking viewer; {FORMATS_HELP}")
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.vertices) == 0:
        raise ToolkitError(f"{mesh_path}: empty mesh")
    pc = o3d.geometry.PointCloud(mesh.vertices)  # the editing viewer picks points of a cloud
    if mesh.has_vertex_colors():
        pc.colors = mesh.vertex_colors
    vis = o3d.visualization.VisualizerWithEditing()
    if not vis.create_window(window_name=title):
        raise ToolkitError(f"could not open a window on display {os.environ.get('DISPLAY')}; {FORMATS_HELP}")
    vis.add_geometry(pc)
    vis.run()  # get_picked_points() before run() segfaults (PLATFORM_NOTES)
    idx = vis.get_picked_points()
    vis.destroy_window()
    return np.asarray(pc.points)[np.asarray(idx, int)] if len(idx) else np.zeros((0, 3))


def picks_from_points(ref_pts: np.ndarray, scene_pts: np.ndarray, scene_key: str = "world") -> dict:
    """A picks document from two equal-length (N, 3) lists picked in the same order."""
    if len(ref_pts) != len(scene_pts):
        raise ToolkitError(f"picked {len(ref_pts)} reference and {len(scene_pts)} scene points: pick the same "
                           "points in the same order in both windows")
    if len(ref_pts) < 3:
        raise ToolkitError(f"picked {len(ref_pts)} pairs; at least 3 are needed")
    return {"pairs": [{"reference": r.tolist(), "scene": {scene_key: s.tolist()}} for r, s in zip(ref_pts, scene_pts)]}
