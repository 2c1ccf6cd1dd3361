"""The refiner's solver: one pass over a part's measurements (safag/refine/measure.py) that turns
the network's rotation in three fixed steps, each set by the strongest measurement it has:

1. **Front axis** (the class's ``front_axis``: z, a drawer's x): first the least-squares plane,
   snapped where the part is flat ("face": signed towards the camera, or for a class whose symmetry
   flips z the sign nearest the network's), otherwise blended into the axis nearest the normal by a
   weight that falls with the cloud's flatness ("plane"); then, where there is one, the host front a
   handle stands on ("mounted", "handle_front") or else the part's own largest plane ("front", where
   it holds enough of the points and lies far from z: not the tray's floor) sets the front axis.
2. **In-plane angle** about that axis: a mounted bar's long direction in its front, else the edges
   of the smallest rectangle around the front's points ("outline"; a drawer's front points only).
3. **Hinge side** (pi about z): the handle seen on the door, which sits at its free edge
   ("handle_side"), else the hinge probe ("hinge"), which votes on the side the network chose (the
   turns of step 1 can carry y far when the network put the face on the wrong axis).

Each step reads the rotation the previous one left. The translation is kept. Pure functions."""
from __future__ import annotations

import numpy as np

from core.gapart import get_class

from .config import RefineConfig
from .geometry import axis_onto, edge_snap, flips_z, frame_from, smallest_rotation
from .measure import PartMeasurements

_TURN_Z = np.diag([-1.0, -1.0, 1.0])  # pi about the part's own z


def blend_toward_normal(R_cp: np.ndarray, normal_c: np.ndarray, flatness: float, cfg: RefineConfig = RefineConfig()) -> np.ndarray:
    """``R_cp`` with its axis nearest ``normal_c`` turned towards it by
    ``w = 1 / (1 + (flatness / flatness_scale) ** flatness_power)``; unchanged where the normal is
    further than ``max_angle_deg`` from every axis (the network disagrees about which face is seen)."""
    d = R_cp.T @ normal_c
    j = int(np.argmax(np.abs(d)))
    if np.degrees(np.arccos(min(1.0, abs(d[j])))) > cfg.max_angle_deg:
        return R_cp
    a = R_cp[:, j]
    w = 1.0 / (1.0 + (flatness / cfg.flatness_scale) ** cfg.flatness_power)
    target = (1 - w) * a + w * np.sign(d[j]) * normal_c
    return smallest_rotation(a, target / np.linalg.norm(target)) @ R_cp


def face_snap(R_cp: np.ndarray, normal_c: np.ndarray, centroid_c: np.ndarray, z_flips: bool) -> np.ndarray:
    """``R_cp`` with z on the face normal ``normal_c``, signed towards the camera (from ``centroid_c``)
    or, where ``z_flips``, the sign nearest the current z."""
    n = normal_c if normal_c @ -centroid_c > 0 else -normal_c
    if z_flips and R_cp[:, 2] @ n < 0:
        n = -n
    return axis_onto(R_cp, 2, n)


def handle_side_vote(T_cp_door: np.ndarray, door_points_c: np.ndarray, handles_c: np.ndarray,
                     cfg: RefineConfig = RefineConfig()) -> tuple:
    """(index of the handle that decides or None, True where the free edge (+y) must turn to it).
    A handle decides where it lies on the door (inside its points' x-y extent grown by
    ``side_grow_m``, within ``side_max_out_m`` of its plane) clearly to one side (|y| at least
    ``side_min_offset_m`` and |x|); of several, the one furthest from the hinge axis."""
    R, t = T_cp_door[:3, :3], T_cp_door[:3, 3]
    q_door = (np.asarray(door_points_c, float) - t) @ R
    lo, hi = q_door.min(0) - cfg.side_grow_m, q_door.max(0) + cfg.side_grow_m
    best, best_y = None, 0.0
    for i, q in enumerate((np.asarray(handles_c, float).reshape(-1, 3) - t) @ R):
        on_door = lo[0] <= q[0] <= hi[0] and lo[1] <= q[1] <= hi[1] and abs(q[2]) <= cfg.side_max_out_m
        if on_door and abs(q[1]) >= max(abs(q[0]), cfg.side_min_offset_m) and abs(q[1]) > abs(best_y):
            best, best_y = i, float(q[1])
    return best, best is not None and best_y < 0


def front_axis_step(R: np.ndarray, m: PartMeasurements, cfg: RefineConfig) -> tuple:
    """Step 1: (rotation, what set it or None). The plane (snap or blend) comes first; a host front
    or a largest plane, where there is one, then sets the front axis from there (the front's guard
    reads the plane's z, the better estimate)."""
    a = get_class(m.cls).front_axis
    by = None
    if m.plane is not None:
        n, flatness = m.plane
        if "face" in m.rules and flatness < cfg.face_flatness:
            R, by = face_snap(R, n, m.points_c.mean(0), flips_z(m.cls)), "face"
        else:
            R, by = blend_toward_normal(R, n, flatness, cfg), "plane"
    if m.mount is not None:
        return axis_onto(R, a, m.mount.front.normal_c), "mount"
    f = m.front
    if f is not None and f.share >= cfg.front_min_inliers and R[:, a] @ f.normal_c >= -0.999 \
            and np.degrees(np.arccos(min(1.0, abs(float(f.normal_c @ R[:, 2]))))) > cfg.front_guard_deg:
        return smallest_rotation(R[:, a], f.normal_c) @ R, "front"
    return R, by


def in_plane_step(R: np.ndarray, m: PartMeasurements, cfg: RefineConfig) -> tuple:
    """Step 2: (rotation, what set it or None)."""
    c = get_class(m.cls)
    a = c.front_axis
    if m.mount is not None and c.mounted_on and c.long_axis is not None:  # a bar on its host's front
        n = R[:, a]
        q = m.points_c - m.points_c.mean(0)
        q -= np.outer(q @ n, n)
        bar = np.linalg.eigh(q.T @ q)[1][:, 2]
        return frame_from(a, n, c.long_axis, bar if bar @ R[:, c.long_axis] >= 0 else -bar), "bar"
    if "outline" not in m.rules:
        return R, None
    if m.mount is not None and not c.mounted_on:  # a drawer: its points on the front its handle stands on
        pts = m.points_c[m.mount.front.inliers]
    elif a != 2:  # a drawer's cloud holds its tray too: its own front plane's points only
        pts = m.points_c[m.front.inliers] if m.front is not None else m.points_c[:0]
    else:
        pts = m.points_c
    if len(pts) < 3:
        return R, None
    return edge_snap(R, pts, a, cfg.edge_max_turn_deg), "outline"


def side_step(T: np.ndarray, m: PartMeasurements, cfg: RefineConfig, R_net: np.ndarray) -> tuple:
    """Step 3: (rotation, what decided or None, whether it turned, the deciding handle's batch index);
    ``R_net`` the network's rotation, whose free edge the probe votes on."""
    R = T[:3, :3]
    if m.handles_c is not None and len(m.handles_c):
        k, turn = handle_side_vote(T, m.points_c, m.handles_c, cfg)
        if k is not None:
            return (R @ _TURN_Z if turn else R), "handle", turn, m.handle_parts[k]
    if m.hinge is not None:
        logit, F = m.hinge
        turn = (R_net[:, 1] @ F[:, 1] > 0) != (logit > 0)
        return (R @ _TURN_Z if turn else R), "probe", bool(turn), None
    return R, None, False, None


def solve_part(T_cp: np.ndarray, m: PartMeasurements, cfg: RefineConfig = RefineConfig()) -> tuple:
    """(refined T_cp (4, 4), record {"front_axis", "in_plane", "side", "turned", "partner"}) for one
    part's network pose ``T_cp`` (4, 4) and measurements ``m``."""
    T = np.array(T_cp, float, copy=True)
    R, front_by = front_axis_step(T[:3, :3], m, cfg)
    R, plane_by = in_plane_step(R, m, cfg)
    T[:3, :3] = R
    T[:3, :3], side_by, turned, handle = side_step(T, m, cfg, np.asarray(T_cp, float)[:3, :3])
    partner = m.mount.partner if m.mount is not None else handle
    return T, {"front_axis": front_by, "in_plane": plane_by, "side": side_by, "turned": turned, "partner": partner}
