"""`capture bag`: a session from a RealSense .bag recording (any device, L515 included).

The recording is played through an ``rs.pipeline`` (not in real time, so no frame is dropped) and
the same frame loop as live capture keeps frames at the requested rate by device timestamp.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.config import config_dict
from core.errors import ToolkitError

from .rs_frames import PipelineSource, calibration_from_profiles, capture_to_session, device_info, sdk_version


@dataclass(frozen=True)
class BagSettings:
    fps: float = 4.0  # frames kept per second of recording (the paper keeps 4 FPS); 0 = every frame
    warmup: int = 0  # framesets dropped at the start (a recording is usually started once settled)
    max_frames: int = 0  # stop after this many kept frames; 0 = the whole recording
    timeout_s: float = 5.0  # a recording that delivers nothing for this long is broken


def _streams(profile) -> dict:
    """{"depth": video_stream_profile, "color": ...} of a started pipeline (first of each kind)."""
    import pyrealsense2 as rs

    out = {}
    for s in profile.get_streams():
        kind = {rs.stream.depth: "depth", rs.stream.color: "color"}.get(s.stream_type())
        if kind and kind not in out:
            out[kind] = s.as_video_stream_profile()
    return out


def open_bag(path, timeout_s: float = 5.0) -> PipelineSource:
    """Start playback of ``path``; raises ToolkitError for a missing/corrupt file or missing streams."""
    import pyrealsense2 as rs

    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: recording not found (give the path of a RealSense .bag file)")
    pipeline = rs.pipeline()
    cfg = rs.config()
    try:
        cfg.enable_device_from_file(str(path), repeat_playback=False)
        profile = pipeline.start(cfg)
    except RuntimeError as e:
        raise ToolkitError(f"{path}: not a readable RealSense .bag recording ({e}); pyrealsense2 {sdk_version()} "
                           "reads .bag files from RealSense Viewer / rs.recorder") from None
    try:
        dev = profile.get_device()
        playback = dev.as_playback()
        playback.set_real_time(False)  # deliver every frame, as fast as we write them
        streams = _streams(profile)
        missing = [k for k in ("depth", "color") if k not in streams]
        if missing:
            have = ", ".join(str(s.stream_type()).split(".")[-1] for s in profile.get_streams()) or "none"
            raise ToolkitError(f"{path}: the recording has no {' and no '.join(missing)} stream (it holds: {have}); "
                               "record depth and colour together")
        cal = calibration_from_profiles(streams["depth"], streams["color"],
                                        dev.first_depth_sensor().get_depth_scale(), device_info(dev))
    except BaseException:
        pipeline.stop()
        raise
    src = PipelineSource(pipeline, cal, str(path), playback=playback, timeout_s=timeout_s)
    src.duration_s = playback.get_duration().total_seconds()
    return src


def run(bag, out, settings: BagSettings = BagSettings(), overwrite: bool = False, on_frame=None):
    """Write session ``out`` from ``bag``. Returns the loop result (kept, stopped_by, error)."""
    src = open_bag(bag, settings.timeout_s)
    info = {"source": "bag", "path": str(Path(bag).resolve()), "settings": config_dict(settings)}
    return capture_to_session(src, out, info, settings.fps, settings.warmup, settings.max_frames, overwrite, on_frame)
