"""The tsdf-fusion importer against the real tote sequence, the TUM importer against a synthetic TUM
folder with known poses and timestamps, and bad input through the CLI."""
import json
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import cli
from capture.importers import associate, pose_at
from core.formats import Session

runner = CliRunner()


@pytest.fixture(scope="module")
def tote_session(tote, tmp_path_factory):
    out = tmp_path_factory.mktemp("tote") / "s"
    r = runner.invoke(cli.app, ["capture", "import", "tsdf-fusion", str(tote), str(out)])
    assert r.exit_code == 0, r.output
    return Session.load(out)


def test_tote_import_against_its_files(tote_session, tote):
    s, src = tote_session, tote
    assert len(s) == 16
    assert s.depth_scale_m == 0.001
    K = np.loadtxt(src / "intrinsics.K.txt")
    for cam in (s.depth_camera, s.color_camera):  # registered: one camera for both
        assert (cam.width_px, cam.height_px) == (640, 480)
        np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(s.T_kc, np.eye(4))
    assert s.data["device"]["name"] == "imported (tsdf-fusion)"
    T_wc = s.gt_T_wc()
    np.testing.assert_allclose(T_wc[0], np.eye(4), atol=1e-6)  # frame 15 is the identity (file precision)
    for i, f in enumerate(s.frames):
        n = f["source_frame"]
        assert n == 15 + 2 * i
        assert np.array_equal(s.read_color(i), cv2.imread(str(src / f"frame-{n:06d}.color.png"), cv2.IMREAD_UNCHANGED))
        assert np.array_equal(s.read_depth_raw(i), cv2.imread(str(src / f"frame-{n:06d}.depth.png"), cv2.IMREAD_UNCHANGED))
        np.testing.assert_array_equal(T_wc[i], np.loadtxt(src / f"frame-{n:06d}.pose.txt"))


def small_tote(tote, tmp_path, n=3):
    """A copy of the first n tote frames (+ intrinsics) to break."""
    src = tote
    dst = tmp_path / "tote"
    dst.mkdir()
    shutil.copy(src / "intrinsics.K.txt", dst)
    for k in range(n):
        for kind in ("color.png", "depth.png", "pose.txt"):
            shutil.copy(src / f"frame-{15 + 2 * k:06d}.{kind}", dst)
    return dst


def test_tsdf_fusion_bad_input(tote, tmp_path):
    out = tmp_path / "s"
    imp = ["capture", "import", "tsdf-fusion"]
    r = runner.invoke(cli.app, imp + [str(tmp_path / "missing"), str(out)])
    assert r.exit_code == 1 and "missing: source folder not found" in r.output
    src = small_tote(tote, tmp_path)
    (src / "intrinsics.K.txt").rename(tmp_path / "K.txt")
    r = runner.invoke(cli.app, imp + [str(src), str(out)])
    assert r.exit_code == 1 and "no camera-intrinsics.txt or intrinsics.K.txt" in r.output
    (tmp_path / "K.txt").rename(src / "camera-intrinsics.txt")  # the other name tsdf-fusion uses
    assert runner.invoke(cli.app, imp + [str(src), str(out)]).exit_code == 0
    good = json.loads((out / "session.json").read_text())
    # a corrupt PNG in a re-import: clear error naming the file, the earlier session untouched
    bad = src / "frame-000017.depth.png"
    bad.write_bytes(b"\x89PNG not really" + bytes(100))
    r = runner.invoke(cli.app, imp + [str(src), str(out), "--overwrite"])
    assert r.exit_code == 1 and "frame-000017.depth.png: missing or not a readable image" in r.output
    assert json.loads((out / "session.json").read_text()) == good and len(Session.load(out)) == 3
    # mismatched sizes
    shutil.copy(tote / "frame-000017.depth.png", bad)
    col = cv2.imread(str(src / "frame-000019.color.png"))
    cv2.imwrite(str(src / "frame-000019.color.png"), col[:240, :320])
    r = runner.invoke(cli.app, imp + [str(src), str(tmp_path / "s2")])
    assert r.exit_code == 1 and "frame-000019.color.png: image is 320x240, the sequence is 640x480" in r.output
    assert not (tmp_path / "s2").exists()
    # a missing pose
    (src / "frame-000019.pose.txt").unlink()
    r = runner.invoke(cli.app, imp + [str(src), str(tmp_path / "s2")])
    assert r.exit_code == 1 and "frame-000019.pose.txt: missing" in r.output


# ---- TUM ----------------------------------------------------------------------------------------
def Rz(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def true_T_wc(t):
    """A camera turning about world z at 0.5 rad/s while moving along x at 0.2 m/s."""
    T = np.eye(4)
    T[:3, :3] = Rz(0.5 * t)
    T[:3, 3] = [0.2 * t, 0.1, 1.5]
    return T


def write_tum(root, t_rgb, t_depth, t_gt, rng, t_ref=0.0):
    """A TUM folder; the poses are true_T_wc(t - t_ref)."""
    root.mkdir()
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    images = {}
    for name, stamps, folder in (("rgb.txt", t_rgb, "rgb"), ("depth.txt", t_depth, "depth")):
        lines = ["# timestamp filename", "# a TUM-style header", "# third line"]
        for t in stamps:
            rel = f"{folder}/{t:.6f}.png"
            img = (rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) if folder == "rgb"
                   else rng.integers(0, 65536, (480, 640), dtype=np.uint16))  # TUM size
            cv2.imwrite(str(root / rel), img)
            images[rel] = img
            lines.append(f"{t:.6f} {rel}")
        (root / name).write_text("\n".join(lines) + "\n")
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t in t_gt:
        T = true_T_wc(t - t_ref)
        half = 0.25 * (t - t_ref)  # quaternion of a rotation about z, written out by hand (x, y, z, w)
        lines.append(f"{t:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} 0 0 {np.sin(half):.12f} {np.cos(half):.12f}")
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return images


def test_tum_import_associates_and_interpolates(tmp_path):
    rng = np.random.default_rng(3)
    t0 = 1305031100.0
    t_rgb = t0 + np.arange(10) / 30.0
    t_depth = t_rgb + 0.005  # depth 5 ms after colour, as in TUM
    t_depth[4] += 0.05  # 55 ms from any colour frame: unmatched
    t_rgb = np.append(t_rgb, t0 + 2.0)  # a colour frame with no depth
    t_gt = t0 + np.arange(0, 0.25, 0.01)  # 100 Hz ground truth that ends before the last 2 depth frames
    images = write_tum(tmp_path / "rgbd_dataset_freiburg1_xyz", t_rgb, t_depth, t_gt, rng, t0)
    out = tmp_path / "s"
    r = runner.invoke(cli.app, ["capture", "import", "tum", str(tmp_path / "rgbd_dataset_freiburg1_xyz"), str(out)])
    assert r.exit_code == 0, r.output
    s = Session.load(out)
    # 10 depth frames: #4 has no colour within 20 ms; #8, #9 (0.272, 0.305 s) are past the last pose
    # (0.24 s) by more than 20 ms
    keep = [0, 1, 2, 3, 5, 6, 7]
    assert len(s) == 7 and "7 of 10 depth frames (1 without colour within 0.02 s, 2 without a pose)" in r.output
    assert [f["depth_stamp_s"] for f in s.frames] == pytest.approx(list(t_depth[keep]), abs=1e-6)
    assert s.depth_scale_m == 0.0002
    assert (s.depth_camera.fx_px, s.depth_camera.fy_px, s.depth_camera.cx_px, s.depth_camera.cy_px) == (517.3, 516.5, 318.6, 255.3)
    assert s.color_camera == s.depth_camera
    np.testing.assert_array_equal(s.T_kc, np.eye(4))
    for i, (f, k) in enumerate(zip(s.frames, keep)):
        assert np.array_equal(s.read_depth_raw(i), images[f"depth/{t_depth[k]:.6f}.png"])
        assert np.array_equal(s.read_color(i), images[f"rgb/{t_rgb[k]:.6f}.png"])
        # slerp + lerp of a constant-rate turn and a constant velocity is exact; 1e-6 covers the
        # 6-decimal timestamps (0.5 rad/s * 1e-6 s) and the 9-12 digit text
        np.testing.assert_allclose(s.gt_T_wc()[i], true_T_wc(t_depth[k] - t0), atol=2e-6)


def test_tum_pose_and_association_helpers():
    # greedy one-to-one: 1.00 takes 1.005 (closer) so 1.01 gets nothing within 0.02 except 1.005
    assert associate(np.array([1.0, 1.01, 2.0]), np.array([1.005, 3.0]), 0.02) == [(0, 0)]
    assert associate(np.array([1.0, 1.03]), np.array([1.01, 1.02]), 0.02) == [(0, 0), (1, 1)]
    t = np.array([0.0, 0.01, 0.5])
    T = np.stack([true_T_wc(x) for x in t])
    np.testing.assert_allclose(pose_at(0.004, t, T, 0.1, 0.02), true_T_wc(0.004), atol=1e-12)
    # between samples 0.49 s apart: no interpolation, nearest within 20 ms or nothing
    np.testing.assert_array_equal(pose_at(0.49, t, T, 0.1, 0.02), T[2])
    assert pose_at(0.2, t, T, 0.1, 0.02) is None


def test_tum_intrinsics_choice_and_bad_input(tmp_path):
    rng = np.random.default_rng(4)
    t = 100.0 + np.arange(3) / 30.0
    write_tum(tmp_path / "seq", t, t + 0.004, np.arange(99.9, 100.2, 0.01), rng)
    tum = ["capture", "import", "tum"]
    r = runner.invoke(cli.app, tum + [str(tmp_path / "seq"), str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    assert Session.load(tmp_path / "a").depth_camera.fx_px == 525.0  # no freiburg in the name: ROS default
    r = runner.invoke(cli.app, tum + [str(tmp_path / "seq"), str(tmp_path / "b"), "--intrinsics", "500,501,331.5,243.5"])
    assert r.exit_code == 0, r.output
    c = Session.load(tmp_path / "b").color_camera
    assert (c.fx_px, c.fy_px, c.cx_px, c.cy_px) == (500, 501, 331.5, 243.5)
    r = runner.invoke(cli.app, tum + [str(tmp_path / "seq"), str(tmp_path / "c"), "--intrinsics", "fr9"])
    assert r.exit_code == 1 and "--intrinsics 'fr9'" in r.output
    r = runner.invoke(cli.app, tum + [str(tmp_path / "nope"), str(tmp_path / "c")])
    assert r.exit_code == 1 and "nope: source folder not found" in r.output
    with open(tmp_path / "seq" / "groundtruth.txt", "a") as f:
        f.write("100.5 1 2 3 0 0 0\n")
    r = runner.invoke(cli.app, tum + [str(tmp_path / "seq"), str(tmp_path / "c")])
    assert r.exit_code == 1 and "groundtruth.txt:" in r.output and "expected 8 fields" in r.output
    (tmp_path / "seq" / "depth.txt").unlink()
    r = runner.invoke(cli.app, tum + [str(tmp_path / "seq"), str(tmp_path / "c")])
    assert r.exit_code == 1 and "depth.txt: not found" in r.output
    assert not (tmp_path / "c").exists()


def test_tsdf_fusion_jpg_colour_and_slightly_skewed_poses(tote, tmp_path):
    """Real pose files from other systems are orthonormal only to ~1e-4 (a 1000-frame Kinect
    sequence: 1e-4..4e-4) and colour comes as .color.jpg: both import; the rotations are projected
    onto the nearest ones (within 1e-9 of orthonormal after) and counted; a pose skewed by 5e-2 is
    refused naming its file."""
    src = small_tote(tote, tmp_path, n=3)
    for k in range(3):
        png = src / f"frame-{15 + 2 * k:06d}.color.png"
        cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
        png.unlink()
    pose = src / "frame-000017.pose.txt"
    T = np.loadtxt(pose)
    T_skew = T.copy()
    T_skew[:3, :3] = T[:3, :3] @ (np.eye(3) + np.diag([3e-4, -2e-4, 1e-4]))  # scale error ~3e-4, like the Kinect poses
    np.savetxt(pose, T_skew)
    r = runner.invoke(cli.app, ["capture", "import", "tsdf-fusion", str(src), str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    assert "1 of 3 pose rotations" in r.output
    s = Session.load(tmp_path / "s")
    assert len(s) == 3 and s.data["capture"]["poses_reorthonormalised"] == 1
    R = s.gt_T_wc()[1][:3, :3]
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-9
    assert np.abs(R - T[:3, :3]).max() < 1e-3  # the nearest rotation: within the skew of the original
    jpg = cv2.imread(str(src / "frame-000015.color.jpg"))
    assert np.array_equal(s.read_color(0), jpg)  # the decoded JPEG, stored losslessly
    T_skew[:3, :3] = T[:3, :3] @ (np.eye(3) + np.diag([5e-2, 0, 0]))
    np.savetxt(pose, T_skew)
    r = runner.invoke(cli.app, ["capture", "import", "tsdf-fusion", str(src), str(tmp_path / "s2")])
    assert r.exit_code == 1 and "frame-000017.pose.txt" in r.output and "re-orthonormalised" in r.output
    assert not (tmp_path / "s2").exists()


def test_tsdf_fusion_invalid_depth_marker(tote, tmp_path):
    """7-Scenes' Kinect frames mark "no reading" as raw 65535 (65.5 m if read as depth): the importer
    writes those pixels as 0, the session's marker, leaves every other pixel as it was, and says
    how many there were."""
    src = small_tote(tote, tmp_path, n=2)
    path = src / "frame-000017.depth.png"
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    marked = depth.copy()
    marked[100:110, 200:230] = 65535  # 300 pixels
    cv2.imwrite(str(path), marked)
    r = runner.invoke(cli.app, ["capture", "import", "tsdf-fusion", str(src), str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    assert "300 depth pixels in 1 frames held 65535" in r.output
    s = Session.load(tmp_path / "s")
    expected = depth.copy()
    expected[100:110, 200:230] = 0
    assert np.array_equal(s.read_depth_raw(1), expected)
    assert s.data["capture"]["invalid_depth_pixels"] == 300 and s.data["capture"]["invalid_depth_frames"] == 1


def test_import_hands_every_frame_to_progress(tote, tmp_path):
    """`capture import` shows a bar over the frames (the 50-frame tote recording is ~23 s of PNG
    re-encoding): the importer passes every frame through ``progress``, in order."""
    from capture.importers import import_tsdf_fusion

    src = small_tote(tote, tmp_path, n=3)
    seen = []

    def progress(frames):
        for f in frames:
            seen.append(f[-1]["source_frame"])
            yield f

    assert len(import_tsdf_fusion(src, tmp_path / "s", progress=progress)) == 3
    assert seen == [15, 17, 19]
