"""core/: SE(3) helpers, camera, session contract, GAPart table, pose errors."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core import se3
from core.camera import L515_DEPTH, PinholeCamera
from core.errors import SessionError, ToolkitError
from core.gapart import CLASSES, get_class
from core.pose_errors import accuracy_at_thresholds, pose_errors, rotation_error_deg, rotation_error_safag_deg
from core.formats import Session, SessionWriter, new_session_data


def random_T(rng):
    return se3.make_T(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3))


def test_inverse_and_composition():
    rng = np.random.default_rng(0)
    T_ab, T_bc = random_T(rng), random_T(rng)
    T_ac = T_ab @ T_bc
    np.testing.assert_allclose(se3.inv_T(T_ac) @ T_ac, np.eye(4), atol=1e-12)
    p_c = rng.normal(size=(5, 3))
    np.testing.assert_allclose(se3.transform_points(T_ac, p_c),
                               se3.transform_points(T_ab, se3.transform_points(T_bc, p_c)), atol=1e-12)
    batch = np.stack([T_ab, T_bc])
    np.testing.assert_allclose(se3.inv_T(batch)[1], se3.inv_T(T_bc), atol=1e-12)


def test_rigidity_check_names_the_problem():
    assert se3.rigidity_problem(np.eye(4)) is None
    assert "orthonormal" in se3.rigidity_problem(np.diag([2.0, 1, 1, 1]))
    assert "reflection" in se3.rigidity_problem(np.diag([-1.0, 1, 1, 1]))
    assert "shape" in se3.rigidity_problem(np.eye(3))


def test_kabsch_recovers_transform_and_refuses_reflection():
    rng = np.random.default_rng(1)
    T = random_T(rng)
    src = rng.normal(size=(6, 3))
    np.testing.assert_allclose(se3.kabsch(src, se3.transform_points(T, src)), T, atol=1e-9)
    mirrored = src * np.array([-1.0, 1, 1])
    assert np.linalg.det(se3.kabsch(src, mirrored)[:3, :3]) > 0


def test_camera_project_back_project_round_trip():
    cam = L515_DEPTH
    depth = np.zeros((cam.height_px, cam.width_px), np.float32)
    depth[100, 200] = 0.5
    depth[700, 1000] = 1.1
    pts, pix = cam.back_project(depth)
    uv, z = cam.project(pts)
    np.testing.assert_allclose(uv, pix, atol=1e-9)
    np.testing.assert_allclose(z, [0.5, 1.1], atol=1e-6)
    assert "principal point" in PinholeCamera(640, 480, 500, 500, 900, 240).problem()


def test_look_at_points_camera_z_at_target():
    T_wc = se3.look_at_T_wc([1.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    p_c = se3.transform_points(se3.inv_T(T_wc), np.zeros((1, 3)))
    assert abs(p_c[0, 0]) < 1e-9 and abs(p_c[0, 1]) < 1e-9 and p_c[0, 2] > 0
    assert se3.is_rigid(T_wc)


def _write_small_session(root, n=2):
    cam = PinholeCamera(8, 6, 10.0, 10.0, 4.0, 3.0)
    data = new_session_data(cam, 0.001, cam)
    data["custom_user_key"] = {"keep": True}
    w = SessionWriter(root, data)
    for i in range(n):
        w.add_frame(np.full((6, 8, 3), 10 * i, np.uint8), np.full((6, 8), 500 + i, np.uint16), stamp_s=0.25 * i)
    return w.session


def test_session_round_trip_keeps_unknown_keys(tmp_path):
    _write_small_session(tmp_path / "s")
    s = Session.load(tmp_path / "s")
    assert len(s) == 2 and s.depth_scale_m == 0.001
    assert s.read_depth_raw(1)[0, 0] == 501
    np.testing.assert_allclose(s.read_depth_m(0)[0, 0], 0.5, atol=1e-6)
    s.data["frames"][0]["note"] = "x"
    s.save()
    again = json.loads((tmp_path / "s" / "session.json").read_text())
    assert again["custom_user_key"] == {"keep": True} and again["frames"][0]["note"] == "x"


def test_session_writer_refuses_to_overwrite(tmp_path):
    _write_small_session(tmp_path / "s")
    with pytest.raises(SessionError, match="already exists"):
        _write_small_session(tmp_path / "s")
    assert len(Session.load(tmp_path / "s")) == 2  # nothing lost


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["depth_camera"].pop("fx_px"), "depth_camera.fx_px"),
    (lambda d: d["depth_camera"].update(fx_px=-3), "depth_camera"),
    (lambda d: d["depth_camera"].update(depth_scale_m=0), "depth_scale_m"),
    (lambda d: d.update(T_kc=np.diag([1.0, 2, 1, 1]).tolist()), "T_kc"),
    (lambda d: d.update(format="other"), "format"),
])
def test_session_contract_violations_name_the_field(tmp_path, mutate, field):
    s = _write_small_session(tmp_path / "s")
    mutate(s.data)
    s.save()
    with pytest.raises(SessionError, match=field.replace(".", r"\.")) as e:
        Session.load(tmp_path / "s")
    assert "session.json" in str(e.value)


def test_session_refuses_wrong_image_size_and_bit_depth(tmp_path):
    import cv2

    s = _write_small_session(tmp_path / "s")
    cv2.imwrite(str(tmp_path / "s" / "depth" / "000000.png"), np.zeros((6, 8), np.uint8))
    with pytest.raises(SessionError, match="16-bit"):
        s.read_depth_raw(0)
    cv2.imwrite(str(tmp_path / "s" / "depth" / "000001.png"), np.zeros((5, 8), np.uint16))
    with pytest.raises(SessionError, match="000001.png"):
        s.read_depth_raw(1)
    (tmp_path / "s" / "color" / "000001.png").unlink()
    with pytest.raises(SessionError, match="000001.png"):
        Session.load(tmp_path / "s")


def test_gapart_table_and_unknown_class():
    assert [c.id for c in CLASSES] == list(range(1, 10))
    assert get_class("hinge_knob").axis_flip and get_class(5).symmetry_type == "none"
    with pytest.raises(ToolkitError, match="valid classes"):
        get_class("wheel")


def test_rotation_errors_respect_symmetry():
    rng = np.random.default_rng(3)
    R = Rotation.random(random_state=4).as_matrix()
    Rz = lambda a: se3.rot_axis_angle([0, 0, 1], a)
    Ry = lambda a: se3.rot_axis_angle([0, 1, 0], a)
    # continuous symmetry about z: any spin about z costs nothing
    assert rotation_error_deg(R @ Rz(1.234), R, "round_fixed_handle") < 1e-6
    # hinge_knob also allows the flip of its axis; round_fixed_handle does not
    assert rotation_error_deg(R @ Ry(np.pi), R, "hinge_knob") < 1e-6
    assert abs(rotation_error_deg(R @ Ry(np.pi), R, "round_fixed_handle") - 180) < 1e-6
    # ... but the SAFAG protocol ignores the axis sign for every axis class
    assert rotation_error_safag_deg(R @ Ry(np.pi), R, "round_fixed_handle") < 1e-6
    # C2 about z for handles, about y for doors
    assert rotation_error_deg(R @ Rz(np.pi), R, "line_fixed_handle") < 1e-6
    assert abs(rotation_error_deg(R @ Rz(np.pi), R, "hinge_door") - 180) < 1e-6
    assert rotation_error_deg(R @ Ry(np.pi), R, "hinge_door") < 1e-6
    # the SAFAG mirror protocol also forgives Rx(pi), the contract's group does not
    Rx = se3.rot_axis_angle([1, 0, 0], np.pi)
    assert rotation_error_safag_deg(R @ Rx, R, "hinge_door") < 1e-6
    assert abs(rotation_error_deg(R @ Rx, R, "hinge_door") - 180) < 1e-6
    # a small off-axis tilt is measured as itself
    tilt = se3.rot_axis_angle([1, 0, 0], np.radians(3.0))
    for c in CLASSES:
        assert abs(rotation_error_deg(R @ tilt, R, c) - 3.0) < 1e-6, c.name
    assert rng is not None


def test_pose_errors_and_accuracy():
    T_gt = se3.make_T(np.eye(3), [0, 0, 1])
    T_est = se3.make_T(se3.rot_axis_angle([1, 0, 0], np.radians(4)), [0.03, 0, 1])
    e = pose_errors(T_est, T_gt, "slider_drawer")
    assert abs(e["rot_err_deg"] - 4) < 1e-9 and abs(e["trans_err_m"] - 0.03) < 1e-12
    acc = accuracy_at_thresholds([4.0, 7.0, 20.0], [0.03, 0.01, 0.0])
    assert acc == pytest.approx({"acc_5deg2cm": 0.0, "acc_5deg5cm": 1 / 3, "acc_10deg5cm": 2 / 3, "acc_10deg10cm": 2 / 3})


def test_atomic_writes_are_readable_by_others_like_plain_files(tmp_path):
    """mkstemp creates 0600 files; a report or session must be as readable as open() would make it."""
    import os

    from core.io import write_json_atomic

    write_json_atomic(tmp_path / "a.json", {"x": 1})
    (tmp_path / "b.json").write_text("{}")
    assert os.stat(tmp_path / "a.json").st_mode & 0o777 == os.stat(tmp_path / "b.json").st_mode & 0o777
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}


def test_camera_rays_pass_through_integer_pixel_centres():
    """Rays (unit camera z, world frame) hit the point that projects to their own pixel at (u, v)."""
    from core.camera import camera_rays

    cam = PinholeCamera(8, 6, 10.0, 12.0, 3.7, 2.2)
    T_wc = se3.look_at_T_wc([0.3, -0.2, 0.5], [0.0, 0.0, 0.0])
    rays = camera_rays(cam, T_wc)
    assert rays.shape == (6, 8, 6) and rays.dtype == np.float32
    z = 0.8
    p_w = rays[..., :3] + z * rays[..., 3:]
    uv, depth = cam.project(se3.transform_points(se3.inv_T(T_wc), p_w.reshape(-1, 3)))
    vv, uu = np.mgrid[0:6, 0:8]
    np.testing.assert_allclose(uv, np.stack([uu.ravel(), vv.ravel()], 1), atol=1e-4)
    np.testing.assert_allclose(depth, z, atol=1e-5)
