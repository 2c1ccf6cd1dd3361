"""Point-to-surface distances to a trimesh mesh for the tests (Open3D's exact query)."""
import numpy as np
import open3d as o3d
import trimesh


def scene_of(mesh: trimesh.Trimesh):
    """Open3D raycasting scene of ``mesh``, for ``dist_to``."""
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return sc


def dist_to(sc, pts) -> np.ndarray:
    """(N,) unsigned distances of (N, 3) points (the mesh's frame, metres) to the scene's surface."""
    return sc.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32).reshape(-1, 3))).numpy()
