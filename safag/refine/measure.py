"""The refiner's measurements: what a part's own points, and the other parts of its frame, say
about its pose. Each is computed once, before the solver runs (safag/refine/solve.py), and only for
the rules its class uses (core/gapart.py). Pure functions: points (N, 3) in the camera frame, metres."""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from core.errors import ShapeError
from core.gapart import get_class

from .config import RefineConfig
from .geometry import pixel_area_weights, plane_normal, ransac_plane
from .hinge import hinge_logit


class Plane(NamedTuple):
    normal_c: np.ndarray  # (3,) unit, sign arbitrary: the robust least-squares plane of all the points
    flatness: float       # third over second singular value of the points (0: a plane)


class FrontPlane(NamedTuple):
    normal_c: np.ndarray  # (3,) unit, towards the camera (at the origin) or, for a mount, towards the handle
    offset_m: float       # the plane is normal_c @ x = offset_m
    inliers: np.ndarray   # (N,) bool: the part's own points on the plane
    share: float          # fraction of the fitted points on the plane


class MountFront(NamedTuple):
    front: FrontPlane     # the host's front around the handle (its inliers are the host's points)
    n_points: int         # host points near the handle that the plane was fitted to
    partner: int          # the other part: a handle's host, a drawer's handle (an index into the batch)


@dataclass(frozen=True)
class PartMeasurements:
    cls: str
    rules: frozenset
    points_c: np.ndarray                   # (N, 3) the points read (at most max_points)
    plane: Plane | None = None             # "plane"
    front: FrontPlane | None = None        # "front"
    hinge: tuple | None = None             # "hinge": (logit that the free edge is at the hinge frame's +y, that frame (3, 3))
    mount: MountFront | None = None        # "mounted" (a handle's host front) or "handle_front" (a drawer's handle's)
    handles_c: np.ndarray | None = None    # "handle_side": (H, 3) centroids of the handles in the same frame
    handle_parts: tuple = ()               # their indices into the batch


def front_at_handle(host_points_c: np.ndarray, handle_centroid_c: np.ndarray, cfg: RefineConfig = RefineConfig()):
    """(FrontPlane of the host's points near the handle, the handle in front of it; the number of
    those points), or None where they do not make such a front: too few, not planar, the handle not
    standing 0.5-5 cm off it, the front not facing the camera, or its points off to one side of the
    handle (a side wall, a drawer's edge strip seen obliquely)."""
    p = np.asarray(host_points_c, float)
    h = np.asarray(handle_centroid_c, float)
    if p.ndim != 2 or p.shape[1] != 3 or h.shape != (3,):
        raise ShapeError(f"need (N, 3) host points and a (3,) handle centroid, got {p.shape} and {h.shape}")
    near = np.linalg.norm(p - h, axis=1) < cfg.mount_radius_m
    if near.sum() < max(cfg.mount_min_points, 3):
        return None
    n, offset, inliers = ransac_plane(p[near], cfg.mount_plane_m)
    standoff = float(n @ h - offset)
    if standoff < 0:
        n, offset, standoff = -n, -offset, -standoff
    if inliers.mean() < cfg.mount_min_inlier_share or not cfg.mount_min_standoff_m <= standoff <= cfg.mount_max_standoff_m:
        return None
    if n @ -h < cfg.mount_min_facing_cos * np.linalg.norm(h):
        return None
    q = p[near][inliers] - h
    if np.linalg.norm(q.mean(0) - (q.mean(0) @ n) * n) > cfg.mount_max_off_centre_m:
        return None
    on = np.abs(p @ n - offset) < cfg.mount_plane_m  # all the host's points on that front
    return FrontPlane(n, float(offset), on, float(inliers.mean())), int(near.sum())


def own_measurements(points_c: np.ndarray, cls_name: str, rules: frozenset, cfg: RefineConfig, probe: dict | None) -> PartMeasurements:
    """What the part's own points give, for the rules its class uses."""
    p = np.asarray(points_c, float)
    if len(p) > cfg.max_points:
        p = p[np.random.default_rng(0).choice(len(p), cfg.max_points, replace=False)]
    plane = front = hinge = None
    if "plane" in rules:
        w = pixel_area_weights(p, cfg.normal_k, cfg.min_incidence_cos) if cfg.normal_weighting == "area" else None
        plane = Plane(*plane_normal(p, cfg.robust_iters, cfg.robust_k, w))
    if "front" in rules:
        n, offset, inliers = ransac_plane(p, cfg.front_ransac_m, cfg.front_iterations)
        front = FrontPlane(n, offset, inliers, float(inliers.mean()))
    if "hinge" in rules and probe is not None:
        hinge = hinge_logit(p, probe)
    return PartMeasurements(cls_name, rules, p, plane, front, hinge)


def scene_measurements(parts: list[PartMeasurements], frames, cfg: RefineConfig) -> list[PartMeasurements]:
    """``parts`` with what the other parts of their frame (``frames`` (B,), one id per part) say:
    a fixed handle's host front (the host of its ``mounted_on`` classes whose front around it has the
    most points), a drawer's front from the handle on it with the most such points, and a door's
    handles. A copy; parts without such a neighbour are unchanged."""
    from dataclasses import replace

    out = list(parts)
    by_frame: dict = {}
    for i, f in enumerate(frames):
        by_frame.setdefault(f, []).append(i)
    for members in by_frame.values():
        handles = [i for i in members if get_class(parts[i].cls).mounted_on]
        on: dict = {}  # handle -> MountFront on its host
        for h in handles:
            centroid = parts[h].points_c.mean(0)
            fronts = [(j, front_at_handle(parts[j].points_c, centroid, cfg)) for j in members
                      if parts[j].cls in get_class(parts[h].cls).mounted_on]
            fronts = [(j, f) for j, f in fronts if f is not None]
            if fronts:
                j, (front, n) = max(fronts, key=lambda jf: jf[1][1])
                on[h] = MountFront(front, n, j)
        for h, m in on.items():
            if "mounted" in parts[h].rules:
                out[h] = replace(out[h], mount=m)
        for j in members:
            if "handle_front" in parts[j].rules:
                mine = [(h, m) for h, m in on.items() if m.partner == j]
                if mine:
                    h, m = max(mine, key=lambda hm: hm[1].n_points)
                    out[j] = replace(out[j], mount=MountFront(m.front, m.n_points, h))
            if "handle_side" in parts[j].rules and handles:
                out[j] = replace(out[j], handles_c=np.array([parts[h].points_c.mean(0) for h in handles]),
                                 handle_parts=tuple(handles))
    return out
