"""RealSense capture without hardware: pyrealsense2's software device stands in for a live camera
(same frame loop) and writes real .bag recordings that `capture bag` reads back."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

import cli
from capture import realsense
from capture.rs_frames import RateKeeper, T_from_extrinsics
from capture.rs_software import SoftwareCamera
from core.camera import PinholeCamera
from core.formats import Session

runner = CliRunner()
DEPTH = PinholeCamera(64, 48, 50.5, 51.25, 31.5, 23.25)
COLOR = PinholeCamera(80, 60, 70.125, 71.0, 40.25, 30.5)
T_KC = np.eye(4)
T_KC[:3, :3] = Rotation.from_euler("xyz", [3, -5, 10], degrees=True).as_matrix()
T_KC[:3, 3] = [0.0145, -0.002, 0.004]
# The SDK keeps intrinsics/extrinsics as float32: 1e-6 is float32 resolution on these magnitudes.
F32_TOL = 1e-6


def random_frames(n, depth_cam=DEPTH, color_cam=COLOR, seed=0):
    rng = np.random.default_rng(seed)  # noise: any pixel that changes shows up
    return [(rng.integers(0, 256, (color_cam.height_px, color_cam.width_px, 3), dtype=np.uint8),
             rng.integers(0, 65536, (depth_cam.height_px, depth_cam.width_px), dtype=np.uint16)) for _ in range(n)]


def check_calibration(s: Session, depth_cam=DEPTH, color_cam=COLOR, depth_scale_m=0.00025):
    assert s.depth_camera == depth_cam and s.color_camera == color_cam  # exact: float32-representable values
    assert s.depth_scale_m == depth_scale_m
    np.testing.assert_allclose(s.T_kc, T_KC, atol=F32_TOL)


# ---- pure logic -------------------------------------------------------------------------------
def test_rate_keeper_keeps_first_frame_at_each_tick():
    stamps = np.arange(90) / 30.0  # 3 s of a 30 FPS camera
    rk = RateKeeper(4.0)
    kept = [t for t in stamps if rk.keep(t)]
    # ticks at k/4 s; the first 30 FPS frame at or after each: ceil(k * 7.5) / 30
    expected = [np.ceil(k * 7.5 - 1e-9) / 30 for k in range(12)]
    np.testing.assert_allclose(kept, expected)
    rk = RateKeeper(4.0)  # a gap of 1 s skips ticks instead of bursting to catch up
    kept = [t for t in [0.0, 0.25, 1.3, 1.34, 1.5] if rk.keep(t)]
    assert kept == [0.0, 0.25, 1.3, 1.5]
    rk = RateKeeper(0)
    assert all(rk.keep(t) for t in stamps[:5])
    rk = RateKeeper(4.0)  # clock jumps back (a new recording): starts over
    assert [rk.keep(t) for t in (10.0, 10.1, 0.0, 0.1, 0.25)] == [True, False, True, False, True]


def test_extrinsics_convention_matches_the_sdk():
    cam = SoftwareCamera(DEPTH, COLOR, 0.00025, T_KC)
    import pyrealsense2 as rs

    ex = cam.depth_profile.get_extrinsics_to(cam.color_profile)
    p = [0.1, -0.2, 0.7]
    T = T_from_extrinsics(ex)
    np.testing.assert_allclose(T[:3, :3] @ p + T[:3, 3], rs.rs2_transform_point_to_point(ex, p), atol=F32_TOL)
    np.testing.assert_allclose(T, T_KC, atol=F32_TOL)


def test_profiles_per_model():
    l515 = SoftwareCamera(PinholeCamera(1024, 768, 730.75, 732.0, 484.8, 397.42),
                          PinholeCamera(1280, 720, 900.0, 900.0, 640.0, 360.0), 0.00025)
    d, c = realsense.choose_profiles("L500", realsense.offered_streams(l515.dev))
    assert (d.width, d.height, d.fps, d.fmt) == (1024, 768, 30, "z16")
    assert (c.width, c.height, c.fps, c.fmt) == (1280, 720, 30, "bgr8")
    O = realsense.Offer
    d400 = ([O("depth", "z16", w, h, f) for w, h in [(1280, 720), (848, 480), (640, 480)] for f in (6, 15, 30, 90)]
            + [O("color", fmt, w, h, f) for fmt in ("rgb8", "yuyv", "bgr8") for w, h in [(1920, 1080), (1280, 720)]
               for f in (15, 30)])
    assert realsense.choose_profiles("D400", d400) == (O("depth", "z16", 1280, 720, 30), O("color", "bgr8", 1280, 720, 30))
    # an unknown model: the largest Z16 at 30 FPS, colour nearest 1280x720 in the best format
    other = [O("depth", "z16", 640, 480, 30), O("depth", "z16", 320, 240, 30), O("depth", "z16", 1280, 720, 5),
             O("color", "yuyv", 1280, 720, 30), O("color", "rgb8", 640, 480, 30)]
    assert realsense.choose_profiles("SR300", other) == (other[0], other[4])
    with pytest.raises(Exception, match="needs a Z16 depth"):
        realsense.choose_profiles("D400", [O("color", "bgr8", 640, 480, 30)])


def test_l515_detection_and_message(tmp_path):
    (tmp_path / "2-1").mkdir()
    (tmp_path / "2-1" / "idVendor").write_text("8086\n")
    (tmp_path / "2-1" / "idProduct").write_text("0b07\n")  # a D435
    assert not realsense.l515_on_usb(tmp_path)
    (tmp_path / "2-2").mkdir()
    (tmp_path / "2-2" / "idVendor").write_text("8086\n")
    (tmp_path / "2-2" / "idProduct").write_text("0b64\n")  # an L515
    assert realsense.l515_on_usb(tmp_path)
    msg = realsense.no_device_message("2.56.5.9235", True)
    assert "L515" in msg and "2.56.5.9235" in msg and "2.50" in msg and "capture bag" in msg


# ---- live path through the software device -----------------------------------------------------
def software_source(frames, **kw):
    cam = SoftwareCamera(DEPTH, COLOR, 0.00025, T_KC, name="Intel RealSense D435", product_line="D400")
    stamps = [1000.0 * i / 30 for i in range(len(frames))]  # the SDK syncer pairs software frames reliably from t = 0
    return lambda settings, record_bag: cam.source(frames, stamps, **kw)


def test_live_capture_warmup_rate_pixels(tmp_path):
    frames = random_frames(45)
    settings = realsense.RealSenseSettings(frames=5, fps=4.0, warmup=3)
    res = realsense.run(tmp_path / "s", settings, open_source=software_source(frames))
    assert (res.kept, res.stopped_by) == (5, "done")
    s = Session.load(tmp_path / "s")
    check_calibration(s)
    assert s.data["device"]["name"] == "Intel RealSense D435"
    assert s.data["capture"]["settings"]["warmup"] == 3 and s.data["capture"]["stopped_by"] == "done"
    numbers = [f["device_frame"] for f in s.frames]
    assert numbers[0] >= 3  # at least the 3 warm-up framesets went first
    # 30 FPS kept at 4 FPS by device time: the first frame at or after each quarter second
    assert numbers == [numbers[0] + int(np.ceil(k * 7.5 - 1e-9)) for k in range(5)]
    np.testing.assert_allclose([f["stamp_s"] for f in s.frames], [np.ceil(k * 7.5 - 1e-9) / 30 for k in range(5)], atol=1e-6)
    for i, n in enumerate(numbers):
        assert np.array_equal(s.read_color(i), frames[n][0]) and np.array_equal(s.read_depth_raw(i), frames[n][1])


@pytest.mark.parametrize("kw,code,text,kept", [({"interrupt_after": 7}, 130, "interrupted: kept 4 frames", 4),
                                               ({"fail_after": 4}, 1, "the camera stopped", 1)])
def test_live_capture_stops_cleanly(tmp_path, monkeypatch, kw, code, text, kept):
    frames = random_frames(30)
    monkeypatch.setattr(realsense, "open_device", software_source(frames, **kw))
    out = tmp_path / "s"
    r = runner.invoke(cli.app, ["capture", "realsense", str(out), "--warmup", "3", "--fps", "0", "--frames", "20"])
    assert r.exit_code == code, r.output
    assert text in r.output
    s = Session.load(out)  # a valid session holding every frame kept before the stop
    assert len(s) == kept
    assert s.data["capture"]["stopped_by"] == ("interrupted" if code == 130 else "device error")
    for i, f in enumerate(s.frames):
        assert np.array_equal(s.read_depth_raw(i), frames[f["device_frame"]][1])


def test_no_camera_is_a_clear_error(tmp_path):
    if realsense.l515_on_usb():
        pytest.fail("this test needs a machine without a RealSense camera")
    r = runner.invoke(cli.app, ["capture", "realsense", str(tmp_path / "s")])
    assert r.exit_code == 1
    assert "no RealSense camera found (pyrealsense2 2.56.5" in r.output and "capture bag" in r.output
    assert not (tmp_path / "s").exists()


# ---- .bag round trip ------------------------------------------------------------------------------
def check_played_back(s: Session, frames, first: int, every: bool = True):
    """Pixels bit-exact; with ``every``, no recorded frame missing. Device frames before ``first`` are
    the recorder's lead-in (copies of frames[0]), of which playback drops one or two."""
    numbers = [f["device_frame"] for f in s.frames]
    if every:
        assert numbers[0] <= first and numbers == list(range(numbers[0], first + len(frames)))
    for i, n in enumerate(numbers):
        assert np.array_equal(s.read_color(i), frames[max(n - first, 0)][0])
        assert np.array_equal(s.read_depth_raw(i), frames[max(n - first, 0)][1])


def test_bag_round_trip_small(tmp_path):
    frames = random_frames(24)
    bag = tmp_path / "rec.bag"
    first = SoftwareCamera(DEPTH, COLOR, 0.00025, T_KC, serial="1234").record_bag(bag, frames)
    r = runner.invoke(cli.app, ["capture", "bag", str(bag), str(tmp_path / "all"), "--fps", "0"])
    assert r.exit_code == 0, r.output
    s = Session.load(tmp_path / "all")
    check_calibration(s)
    assert s.data["device"]["serial"] == "1234" and s.data["capture"]["stopped_by"] == "end of recording"
    check_played_back(s, frames, first)
    # at 10 FPS of a 30 FPS recording (from a settings file): every third frame by device time
    (tmp_path / "cfg.json").write_text('{"fps": 10}')
    r = runner.invoke(cli.app, ["capture", "bag", str(bag), str(tmp_path / "all"), "--config", str(tmp_path / "cfg.json"),
                                "--overwrite"])
    assert r.exit_code == 0, r.output
    s = Session.load(tmp_path / "all")
    numbers = [f["device_frame"] for f in s.frames]
    assert np.all(np.diff(numbers) == 3) and numbers[0] <= first and numbers[-1] >= first + 24 - 3
    check_played_back(s, frames, first, every=False)
    assert sorted(p.name for p in (tmp_path / "all" / "color").iterdir()) == [f"{i:06d}.png" for i in range(len(s))]
    assert s.data["capture"]["settings"]["fps"] == 10  # the resolved settings are saved


def test_bag_rgb8_colour_is_stored_bgr(tmp_path):
    frames = random_frames(3)
    bag = tmp_path / "rgb.bag"
    cam = SoftwareCamera(DEPTH, COLOR, 0.001, T_KC, color_format="rgb8", name="Intel RealSense D415", product_line="D400")
    first = cam.record_bag(bag, frames)  # the pixels pushed are R, G, B in that order
    r = runner.invoke(cli.app, ["capture", "bag", str(bag), str(tmp_path / "s"), "--fps", "0"])
    assert r.exit_code == 0, r.output
    s = Session.load(tmp_path / "s")
    check_calibration(s, depth_scale_m=0.001)
    check_played_back(s, [(c[..., ::-1], d) for c, d in frames], first)


def test_bag_round_trip_l515_profile(tmp_path):
    d, c = PinholeCamera(1024, 768, 730.75, 732.0, 484.75, 397.5), PinholeCamera(1280, 720, 905.5, 906.25, 640.5, 361.0)
    frames = random_frames(2, d, c)
    bag = tmp_path / "l515.bag"
    first = SoftwareCamera(d, c, 0.00025, T_KC).record_bag(bag, frames)
    r = runner.invoke(cli.app, ["capture", "bag", str(bag), str(tmp_path / "s"), "--fps", "0"])
    assert r.exit_code == 0, r.output
    s = Session.load(tmp_path / "s")
    check_calibration(s, d, c)
    assert s.data["device"]["name"] == "Intel RealSense L515"
    check_played_back(s, frames, first)


def colour_only_bag(path):
    import time

    import pyrealsense2 as rs

    dev = rs.software_device()
    sensor = dev.add_sensor("Color")
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = rs.stream.color, 0, 0, 8, 6, 30, 3, rs.format.bgr8
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = 8, 6, 5.0, 5.0, 4.0, 3.0
    vs.intrinsics = intr
    prof = sensor.add_video_stream(vs).as_video_stream_profile()
    rec = rs.recorder(str(path), dev)
    sensor.open(prof)
    sensor.start(rs.frame_queue(10))
    for i in range(3):
        f = rs.software_video_frame()
        f.pixels, f.bpp, f.stride, f.timestamp, f.frame_number = np.zeros((6, 8, 3), np.uint8), 3, 24, i * 33.3, i
        f.domain, f.profile = rs.timestamp_domain.hardware_clock, prof
        sensor.on_video_frame(f)
        time.sleep(1 / 30)
    sensor.stop()
    sensor.close()
    del rec


def test_bag_bad_input(tmp_path):
    out = tmp_path / "s"
    r = runner.invoke(cli.app, ["capture", "bag", str(tmp_path / "nope.bag"), str(out)])
    assert r.exit_code == 1 and "nope.bag: recording not found" in r.output
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    r = runner.invoke(cli.app, ["capture", "bag", str(junk), str(out)])
    assert r.exit_code == 1 and "junk.bag: not a readable RealSense .bag" in r.output
    colour_only_bag(tmp_path / "colour.bag")
    r = runner.invoke(cli.app, ["capture", "bag", str(tmp_path / "colour.bag"), str(out)])
    assert r.exit_code == 1 and "colour.bag: the recording has no depth stream" in r.output
    assert not out.exists()
    # a session already there is kept, not overwritten
    bag = tmp_path / "ok.bag"
    SoftwareCamera(DEPTH, COLOR, 0.00025, T_KC).record_bag(bag, random_frames(2))
    assert runner.invoke(cli.app, ["capture", "bag", str(bag), str(out), "--fps", "0"]).exit_code == 0
    before = json.loads((out / "session.json").read_text())
    r = runner.invoke(cli.app, ["capture", "bag", str(bag), str(out)])
    assert r.exit_code == 1 and "a session already exists here" in r.output
    assert json.loads((out / "session.json").read_text()) == before
