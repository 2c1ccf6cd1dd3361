"""A RealSense camera without hardware: pyrealsense2's software device with a depth (Z16) and a
colour sensor. It stands in for a live camera (``source``: the same frame-handling code as a live
pipeline, through an ``rs.syncer``) and writes real .bag recordings (``record_bag``).
Used by the tests and the benchmark.
"""
from __future__ import annotations

import time

import numpy as np

from core.camera import PinholeCamera

from .rs_frames import RawFrame, calibration_from_profiles, device_info, frame_from_frameset

_BPP = {"z16": 2, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "yuyv": 2}


def _intrinsics(rs, cam: PinholeCamera, model: str, coeffs):
    i = rs.intrinsics()
    i.width, i.height = cam.width_px, cam.height_px
    i.fx, i.fy, i.ppx, i.ppy = cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px
    i.model = getattr(rs.distortion, model)
    i.coeffs = list(coeffs)
    return i


class SoftwareCamera:
    """A software device with the given calibration. ``T_kc`` (4, 4) maps depth into colour."""

    def __init__(self, depth_camera: PinholeCamera, color_camera: PinholeCamera, depth_scale_m: float,
                 T_kc: np.ndarray | None = None, fps: int = 30, name: str = "Intel RealSense L515",
                 serial: str = "00000000", firmware: str = "1.5.8.1", product_line: str = "L500",
                 color_format: str = "bgr8", color_distortion=("brown_conrady", (0.0,) * 5)):
        import pyrealsense2 as rs

        self.rs, self.fps, self.color_format = rs, fps, color_format
        self.depth_camera, self.color_camera = depth_camera, color_camera
        self.dev = rs.software_device()
        for info, value in ((rs.camera_info.name, name), (rs.camera_info.serial_number, serial),
                            (rs.camera_info.firmware_version, firmware), (rs.camera_info.product_line, product_line)):
            self.dev.register_info(info, value)
        self.depth_sensor = self.dev.add_sensor("Depth")
        self.color_sensor = self.dev.add_sensor("Color")
        self.depth_profile = self._add_stream(self.depth_sensor, rs.stream.depth, 0, depth_camera, "z16",
                                              ("none", (0.0,) * 5))
        self.color_profile = self._add_stream(self.color_sensor, rs.stream.color, 1, color_camera, color_format,
                                              color_distortion)
        # a read-only depth_units option is what makes get_depth_scale() work on the recording
        self.depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_scale_m))
        self.depth_scale_m = float(depth_scale_m)
        T = np.eye(4) if T_kc is None else np.asarray(T_kc, dtype=np.float64)
        ex = rs.extrinsics()
        ex.rotation = T[:3, :3].T.reshape(-1).tolist()  # the SDK stores rotations column-major
        ex.translation = T[:3, 3].tolist()
        self.depth_profile.register_extrinsics_to(self.color_profile, ex)
        self._frame_no = 0
        self._started = False

    def _add_stream(self, sensor, stream, uid, cam, fmt, distortion):
        rs = self.rs
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = stream, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp = cam.width_px, cam.height_px, self.fps, _BPP[fmt]
        vs.fmt = getattr(rs.format, fmt)
        vs.intrinsics = _intrinsics(rs, cam, *distortion)
        return sensor.add_video_stream(vs).as_video_stream_profile()

    def calibration(self):
        return calibration_from_profiles(self.depth_profile, self.color_profile,
                                         self.depth_sensor.as_depth_sensor().get_depth_scale(),
                                         device_info(self.dev))

    # ---- streaming ---------------------------------------------------------------------------
    def _start(self, sink):
        self._frame_no = 0
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(sink)
        self.color_sensor.start(sink)
        self._started = True

    def _stop(self):
        if self._started:
            self._started = False
            for s in (self.depth_sensor, self.color_sensor):
                s.stop()
                s.close()

    def push(self, color: np.ndarray, depth_raw: np.ndarray, stamp_ms: float) -> None:
        """Send one depth + colour pair with the same device timestamp. ``color`` is in the colour
        stream's own format (BGR for bgr8)."""
        rs = self.rs
        for sensor, prof, img, bpp in ((self.depth_sensor, self.depth_profile, depth_raw, 2),
                                       (self.color_sensor, self.color_profile, color, _BPP[self.color_format])):
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(img)
            f.bpp, f.stride = bpp, bpp * prof.width()
            f.timestamp, f.frame_number = float(stamp_ms), self._frame_no
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = prof
            if sensor is self.depth_sensor:
                f.depth_units = self.depth_scale_m
            sensor.on_video_frame(f)
        self._frame_no += 1

    def record_bag(self, path, frames, stamps_ms=None, lead_in: int = 3) -> int:
        """Write ``frames`` [(color, depth_raw), ...] to a .bag at ``path`` through ``rs.recorder``.
        Returns the device frame number of ``frames[0]`` (frame k plays back as number k + that).
        As measured (PLATFORM_NOTES.md): the recorder exists before the sensors open, throw-away
        frames go first and pushes are paced at 1/fps. Playback drops the first frameset (and once,
        on a loaded machine, the second too), so ``lead_in`` copies of frames[0] come first."""
        rs = self.rs
        frames = list(frames)
        period_ms = 1000.0 / self.fps
        if stamps_ms is None:
            stamps_ms = [period_ms * (i + lead_in) for i in range(len(frames))]
        recorder = rs.recorder(str(path), self.dev)
        self._start(rs.frame_queue(4 * (len(frames) + lead_in) + 8))
        try:
            for k in range(lead_in):
                self.push(*frames[0], stamps_ms[0] - (lead_in - k) * period_ms)
                time.sleep(1.0 / self.fps)
            for (color, depth), t in zip(frames, stamps_ms):
                self.push(color, depth, t)
                time.sleep(1.0 / self.fps)
        finally:
            self._stop()
            del recorder  # the file is closed when the recorder goes
        return lead_in

    def source(self, frames, stamps_ms, fail_after: int | None = None, interrupt_after: int | None = None):
        """A frame source (see rs_frames) that pushes ``frames`` one by one through a syncer, like a
        live camera. ``fail_after``/``interrupt_after`` n framesets it raises RuntimeError (an
        unplugged camera, as pyrealsense2 reports it) / KeyboardInterrupt (Ctrl-C).
        Start ``stamps_ms`` at 0: measured with 2.56.5, the SDK's syncer pairs software frames only
        intermittently for a while when the device clock starts later (colour-only framesets)."""
        return _SyncerSource(self, list(frames), list(stamps_ms), fail_after, interrupt_after)


class _SyncerSource:
    def __init__(self, cam: SoftwareCamera, frames, stamps_ms, fail_after, interrupt_after):
        self.cam, self.frames, self.stamps_ms = cam, frames, stamps_ms
        self.fail_after, self.interrupt_after = fail_after, interrupt_after
        self.calibration = cam.calibration()
        self.syncer = cam.rs.syncer()
        cam._start(self.syncer)
        self.i = 0
        self.delivered = 0

    def next(self) -> RawFrame | None:
        if self.fail_after is not None and self.delivered >= self.fail_after:
            raise RuntimeError("Frame didn't arrive within 5000")
        if self.interrupt_after is not None and self.delivered >= self.interrupt_after:
            raise KeyboardInterrupt
        while self.i < len(self.frames):
            color, depth = self.frames[self.i]
            self.cam.push(color, depth, self.stamps_ms[self.i])
            self.i += 1
            ok, fs = self.syncer.try_wait_for_frames(1000)
            frame = frame_from_frameset(fs, "software camera") if ok else None
            if frame is not None:
                self.delivered += 1
                return frame
        return None

    def close(self) -> None:
        self.cam._stop()
