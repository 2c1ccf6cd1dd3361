"""Depth image -> cropped tracking cloud in the camera frame (with normals), table plane removed."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from core.camera import PinholeCamera
from core.errors import ShapeError
from core.repeatable import open3d_parallel

from .config import ReconConfig


def in_crop_box(x_m: np.ndarray, y_m: np.ndarray, z_m: np.ndarray, cfg: ReconConfig) -> np.ndarray:
    """Mask of the camera-frame coordinates (any equal shapes, metres) inside the depth range and
    the x/y pass-through box."""
    return ((z_m >= cfg.depth_min_m) & (z_m <= cfg.depth_max_m)
            & (x_m >= cfg.crop_x_m[0]) & (x_m <= cfg.crop_x_m[1])
            & (y_m >= cfg.crop_y_m[0]) & (y_m <= cfg.crop_y_m[1]))


def crop_depth(depth_m: np.ndarray, cam: PinholeCamera, cfg: ReconConfig) -> np.ndarray:
    """(H, W) depth in metres with readings outside the depth range or the x/y pass-through box
    (camera frame) set to 0. Returns a new float32 array."""
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.shape != (cam.height_px, cam.width_px):
        raise ShapeError(f"depth is {depth_m.shape}, camera is {cam.height_px}x{cam.width_px}")
    u = (np.arange(cam.width_px, dtype=np.float32) - cam.cx_px) / cam.fx_px  # x / z per column
    v = (np.arange(cam.height_px, dtype=np.float32) - cam.cy_px) / cam.fy_px  # y / z per row
    x = depth_m * u[None, :]
    y = depth_m * v[:, None]
    return np.where(in_crop_box(x, y, depth_m, cfg), depth_m, np.float32(0.0))


def crop_raw_depth(raw: np.ndarray, depth_scale_m: float, cam: PinholeCamera,
                   cfg: ReconConfig) -> tuple[np.ndarray, np.ndarray]:
    """A frame's (H, W) raw depth (session units of ``depth_scale_m`` metres) cropped (``crop_depth``).
    Returns (depth in metres, float32; the raw depth, uint16, with cropped readings 0): the tracking
    pass and the fusion pass both crop through here, so they see the same values."""
    depth_m = crop_depth(raw.astype(np.float32) * np.float32(depth_scale_m), cam, cfg)
    return depth_m, np.where(depth_m > 0, raw, np.uint16(0))


def fit_table_plane(pts_c: np.ndarray, cfg: ReconConfig, hint: np.ndarray | None = None, seed: int = 0):
    """RANSAC plane on a ``plane_voxel_m`` copy of (N, 3) camera points.

    Without ``hint`` the largest plane, kept when it holds at least plane_min_fraction of the points.
    With ``hint`` (4,) (the table predicted from the previous frames) only points within
    plane_hint_m of it are searched and the plane must lie within plane_hint_deg of it, so a large
    face of the object is never taken for the table. Returns (plane (4,) [a, b, c, d], unit normal,
    or None; fraction of the voxel cloud on it; (M, 3) its inliers in the voxel cloud, empty if None)."""
    none = np.zeros((0, 3))
    if len(pts_c) < 3:
        return None, 0.0, none
    small = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_c)).voxel_down_sample(cfg.plane_voxel_m).points)
    n_all = len(small)
    if hint is not None:
        small = small[np.abs(small @ hint[:3] + hint[3]) < cfg.plane_hint_m]
    if len(small) < 10:
        return None, 0.0, none
    o3d.utility.random.seed(seed)  # reproducible RANSAC (on one thread: recon.run holds core.repeatable)
    plane, inliers = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small)).segment_plane(
        cfg.plane_distance_m, 3, cfg.plane_iterations)
    plane = np.asarray(plane, dtype=np.float64)
    plane /= np.linalg.norm(plane[:3])
    fraction = len(inliers) / n_all
    if hint is None:
        ok = fraction >= cfg.plane_min_fraction
    else:
        ok = abs(plane[:3] @ hint[:3]) > np.cos(np.radians(cfg.plane_hint_deg)) and fraction >= 0.02
    return (plane, fraction, small[inliers]) if ok else (None, fraction, none)


def plane_to_frame(plane_b: np.ndarray, T_ab: np.ndarray) -> np.ndarray:
    """Plane [n, d] (n . p + d = 0) given in frame b, expressed in frame a."""
    n_a = T_ab[:3, :3] @ plane_b[:3]
    return np.append(n_a, plane_b[3] - n_a @ T_ab[:3, 3])


@dataclass
class TrackingCloud:
    """One frame's tracking clouds in its camera frame: ``fine`` at track_voxel_m, ``coarse`` at
    twice that. ``plane`` is the removed plane or None, ``table_pts`` (M, 3) the plane's inliers at
    plane_voxel_m (for the frame-to-model refinement; empty without a plane). Normals (facing the camera) are computed
    only when the frame serves as an ICP target (``ensure_normals``): most frames never do.
    ``fine`` is None once a frame that did not become a keyframe is tracked (``for_refinement``)."""
    fine: o3d.geometry.PointCloud | None
    coarse: o3d.geometry.PointCloud
    plane: np.ndarray | None
    plane_fraction: float
    normal_radius_m: float
    voxel_m: float  # of the fine cloud; the coarse one has twice this
    table_pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    fpfh: object = None  # FPFH features of ``coarse`` once computed (odometry.fpfh_features)

    def __len__(self) -> int:
        return len(self.fine.points)

    def for_refinement(self) -> "TrackingCloud":
        """This frame without its fine cloud: the refinement, its target and the pose check read
        only ``coarse``, ``plane`` and ``table_pts`` of a frame that is not a keyframe, and the fine
        cloud is most of a frame's points (kept for every frame, 1000 frames at 640x480 held ~0.3 GB)."""
        return TrackingCloud(None, self.coarse, self.plane, self.plane_fraction, self.normal_radius_m,
                             self.voxel_m, self.table_pts)

    def ensure_normals(self) -> "TrackingCloud":
        if not self.fine.has_normals():
            with open3d_parallel():  # each point's normal on its own: the same on any number of threads
                self.fine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius_m, max_nn=20))
                self.fine.orient_normals_towards_camera_location(np.zeros(3))
            self.coarse = self.fine.voxel_down_sample(2 * self.voxel_m)  # averages the normals
            self.coarse.normalize_normals()
        return self



def tracking_cloud(depth_m: np.ndarray, cam: PinholeCamera, cfg: ReconConfig,
                   plane_hint: np.ndarray | None = None) -> TrackingCloud:
    """Tracking cloud of a *cropped* (H, W) depth image (see ``crop_depth``), camera frame, with the
    table plane removed (``plane_hint``: the predicted table plane in this camera frame, or None)."""
    pts_c, _ = cam.back_project(depth_m, stride=cfg.pixel_stride)
    plane, fraction, table = None, 0.0, np.zeros((0, 3))
    if cfg.plane_removal:
        plane, fraction, table = fit_table_plane(pts_c, cfg, plane_hint)
        if plane is not None:
            pts_c = pts_c[np.abs(pts_c @ plane[:3] + plane[3]) > cfg.plane_distance_m]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_c))
    fine = pcd.voxel_down_sample(cfg.track_voxel_m)
    return TrackingCloud(fine, fine.voxel_down_sample(2 * cfg.track_voxel_m), plane, fraction,
                         cfg.normal_radius_m, cfg.track_voxel_m, table)
