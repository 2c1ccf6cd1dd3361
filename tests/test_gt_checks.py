"""Self-checks of the automatic registration (a slab slid onto its hidden bottom) and the axis of
revolution of knob-like parts, against synthetic geometry with known truth."""
import numpy as np
import pytest
import trimesh

from core.gapart import get_class
from core.pose_errors import pose_errors
from core.se3 import make_T, rot_axis_angle, transform_points
from gt_tools import parts, register
from gt_tools.config import ObjectConfig

BASE_T = 0.02      # laptop base thickness (m), its bottom on the table at object z = 0
LID_TILT = 0.35    # lid leaning back from vertical (rad, 20 deg)


def _laptop():
    """A base slab 0.30 x 0.25 x 0.02 and a 1 cm lid hinged at its back edge, leaning back."""
    base = trimesh.creation.box(extents=[0.25, 0.30, BASE_T], transform=make_T(t=[0, 0, BASE_T / 2]))
    lid = trimesh.creation.box(extents=[0.01, 0.30, 0.22])
    lid.apply_transform(make_T(rot_axis_angle([0, 1, 0], -LID_TILT), [-0.12, 0, BASE_T]) @ make_T(t=[0, 0, 0.11]))
    return trimesh.util.concatenate([base, lid])


@pytest.fixture(scope="module")
def scene():
    """The laptop on a table (z = 0 of the world is the table), cameras on a ring above it, and the
    object points a scan sees: surface samples some camera faces, none on the base's underside."""
    mesh = _laptop()
    T_wo = make_T(rot_axis_angle([0, 0, 1], 0.6), [0.1, -0.05, 0.0])
    ang = np.linspace(-1.2, 1.2, 12)  # a half ring in front of the laptop (the lid's back is not seen)
    cams_w = np.stack([0.6 * np.cos(ang), 0.6 * np.sin(ang), np.full_like(ang, 0.45)], 1)
    cams_w = transform_points(T_wo, cams_w)
    pts_o, fid = trimesh.sample.sample_surface(mesh, 30000, seed=2)
    cams_o = transform_points(np.linalg.inv(T_wo), cams_w)
    seen = np.zeros(len(pts_o), bool)
    for c in cams_o:
        seen |= np.einsum("ij,ij->i", c - pts_o, mesh.face_normals[fid]) > 0
    seen &= pts_o[:, 2] > 0.002  # the underside rests on the table
    rng = np.random.default_rng(0)
    obs_w = transform_points(T_wo, pts_o[seen]) + rng.normal(0, 0.0005, (int(seen.sum()), 3))
    plane_w = np.array([0.0, 0.0, 1.0, 0.0])
    return mesh, T_wo, obs_w, cams_w, plane_w


def _slid(T_wo):
    """The pose ICP can settle in: lifted by the base's thickness (its bottom on the seen top) and
    slid along the lid's plane by as much, so the lid still fits."""
    d_o = np.array([-np.sin(LID_TILT), 0.0, np.cos(LID_TILT)]) * BASE_T / np.cos(LID_TILT)
    return T_wo @ make_T(t=d_o)


def test_plausibility_flags_a_slab_slid_onto_its_hidden_bottom(scene):
    mesh, T_wo, obs_w, cams_w, plane_w = scene
    dist, cfg = register.SurfaceDistance(mesh), ObjectConfig()
    good, vals = register._plausibility(dist, obs_w, T_wo, plane_w, cams_w, cfg)
    assert good == [], good
    assert abs(vals["table_gap_m"]) < 1e-6  # exact geometry: the base's underside is the table
    assert vals["back_face_fraction"] < 0.1  # only points near the lid's thin edges
    T_bad = _slid(T_wo)
    q_bad = register.fit_quality(dist, obs_w, np.linalg.inv(T_bad), cfg.inlier_dist_m)
    # the fit alone does not tell: most of the points still lie within 5 mm (the 7202 laptop: 0.94)
    assert q_bad.fitness > cfg.min_fitness and q_bad.inlier_rmse_m < cfg.max_rmse_m
    bad, vals = register._plausibility(dist, obs_w, T_bad, plane_w, cams_w, cfg)
    assert abs(vals["table_gap_m"] - BASE_T) < 1e-6
    assert any(r.startswith("off the table") and "floats 20 mm" in r for r in bad), bad
    assert any(r.startswith("back faces") for r in bad), bad  # the base's top matched to its bottom
    # a pose slid sideways within the success limit is not flagged
    ok, _ = register._plausibility(dist, obs_w, make_T(t=[0.004, 0, 0.003]) @ T_wo, plane_w, cams_w, cfg)
    assert ok == [], ok


def test_reseat_on_table_recovers_the_slid_pose(scene):
    mesh, T_wo, obs_w, _, plane_w = scene
    dist, cfg = register.SurfaceDistance(mesh), ObjectConfig()
    ref = register.sample_mesh(mesh, 20000)
    T_bad = _slid(T_wo)
    # ICP started from the slid pose stays there: it is a local minimum, not a weak direction
    T_icp = np.linalg.inv(register.icp_point_to_plane(obs_w, ref, np.linalg.inv(T_bad), cfg.icp_voxels_m,
                                                      cfg.icp_max_dist_m, cfg.icp_iterations))
    assert np.linalg.norm(T_icp[:3, 3] - T_wo[:3, 3]) > 0.015
    T, q = register.reseat_on_table(obs_w, ref, dist, T_bad, plane_w, cfg)
    e = pose_errors(T, T_wo, "slider_drawer")
    assert e["trans_err_m"] < 0.001 and e["rot_err_deg"] < 0.2, e  # 0.5 mm noise, exact mesh
    assert q.fitness > register.fit_quality(dist, obs_w, np.linalg.inv(T_bad), cfg.inlier_dist_m).fitness


def _knob(r=0.015, h=0.025, ridge=True):
    """A rotary knob, axis z, with a pointer ridge on its top along +x (the synthetic knobs' shape)."""
    m = [trimesh.creation.cylinder(radius=r, height=h, sections=48, transform=make_T(t=[0, 0, h / 2]))]
    if ridge:
        m.append(trimesh.creation.box(extents=[0.9 * r, 0.003, 0.0035], transform=make_T(t=[0.45 * r, 0, h + 0.00075])))
    k = trimesh.util.concatenate(m)
    c = k.bounds.mean(0)
    k.apply_translation(-c)  # the box centre at the origin, as the part frame has it
    return k


def test_knob_axis_from_its_surface_of_revolution():
    knob = _knob()
    T_op = make_T(rot_axis_angle([0.3, -0.8, 0.2], 1.0), [0.1, 0.05, 0.3])
    pts_o = transform_points(T_op, knob.vertices)
    obj = trimesh.creation.box(extents=[0.4, 0.4, 0.4])
    hints = {"outward": T_op[:3, 2].tolist()}
    T, size = parts.canonical_box(pts_o, get_class("hinge_knob"), hints, obj, np.asarray(knob.faces))
    e = pose_errors(T, T_op, "hinge_knob")
    assert e["rot_err_deg"] < 0.05 and e["trans_err_m"] < 1e-4, e  # exact mesh: only float rounding
    assert abs(size[2] - np.ptp(knob.vertices[:, 2])) < 1e-6  # height with the ridge
    assert np.allclose(size[:2], 0.03, atol=2e-4)  # across: the diameter (48 facets)
    # the vertices' covariance alone is tilted by the ridge (the fix's reason: ~8 deg on the bench)
    T_pca, _ = parts.canonical_box(pts_o, get_class("hinge_knob"), hints, obj)
    assert pose_errors(T_pca, T_op, "hinge_knob")["rot_err_deg"] > 1.0


def test_revolution_axis_rejects_a_box():
    box = trimesh.creation.box(extents=[0.02, 0.015, 0.008])  # a box push button: no axis of revolution
    assert parts.revolution_axis(box.vertices, box.faces) is None
    a = parts.revolution_axis(_knob(ridge=False).vertices, _knob(ridge=False).faces)
    assert a is not None and abs(abs(a[2]) - 1) < 1e-9
