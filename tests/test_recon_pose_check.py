"""recon.pose_check: the per-frame verdict and covariance of T_wc, with known truth.

- a degenerate view (a table and one long ridge: nothing holds a slide along the ridge) and a
  well-constrained one (three walls), function level;
- a scan whose frames 20-23 have their depth scaled by 6 % (a wrong depth scale, as a wrong camera
  model gives): their poses are truly wrong, the check flags them and `gt labels` flags their labels;
- an old trajectory.json without the check still loads.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import replace

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from core.formats import Session
from core.formats.gt import load_pose_covariances, tracking_flags
from core.se3 import inv_T, make_T, transform_points
from core.uncertainty import pose_error, readable, within_bound
from recon.config import ReconConfig
from recon.pose_check import (check_target, correction, fit_to_model, fitness_threshold, pose_covariance,
                              prior_covariance, prior_sd, residual_threshold_m, verdict)
from recon.preprocess import TrackingCloud
from recon.refine import refine_frame


def _grid(u_range, v_range, step):
    u, v = np.meshgrid(np.arange(*u_range, step), np.arange(*v_range, step))
    return u.ravel(), v.ravel()


def _look_at(eye, target):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return make_T(np.c_[x, np.cross(z, x), z], eye)


def _pcd(pts, nrm):
    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    p.normals = o3d.utility.Vector3dVector(nrm)
    return p


def _cloud(src_c, cfg):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_c))
    return TrackingCloud(pc, pc, None, 0.0, cfg.normal_radius_m, cfg.track_voxel_m)


def _ridge_scene():
    """World points with normals: the table z = 0 and a ridge 3 cm wide, 3 cm high along x (its top
    and both sides, no ends), x in [-0.5, 0.5] m: nothing in it has a normal along x."""
    u, v = _grid((-0.5, 0.5), (-0.3, 0.3), 0.004)
    table = np.c_[u, v, np.zeros_like(u)]
    table = table[np.abs(table[:, 1]) > 0.015]
    u, v = _grid((-0.5, 0.5), (0.0, 0.03), 0.002)
    top = np.c_[u, v - 0.015, np.full_like(u, 0.03)]
    side_a = np.c_[u, np.full_like(u, -0.015), v]
    side_b = np.c_[u, np.full_like(u, 0.015), v]
    pts = np.vstack([table, top, side_a, side_b])
    nrm = np.vstack([np.tile([0, 0, 1.0], (len(table), 1)), np.tile([0, 0, 1.0], (len(top), 1)),
                     np.tile([0, -1.0, 0], (len(side_a), 1)), np.tile([0, 1.0, 0], (len(side_b), 1))])
    return pts, nrm


def _walls_scene():
    """Three walls of a corner (floor z = 0, walls x = 0 and y = 0, 40 cm), normals inwards."""
    u, v = _grid((0.0, 0.4), (0.0, 0.4), 0.003)
    floor, wall_x, wall_y = np.c_[u, v, 0 * u], np.c_[0 * u, u, v], np.c_[u, 0 * u, v]
    pts = np.vstack([floor, wall_x, wall_y])
    nrm = np.vstack([np.tile(n, (len(u), 1)) for n in ([0, 0, 1.0], [1.0, 0, 0], [0, 1.0, 0])])
    return pts, nrm


def _seen(pts, nrm, T_wc, rng, noise_m, keep=None):
    """What the camera at T_wc sees of the scene (points facing it, every 3rd), in its frame, noisy."""
    sel = ((T_wc[:3, 3] - pts) * nrm).sum(1) > 0
    if keep is not None:
        sel &= keep(pts)
    p = pts[sel][::3]
    return transform_points(inv_T(T_wc), p) + rng.normal(0, noise_m, p.shape)


def test_a_slide_along_a_ridge_is_the_worst_direction_and_within_the_bound():
    """A frame that sees the table and a ridge along x: the refinement cannot move it along x (the
    view leaves that slide free), so its error there is what it had before, and the covariance says
    so: the worst translation direction is x, its sd is the prior's, every other direction is far
    tighter, and the true error (a slide of 4 mm, below the prior's 5 mm) lies within the 95 % bound."""
    rng = np.random.default_rng(0)
    cfg = ReconConfig()
    pts, nrm = _ridge_scene()
    T_true = _look_at(np.array([0.05, -0.35, 0.45]), [0.0, 0.0, 0.0])
    src_c = _seen(pts, nrm, T_true, rng, 0.0005, keep=lambda p: np.abs(p[:, 0]) < 0.25)  # no ridge end in view
    T_est = make_T(None, [0.004, 0.0, 0.0]) @ T_true  # slid 4 mm along the ridge
    T_ref, fitness, ok = refine_frame(_cloud(src_c, cfg), _pcd(pts, nrm), T_est, cfg)
    assert ok and fitness > 0.95
    assert abs(T_ref[0, 3] - T_est[0, 3]) < 0.0005  # the refinement leaves the slide where it was

    sd_m, sd_rad = 0.005, np.radians(0.5)  # the prior's RMS errors (per axis: / sqrt(3))
    fit = fit_to_model(src_c, T_ref, check_target(pts, nrm), cfg.refine_max_dist_m, cfg.tukey_k_m)
    assert fit.fitness > 0.95 and fit.residual_m < 0.0006  # it fits: nothing to flag
    S = pose_covariance(fit, T_ref[:3, 3], prior_covariance(sd_m, sd_rad))
    lam, vec = np.linalg.eigh(S[3:, 3:])
    assert abs(vec[0, -1]) > 0.99  # worst translation direction: along the ridge
    # as free as the prior says, never freer (1e-9: an exact equality, computed in floating point)
    assert 0.9 < np.sqrt(lam[-1]) / (sd_m / np.sqrt(3)) <= 1.0 + 1e-9
    assert np.sqrt(lam[-2]) < 0.05 * np.sqrt(lam[-1])  # every other direction held by the model
    e = pose_error(T_ref, T_true)
    assert 0.0035 < np.linalg.norm(e[3:]) < 0.0045
    assert all(within_bound(e, S, 0.95))
    r = readable(S)
    assert abs(r["trans_worst_dir"][0]) > 0.99 and r["trans_bound95_mm"] > 4.0


def test_three_walls_give_a_small_bound_that_holds_the_true_error():
    """A corner (three walls) fixes all six directions: the covariance is a fraction of a millimetre,
    and over 20 noisy views (1 mm noise), refined from 2 mm / 0.3 deg off, the true error lies inside
    the 95 % bound (each of the rotation and translation blocks) in at least 16: the covariance is
    calibrated where its model holds (independent noise, an exact model)."""
    rng = np.random.default_rng(1)
    cfg = ReconConfig()
    pts, nrm = _walls_scene()
    target, tgt = _pcd(pts, nrm), check_target(pts, nrm)
    prior = prior_covariance(0.005, np.radians(0.5))
    inside, bounds = [], []
    for _ in range(20):
        T_true = _look_at(np.array([0.55, 0.6, 0.5]) + rng.normal(0, 0.02, 3), [0.1, 0.1, 0.1])
        src_c = _seen(pts, nrm, T_true, rng, 0.001)
        off = make_T(Rotation.from_rotvec(rng.normal(0, np.radians(0.3) / np.sqrt(3), 3)).as_matrix(),
                     rng.normal(0, 0.002 / np.sqrt(3), 3))
        T_ref, _, ok = refine_frame(_cloud(src_c, cfg), target, off @ T_true, cfg)
        assert ok
        fit = fit_to_model(src_c, T_ref, tgt, cfg.refine_max_dist_m, cfg.tukey_k_m)
        S = pose_covariance(fit, T_ref[:3, 3], prior)
        inside.append(within_bound(pose_error(T_ref, T_true), S, 0.95))
        bounds.append(readable(S)["trans_bound95_mm"])
    assert max(bounds) < 0.5  # thousands of points, 1 mm noise: well under a millimetre
    inside = np.array(inside)
    assert inside[:, 0].sum() >= 16 and inside[:, 1].sum() >= 16, inside.sum(0)


def test_prior_threshold_and_verdict_rules():
    """The prior is the RMS of the corrections (with floors); the residual limit is median + k MAD
    (with a floor), the fitness limit median - k MAD (capped, with a floor); each rule gives its reason."""
    cfg = ReconConfig()
    R = Rotation.from_rotvec([0, 0, np.radians(0.4)]).as_matrix()
    assert np.allclose(correction(np.eye(4), make_T(R, [0.003, 0.004, 0.0])), (0.005, np.radians(0.4)))
    sd_m, sd_rad = prior_sd([(0.003, 0.001), (0.004, 0.002)], cfg)
    assert np.isclose(sd_m, np.sqrt((0.003 ** 2 + 0.004 ** 2) / 2)) and np.isclose(sd_rad, np.sqrt(2.5e-6))
    assert prior_sd([], cfg) == (cfg.pose_check_prior_floor_m, np.radians(cfg.pose_check_prior_floor_deg))
    P = prior_covariance(0.006, 0.01)
    assert np.isclose(readable(P)["trans_sd_mm"], 6.0) and np.isclose(np.trace(P[:3, :3]), 1e-4)
    res = [0.0010, 0.0011, 0.0012, 0.0011, 0.0010, 0.0030]  # one outlier does not move the limit
    med, sd = 0.0011, 1.4826 * 0.0001
    assert np.isclose(residual_threshold_m(res, cfg),
                      max(med + cfg.pose_check_mad_k * sd, cfg.pose_check_residual_floor_m))
    assert residual_threshold_m([0.0005] * 5, cfg) == cfg.pose_check_residual_floor_m
    # fitness: the session's median - k sd, capped at min_fitness, at least the floor
    assert fitness_threshold([0.95, 0.96, 0.97, 0.96, 0.95, 0.40], cfg) == cfg.pose_check_min_fitness
    real = [0.77, 0.78, 0.80, 0.81, 0.80, 0.79, 0.82, 0.78]  # a scan whose model holds less of each frame
    m = np.median(real)
    lim = m - cfg.pose_check_mad_k * 1.4826 * np.median(np.abs(np.array(real) - m))
    assert cfg.pose_check_fitness_floor < lim < cfg.pose_check_min_fitness and np.isclose(fitness_threshold(real, cfg), lim)
    assert fitness_threshold([0.3, 0.9, 0.2, 0.95], cfg) == cfg.pose_check_fitness_floor
    fit = fit_to_model(*_fit_inputs())
    assert verdict(fit, 0.01, 0.8, False, None) == ("ok", [])
    v, why = verdict(fit, 1e-6, 0.8, True, "against keyframe 2 (frame 8) after ...")
    assert v == "flagged" and len(why) == 3 and "residual" in why[0] and "rejected" in why[1] and "re-localised" in why[2]
    assert "fitness 0.50 < 0.80" in verdict(replace(fit, fitness=0.5), 0.01, 0.8, False, None)[1][0]
    assert verdict(None, 0.01, 0.8, False, None)[0] == "flagged"


def _fit_inputs():
    rng = np.random.default_rng(2)
    pts, nrm = _walls_scene()
    T = _look_at(np.array([0.55, 0.6, 0.5]), [0.1, 0.1, 0.1])
    return _seen(pts, nrm, T, rng, 0.0005), T, check_target(pts, nrm), 0.01, 0.02


# ---- a scan with a wrong depth scale in four frames -------------------------------------------
FRAMES = 60
BAD = (20, 21, 22, 23)
DEPTH_FACTOR = 1.06


@pytest.fixture(scope="module")
def corrupted(tmp_path_factory):
    """A quarter-resolution drawer-cabinet orbit (seed 1, 60 frames) whose frames 20-23 read depth
    6 % too far, through recon and the labels (`run`: recon, gt object, gt part, gt labels)."""
    from pipeline import run as pipeline
    from synth import SynthConfig
    from synth import run as synth_run

    root = tmp_path_factory.mktemp("pose_check") / "cab"
    s = synth_run(root, "drawer_cabinet", FRAMES, seed=1, cfg=SynthConfig(resolution_scale=0.25))
    for i in BAD:
        p = root / s.frames[i]["depth"]
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), np.where(raw > 0, np.clip(np.round(raw * DEPTH_FACTOR), 0, 65535), 0).astype(np.uint16))
    pipeline.run(root, root / "reference" / "object.ply", pipeline.parts_from_annotation(root), skip_eval=True)
    return root


def _true_errors(root):
    from recon.evaluate import ate

    s = Session.load(root)
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    poses = [None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]]
    gt = s.gt_T_wc()
    _, T_gw, _ = ate(poses, gt)  # recon-check's alignment
    return traj, {i: pose_error(T_gw @ T, gt[i]) for i, T in enumerate(poses) if T is not None}


def test_wrong_depth_scale_frames_are_flagged(corrupted):
    traj, err = _true_errors(corrupted)
    summary = traj["summary"]["pose_check"]
    assert {"flagged_frames", "residual_threshold_mm", "min_fitness", "prior_sd_mm", "prior_sd_deg"} <= set(summary)
    flagged = set(summary["flagged_frames"])
    for i, f in enumerate(traj["frames"]):
        pc = f["pose_check"]
        assert set(pc) >= {"verdict", "reasons", "model_fitness", "model_residual_mm", "T_wc_cov", "rot_sd_deg", "trans_sd_mm"}
        assert np.array(pc["T_wc_cov"]).shape == (6, 6) and (pc["verdict"] == "flagged") == (i in flagged)
    bad_err_mm = [1000 * np.linalg.norm(err[i][3:]) for i in BAD if i in err]
    clean_err_mm = [1000 * np.linalg.norm(e[3:]) for i, e in err.items() if i not in BAD]
    # the corrupted frames' poses are truly wrong (measured 30 mm, the camera 6 % too far from what
    # it sees; the clean frames' median 5 mm, max 8 mm) and all flagged; at most 2 of the 56 clean
    # frames flagged (measured: none)
    assert min(bad_err_mm) > 20 and min(bad_err_mm) > 3 * np.median(clean_err_mm), (bad_err_mm, np.median(clean_err_mm))
    assert all(i in flagged for i in BAD if i in err), (sorted(flagged), BAD)
    assert len(flagged - set(BAD)) <= 2, sorted(flagged)


def test_gt_labels_flags_the_pose_check_s_frames(corrupted):
    traj = json.loads((corrupted / "recon" / "trajectory.json").read_text())
    flagged = set(traj["summary"]["pose_check"]["flagged_frames"])
    per_frame, poor = tracking_flags(Session.load(corrupted))
    assert flagged <= set(per_frame) and all("pose check flagged" in per_frame[i] for i in flagged)
    labels = list((corrupted / "gt" / "labels").glob("*.json"))
    checked = 0
    for f in labels:
        for fr in json.loads(f.read_text())["frames"]:
            if fr["index"] in flagged and fr["tracked"]:
                assert fr["flagged"] and any("pose check flagged" in r for r in fr["reasons"]), fr
                checked += 1
    assert checked >= len(BAD) * len(labels) > 0  # every part's label in every flagged frame
    S = load_pose_covariances(Session.load(corrupted))
    assert set(S) == set(range(FRAMES)) and all(v is None or v.shape == (6, 6) for v in S.values())


def test_the_check_repeats_exactly(corrupted, tmp_path):
    """A second recon of a copy, through the CLI in its own process, gives the same verdicts and
    covariances, bit for bit (recon stays repeatable: the check's tree queries run on one thread,
    core/repeatable.py), and warns naming the flagged frames."""
    from conftest import run_cli

    copy = tmp_path / "copy"
    shutil.copytree(corrupted, copy, ignore=shutil.ignore_patterns("recon", "gt", ".stamp-*"))
    res = run_cli("recon", copy)
    assert res.returncode == 0, res.stderr
    a, b = (json.loads((r / "recon" / "trajectory.json").read_text()) for r in (corrupted, copy))
    assert [f["pose_check"] for f in a["frames"]] == [f["pose_check"] for f in b["frames"]]
    assert a["summary"]["pose_check"] == b["summary"]["pose_check"]
    flagged = a["summary"]["pose_check"]["flagged_frames"]
    assert f"the pose check flagged {len(flagged)} frames ({', '.join(map(str, flagged))})" in res.stderr, res.stderr


def test_an_old_trajectory_without_the_check_still_loads(tmp_path):
    """A trajectory.json written before the pose check (no pose_check, no summary): no flags, no
    covariances, no error; a damaged covariance is an error naming the field."""
    from gt_fixture import make_session

    make_session(tmp_path, frames=4)
    s = Session.load(tmp_path)
    assert tracking_flags(s) == ({}, [])
    assert load_pose_covariances(s) == {0: None, 1: None, 2: None, 3: None}
    path = tmp_path / "recon" / "trajectory.json"
    d = json.loads(path.read_text())
    d["frames"][1]["pose_check"] = None  # an untracked frame's record
    d["frames"][2]["pose_check"] = {"verdict": "flagged", "reasons": ["model fitness 0.40 < ..."],
                                    "T_wc_cov": (np.eye(6) * 1e-6).tolist()}
    path.write_text(json.dumps(d))
    per_frame, _ = tracking_flags(s)
    assert list(per_frame) == [2] and "model fitness 0.40" in per_frame[2]
    S = load_pose_covariances(s)
    assert S[1] is None and np.allclose(S[2], np.eye(6) * 1e-6)
    d["frames"][2]["pose_check"]["T_wc_cov"] = [[1.0, 2.0]]
    path.write_text(json.dumps(d))
    from core.errors import SessionError

    with pytest.raises(SessionError, match=r"frames\[2\].pose_check.T_wc_cov"):
        load_pose_covariances(s)
