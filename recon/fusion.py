"""TSDF fusion into Open3D's hash-based VoxelBlockGrid (the legacy ScalableTSDFVolume integrates
nothing in Open3D 0.20) and mesh extraction with vertex normals and colours."""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from core.camera import PinholeCamera
from core.se3 import inv_T

from .config import ReconConfig


class ColorToDepth:
    """Registers colour images to the depth camera (state: per-pixel rays of the depth camera
    already rotated into the colour camera, so a frame costs a few array operations and one remap).

    A depth pixel (u, v) with depth z is the point z * r(u, v), r = [(u-cx)/fx, (v-cy)/fy, 1]; in the
    colour camera it is z * (R_kc r) + t_kc, so only R_kc r depends on the pixel and is computed once."""

    def __init__(self, cam_d: PinholeCamera, cam_k: PinholeCamera, T_kc: np.ndarray):
        self.cam_k = cam_k
        self.identity = bool(np.allclose(T_kc, np.eye(4), atol=1e-9) and cam_k == cam_d)
        u = (np.arange(cam_d.width_px, dtype=np.float64) - cam_d.cx_px) / cam_d.fx_px
        v = (np.arange(cam_d.height_px, dtype=np.float64) - cam_d.cy_px) / cam_d.fy_px
        R = np.asarray(T_kc, dtype=np.float64)[:3, :3]
        # (3, H, W): R @ [u, v, 1] per pixel
        self.ray_k = (R[:, 0, None, None] * u[None, None, :] + R[:, 1, None, None] * v[None, :, None]
                      + R[:, 2, None, None]).astype(np.float32)
        self.t_k = np.asarray(T_kc, dtype=np.float32)[:3, 3]

    def __call__(self, color_bgr: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB, one value per depth pixel of the (H, W) depth in metres (bilinear);
        pixels without depth or outside the colour image are black. Occlusion between the two
        viewpoints is not handled (the cameras of one device sit centimetres apart)."""
        if self.identity:
            return cv2.cvtColor(color_bgr, cv2.COLOR_BGR2RGB)
        z = np.asarray(depth_m, dtype=np.float32)
        k, t, ray = self.cam_k, self.t_k, self.ray_k
        hole = z <= 0  # no reading: sample outside the image (black); depth >= 0.15 m keeps zk > 0
        zk = z * ray[2]
        zk += t[2]
        np.copyto(zk, np.float32(1.0), where=hole)
        inv = np.float32(1.0) / zk
        # in-place float32 steps: this runs for every frame at full resolution
        map_u = z * ray[0]
        map_u += t[0]
        map_u *= inv
        map_u *= np.float32(k.fx_px)
        map_u += np.float32(k.cx_px)
        map_v = z * ray[1]
        map_v += t[1]
        map_v *= inv
        map_v *= np.float32(k.fy_px)
        map_v += np.float32(k.cy_px)
        np.copyto(map_u, np.float32(-1e4), where=hole)
        out = cv2.remap(color_bgr, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)


def color_in_depth(color_bgr: np.ndarray, depth_m: np.ndarray, cam_d: PinholeCamera,
                   cam_k: PinholeCamera, T_kc: np.ndarray) -> np.ndarray:
    """Colour registered to the depth camera, (H, W, 3) uint8 RGB (one-off form of ``ColorToDepth``;
    build that once per session when registering many frames)."""
    return ColorToDepth(cam_d, cam_k, T_kc)(color_bgr, depth_m)


class TSDFFusion:
    """A growing TSDF + colour volume in the world frame (state: the voxel hash map)."""

    def __init__(self, cam_d: PinholeCamera, cfg: ReconConfig):
        self.cfg = cfg
        self.K = o3c.Tensor(cam_d.K, o3c.float64)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=cfg.voxel_size_m, block_resolution=16,
            block_count=2000)  # 80 kB per block; the hash map grows past this when needed

    def integrate(self, depth: np.ndarray, rgb: np.ndarray, T_wc: np.ndarray, depth_units_per_m: float = 1.0) -> None:
        """Fuse one frame: cropped (H, W) depth, (H, W, 3) uint8 RGB registered to it, and the camera
        pose T_wc. ``depth`` is in units of 1/depth_units_per_m metres (a session's raw depth, or
        metres with the default 1). Open3D takes (uint16 depth, uint8 colour) or (float, float): the
        raw uint16 pair skips two float conversions of the frame (the same mesh, ~30 ms a frame less
        at 1024x768); any other depth type is converted to float metres."""
        if depth.dtype == np.uint16:
            color_np = np.ascontiguousarray(rgb, dtype=np.uint8)
            depth_np = np.ascontiguousarray(depth)
        else:
            color_np = np.ascontiguousarray(rgb, dtype=np.float32) / np.float32(255.0)
            depth_np = np.ascontiguousarray(depth, dtype=np.float32) / np.float32(depth_units_per_m)
            depth_units_per_m = 1.0
        depth_t = o3d.t.geometry.Image(o3c.Tensor(depth_np))
        color = o3d.t.geometry.Image(o3c.Tensor(color_np))
        T_cw = o3c.Tensor(inv_T(T_wc), o3c.float64)
        trunc = self.cfg.trunc_voxels
        blocks = self.vbg.compute_unique_block_coordinates(depth_t, self.K, T_cw, depth_units_per_m,
                                                           self.cfg.depth_max_m, trunc)
        self.vbg.integrate(blocks, depth_t, color, self.K, T_cw, depth_units_per_m, self.cfg.depth_max_m, trunc)

    def surface(self) -> o3d.geometry.PointCloud:
        """The fused surface as a legacy point cloud with normals (world frame): zero crossings of
        voxels observed with at least weight_threshold, as the mesh."""
        return self.vbg.extract_point_cloud(weight_threshold=self.cfg.weight_threshold).to_legacy()

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """Legacy triangle mesh in the world frame with vertex normals and colours (0-1 floats)."""
        m = self.vbg.extract_triangle_mesh(weight_threshold=self.cfg.weight_threshold).to_legacy()
        if len(m.vertices) and not m.has_vertex_normals():
            m.compute_vertex_normals()
        if m.has_vertex_colors():  # averaging leaves values a hair above 1
            m.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(m.vertex_colors), 0.0, 1.0))
        return m
