"""recon-check: ATE / RPE against figures computed by hand, the TUM files read back by an independent
reader (numpy.loadtxt + scipy's Rotation), and the command on a small hand-written session.

Truth poses are T_gc (truth world g), estimates T_wc (recon world w); every test builds both itself."""
import hashlib
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

import cli
from conftest import run_cli
from core.camera import PinholeCamera
from core.formats import SessionWriter, new_session_data
from core.io import write_json_atomic
from core.se3 import inv_T, look_at_T_wc, make_T
from recon.check import (absolute_trajectory_error, choose_stamps, error_stats, frame_pairs, match_frames,
                         relative_pose_error, tum_line, tum_text)

runner = CliRunner()

# Float64 round-off: composing a few 4x4 products and one 3x3 SVD on values of about a metre leaves
# errors near 1e-15 m; 1e-9 m (a nanometre) is far above that and far below any tracking error (mm).
EXACT_M = 1e-9
EXACT_RAD = 1e-9  # the same reasoning for angles (radians)


def orbit(n: int, radius_m: float = 0.5, height_m: float = 0.4, turns: float = 1.0) -> np.ndarray:
    """(n, 4, 4) T_gc: cameras equally spaced on a horizontal circle of ``radius_m`` about the z axis
    at ``height_m``, looking at the origin (the positions' centroid is (0, 0, height_m) for whole turns)."""
    a = np.linspace(0.0, 2 * np.pi * turns, n, endpoint=False)
    return np.array([look_at_T_wc([radius_m * np.cos(t), radius_m * np.sin(t), height_m], [0.0, 0.0, 0.0])
                     for t in a])


def random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return np.array([make_T(R[i], rng.normal(0.0, 0.5, 3)) for i in range(n)])


ARBITRARY_T = make_T(Rotation.from_rotvec([0.3, -1.1, 2.0]).as_matrix(), [1.5, -0.7, 0.25])  # some T_wg


def rpe_all(T_est, T_true, delta=1):
    pairs, skipped = frame_pairs(np.ones(len(T_true), bool), delta)
    assert skipped == 0
    return relative_pose_error(T_est, T_true, pairs)


# ---- (1) a rigidly moved copy of the truth ---------------------------------------------------
def test_truth_moved_rigidly_has_zero_ate_and_rpe():
    T_true = random_poses(15, seed=4)
    T_est = ARBITRARY_T @ T_true  # the same trajectory in another world: p_w = T_wg p_g
    T_gw, err_m = absolute_trajectory_error(T_est, T_true)
    assert err_m.shape == (15,) and err_m.max() < EXACT_M
    assert np.allclose(T_gw, inv_T(ARBITRARY_T), atol=EXACT_M)  # the alignment found is the one applied
    t_m, r_rad = rpe_all(T_est, T_true)
    assert t_m.shape == r_rad.shape == (14,)
    assert t_m.max() < EXACT_M and r_rad.max() < EXACT_RAD
    t_m, r_rad = rpe_all(T_est, T_true, delta=3)
    assert t_m.shape == (12,) and t_m.max() < EXACT_M and r_rad.max() < EXACT_RAD


# ---- (2) one frame's position offset by d ------------------------------------------------------
def test_one_frame_offset_gives_the_hand_computed_figures():
    n, k, d_m = 20, 7, 0.005
    T_true = orbit(n)
    T_off = T_true.copy()
    radial = T_true[k, :3, 3] - T_true[:, :3, 3].mean(0)  # from the centroid, in the orbit's plane
    T_off[k, :3, 3] += d_m * radial / np.linalg.norm(radial)
    T_est = ARBITRARY_T @ T_off  # and in another world: no figure may change
    # By hand: the offset is radial from the centroid, so the cross-covariance of the positions stays
    # symmetric positive semi-definite and the best rotation is the identity; the best translation
    # moves every estimate by -offset / n. Frame k is then d (n-1)/n off, every other frame d/n.
    _, err_m = absolute_trajectory_error(T_est, T_true)
    s = error_stats(err_m)
    # tolerances: float round-off as in EXACT_M (the figures are exact up to it)
    assert s["n"] == n
    assert s["rmse"] == pytest.approx(d_m * np.sqrt(n - 1) / n, abs=EXACT_M)
    assert s["mean"] == pytest.approx(2 * d_m * (n - 1) / n ** 2, abs=EXACT_M)
    assert s["median"] == pytest.approx(d_m / n, abs=EXACT_M)
    assert s["max"] == pytest.approx(d_m * (n - 1) / n, abs=EXACT_M)
    assert int(np.argmax(err_m)) == k
    # RPE, delta 1: the jump is seen twice (into frame k and out of it), each time the whole d;
    # the other n - 3 pairs see nothing, and no rotation changed.
    t_m, r_rad = rpe_all(T_est, T_true)
    st = error_stats(t_m)
    assert st["n"] == n - 1
    assert np.flatnonzero(t_m > EXACT_M).tolist() == [k - 1, k]
    assert t_m[[k - 1, k]] == pytest.approx([d_m, d_m], abs=EXACT_M)
    assert st["rmse"] == pytest.approx(d_m * np.sqrt(2 / (n - 1)), abs=EXACT_M)
    assert st["mean"] == pytest.approx(2 * d_m / (n - 1), abs=EXACT_M)
    assert st["median"] == pytest.approx(0.0, abs=EXACT_M)
    assert st["max"] == pytest.approx(d_m, abs=EXACT_M)
    assert r_rad.max() < EXACT_RAD


# ---- (3) a yaw drift per frame ---------------------------------------------------------------
def test_yaw_drift_per_frame_is_the_rpe_rotation():
    n, eps_rad, r_m = 25, np.radians(0.5), 0.5
    T_true = orbit(n, radius_m=r_m, height_m=0.3)
    # estimate i is the truth turned by i * eps about the world's vertical axis (z): a heading drift
    T_est = np.array([make_T(Rotation.from_rotvec([0, 0, i * eps_rad]).as_matrix()) @ T for i, T in enumerate(T_true)])
    t_m, r_rad = rpe_all(T_est, T_true)
    # By hand: E = inv(Q_j) Rz(eps) Q_j for every pair: a rotation by exactly eps (a conjugate keeps
    # the angle), with translation (Rz(eps) - I) t_j of length 2 r sin(eps / 2) (t_j at radius r from z).
    assert r_rad == pytest.approx(np.full(n - 1, eps_rad), abs=EXACT_RAD)
    assert t_m == pytest.approx(np.full(n - 1, 2 * r_m * np.sin(eps_rad / 2)), abs=EXACT_M)
    s = error_stats(np.degrees(r_rad))
    for key in ("rmse", "mean", "median", "max"):
        assert s[key] == pytest.approx(0.5, abs=1e-7)  # degrees; EXACT_RAD in degrees is 6e-8
    # over delta 2 the drift adds up: 2 eps
    _, r2 = rpe_all(T_est, T_true, delta=2)
    assert r2 == pytest.approx(np.full(n - 2, 2 * eps_rad), abs=EXACT_RAD)


# ---- lost frames, stamps ----------------------------------------------------------------------
def test_lost_frames_are_counted_and_pairs_never_bridge_them():
    traj = {0: np.eye(4), 1: np.eye(4), 2: None, 3: np.eye(4), 4: np.eye(4), 5: np.eye(4), 99: np.eye(4)}
    m = match_frames([0, 1, 2, 3, 4, 5, 6], traj)
    assert m["has_pose"].tolist() == [True, True, False, True, True, True, False]
    assert m["dropped"] == [2] and m["missing"] == [6] and m["unknown"] == [99]
    pairs, skipped = frame_pairs(m["has_pose"], 1)
    assert pairs.tolist() == [[0, 1], [3, 4], [4, 5]] and skipped == 3  # (1,2) (2,3) (5,6)
    pairs, skipped = frame_pairs(m["has_pose"], 2)
    assert pairs.tolist() == [[1, 3], [3, 5]] and skipped == 3  # (0,2) (2,4) (4,6)
    assert error_stats([])["n"] == 0 and error_stats([])["rmse"] is None


def test_stamps_fall_back_to_the_frame_index():
    f = [{"index": i, "stamp_s": 10.0 + 0.5 * i} for i in range(4)]
    t, source, note = choose_stamps(f)
    assert source == "stamp_s" and note is None and t.tolist() == [10.0, 10.5, 11.0, 11.5]
    t, source, note = choose_stamps([f[0], {"index": 1}, f[2], f[3]])
    assert source == "frame index" and "1 of 4 frames have no stamp_s" in note and t.tolist() == [0, 1, 2, 3]
    t, source, note = choose_stamps([f[0], f[2], f[1], f[3]])  # out of capture order
    assert source == "frame index" and "does not increase" in note


# ---- (4) TUM files read back ---------------------------------------------------------------------
def read_tum(path_or_text):
    """An independent TUM reader: numpy.loadtxt (skips '#' lines) and scipy's quaternion (x, y, z, w)."""
    a = np.atleast_2d(np.loadtxt(path_or_text))
    assert a.shape[1] == 8
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T, a[:, 4:8]


def assert_same_poses(T_a, T_b):
    assert np.abs(T_a[:, :3, 3] - T_b[:, :3, 3]).max() < 1e-9  # 9 decimals: rounding <= 5e-10 m
    ang = Rotation.from_matrix(np.swapaxes(T_a[:, :3, :3], 1, 2) @ T_b[:, :3, :3]).magnitude()
    assert ang.max() < 1e-8  # 4 components rounded at 5e-10 each: well under 1e-8 rad


def test_tum_files_round_trip(tmp_path):
    T = np.concatenate([random_poses(30, seed=9), orbit(5)])
    stamps = 1305031102.175304 + 0.033 * np.arange(len(T))  # TUM-like absolute stamps
    path = tmp_path / "t.tum"
    path.write_text(tum_text(stamps, T, "a header\nof two lines"))
    assert path.read_text().startswith("# a header\n# of two lines\n# timestamp tx ty tz qx qy qz qw\n")
    t, T_back, q_xyzw = read_tum(path)
    assert np.abs(t - stamps).max() < 1e-6  # 6 decimals: rounding <= 5e-7 s (float64 holds ~2e-7 s at 1.3e9 s)
    assert_same_poses(T_back, T)
    assert (q_xyzw[:, 3] >= 0).all()
    # TUM holds T_wc: the camera's position in the world, and its orientation (its optical axis, z)
    eye, target = np.array([0.3, -0.2, 0.5]), np.array([0.0, 0.1, 0.0])
    _, T1, _ = read_tum(tum_line(2.0, look_at_T_wc(eye, target)).splitlines())
    assert np.allclose(T1[0, :3, 3], eye, atol=1e-9)  # printing rounding, as above
    view = (target - eye) / np.linalg.norm(target - eye)
    assert np.allclose(T1[0, :3, :3] @ [0, 0, 1], view, atol=1e-8)  # quaternion rounding, as above


# ---- (5) the command -----------------------------------------------------------------------------
N_FRAMES = 12


def make_session(root, ground_truth: bool = True):
    """A 12-frame session with 8x6 images (nothing reads them), stamps 0.25 s apart, truth on an orbit."""
    cam = PinholeCamera(8, 6, 10.0, 10.0, 4.0, 3.0)
    w = SessionWriter(root, new_session_data(cam, 0.001, cam))
    for i in range(N_FRAMES):
        w.add_frame(np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.uint16), 0.25 * i)
    T_true = orbit(N_FRAMES, turns=0.5) @ make_T(Rotation.from_rotvec([0.05, 0, 0]).as_matrix())
    if ground_truth:
        w.set_ground_truth({"T_wc": [T.tolist() for T in T_true], "objects": []})
    return T_true


def write_trajectory(root, T_wc: dict):
    write_json_atomic(root / "recon" / "trajectory.json",
                      {"frames": [{"index": i, "T_wc": None if T is None else T.tolist(), "used_for_fusion": T is not None,
                                   "fitness": 1.0, "inlier_rmse_m": 0.0} for i, T in T_wc.items()], "config": {}})


def tree_digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_cli_check_on_a_small_session(tmp_path):
    root = tmp_path / "s"
    T_true = make_session(root)
    # recon's world is the first camera's; frame 5 lost, frame 11 not listed; frame 8 off by 3 mm
    T_est = {i: inv_T(T_true[0]) @ T_true[i] for i in range(N_FRAMES - 1)}
    T_est[8] = T_est[8] @ make_T(t=[0.003, 0, 0])
    T_est[5] = None
    write_trajectory(root, T_est)
    res = runner.invoke(cli.app, ["recon-check", str(root)])
    assert res.exit_code == 0, res.output
    assert "compared 10 of 12 frames (1 dropped by recon, 1 missing from trajectory.json)" in res.output
    assert "8 pairs, 3 skipped over lost frames" in res.output and "TUM time stamps: session.json" in res.output
    out = root / "recon" / "check"
    c = json.loads((out / "check.json").read_text())
    assert c["frames"] == {"session": 12, "compared": 10, "dropped": [5], "missing": [11]}
    assert c["settings"]["delta_frames"] == 1 and c["settings"]["stamps"] == "stamp_s"
    assert [f["status"] for f in c["per_frame"]].count("compared") == 10
    assert c["per_frame"][5] == {"index": 5, "stamp_s": 1.25, "status": "dropped", "ate_mm": None}
    # the 3 mm jump of frame 8 is seen by its two pairs, (7, 8) and (8, 9), whole (a camera-frame offset)
    jumps = {(p["from"], p["to"]): p["translation_mm"] for p in c["per_pair"] if p["translation_mm"] > 1e-6}
    assert jumps == pytest.approx({(7, 8): 3.0, (8, 9): 3.0}, abs=1e-6)  # 1e-6 mm: float round-off, as EXACT_M
    assert 0 < c["ate"]["rmse_mm"] < 3.0 and c["rpe"]["rotation"]["max_deg"] < 1e-6  # no rotation was changed
    # the TUM files: the truth whole, the estimate without the lost frames, same stamps per frame
    t, T_back, _ = read_tum(out / "groundtruth.tum")
    assert np.allclose(t, 0.25 * np.arange(N_FRAMES), atol=1e-6)  # stamps printed at 6 decimals
    assert_same_poses(T_back, T_true)
    t, T_back, _ = read_tum(out / "estimate.tum")
    kept = [i for i in range(N_FRAMES) if T_est.get(i) is not None]
    assert np.allclose(t, 0.25 * np.array(kept), atol=1e-6)  # as above
    assert_same_poses(T_back, np.array([T_est[i] for i in kept]))
    # the alignment in check.json takes the estimate back into the truth's world (to the 3 mm offset)
    T_gw = np.array(c["T_gw"])
    assert np.abs((T_gw @ T_back[0])[:3, 3] - T_true[0, :3, 3]).max() < 0.003


def test_cli_without_ground_truth_or_recon_is_one_line_and_writes_nothing(tmp_path):
    root = tmp_path / "nogt"
    T_true = make_session(root, ground_truth=False)
    write_trajectory(root, {i: inv_T(T_true[0]) @ T_true[i] for i in range(N_FRAMES)})
    before = tree_digest(root)
    res = run_cli("recon-check", root, timeout=60)
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {root / 'session.json'} [ground_truth.T_wc]: ")
    assert "imported or synthetic ground-truth poses" in lines[0] and "Traceback" not in res.stdout + res.stderr
    assert tree_digest(root) == before and not (root / "recon" / "check").exists()

    root = tmp_path / "norecon"
    make_session(root)
    before = tree_digest(root)
    res = run_cli("recon-check", root, timeout=60)
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {root / 'recon' / 'trajectory.json'}: no reconstruction yet")
    assert "recon" in lines[0].split("(")[-1]  # the fix names the recon command
    assert tree_digest(root) == before


def test_cli_trajectory_of_another_capture_is_refused(tmp_path):
    root = tmp_path / "s"
    T_true = make_session(root)
    write_trajectory(root, {i: T_true[i % N_FRAMES] for i in range(N_FRAMES + 3)})  # indices 12..14 unknown
    res = runner.invoke(cli.app, ["recon-check", str(root)])
    assert res.exit_code == 1
    assert "trajectory.json [frames]: frames 12, 13, 14 are not in" in res.output


def test_a_new_recon_run_removes_the_old_check(tmp_path):
    """recon swaps its outputs in with StagedOutputs(RECON_OUTPUTS): recon/check/ describes the old
    trajectory, so the commit of a new run removes it (the same commit recon makes, without tracking)."""
    from core.io import StagedOutputs
    from recon import RECON_OUTPUTS

    root = tmp_path / "s"
    T_true = make_session(root)
    write_trajectory(root, {i: inv_T(T_true[0]) @ T_true[i] for i in range(N_FRAMES)})
    assert runner.invoke(cli.app, ["recon-check", str(root)]).exit_code == 0
    assert (root / "recon" / "check" / "check.json").is_file()
    with StagedOutputs(root, "recon", list(RECON_OUTPUTS)) as staged:
        staged.staged("recon/trajectory.json").write_text((root / "recon" / "trajectory.json").read_text())
        staged.commit()
    assert (root / "recon" / "trajectory.json").is_file() and not (root / "recon" / "check").exists()


@pytest.mark.slow
def test_recon_then_check_on_a_synthetic_scan(tmp_path):
    """End to end: a quarter-resolution synthetic orbit, recon, then recon-check; its ATE is the one
    recon.evaluate.ate gives on the same poses (tests/test_recon.py's figure)."""
    from core.formats import Session
    from recon.evaluate import ate
    from synth import SynthConfig
    from synth import run as synth_run

    root = tmp_path / "cab"
    synth_run(root, "drawer_cabinet", 20, seed=1, cfg=SynthConfig(resolution_scale=0.25))
    assert runner.invoke(cli.app, ["recon", str(root)]).exit_code == 0
    res = runner.invoke(cli.app, ["recon-check", str(root)])
    assert res.exit_code == 0, res.output
    c = json.loads((root / "recon" / "check" / "check.json").read_text())
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    rmse_m, _, _ = ate([None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]],
                       Session.load(root).gt_T_wc())
    assert c["ate"]["rmse_mm"] == pytest.approx(rmse_m * 1000, abs=1e-9)  # the same computation
    assert c["ate"]["rmse_mm"] < 20  # a tracked scan: millimetres (test_recon.py holds the real bound)
    assert c["settings"]["stamps"] == "stamp_s"


def test_figures_match_evo(tmp_path):
    """evo (evo_ape / evo_rpe's library) on the two TUM files recon-check wrote gives the same ATE
    and RPE as check.json: APE of the translation after an SE(3) alignment (no scale), RPE over
    1-frame steps (translation and rotation angle), each to 1e-6 relative (the TUM files print 9-10
    significant digits; the figures are millimetres). A trajectory without lost frames: evo pairs
    the frames either side of a gap, recon-check skips such pairs (docs/recon.md)."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    root = tmp_path / "s"
    T_true = make_session(root)
    rng = np.random.default_rng(4)
    T_est = {i: make_T(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.004, 3))
             @ ARBITRARY_T @ T_true[i] for i in range(N_FRAMES)}  # another world, mm and sub-degree errors
    write_trajectory(root, T_est)
    assert runner.invoke(cli.app, ["recon-check", str(root)]).exit_code == 0
    out = root / "recon" / "check"
    c = json.loads((out / "check.json").read_text())
    ref = file_interface.read_tum_trajectory_file(str(out / "groundtruth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "estimate.tum"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    rpe = {}
    for what, rel in (("translation", metrics.PoseRelation.translation_part),
                      ("rotation", metrics.PoseRelation.rotation_angle_deg)):
        m = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        rpe[what] = m.get_statistic(metrics.StatisticsType.rmse)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert c["ate"]["rmse_mm"] > 1.0  # errors a scorer must see
    assert c["ate"]["rmse_mm"] == pytest.approx(1000 * ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    assert c["ate"]["max_mm"] == pytest.approx(1000 * ape.get_statistic(metrics.StatisticsType.max), rel=1e-6)
    assert c["rpe"]["translation"]["rmse_mm"] == pytest.approx(1000 * rpe["translation"], rel=1e-6)
    assert c["rpe"]["rotation"]["rmse_deg"] == pytest.approx(rpe["rotation"], rel=1e-6)
