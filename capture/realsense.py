"""`capture realsense`: a session from a live RealSense camera.

Stream profiles are chosen per model from what the device offers (the paper's L515 profile on an
L515, 1280x720 depth + colour at 30 FPS on a D400); depth units, both intrinsics and the
depth->colour extrinsic are read from the device. The L515 is not supported by the installed SDK
(librealsense dropped it in 2.54.1, see docs/capture.md): with no usable camera the error says which
SDK is installed and what to do.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from core.config import config_dict
from core.errors import ToolkitError

from .rs_frames import PipelineSource, calibration_from_profiles, capture_to_session, device_info, sdk_version


@dataclass(frozen=True)
class RealSenseSettings:
    frames: int = 120  # frames kept (the paper: 120 frames at 4 FPS, 30 s of scanning)
    fps: float = 4.0  # kept per second of device time; the camera itself streams at 30
    warmup: int = 30  # framesets dropped first, while auto-exposure settles (1 s at 30 FPS)
    timeout_s: float = 5.0  # no frameset for this long = the camera is gone
    serial: str = ""  # which camera, when several are attached ("" = the first)


class Offer(NamedTuple):
    stream: str  # "depth" | "color"
    fmt: str  # "z16", "bgr8", ...
    width: int
    height: int
    fps: int


# Preferred (depth, colour) sizes and rate per product line; depth is Z16, colour BGR8 (or RGB8).
PROFILES = {
    "L500": ((1024, 768, 30), (1280, 720, 30)),  # the paper's L515 profile
    "D400": ((1280, 720, 30), (1280, 720, 30)),  # D415/D435/D455/D405
    "D500": ((1280, 720, 30), (1280, 720, 30)),  # D555
}
COLOR_FORMATS = ("bgr8", "rgb8", "yuyv")  # in order of preference; all stored as BGR
L515_USB_IDS = {("8086", "0b64"), ("8086", "0b3d")}  # L515 and its pre-production id


def offered_streams(dev) -> list[Offer]:
    """Every depth/colour video profile an ``rs.device`` offers (software devices too)."""
    import pyrealsense2 as rs

    kinds = {rs.stream.depth: "depth", rs.stream.color: "color"}
    out = []
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            kind = kinds.get(p.stream_type())
            if kind and p.is_video_stream_profile():
                v = p.as_video_stream_profile()
                out.append(Offer(kind, str(p.format()).split(".")[-1], v.width(), v.height(), p.fps()))
    return out


def choose_profiles(product_line: str, offers: list[Offer], what: str = "camera") -> tuple[Offer, Offer]:
    """(depth, colour) profiles: the model's preferred ones where offered, else Z16 depth at the
    largest size at (or nearest to) 30 FPS and colour at that rate closest to 1280x720."""
    depth = [o for o in offers if o.stream == "depth" and o.fmt == "z16"]
    color = [o for o in offers if o.stream == "color" and o.fmt in COLOR_FORMATS]
    if not depth or not color:
        have = sorted({f"{o.stream} {o.fmt}" for o in offers}) or ["nothing"]
        raise ToolkitError(f"{what}: needs a Z16 depth and a colour ({'/'.join(COLOR_FORMATS)}) stream; it offers "
                           f"{', '.join(have)}")
    rank = {f: i for i, f in enumerate(COLOR_FORMATS)}
    pref = PROFILES.get(product_line)
    if pref:
        d = [o for o in depth if (o.width, o.height, o.fps) == pref[0]]
        c = sorted((o for o in color if (o.width, o.height, o.fps) == pref[1]), key=lambda o: rank[o.fmt])
        if d and c:
            return d[0], c[0]
    fps = min({o.fps for o in depth}, key=lambda f: (abs(f - 30), -f))
    d = max((o for o in depth if o.fps == fps), key=lambda o: o.width * o.height)
    c_at = [o for o in color if o.fps == fps] or color
    c = min(c_at, key=lambda o: (rank[o.fmt], abs(o.width * o.height - 1280 * 720), abs(o.fps - fps)))
    return d, c


def l515_on_usb(sysfs_root="/sys/bus/usb/devices") -> bool:
    """Whether an L515 is plugged in, from the USB ids in sysfs (the SDK cannot see one)."""
    root = Path(sysfs_root)
    if not root.is_dir():
        return False
    for dev in root.iterdir():
        try:
            ids = ((dev / "idVendor").read_text().strip().lower(), (dev / "idProduct").read_text().strip().lower())
        except OSError:
            continue
        if ids in L515_USB_IDS:
            return True
    return False


def no_device_message(sdk: str, l515_attached: bool) -> str:
    fix = ("an L515 needs librealsense 2.50.0 or 2.51.1 (with a Python older than 3.11, which those pyrealsense2 "
           "wheels are built for); or record a .bag with that SDK's RealSense Viewer and run `capture bag BAG OUT`. "
           "D400-family cameras work with this SDK.")
    if l515_attached:
        return (f"an Intel RealSense L515 is plugged in but pyrealsense2 {sdk} cannot open it "
                f"(librealsense dropped the L515 in 2.54.1): {fix}")
    return (f"no RealSense camera found (pyrealsense2 {sdk}); check the USB 3 cable and permissions (udev rules). "
            f"If it is an L515: {fix}")


def open_device(settings: RealSenseSettings, record_bag: Path | None = None, ctx=None) -> PipelineSource:
    """Find the camera, choose its profiles, start streaming (and recording every frame to
    ``record_bag`` when given). ToolkitError when there is no usable camera."""
    import pyrealsense2 as rs

    sdk = sdk_version()
    try:
        ctx = ctx or rs.context()
        devices = list(ctx.query_devices())
    except RuntimeError as e:
        raise ToolkitError(f"cannot query RealSense devices ({e}); pyrealsense2 {sdk}") from None
    if settings.serial:
        devices = [d for d in devices if device_info(d)["serial"] == settings.serial]
    if not devices:
        if settings.serial:
            raise ToolkitError(f"no RealSense camera with serial {settings.serial} (pyrealsense2 {sdk})")
        raise ToolkitError(no_device_message(sdk, l515_on_usb()))
    dev = devices[0]
    info = device_info(dev)
    what = f"{info['name']} (serial {info['serial']})"
    d, c = choose_profiles(info["product_line"], offered_streams(dev), what)
    cfg = rs.config()
    cfg.enable_device(info["serial"])
    cfg.enable_stream(rs.stream.depth, d.width, d.height, rs.format.z16, d.fps)
    cfg.enable_stream(rs.stream.color, c.width, c.height, getattr(rs.format, c.fmt), c.fps)
    if record_bag is not None:
        record_bag = Path(record_bag)
        if record_bag.suffix != ".bag":
            raise ToolkitError(f"{record_bag}: the recording must end in .bag")
        record_bag.parent.mkdir(parents=True, exist_ok=True)
        cfg.enable_record_to_file(str(record_bag))
    pipeline = rs.pipeline(ctx)
    try:
        profile = pipeline.start(cfg)
    except RuntimeError as e:
        hint = no_device_message(sdk, True) if info["product_line"] == "L500" else "unplug and replug it, then retry"
        raise ToolkitError(f"{what}: could not start depth {d.width}x{d.height} and colour {c.width}x{c.height} "
                           f"at {d.fps} FPS ({e}); {hint}") from None
    try:
        cal = calibration_from_profiles(profile.get_stream(rs.stream.depth).as_video_stream_profile(),
                                        profile.get_stream(rs.stream.color).as_video_stream_profile(),
                                        profile.get_device().first_depth_sensor().get_depth_scale(), info)
    except BaseException:
        pipeline.stop()
        raise
    return PipelineSource(pipeline, cal, what, timeout_s=settings.timeout_s)


def run(out, settings: RealSenseSettings = RealSenseSettings(), overwrite: bool = False, on_frame=None,
        open_source=None, record_bag=None):
    """Capture ``settings.frames`` frames into session ``out``. ``open_source(settings, record_bag)``
    gives the frame source (tests pass a software camera's). ``record_bag``: also record the
    full-rate streams to this .bag. Returns the loop result (kept, stopped_by, error)."""
    src = (open_source or open_device)(settings, record_bag)
    info = {"source": "realsense", "settings": config_dict(settings),
            "record_bag": None if record_bag is None else str(record_bag)}
    return capture_to_session(src, out, info, settings.fps, settings.warmup, settings.frames, overwrite, on_frame)
