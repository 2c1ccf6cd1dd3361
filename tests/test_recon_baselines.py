"""benchmarks/recon_baselines.py: each baseline adapter returns one T_wc per frame with world = the
first camera (checked against the truth of a tiny synthetic arc), run_baselines' fields, the
settings derived from the data. kiss_icp is imported at the top on purpose: without it this module
fails (it does not skip)."""
import numpy as np
import pytest

import kiss_icp  # noqa: F401  (a missing KISS-ICP must fail these tests, not skip them)
from benchmarks import recon_baselines as rb
from core.formats import Session
from core.se3 import inv_T, is_rigid, rotation_angle_rad
from synth import SynthConfig
from synth import run as synth_run

FRAMES = 24
# quarter resolution (256x192 depth, renders in a few seconds); a fifth of an orbit in 24 frames: 3
# degrees and ~5 cm per frame, the benchmark's step (120 frames per orbit); seed 11 is no benchmark's
ARC = SynthConfig(resolution_scale=0.25, orbits=0.2)


@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines") / "box"
    synth_run(root, "storage_box", FRAMES, seed=11, cfg=ARC)
    return root


@pytest.fixture(scope="module")
def results(arc):
    return rb.run_baselines(arc)


def test_kiss_icp_version():
    assert kiss_icp.__version__ == "1.3.0"  # the version requirements.txt pins and the settings were tuned on


# ATE limits per method on this arc. Measured (2-core AMD EPYC): RGB-D odometry 1.5 mm, chained ICP
# 9.0 mm, KISS-ICP 38.9 mm (it under-estimates the motion on table-top depth: docs/recon_baselines.md).
# About 2.5-4x that: room for other CPUs' floating point, and still far below what a lost baseline
# gives (hundreds of millimetres); a wrong convention is caught by the unaligned check below.
ATE_LIMIT_M = {"rgbd_odometry": 0.006, "icp_chained": 0.025, "kiss_icp": 0.10}


@pytest.mark.parametrize("method", rb.METHODS)
def test_poses_are_T_wc_in_the_first_camera(arc, results, method):
    r = results[method]
    s = Session.load(arc)
    gt = s.gt_T_wc()
    gt_c0 = np.array([inv_T(gt[0]) @ T for T in gt])  # the truth with world = first camera
    poses = r["poses"]
    assert len(poses) == FRAMES and r["frames"] == FRAMES and r["posed"] == FRAMES and r["failures"] == 0
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)
    assert all(is_rigid(np.asarray(T)) for T in poses)
    # Same world as the truth moved to the first camera, no alignment: positions and orientations
    # agree. The last frame is ~0.97 m and ~70 deg from the first; measured errors there: 7 / 33 / 153 mm
    # and 0.4 / 0.6 / 2.1 deg (RGB-D odometry / ICP / KISS-ICP), while reading the poses as T_cw
    # puts the camera ~1.5 m off, and another world frame would be off by about the arc itself.
    span = np.linalg.norm(gt_c0[-1][:3, 3])
    assert span > 0.5
    for k in (FRAMES // 2, FRAMES - 1):
        assert np.linalg.norm(poses[k][:3, 3] - gt_c0[k][:3, 3]) < 0.25 * span, (method, k)
        assert np.degrees(rotation_angle_rad((inv_T(gt_c0[k]) @ poses[k])[:3, :3])) < 7.0, (method, k)
    assert r["ate_m"] < ATE_LIMIT_M[method], f"{method}: ATE {r['ate_m'] * 1000:.1f} mm"
    assert r["ms_per_frame"] > 0


def test_settings_come_from_the_data(arc, results):
    s = Session.load(arc)
    st = rb.depth_stats(s)
    assert st["fps"] == pytest.approx(ARC.fps)
    z50 = rb._pct(st, "z_pct", 50)
    got = results["rgbd_odometry"]["settings"]
    assert got["depth_max_m"] == pytest.approx(rb._cap(st, "z_pct", rb.RgbdOdometrySettings().depth_max_percentile,
                                                      rb.RgbdOdometrySettings().depth_max_median_x))
    assert got["depth_scale"] == pytest.approx(1 / s.depth_scale_m)
    assert results["icp_chained"]["settings"]["voxel_m"] == pytest.approx(rb.IcpChainedSettings().voxel_frac * z50)
    k = results["kiss_icp"]["settings"]
    assert k["deskew"] is False and 0 < k["max_range_m"] < 10  # a depth camera's range, not a lidar's 100 m
    for r in results.values():
        assert r["ate_m"] is not None


def test_run_baselines_rejects_unknown_methods(arc):
    with pytest.raises(ValueError, match="unknown baseline"):
        rb.run_baselines(arc, which=("orb_slam",))


def test_similarity_scale_of_a_shrunk_trajectory():
    """The in-situ tuning's scale figure (benchmarks/recon_tuning.py): a trajectory 3 % short, rotated
    and moved, has scale 0.97 relative to the truth (exact up to float rounding)."""
    from scipy.spatial.transform import Rotation

    from benchmarks.recon_tuning import similarity_scale

    true = np.random.default_rng(0).normal(size=(50, 3))
    tracked = 0.97 * true @ Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix().T + [1.0, 2.0, 3.0]
    assert similarity_scale(true, tracked) == pytest.approx(0.97, abs=1e-9)
