"""The frame loop shared by live RealSense capture and .bag playback.

A *frame source* is anything with ``calibration`` (a ``Calibration``), ``next()`` -> ``RawFrame`` or
None at the end of a recording, and ``close()``. ``PipelineSource`` wraps an ``rs.pipeline`` started
on a device or on a .bag file; tests wrap pyrealsense2's software device (capture/rs_software.py).
Whatever the source, the same code turns framesets into arrays, reads the calibration from the
stream profiles, keeps frames at the requested rate by device timestamp and writes the session.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from core.camera import PinholeCamera
from core.errors import ToolkitError


def f32(x: float) -> float:
    """The shortest decimal of a float32 value (the SDK stores intrinsics and depth units as float32:
    0.00025 comes back as 0.0002500000118..., which would read as a different depth unit)."""
    return float(str(np.float32(x)))


@dataclass(frozen=True)
class Calibration:
    """What a session needs from the device: both cameras, the depth unit, depth->colour extrinsic."""

    depth_camera: PinholeCamera
    color_camera: PinholeCamera
    depth_scale_m: float
    T_kc: np.ndarray  # (4, 4) depth camera -> colour camera, metres
    device: dict  # name, serial, firmware, product_line
    distortion: dict = field(default_factory=dict)  # {"depth"|"color": {"model", "coeffs"}}


class RawFrame(NamedTuple):
    color_bgr: np.ndarray  # (H, W, 3) uint8
    depth_raw: np.ndarray  # (H, W) uint16 raw units
    stamp_ms: float  # device timestamp of the depth frame
    frame_number: int


def _rs():
    import pyrealsense2 as rs

    return rs


def sdk_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pyrealsense2")
    except PackageNotFoundError:
        return "unknown"


def device_info(dev) -> dict:
    """name, serial, firmware, product_line of an ``rs.device`` (empty where it does not say)."""
    rs = _rs()
    out = {}
    for key, info in (("name", rs.camera_info.name), ("serial", rs.camera_info.serial_number),
                      ("firmware", rs.camera_info.firmware_version), ("product_line", rs.camera_info.product_line)):
        out[key] = dev.get_info(info) if dev.supports(info) else ""
    return out


def camera_from_intrinsics(intr) -> tuple[PinholeCamera, dict]:
    """``rs.intrinsics`` -> (PinholeCamera, {"model", "coeffs"}). RealSense pixel coordinates put
    the centre of the top-left pixel at (0, 0), as OpenCV does, so ppx/ppy carry over unchanged."""
    cam = PinholeCamera(int(intr.width), int(intr.height), f32(intr.fx), f32(intr.fy), f32(intr.ppx), f32(intr.ppy))
    model = str(intr.model).split(".")[-1]
    return cam, {"model": model, "coeffs": [f32(c) for c in intr.coeffs]}


def T_from_extrinsics(ex) -> np.ndarray:
    """``rs.extrinsics`` (rotation stored column-major, translation in metres) -> (4, 4) T."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(ex.rotation, dtype=np.float64).reshape(3, 3).T
    T[:3, 3] = np.asarray(ex.translation, dtype=np.float64)
    return T


def calibration_from_profiles(depth_profile, color_profile, depth_scale_m: float, device: dict) -> Calibration:
    """Read both intrinsics and the depth->colour extrinsic from two ``rs.video_stream_profile``."""
    cam_d, dist_d = camera_from_intrinsics(depth_profile.get_intrinsics())
    cam_k, dist_k = camera_from_intrinsics(color_profile.get_intrinsics())
    T_kc = T_from_extrinsics(depth_profile.get_extrinsics_to(color_profile))
    return Calibration(cam_d, cam_k, f32(depth_scale_m), T_kc, device, {"depth": dist_d, "color": dist_k})


def color_to_bgr(data: np.ndarray, fmt: str, what: str) -> np.ndarray:
    """A colour frame's pixels in format ``fmt`` (bgr8, rgb8, bgra8, rgba8, yuyv) -> (H, W, 3) BGR."""
    if fmt == "bgr8":
        return np.ascontiguousarray(data)
    if fmt == "rgb8":
        return np.ascontiguousarray(data[..., ::-1])
    if fmt == "bgra8":
        return np.ascontiguousarray(data[..., :3])
    if fmt == "rgba8":
        return np.ascontiguousarray(data[..., 2::-1])
    if fmt == "yuyv":
        import cv2

        return cv2.cvtColor(data.reshape(data.shape[0], -1, 2), cv2.COLOR_YUV2BGR_YUYV)
    raise ToolkitError(f"{what}: colour stream format {fmt} is not supported (use bgr8, rgb8, rgba8, bgra8 or yuyv)")


def frame_from_frameset(fs, what: str = "frame") -> RawFrame | None:
    """An ``rs.composite_frame`` -> RawFrame, or None when it lacks depth or colour (a syncer's first
    frameset often does). Depth stays raw Z16 in the depth camera's pixels: nothing is aligned."""
    depth, color = fs.get_depth_frame(), fs.get_color_frame()
    if not depth or not color:
        return None
    dfmt = str(depth.profile.format()).split(".")[-1]
    if dfmt != "z16":
        raise ToolkitError(f"{what}: depth stream format {dfmt}, expected z16")
    cfmt = str(color.profile.format()).split(".")[-1]
    depth_raw = np.array(depth.get_data(), dtype=np.uint16, copy=True)
    color_bgr = color_to_bgr(np.asanyarray(color.get_data()), cfmt, what)
    return RawFrame(color_bgr, depth_raw, float(depth.get_timestamp()), int(depth.get_frame_number()))


class PipelineSource:
    """An ``rs.pipeline`` already started on a device (``playback=None``) or on a .bag file."""

    def __init__(self, pipeline, calibration: Calibration, what: str, playback=None, timeout_s: float = 5.0):
        self.pipeline, self.calibration, self.what = pipeline, calibration, what
        self.playback, self.timeout_ms = playback, int(timeout_s * 1000)
        self._open = True

    def next(self) -> RawFrame | None:
        """The next complete frameset. None at the end of a recording; RuntimeError if a device
        stops sending (unplugged) -- the loop turns that into a clean stop."""
        rs = _rs()
        while True:
            if self.playback is None:
                fs = self.pipeline.wait_for_frames(self.timeout_ms)
            else:  # short waits: the end of a recording shows only as "stopped" after a timeout
                waited_ms = 0
                while True:
                    ok, fs = self.pipeline.try_wait_for_frames(100)
                    if ok:
                        break
                    if self.playback.current_status() == rs.playback_status.stopped:
                        return None
                    waited_ms += 100
                    if waited_ms >= self.timeout_ms:
                        raise RuntimeError(f"no frame within {self.timeout_ms} ms while playing {self.what}")
            frame = frame_from_frameset(fs, self.what)
            if frame is not None:
                return frame

    def close(self) -> None:
        if self._open:
            self._open = False
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass  # already stopped (device gone)


class RateKeeper:
    """Keeps the first frame at or after each tick t0 + k / fps of the device clock (t0 = the first
    frame kept). Ticks, not "time since the last kept frame", so the rate does not drift below fps on
    a camera whose frames do not divide the period (30 -> 4 FPS keeps 4, not 3.75, per second).
    ``fps <= 0`` keeps every frame. A clock that jumps back (a new recording) restarts the ticks."""

    def __init__(self, fps: float, tol_s: float = 1e-3):
        self.period_s = 1.0 / fps if fps > 0 else 0.0
        self.tol_s = tol_s  # timestamps jitter by microseconds; a frame this close to a tick is on it
        self.next_s: float | None = None
        self.last_s: float | None = None

    def keep(self, stamp_s: float) -> bool:
        if self.last_s is not None and stamp_s < self.last_s - self.tol_s:
            self.next_s = None
        self.last_s = stamp_s
        if self.period_s == 0.0:
            return True
        if self.next_s is None:
            self.next_s = stamp_s + self.period_s
            return True
        if stamp_s < self.next_s - self.tol_s:
            return False
        ticks = np.floor((stamp_s - self.next_s + self.tol_s) / self.period_s) + 1
        self.next_s += ticks * self.period_s
        return True


@dataclass
class LoopResult:
    kept: int = 0
    seen: int = 0  # complete framesets received, warm-up included
    stopped_by: str = "done"  # done | end of recording | interrupted | device error
    error: str = ""


def capture_loop(source, writer, fps: float, warmup: int, max_frames: int,
                 on_frame: Callable[[int, float], None] | None = None) -> LoopResult:
    """Drop ``warmup`` framesets, then write frames at ``fps`` (device clock) through ``writer``
    (a core.session.SessionWriter) until ``max_frames`` are kept (0 = no limit) or the source ends.

    Ctrl-C and device errors end the loop without raising: session.json is rewritten after every
    frame, so what was kept is a valid session either way; the result says why it stopped.
    """
    res = LoopResult()
    rate = RateKeeper(fps)
    t0_ms = None
    try:
        while max_frames <= 0 or res.kept < max_frames:
            frame = source.next()
            if frame is None:
                res.stopped_by = "end of recording"
                break
            res.seen += 1
            if res.seen <= warmup or not rate.keep(frame.stamp_ms / 1000.0):
                continue
            t0_ms = frame.stamp_ms if t0_ms is None else t0_ms
            stamp_s = (frame.stamp_ms - t0_ms) / 1000.0
            writer.add_frame(frame.color_bgr, frame.depth_raw, stamp_s,
                             {"device_stamp_ms": frame.stamp_ms, "device_frame": frame.frame_number})
            res.kept += 1
            if on_frame is not None:
                on_frame(res.kept, stamp_s)
    except KeyboardInterrupt:
        res.stopped_by = "interrupted"
    except RuntimeError as e:  # pyrealsense2 reports a lost device / timeout as RuntimeError
        res.stopped_by, res.error = "device error", str(e)
    return res


def session_data_for(cal: Calibration) -> dict:
    """session.json contents (no frames yet) for a calibration; distortion kept as extra keys."""
    from core.formats import new_session_data

    data = new_session_data(cal.depth_camera, cal.depth_scale_m, cal.color_camera, cal.T_kc, cal.device)
    for cam in ("depth", "color"):
        if cam in cal.distortion:
            data[f"{cam}_camera"]["distortion"] = cal.distortion[cam]
    return data


def capture_to_session(src, out, info: dict, fps: float, warmup: int, max_frames: int,
                       overwrite: bool = False, on_frame=None) -> LoopResult:
    """Run the frame loop from an open source into session ``out`` and close the source.
    ``info`` (source, resolved settings, ...) is saved as session.json's "capture" block, with
    why the capture stopped and how many frames it kept."""
    from core.formats import finish, open_writer

    try:
        data = session_data_for(src.calibration)
        info = {**info, "sdk": sdk_version(), "stopped_by": "in progress"}
        data["capture"] = info
        writer = open_writer(out, data, overwrite)
        res = capture_loop(src, writer, fps, warmup, max_frames, on_frame)
    finally:
        src.close()
    finish(writer, {**info, "stopped_by": res.stopped_by, "error": res.error, "kept": res.kept, "seen": res.seen})
    return res
