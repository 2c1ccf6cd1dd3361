"""Localise the object: accumulate depth in the world, fit the table plane, cluster what stands on it.

All points are in the world frame ``w`` of the reconstruction (metres).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import PinholeCamera
from core.errors import ToolkitError
from core.se3 import transform_points

from .config import ObjectConfig


@dataclass
class Localisation:
    plane_w: np.ndarray | None  # (4,) [nx, ny, nz, d], unit normal pointing up (towards the cameras);
    #                             None: the object was found from the picks (ObjectConfig.picks_crop_m)
    object_pts_w: np.ndarray   # (N, 3) points of the largest cluster above the table (or near the picks' pose)
    scene_pts_w: np.ndarray    # (M, 3) the whole accumulated cloud

    @property
    def up_w(self) -> np.ndarray:
        return self.plane_w[:3]


def voxel_down(pts: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) -> voxel-grid centroids (Open3D's legacy downsampling, the fast one)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, np.float64)))
    return np.asarray(pc.voxel_down_sample(voxel_m).points)


def frame_clouds(depths_m, T_wc_list, camera: PinholeCamera, cfg: ObjectConfig) -> list[np.ndarray]:
    """Back-project (H, W) depth frames with their camera poses: one (N_k, 3) world cloud per frame
    (each voxel-downsampled on its own). ``depths_m`` and ``T_wc_list`` are equal-length iterables;
    a None pose skips its frame."""
    chunks = []
    for depth_m, T_wc in zip(depths_m, T_wc_list):
        if T_wc is None:
            continue
        d = np.where(depth_m <= cfg.max_depth_m, depth_m, 0.0)
        pts_c, _ = camera.back_project(d, stride=cfg.pixel_stride)
        if len(pts_c):
            chunks.append(voxel_down(transform_points(T_wc, pts_c), cfg.accum_voxel_m))
    if not chunks:
        raise ToolkitError("no depth readings in any tracked frame: nothing to localise the object in")
    return chunks


def accumulate_depth(depths_m, T_wc_list, camera: PinholeCamera, cfg: ObjectConfig) -> np.ndarray:
    """Back-project (H, W) depth frames with their camera poses into one (N, 3) world cloud, one
    point per ``accum_voxel_m`` voxel however many frames saw it."""
    return voxel_down(np.concatenate(frame_clouds(depths_m, T_wc_list, camera, cfg)), cfg.accum_voxel_m)


def frame_weighted_points(frame_pts_w: np.ndarray, object_pts_w: np.ndarray, voxel_m: float) -> np.ndarray:
    """The (N, 3) per-frame points (all frames' clouds stacked) behind the object's (M, 3) voxel
    centroids: every point within a voxel diagonal of a centroid. Each frame's view of a surface then
    counts once per frame, not once per voxel: where the trajectory disagrees with itself (a segment of
    frames a few mm off the rest), a fit to these follows the majority of the frames, which the
    per-frame labels are scored on, instead of whichever copy of a surface has more area."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(object_pts_w).query(frame_pts_w, distance_upper_bound=voxel_m * np.sqrt(3.0))
    return frame_pts_w[np.isfinite(d)]


def fit_table_plane(pts_w: np.ndarray, cam_up_w: np.ndarray, cam_centres_w: np.ndarray,
                    cfg: ObjectConfig) -> np.ndarray:
    """RANSAC the table. Candidates: the largest planes whose normal is within ``plane_max_tilt_deg``
    of the cameras' mean up direction (the floor and the object's top are candidates too); the table
    is the one with the most points 0.01-0.35 m above it (the object stands on it).
    Returns [n, d] with n . p + d = 0 and the cameras on the + side."""
    import open3d as o3d

    o3d.utility.random.seed(cfg.seed)
    rest = voxel_down(pts_w, cfg.plane_voxel_m)
    all_pts = rest
    cam_up_w = np.asarray(cam_up_w, np.float64) / np.linalg.norm(cam_up_w)
    cos_tilt = np.cos(np.radians(cfg.plane_max_tilt_deg))
    cands = []  # (inliers, plane)
    for _ in range(6):  # walls of the object, the floor, the table: look at several planes
        if len(rest) < 100:
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rest))
        plane, inliers = pc.segment_plane(cfg.plane_dist_m, 3, cfg.plane_iterations)
        if len(inliers) < 100:
            break
        plane = np.asarray(plane, np.float64)
        plane /= np.linalg.norm(plane[:3])
        if np.mean(cam_centres_w @ plane[:3] + plane[3]) < 0:
            plane = -plane
        if plane[:3] @ cam_up_w >= cos_tilt:
            cands.append((len(inliers), plane))
        rest = np.delete(rest, inliers, axis=0)
    best, best_score = None, -1
    # small planes are slivers of a larger one (or clutter): only planes of a real size compete
    for n_in, plane in cands:
        if n_in < cfg.plane_min_fraction * max(c[0] for c in cands):
            continue
        h = all_pts @ plane[:3] + plane[3]
        score = int(np.count_nonzero((h >= cfg.min_height_m) & (h <= cfg.max_height_m)))
        if score > best_score:
            best, best_score = plane, score
    if best is None:
        raise ToolkitError("no table plane found under the object (a large horizontal plane below the "
                           "cameras); check the trajectory, or raise plane_max_tilt_deg in the config")
    return best


def largest_cluster(pts: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """Points of the largest DBSCAN cluster of (N, 3) points."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    labels = np.asarray(pc.cluster_dbscan(eps_m, min_points, print_progress=False))
    if labels.size == 0 or labels.max() < 0:
        return pts[:0]
    best = np.bincount(labels[labels >= 0]).argmax()
    return pts[labels == best]


def localise(pts_w: np.ndarray, cam_up_w: np.ndarray, cam_centres_w: np.ndarray,
             cfg: ObjectConfig) -> Localisation:
    """Table plane (in-situ: the floor), then the largest connected cluster 0.01-0.35 m above it
    (the paper's band; in-situ 2.5 m, with the walls removed: ``remove_walls``)."""
    plane = fit_table_plane(pts_w, cam_up_w, cam_centres_w, cfg)
    h = pts_w @ plane[:3] + plane[3]
    band = remove_walls(pts_w[(h >= cfg.min_height_m) & (h <= cfg.max_height_m)], plane[:3], cfg)
    if len(band) < cfg.cluster_min_points:
        raise ToolkitError(f"nothing stands {cfg.min_height_m}-{cfg.max_height_m} m above the table plane; "
                           "is the object in view?")
    # cluster on a coarse copy (fast), then keep every fine point near the winning cluster
    coarse = voxel_down(band, cfg.cluster_eps_m / 2.5)
    obj = largest_cluster(coarse, cfg.cluster_eps_m, cfg.cluster_min_points)
    if len(obj) == 0:
        raise ToolkitError("no object cluster above the table plane")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(obj).query(band, distance_upper_bound=cfg.cluster_eps_m)
    return Localisation(plane, band[np.isfinite(d)], pts_w)


def remove_walls(pts_w: np.ndarray, up_w: np.ndarray, cfg: ObjectConfig) -> np.ndarray:
    """(N, 3) points without the walls: the largest planes, in turn, that stand upright (normal
    within ``plane_max_tilt_deg`` of horizontal) and extend at least ``wall_min_extent_m`` along
    the floor (a room's wall, not the object's front: a kitchen cabinet unit is under 1.2 m wide).
    Stops at the first largest plane that is not such a wall. In-situ scans only: on a table the
    object stands free of walls (``wall_min_extent_m`` None: nothing removed)."""
    import open3d as o3d

    if cfg.wall_min_extent_m is None:
        return pts_w
    up_w = np.asarray(up_w, np.float64) / np.linalg.norm(up_w)
    sin_tilt = np.sin(np.radians(cfg.plane_max_tilt_deg))
    o3d.utility.random.seed(cfg.seed)
    for _ in range(4):  # a corner shows two walls; more is clutter
        small = voxel_down(pts_w, cfg.plane_voxel_m)
        if len(small) < 100:
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small))
        plane, inliers = pc.segment_plane(cfg.plane_dist_m, 3, cfg.plane_iterations)
        n = np.asarray(plane[:3], np.float64) / np.linalg.norm(plane[:3])
        along = np.cross(n, up_w)  # the wall's horizontal direction
        if abs(n @ up_w) > sin_tilt or np.linalg.norm(along) < 1e-6:
            break
        lo, hi = np.percentile(small[inliers] @ (along / np.linalg.norm(along)), [2, 98])
        if hi - lo < cfg.wall_min_extent_m:
            break
        d = np.abs(pts_w @ n + plane[3] / np.linalg.norm(plane[:3]))
        pts_w = pts_w[d > cfg.plane_dist_m]
    return pts_w


def near_reference(pts_w: np.ndarray, ref_pts_w: np.ndarray, margin_m: float) -> np.ndarray:
    """The (N, 3) points within ``margin_m`` of the (M, 3) posed reference's points: the object's
    points found from a pose (the picks') instead of a support plane."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ref_pts_w).query(pts_w, distance_upper_bound=margin_m)
    return pts_w[np.isfinite(d)]
