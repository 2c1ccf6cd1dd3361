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


def color_in_depth(color_bgr: np.ndarray, depth_m: np.ndarray, cam_d: PinholeCamera,
                   cam_k: PinholeCamera, T_kc: np.ndarray) -> np.ndarray:
    """Colour registered to the depth camera: (H, W, 3) uint8 RGB, one value per depth pixel.

    Each depth pixel with a reading is moved into the colour camera by ``T_kc`` and sampled there
    (bilinear); pixels without depth or outside the colour image are black. Occlusion between the two
    viewpoints is not handled (the cameras of one device sit centimetres apart)."""
    rgb = cv2.cvtColor(color_bgr, cv2.COLOR_BGR2RGB)
    if np.allclose(T_kc, np.eye(4), atol=1e-9) and cam_k == cam_d:
        return rgb
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = depth_m.astype(np.float32)
    x = (u - cam_d.cx_px) / cam_d.fx_px * z
    y = (v - cam_d.cy_px) / cam_d.fy_px * z
    R, t = T_kc[:3, :3].astype(np.float32), T_kc[:3, 3].astype(np.float32)
    xk = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    yk = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
    zk = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        map_u = np.where(zk > 0, cam_k.fx_px * xk / zk + cam_k.cx_px, -1).astype(np.float32)
        map_v = np.where(zk > 0, cam_k.fy_px * yk / zk + cam_k.cy_px, -1).astype(np.float32)
    out = cv2.remap(rgb, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out[z <= 0] = 0
    return out


class TSDFFusion:
    """A growing TSDF + colour volume in the world frame (state: the voxel hash map)."""

    def __init__(self, cam_d: PinholeCamera, cfg: ReconConfig):
        self.cfg = cfg
        self.K = o3c.Tensor(cam_d.K, o3c.float64)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=cfg.voxel_size_m, block_resolution=16,
            block_count=2000)  # 80 kB per block; the hash map grows past this when needed

    def integrate(self, depth_m: np.ndarray, rgb: np.ndarray, T_wc: np.ndarray) -> None:
        """Fuse one frame: cropped (H, W) float depth in metres, (H, W, 3) uint8 RGB registered to it,
        and the camera pose T_wc."""
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth_m, dtype=np.float32)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0))
        T_cw = o3c.Tensor(inv_T(T_wc), o3c.float64)
        trunc = self.cfg.trunc_voxels
        blocks = self.vbg.compute_unique_block_coordinates(depth, self.K, T_cw, 1.0, self.cfg.depth_max_m, trunc)
        self.vbg.integrate(blocks, depth, color, self.K, T_cw, 1.0, self.cfg.depth_max_m, trunc)

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """Legacy triangle mesh in the world frame with vertex normals and colours (0-1 floats)."""
        m = self.vbg.extract_triangle_mesh(weight_threshold=self.cfg.weight_threshold).to_legacy()
        if len(m.vertices) and not m.has_vertex_normals():
            m.compute_vertex_normals()
        if m.has_vertex_colors():  # averaging leaves values a hair above 1
            m.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(m.vertex_colors), 0.0, 1.0))
        return m
