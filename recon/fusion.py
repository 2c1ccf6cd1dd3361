"""TSDF fusion into Open3D's hash-based VoxelBlockGrid (the legacy ScalableTSDFVolume integrates
nothing in Open3D 0.20) and mesh extraction with vertex normals and colours.

Integration and extraction run on all of Open3D's threads (``core.repeatable.open3d_parallel``):
every voxel gets the same values on any number of threads, but the concurrent hash map lays the
blocks out in whatever order the threads inserted them, so the extracted points and mesh vertices
come out in another order every run; they are sorted into a canonical order here (the refinement's
downsampling and search tree, and mesh.ply, then see the same input every run)."""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c

from core.camera import PinholeCamera
from core.repeatable import open3d_parallel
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
        with open3d_parallel():  # per-voxel updates: the same values on any number of threads
            blocks = self.vbg.compute_unique_block_coordinates(depth_t, self.K, T_cw, depth_units_per_m,
                                                               self.cfg.depth_max_m, trunc)
            self.vbg.integrate(blocks, depth_t, color, self.K, T_cw, depth_units_per_m, self.cfg.depth_max_m, trunc)

    def surface(self) -> o3d.geometry.PointCloud:
        """The fused surface as a legacy point cloud with normals (world frame): zero crossings of
        voxels observed with at least weight_threshold, as the mesh; in canonical order."""
        with open3d_parallel():
            pcd = self.vbg.extract_point_cloud(weight_threshold=self.cfg.weight_threshold).to_legacy()
        return canonical_point_order(pcd)

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """Legacy triangle mesh in the world frame with vertex normals and colours (0-1 floats), its
        vertices and triangles in canonical order."""
        with open3d_parallel():
            m = self.vbg.extract_triangle_mesh(weight_threshold=self.cfg.weight_threshold).to_legacy()
        m = canonical_mesh_order(m)
        if len(m.vertices) and not m.has_vertex_normals():
            m.compute_vertex_normals()
        if m.has_vertex_colors():  # averaging leaves values a hair above 1
            m.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(m.vertex_colors), 0.0, 1.0))
        return m


def _row_order(*arrays: np.ndarray) -> np.ndarray:
    """The permutation sorting the rows of the side-by-side (N, k) arrays (empty ones skipped)
    lexicographically, first column first."""
    key = np.hstack([a for a in arrays if a.size])
    return np.lexsort(key.T[::-1])


def canonical_point_order(pcd: o3d.geometry.PointCloud) -> o3d.geometry.PointCloud:
    """``pcd`` with its points (and their normals and colours) sorted by x, y, z (then normal, colour):
    the same points in the same order however the extraction's threads ran."""
    P, N, C = np.asarray(pcd.points), np.asarray(pcd.normals), np.asarray(pcd.colors)
    if len(P) < 2:
        return pcd
    o = _row_order(P, N, C)
    out = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[o]))
    if len(N):
        out.normals = o3d.utility.Vector3dVector(N[o])
    if len(C):
        out.colors = o3d.utility.Vector3dVector(C[o])
    return out


def canonical_mesh_order(m: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """``m`` (in place) with its vertices sorted as ``canonical_point_order`` sorts points, each
    triangle rotated to start at its lowest vertex index (the winding, hence the facing, kept) and the
    triangles sorted."""
    V, N, C = np.asarray(m.vertices), np.asarray(m.vertex_normals), np.asarray(m.vertex_colors)
    F = np.asarray(m.triangles)
    if len(V) < 2:
        return m
    o = _row_order(V, N, C)
    new_index = np.empty(len(o), dtype=np.int64)
    new_index[o] = np.arange(len(o))
    F = new_index[F]
    first = np.argmin(F, axis=1)
    F = np.stack([F[np.arange(len(F)), (first + k) % 3] for k in range(3)], axis=1)
    f_order = np.lexsort(F.T[::-1])
    FN = np.asarray(m.triangle_normals)
    m.vertices = o3d.utility.Vector3dVector(V[o])
    if len(N):
        m.vertex_normals = o3d.utility.Vector3dVector(N[o])
    if len(C):
        m.vertex_colors = o3d.utility.Vector3dVector(C[o])
    m.triangles = o3d.utility.Vector3iVector(F[f_order].astype(np.int32))
    if len(FN):
        m.triangle_normals = o3d.utility.Vector3dVector(FN[f_order])
    return m
