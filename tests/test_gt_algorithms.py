"""Pure ground-truth algorithms against known geometry (no session files)."""
import numpy as np
import pytest
import trimesh

from core.errors import ToolkitError
from core.gapart import get_class
from core.pose_errors import pose_errors
from core.se3 import inv_T, kabsch, make_T, rot_axis_angle, transform_points
from gt_fixture import CAM, cabinet, gapartnet_bbox
from gt_tools import labels as L
from gt_tools import localize, parts, register
from gt_tools.config import ObjectConfig


@pytest.fixture(scope="module")
def cab():
    return cabinet()


def test_gapartnet_box_round_trip(cab):
    _, _, plist = cab
    for name, cls, T_op, size, _ in plist:
        T, s = parts.box_from_gapartnet(gapartnet_bbox(T_op, size))
        e = pose_errors(T, T_op, cls)
        assert e["rot_err_deg"] < 1e-6 and e["trans_err_m"] < 1e-9, name  # exact up to rounding
        assert np.allclose(s, size, atol=1e-9)


def test_gapartnet_box_rejects_mirrored_and_bad_shape(cab):
    _, _, plist = cab
    _, _, T_op, size, _ = plist[0]
    v = gapartnet_bbox(T_op, size)
    with pytest.raises(ToolkitError, match="mirrored"):
        parts.box_from_gapartnet(v[[1, 0, 3, 2, 5, 4, 7, 6]])  # x reversed: a left-handed box
    with pytest.raises(ToolkitError, match="8 x"):
        parts.box_from_gapartnet(v[:6])


@pytest.mark.parametrize("which", [0, 1, 2])
def test_canonical_box_from_part_mesh_matches_truth(cab, which):
    mesh, _, plist = cab
    name, cls, T_op, size, m = plist[which]
    pts_o = transform_points(T_op, np.asarray(m.vertices))
    hints = None
    if cls == "hinge_door":  # a person clicks two points on the hinge line
        hints = {"hinge": transform_points(T_op, np.array([[-0.1, -size[1] / 2, 0], [0.1, -size[1] / 2, 0]])).tolist()}
    T, s = parts.canonical_box(pts_o, get_class(cls), hints, mesh)
    e = pose_errors(T, T_op, cls)
    # exact geometry: only the minimal-box fit's numerics (cylinder facets for the knob) remain
    assert e["rot_err_deg"] < 0.5 and e["trans_err_m"] < 1e-4, (name, e)
    assert np.allclose(s, size, atol=5e-4), (name, s, size)


def test_canonical_box_drawer_and_hinge_rules():
    # a drawer box pulled out along object -y; z up; its handle side defines outward
    size = np.array([0.30, 0.20, 0.10])  # canonical x (pull), y (across), z (up)
    R = np.stack([[0, -1, 0], [1, 0, 0], [0, 0, 1]], axis=1).astype(float)
    T_op = make_T(R, [0.0, -0.05, 0.2])
    box = trimesh.creation.box(extents=size)
    pts = transform_points(T_op, np.asarray(box.vertices))
    obj = trimesh.creation.box(extents=[0.4, 0.4, 0.4])
    T, s = parts.canonical_box(pts, get_class("slider_drawer"), {"outward": [0, -1, 0]}, obj)
    assert pose_errors(T, T_op, "slider_drawer")["rot_err_deg"] < 1e-6
    assert np.allclose(s, size)
    with pytest.raises(ToolkitError, match="hinge hint"):
        parts.canonical_box(pts, get_class("hinge_door"), None, obj)


def test_extract_faces_selects_the_door_front(cab):
    mesh, labels, plist = cab
    _, _, T_op, size, _ = plist[0]
    corners = np.array([[sx * (size[0] / 2 - 0.02), sy * (size[1] / 2 - 0.02), size[2] / 2]
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    faces, n = parts.extract_faces(mesh, transform_points(T_op, corners), 0.03, 0.005, 20.0)
    assert set(labels[faces]) == {"door"}  # only the door's front, not the body or the handle
    assert np.allclose(n, T_op[:3, 2], atol=1e-9)  # normal points out of the front
    with pytest.raises(ToolkitError, match="collinear"):
        parts.extract_faces(mesh, transform_points(T_op, corners[[0, 1, 1]] * [1, 1, 1]), 0.03, 0.005, 20.0)


def test_pick_geometry_checks():
    with pytest.raises(ToolkitError, match="at least 3"):
        register.check_pick_geometry(np.zeros((2, 3)), 0.01, "picks")
    line = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0.0005, 0], [0.3, 0, 0]])
    with pytest.raises(ToolkitError, match="collinear"):
        register.check_pick_geometry(line, 0.01, "picks")
    register.check_pick_geometry(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]), 0.01, "picks")


def test_picks_then_icp_recovers_pose(cab):
    """Kabsch from 5 picks with 3 mm noise, then ICP on dense observed points: well under 0.5 deg, 1 mm."""
    mesh, _, _ = cab
    rng = np.random.default_rng(3)
    T_wo = make_T(rot_axis_angle([0.2, -0.3, 1.0], 1.1), [0.3, -0.2, 0.5])
    obs_o, _ = trimesh.sample.sample_surface(mesh, 8000, seed=5)
    obs_w = transform_points(T_wo, obs_o) + rng.normal(0, 0.0005, obs_o.shape)
    v = np.asarray(mesh.vertices)
    ref_pts = np.array([v[np.argmax(v @ d)] for d in ([1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1], [1, -1, 0.01])])
    scene = transform_points(T_wo, ref_pts) + rng.normal(0, 0.003 / np.sqrt(3), ref_pts.shape)
    from gt_tools.config import ObjectConfig

    res = register.register_from_picks(ref_pts, scene, obs_w, register.sample_mesh(mesh, 30000),
                                       register.SurfaceDistance(mesh), ObjectConfig())
    e = pose_errors(res.T_wo, T_wo, "slider_drawer")  # "none" symmetry: plain geodesic error
    assert e["rot_err_deg"] < 0.2 and e["trans_err_m"] < 0.001, e  # ICP removes the pick noise
    assert not res.suspect


def test_label_frame_composition_and_occlusion(cab):
    """Render the posed cabinet; the handle occludes part of the door; measured = rendered -> residual 0."""
    mesh, labels, plist = cab
    from core.se3 import look_at_T_wc

    T_wo = make_T(rot_axis_angle([0, 0, 1], 0.4), [0.1, 0.0, 0.0])
    T_wc = look_at_T_wc(T_wo[:3, 3] + rot_axis_angle([0, 0, 1], 0.4) @ [0.1, -0.7, 0.3], T_wo[:3, 3] + [0, 0, 0.15])
    vw = transform_points(T_wo, mesh.vertices)
    d, f = L.Renderer(vw, mesh.faces).render(CAM, T_wc)
    door = labels == "door"
    alone, _ = L.Renderer(vw, mesh.faces[door]).render(CAM, T_wc)
    lab = L.label_frame(d, d, f, door, alone, 0.02)
    assert lab.depth_residual_mm == 0.0 and lab.visible.sum() > 500
    assert lab.all_mask.sum() > lab.visible.sum()  # the handle hides some of the door
    # z-depth check: a rendered pixel back-projects onto the mesh surface
    vs, us = np.nonzero(lab.visible)
    p_c = CAM.back_project_pixels(np.stack([us, vs], 1)[:50], d[vs, us][:50])
    dist = register.SurfaceDistance(mesh)(transform_points(inv_T(T_wo) @ T_wc, p_c))
    assert dist.max() < 1e-4  # float32 ray casting
    # a depth offset of 5 mm shows up as the residual
    lab5 = L.label_frame(d + 0.005 * (d > 0), d, f, door, alone, 0.02)
    assert abs(lab5.depth_residual_mm - 5.0) < 1e-3
    info = L.bop_info_entry(lab)
    assert info["px_count_visib"] == lab.visible.sum() and 0 < info["visib_fract"] < 1


def test_part_faces_exclude_body_faces_lying_on_the_part_box():
    """A closed drawer: the cabinet's front face is coplanar with the drawer box's front face; its
    centroid is inside the grown box, but it is body, not part."""
    import trimesh

    from core.se3 import make_T
    from gt_tools.labels import faces_in_box, faces_near_mesh

    body = trimesh.creation.box(extents=(0.40, 0.40, 0.12))  # front face at x = +0.2
    drawer = trimesh.creation.box(extents=(0.10, 0.30, 0.10), transform=make_T(t=[0.15, 0, 0]))
    ref = trimesh.util.concatenate([body, drawer])
    is_drawer = np.r_[np.zeros(len(body.faces), bool), np.ones(len(drawer.faces), bool)]
    in_box = faces_in_box(ref, make_T(t=[0.15, 0, 0]), (0.10, 0.30, 0.10), margin_m=0.003)
    assert np.array_equal(in_box, is_drawer)
    assert np.array_equal(faces_near_mesh(ref, drawer, dist_m=0.003), is_drawer)


def _face_grid(axis, sign, half, rng, spacing=0.004):
    """(N, 3) points ~spacing apart on one face of a box with half-extents ``half`` (its frame)."""
    u, v = [i for i in range(3) if i != axis]
    U, V = np.meshgrid(np.arange(-half[u], half[u], spacing) + rng.uniform(0, spacing),
                       np.arange(-half[v], half[v], spacing) + rng.uniform(0, spacing))
    p = np.zeros((U.size, 3))
    p[:, u], p[:, v], p[:, axis] = U.ravel(), V.ravel(), sign * half[axis]
    return p + rng.normal(scale=0.0003, size=p.shape)


def test_picks_icp_follows_the_majority_of_frames():
    """bench_gt laptop 7202: recon placed frames 77-106 ~9 mm off the rest along x, and those frames
    saw more of the x-facing surfaces; on the voxel union the picks + ICP pose followed them (8.2 mm
    off for the other 75 % of frames). Here: 5 frames see top, front and +x side in place, 1 frame
    10 mm off along x sees both x sides and the back (more area that fixes x)."""
    cfg = ObjectConfig()
    size = np.array([0.30, 0.20, 0.10])
    ref = register.sample_mesh(trimesh.creation.box(extents=size), cfg.reference_points, cfg.seed)
    rng = np.random.default_rng(5)
    axis = np.array([0.2, 0.3, 1.0]) / np.linalg.norm([0.2, 0.3, 1.0])
    T_wo = make_T(rot_axis_angle(axis, 0.7), np.array([0.1, -0.05, 0.6]))
    shift_o = np.array([0.010, 0.0, 0.0])
    half = size / 2
    frames = []
    for k in range(6):
        faces = [(2, 1), (1, -1), (0, 1)] + ([(0, -1), (1, 1)] if k == 5 else [])
        p = np.concatenate([_face_grid(a, sgn, half, rng) for a, sgn in faces]) + (shift_o if k == 5 else 0.0)
        frames.append(localize.voxel_down(transform_points(T_wo, p), cfg.accum_voxel_m))
    stacked = np.concatenate(frames)
    union = localize.voxel_down(stacked, cfg.accum_voxel_m)
    weighted = localize.frame_weighted_points(stacked, union, cfg.accum_voxel_m)
    assert len(weighted) == len(stacked)  # every frame point lies behind some voxel of the union
    T0 = T_wo @ make_T(t=shift_o / 2)     # picks halfway between the two places: neither basin favoured
    picks_o = np.array([[0.15, 0.1, 0.05], [-0.15, 0.1, 0.05], [0.15, -0.1, 0.05], [-0.15, -0.1, -0.05]])
    picks_w = transform_points(T0, picks_o)
    got = {}
    for fw, obs in ((False, union), (True, weighted)):
        res = register.register_from_picks(picks_o, picks_w, obs, ref, register.SurfaceDistance(
            trimesh.creation.box(extents=size)), cfg, frame_weighted=fw)
        got[fw] = (inv_T(T_wo) @ res.T_wo)[:3, 3]
    # 2 mm: the two places are 10 mm apart, each fit settles within ~0.1 mm of one of them
    assert np.linalg.norm(got[True]) < 0.002          # every frame's view counts: the majority's place
    assert np.linalg.norm(got[False] - shift_o) < 0.002  # the union: the larger copy's place (the old bug)
