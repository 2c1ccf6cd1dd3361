"""Scene-level cues: what another part seen in the same frame says about a part's pose.

A door's handle sits near its free edge, so a handle on the door tells which edge the hinge is on,
the choice the network and the hinge probe (safag/post.py step 2) get wrong about one time in five.
``door_side_from_handles`` reads the handles' centroids in the door's predicted frame: a handle on
the door (inside the door's points' x-y extent, grown by ``grow_m``, and within ``max_out_m`` of its
plane) that lies clearly to one side (|y| at least ``min_offset_m`` and at least |x|: a handle
beside the hinge axis says nothing about the side) must be at +y (CONVENTIONS.md: the hinge edge is
at y = -sy/2). Where it is at -y the pose turns by pi about its z, as the hinge probe's fix does.

Only the side is decided; the handle's direction is not used as the door's y, because real handles
sit anywhere along the free edge (a 37 deg tilt for one 10 cm from the top of a 40 x 30 cm door).

A fixed handle also stands on its host's front (a drawer's or a door's), and that front is a plane
the host's points give to a fraction of a degree, where the network is tens of degrees off on the
small handle clouds and on drawers seen past the training views (docs/model.md).
``front_at_handle`` fits a RANSAC plane to the host points within ``radius_m`` of the handle's
centroid and accepts it as the handle's mounting front only where the handle stands in front of it by
``min_standoff_m``-``max_standoff_m``, the plane faces the camera (a handle that is seen is on a front
that is seen), and the plane's points near the handle are centred on it (a side wall or the edge
strip of a drawer seen obliquely lies off to one side). Then:
- the handle's z is the front's normal (``handle_on_front``), and a bar handle's x is its points' long
  direction in that plane (sign nearest the network's x; the bar is C2 about z);
- a drawer's x is the front's normal (the smallest rotation from the network's), and its y and z
  then turn about x onto the front's edges, the outline of the host points on that plane
  (``drawer_on_front``, with safag/post.py's edge snap): the network's pose picks the edge.
Doors keep their own pose: step 1 of safag/post.py already turns a door's z onto its whole plane.
Pure functions: poses (4, 4) and points (N, 3) in the camera frame, metres.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from core.errors import ShapeError
from safag.post import edge_snap, ransac_plane, smallest_rotation

HANDLE_CLASSES = ("line_fixed_handle", "round_fixed_handle")  # the fixed handles, mounted on doors and drawers
DOOR_CLASS = "hinge_door"
DRAWER_CLASS = "slider_drawer"
HOST_CLASSES = (DRAWER_CLASS, DOOR_CLASS)  # the parts fixed handles are mounted on
BAR_HANDLE = "line_fixed_handle"           # the handle whose x runs along a bar
_TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])  # pi about the door's own z


@dataclass(frozen=True)
class HandleRule:
    grow_m: float = 0.02      # a handle's centroid may lie this far outside the door's points (x, y)
    max_out_m: float = 0.12   # ... and this far in front of or behind the door's plane
    min_offset_m: float = 0.02  # closer to the hinge axis than this (|y|): no decision


def door_side_from_handles(T_cp_door: np.ndarray, door_points_c: np.ndarray, handle_centroids_c: np.ndarray,
                           rule: HandleRule = HandleRule()) -> tuple[np.ndarray, int | None, bool]:
    """The door's pose with its hinge on the side away from the handle on it.

    ``T_cp_door`` (4, 4) the predicted door pose, ``door_points_c`` (N, 3) its segment,
    ``handle_centroids_c`` (H, 3) the handles' segment centroids in the same frame. Returns the pose
    (turned by pi about its z, or unchanged), the index of the handle that decided (None: none was
    on the door clearly to one side) and whether it turned the pose."""
    T = np.asarray(T_cp_door, float)
    pts = np.asarray(door_points_c, float)
    hc = np.asarray(handle_centroids_c, float).reshape(-1, 3)
    if T.shape != (4, 4) or pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ShapeError(f"need a (4, 4) door pose and (N, 3) door points, got {T.shape} and {pts.shape}")
    R, t = T[:3, :3], T[:3, 3]
    q_door = (pts - t) @ R  # in the predicted door frame
    lo, hi = q_door.min(0) - rule.grow_m, q_door.max(0) + rule.grow_m
    best, best_y = None, 0.0
    for i, q in enumerate((hc - t) @ R):
        on_door = lo[0] <= q[0] <= hi[0] and lo[1] <= q[1] <= hi[1] and abs(q[2]) <= rule.max_out_m
        if on_door and abs(q[1]) >= max(abs(q[0]), rule.min_offset_m) and abs(q[1]) > abs(best_y):
            best, best_y = i, float(q[1])
    if best is None or best_y > 0:
        return T, best, False
    return T @ _TURN_Z, best, True


@dataclass(frozen=True)
class MountRule:
    radius_m: float = 0.08        # host points this close to the handle's centroid: the front around it
    min_points: int = 20          # fewer such points: no decision (radius and count chosen on the dev scans of
                                  # docs/eval.md, seeds 2-4, not on the benchmark's)
    plane_m: float = 0.004        # RANSAC inlier distance (twice the L515-like depth noise at 0.5 m)
    min_inlier_share: float = 0.5   # the plane must hold this share of those points
    min_standoff_m: float = 0.005   # the handle's centroid stands at least this far in front of the plane ...
    max_standoff_m: float = 0.05    # ... and at most this (fixed handles stand 1-4 cm off their front)
    max_off_centre_m: float = 0.035  # the plane's points near the handle are centred on it within this (in the plane)
    min_facing_cos: float = 0.1     # the plane faces the camera: cos(normal, direction to the camera) at least this


class Front(NamedTuple):
    normal_c: np.ndarray  # (3,) unit outward normal, towards the handle
    offset_m: float       # the plane is normal_c @ x = offset_m
    n_points: int         # host points near the handle that the plane was fitted to


def front_at_handle(host_points_c: np.ndarray, handle_centroid_c: np.ndarray, rule: MountRule = MountRule()) -> Front | None:
    """The host's front the handle stands on (a ``Front``, the handle in front of it), or None where
    the host's points near the handle do not make such a front. ``host_points_c`` (N, 3),
    ``handle_centroid_c`` (3,)."""
    p = np.asarray(host_points_c, float)
    h = np.asarray(handle_centroid_c, float)
    if p.ndim != 2 or p.shape[1] != 3 or h.shape != (3,):
        raise ShapeError(f"need (N, 3) host points and a (3,) handle centroid, got {p.shape} and {h.shape}")
    near = p[np.linalg.norm(p - h, axis=1) < rule.radius_m]
    if len(near) < max(rule.min_points, 3):
        return None
    n, offset, inliers = ransac_plane(near, rule.plane_m)
    standoff = float(n @ h - offset)
    if standoff < 0:
        n, offset, standoff = -n, -offset, -standoff
    if inliers.mean() < rule.min_inlier_share or not rule.min_standoff_m <= standoff <= rule.max_standoff_m:
        return None
    if n @ -h < rule.min_facing_cos * np.linalg.norm(h):
        return None
    q = near[inliers] - h
    if np.linalg.norm(q.mean(0) - (q.mean(0) @ n) * n) > rule.max_off_centre_m:
        return None
    return Front(n, float(offset), len(near))


def _frame(x: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([x, np.cross(z, x), z], axis=1)


def handle_on_front(T_cp_handle: np.ndarray, handle_points_c: np.ndarray, normal_c: np.ndarray, cls_name: str) -> np.ndarray:
    """The handle's pose with z on its front's outward ``normal_c``: for a bar handle x along its
    points' long direction in the front's plane (sign nearest the pose's x), else turned by the
    smallest rotation. The translation is kept."""
    T = np.array(T_cp_handle, float, copy=True)
    R, n = T[:3, :3], np.asarray(normal_c, float)
    if cls_name == BAR_HANDLE:
        q = np.asarray(handle_points_c, float)
        q = q - q.mean(0)
        q -= np.outer(q @ n, n)
        bar = np.linalg.eigh(q.T @ q)[1][:, 2]
        T[:3, :3] = _frame(bar if bar @ R[:, 0] >= 0 else -bar, n)
    elif R[:, 2] @ n > -1 + 1e-9:
        T[:3, :3] = smallest_rotation(R[:, 2], n) @ R
    else:
        T[:3, :3] = R @ np.diag([1.0, -1.0, -1.0])  # z points straight away: pi about its x
    return T


def drawer_on_front(T_cp_drawer: np.ndarray, drawer_points_c: np.ndarray, normal_c: np.ndarray, offset_m: float,
                    rule: MountRule = MountRule()) -> np.ndarray:
    """The drawer's pose with x turned onto its front's outward ``normal_c`` by the smallest rotation,
    then y and z turned about x onto the front's edges: the edge snap (safag/post.py step 4) on the
    ``drawer_points_c`` within ``rule.plane_m`` of the plane. The translation is kept."""
    T = np.array(T_cp_drawer, float, copy=True)
    R, n = T[:3, :3], np.asarray(normal_c, float)
    if R[:, 0] @ n > -1 + 1e-9:
        R = smallest_rotation(R[:, 0], n) @ R
    else:
        R = R @ np.diag([-1.0, 1.0, -1.0])  # x points straight into the cabinet: pi about its y
    p = np.asarray(drawer_points_c, float)
    on = p[np.abs(p @ n - offset_m) < rule.plane_m]
    T[:3, :3] = edge_snap(R, on, axis=0) if len(on) >= 3 else R
    return T
