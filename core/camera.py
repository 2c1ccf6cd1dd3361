"""Pinhole camera model (OpenCV axes: x right, y down, z forward; no distortion).

Pixel (u, v) has its centre at integer coordinates, as in OpenCV and Open3D.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from .errors import ShapeError


@dataclass(frozen=True)
class PinholeCamera:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def problem(self) -> str | None:
        """Why these intrinsics are unusable, or None."""
        if self.width_px <= 0 or self.height_px <= 0:
            return f"image size {self.width_px}x{self.height_px} must be positive"
        for name in ("fx_px", "fy_px"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                return f"{name} = {v} must be a positive focal length in pixels"
        if not (0 <= self.cx_px <= self.width_px) or not (0 <= self.cy_px <= self.height_px):
            return f"principal point ({self.cx_px}, {self.cy_px}) lies outside the {self.width_px}x{self.height_px} image"
        return None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(int(d["width_px"]), int(d["height_px"]), float(d["fx_px"]), float(d["fy_px"]),
                   float(d["cx_px"]), float(d["cy_px"]))

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at ``factor`` times the resolution (e.g. 0.5 for half size)."""
        return PinholeCamera(int(round(self.width_px * factor)), int(round(self.height_px * factor)),
                             self.fx_px * factor, self.fy_px * factor,
                             (self.cx_px + 0.5) * factor - 0.5, (self.cy_px + 0.5) * factor - 0.5)

    def project(self, pts_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) camera-frame points. Returns (uv_px (N, 2), z_m (N,))."""
        pts_c = np.asarray(pts_c, dtype=np.float64)
        if pts_c.ndim != 2 or pts_c.shape[1] != 3:
            raise ShapeError(f"points must be (N, 3), got {pts_c.shape}")
        z = pts_c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx_px * pts_c[:, 0] / z + self.cx_px
            v = self.fy_px * pts_c[:, 1] / z + self.cy_px
        return np.stack([u, v], axis=1), z

    def back_project(self, depth_m: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Back-project a (H, W) depth image in metres (0 = no reading).

        Returns (pts_c (N, 3), pix (N, 2) integer [u, v]) for valid pixels, every ``stride``-th row
        and column.
        """
        depth_m = np.asarray(depth_m)
        if depth_m.shape != (self.height_px, self.width_px):
            raise ShapeError(f"depth is {depth_m.shape}, camera is {self.height_px}x{self.width_px}")
        d = depth_m[::stride, ::stride]
        vs, us = np.nonzero(d > 0)
        z = d[vs, us].astype(np.float64)
        us = us * stride
        vs = vs * stride
        x = (us - self.cx_px) * z / self.fx_px
        y = (vs - self.cy_px) * z / self.fy_px
        return np.stack([x, y, z], axis=1), np.stack([us, vs], axis=1)

    def back_project_pixels(self, uv_px: np.ndarray, z_m: np.ndarray) -> np.ndarray:
        """Back-project (N, 2) pixel coordinates with their depths (N,) into (N, 3) camera points."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)
        x = (uv[:, 0] - self.cx_px) * z / self.fx_px
        y = (uv[:, 1] - self.cy_px) * z / self.fy_px
        return np.stack([x, y, z], axis=1)

    def to_open3d(self):
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width_px, self.height_px, self.fx_px, self.fy_px,
                                                 self.cx_px, self.cy_px)


@functools.lru_cache(maxsize=4)
def pixel_dirs_c(camera: PinholeCamera) -> np.ndarray:
    """(H*W, 3) float32 camera-frame ray directions with z = 1 through the pixel centres at integer
    (u, v), row-major (Open3D's create_rays_pinhole puts the centres at u + 0.5 instead)."""
    uu, vv = np.meshgrid(np.arange(camera.width_px, dtype=np.float32), np.arange(camera.height_px, dtype=np.float32))
    d = np.stack([(uu - camera.cx_px) / camera.fx_px, (vv - camera.cy_px) / camera.fy_px, np.ones_like(uu)], -1)
    return d.reshape(-1, 3).astype(np.float32)


def camera_rays(camera: PinholeCamera, T_wc: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 rays [origin_w, dir_w] for Open3D's RaycastingScene; directions have unit
    camera z, so the hit distance ``t_hit`` is the z-depth."""
    d_c = pixel_dirs_c(camera)
    rays = np.empty((d_c.shape[0], 6), np.float32)
    rays[:, :3] = np.asarray(T_wc[:3, 3], np.float32)
    R = np.asarray(T_wc[:3, :3], np.float32)
    for j in range(3):  # column arithmetic: much faster than a (N, 3) @ (3, 3) matmul here
        rays[:, 3 + j] = d_c[:, 0] * R[j, 0] + d_c[:, 1] * R[j, 1] + R[j, 2]
    return rays.reshape(camera.height_px, camera.width_px, 6)


# The paper's camera: Intel RealSense L515 depth stream (1024x768, 0.25 mm units).
L515_DEPTH = PinholeCamera(1024, 768, 730.75, 732.00, 484.80, 397.42)
L515_DEPTH_SCALE_M = 0.00025
