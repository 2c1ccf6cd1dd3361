"""Capture throughput: can the frame loop keep up with the paper's 4 FPS at the L515 profile?

Measures, on this machine, (1) the live frame loop fed by pyrealsense2's software device (the code a
live camera runs: frameset -> arrays -> lossless PNGs -> session.json), (2) `.bag` playback into a
session, both at the L515 profile (depth 1024x768 Z16, colour 1280x720 BGR8), and (3) importing the
50-frame tote sequence. Images are random noise (the worst case for PNG) and, for (1), also the
tote's real images upscaled. Run: .venv/bin/python benchmarks/bench_capture.py [--quick]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


from benchmarks.common import REPO, peak_rss_mb, write_result  # noqa: E402

from capture import bag, realsense  # noqa: E402
from capture.importers import import_tsdf_fusion  # noqa: E402
from capture.rs_software import SoftwareCamera  # noqa: E402
from core.camera import L515_DEPTH, PinholeCamera  # noqa: E402

L515_COLOR = PinholeCamera(1280, 720, 905.5, 906.25, 640.5, 361.0)
TOTE = REPO.parent / "shared" / "data" / "realsense_tote"


def noise_frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8),
             rng.integers(0, 65536, (768, 1024), dtype=np.uint16)) for _ in range(n)]


def tote_frames(n):
    import cv2

    files = sorted(TOTE.glob("frame-*.color.png"))[:n]
    out = []
    for f in files:
        c = cv2.resize(cv2.imread(str(f)), (1280, 720), interpolation=cv2.INTER_NEAREST)
        d = cv2.imread(str(f).replace("color", "depth"), cv2.IMREAD_UNCHANGED)
        d = cv2.resize(d * 4, (1024, 768), interpolation=cv2.INTER_NEAREST)  # mm -> 0.25 mm units
        out.append((c, d))
    return out


def live_loop(frames, tmp: Path, name: str) -> float:
    cam = SoftwareCamera(L515_DEPTH, L515_COLOR, 0.00025)
    stamps = [1000.0 * i / 30 for i in range(len(frames) + 1)]
    frames = frames + frames[:1]  # the syncer's first frameset lacks depth
    settings = realsense.RealSenseSettings(frames=len(frames) - 1, fps=0, warmup=0)
    t = time.perf_counter()
    res = realsense.run(tmp / name, settings, open_source=lambda s, b: cam.source(frames, stamps))
    dt = time.perf_counter() - t
    assert res.kept == len(frames) - 1, res
    return res.kept / dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="6 frames instead of 20 (about 7 s instead of 16 s here)")
    args = ap.parse_args()
    n = 6 if args.quick else 20
    rows, data = [], {"frames": n}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        fps_noise = live_loop(noise_frames(n), tmp, "live_noise")
        fps_tote = live_loop(tote_frames(n), tmp, "live_tote")
        rows += [("live loop, software device, random-noise images", fps_noise),
                 ("live loop, software device, tote images upscaled", fps_tote)]
        frames = noise_frames(n, 1)
        t = time.perf_counter()
        SoftwareCamera(L515_DEPTH, L515_COLOR, 0.00025).record_bag(tmp / "rec.bag", frames)
        rec_s = time.perf_counter() - t
        t = time.perf_counter()
        res = bag.run(tmp / "rec.bag", tmp / "bag", bag.BagSettings(fps=0))
        fps_bag = res.kept / (time.perf_counter() - t)
        assert res.kept >= n, res  # n frames + the lead-in frames that play back
        rows.append((".bag playback into a session, random-noise images", fps_bag))
        bag_mb = (tmp / "rec.bag").stat().st_size / 1e6
        t = time.perf_counter()
        s = import_tsdf_fusion(TOTE, tmp / "tote")
        tote_s = time.perf_counter() - t
        data.update(live_noise_fps=fps_noise, live_tote_fps=fps_tote, bag_fps=fps_bag, bag_record_s=rec_s,
                    bag_mb=bag_mb, tote_import_s=tote_s, tote_frames=len(s), peak_rss_mb=peak_rss_mb())
    table = "\n".join(f"| {what} | {v:.1f} |" for what, v in rows)
    md = f"""
Frames written per second at the L515 profile (depth 1024x768 Z16 + colour 1280x720 BGR8, lossless PNG,
session.json rewritten after every frame), {n} frames each. The paper keeps 4 FPS: a rate above 4 means
live capture keeps up on this machine.

| path | frames/s |
|---|---|
{table}

- Recording {n} frames to a .bag (paced at 30 FPS, as a camera would): {rec_s:.1f} s, {bag_mb:.0f} MB.
- Importing the 50-frame tote sequence (tsdf-fusion layout, 640x480): {tote_s:.1f} s ({len(s) / tote_s:.1f} frames/s).
- Peak memory: {peak_rss_mb():.0f} MB.
"""
    path = write_result("capture", "Capture throughput (RealSense frame loop, .bag, importer)", md, data)
    print(path.read_text())


if __name__ == "__main__":
    main()
