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
Pure functions: poses (4, 4) and points (N, 3) in the camera frame, metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import ShapeError

HANDLE_CLASSES = ("line_fixed_handle", "round_fixed_handle")  # the handles mounted on doors
DOOR_CLASS = "hinge_door"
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
