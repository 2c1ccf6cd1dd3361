"""recon.refine: the frame-to-model refinement on known geometry (a box on a table seen from a known
camera) and the world table plane (the scan-level test is in test_recon.py, beside its fixture)."""
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from core.se3 import inv_T, make_T, rotation_angle_rad, transform_points
from recon.config import ReconConfig
from recon.preprocess import TrackingCloud
from recon.refine import facing_camera, refine_frame, world_table_plane


def _box_and_table(rng):
    """World points with normals: the top and two sides of a 20 x 10 x 8 cm box standing on the
    table z = 0 (1.5 mm spacing), and the table (2 cm spacing) around it."""
    g = np.arange(0.0, 1.0, 0.0075)
    u, v = np.meshgrid(g, g)
    u, v = u.ravel(), v.ravel()
    size = np.array([0.2, 0.1, 0.08])
    faces = [(np.c_[u * size[0], v * size[1], np.full_like(u, size[2])], [0, 0, 1]),
             (np.c_[u * size[0], np.zeros_like(u), v * size[2]], [0, -1, 0]),
             (np.c_[np.zeros_like(u), u * size[1], v * size[2]], [-1, 0, 0])]
    obj = np.vstack([p for p, _ in faces])
    obj_n = np.vstack([np.tile(n, (len(p), 1)) for p, n in faces]).astype(float)
    tx, ty = np.meshgrid(np.arange(-0.3, 0.5, 0.02), np.arange(-0.3, 0.4, 0.02))
    table = np.c_[tx.ravel(), ty.ravel(), np.zeros(tx.size)]
    table = table[~((table[:, 0] > -0.01) & (table[:, 0] < 0.21) & (table[:, 1] > -0.01) & (table[:, 1] < 0.11))]
    return obj, obj_n, table


def test_refine_frame_recovers_a_known_offset():
    """A frame 3 mm and 0.5 degrees off its true pose is moved back onto the model: the box fixes all
    six directions, the table adds height and tilt."""
    rng = np.random.default_rng(0)
    obj, obj_n, table = _box_and_table(rng)
    eye = np.array([-0.35, -0.4, 0.45])
    z = np.array([0.1, 0.05, 0.04]) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T_true = make_T(np.c_[x, np.cross(z, x), z], eye)  # camera looking at the box from above
    cfg = ReconConfig()
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([obj, table])))
    target.normals = o3d.utility.Vector3dVector(np.vstack([obj_n, np.tile([0, 0, 1.0], (len(table), 1))]))
    noise = lambda p: p + rng.normal(0, 0.0005, p.shape)  # 0.5 mm sensor noise
    src_c = noise(transform_points(inv_T(T_true), obj[::3]))
    fine = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_c))
    cloud = TrackingCloud(fine, fine, np.array([0, 0, 1.0, 0]), 0.5, cfg.normal_radius_m, cfg.track_voxel_m,
                          noise(transform_points(inv_T(T_true), table)))
    T_off = make_T(Rotation.from_euler("xyz", [0.3, -0.2, 0.35], degrees=True).as_matrix(), [0.002, -0.0015, 0.0015])
    T_init = T_true @ T_off
    T, fitness, ok = refine_frame(cloud, target, T_init, cfg)
    assert ok and fitness > 0.9
    D = inv_T(T_true) @ T
    # noise 0.5 mm over thousands of points: sub-millimetre; the 3 mm / 0.5 deg start would fail this
    assert np.linalg.norm(D[:3, 3]) < 0.0005 and np.degrees(rotation_angle_rad(D[:3, :3])) < 0.05


def test_world_table_plane_median_and_orientation():
    """Per-frame planes (either sign from RANSAC), one outlier: the median plane, normal towards the
    cameras."""
    T1 = make_T(None, [0, 0, 0.5])
    T2 = make_T(Rotation.from_euler("x", 170, degrees=True).as_matrix(), [0.1, 0, 0.6])
    plane_w = np.array([0, 0, 1.0, 0.0])
    planes = [np.array([*(inv_T(T)[:3, :3] @ plane_w[:3]), 0.0]) for T in (T1, T2, T1)]
    for p, T in zip(planes, (T1, T2, T1)):
        p[3] = plane_w[3] - p[:3] @ inv_T(T)[:3, 3]
    planes[1] = -planes[1]
    planes.append(None)
    poses = [T1, T2, T1, T1]
    got = world_table_plane(planes, poses)
    assert np.allclose(got, plane_w, atol=1e-9)
    assert world_table_plane([None, None], poses[:2]) is None



def test_back_faces_culled_for_a_thin_shell():
    """A thin-walled box (walls 4 mm thick, like a laptop lid: each visible face has a back face
    4 mm behind it with the opposite normal, which the camera cannot see). A frame starting 3 mm and
    0.3 deg off towards the back faces: against the whole model ICP settles on the back faces (the
    laptop's failure in docs/recon.md); against the points facing the camera it recovers the truth."""
    rng = np.random.default_rng(1)
    obj, obj_n, table = _box_and_table(rng)
    back = obj - 0.004 * obj_n  # 4 mm inside, facing away from the camera
    eye = np.array([-0.35, -0.4, 0.45])
    z = np.array([0.1, 0.05, 0.04]) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T_true = make_T(np.c_[x, np.cross(z, x), z], eye)
    cfg = ReconConfig(refine_table=False)  # the object's faces alone (the table would pin the height)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack([obj, back])))
    target.normals = o3d.utility.Vector3dVector(np.vstack([obj_n, -obj_n]))
    src_c = transform_points(inv_T(T_true), obj[::3]) + rng.normal(0, 0.0005, (len(obj[::3]), 3))
    fine = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_c))
    cloud = TrackingCloud(fine, fine, None, 0.0, cfg.normal_radius_m, cfg.track_voxel_m)
    inward = -(obj_n.mean(0) / np.linalg.norm(obj_n.mean(0)))  # into the box, towards the back faces
    T_init = make_T(Rotation.from_euler("xyz", [0.2, -0.1, 0.2], degrees=True).as_matrix(), 0.003 * inward) @ T_true

    def err_mm(T):
        return 1000 * np.linalg.norm((inv_T(T_true) @ T)[:3, 3])

    culled = facing_camera(target, T_init[:3, 3])
    assert len(culled.points) == len(obj)  # exactly the outer faces face this camera
    T, _, ok = refine_frame(cloud, culled, T_init, cfg)
    assert ok and err_mm(T) < 0.5  # as in the test above: sub-millimetre from a 3 mm start
    T_all, _, _ = refine_frame(cloud, target, T_init, cfg)
    assert err_mm(T_all) > 2.0  # the back faces pull it the other way: the culling is what fixes it
