"""Label uncertainty with known truth (docs/uncertainty.md): the links' covariances carried into each
label, a trajectory degraded along one direction, a well-constrained one, flags, and eval's use."""
from __future__ import annotations

import json

import numpy as np
import pytest

import gt_tools
from core import uncertainty as U
from core.io import write_json_atomic
from core.se3 import inv_T, make_T
from gt_fixture import make_session, recon_T_wo
from gt_tools.config import LabelConfig

SLIDE_SD_M = 0.008    # the degraded direction's sd in the trajectory's covariance
SMALL_SD_M = 0.0001   # every other direction's (the pose check's raw sd on well-held views: ~0.1-0.2 mm)
SMALL_SD_RAD = np.radians(0.02)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The gt fixture's cabinet with an exact trajectory; the object registered on it; two parts
    from the annotation (exact T_op)."""
    root = tmp_path_factory.mktemp("unc") / "s"
    truth = make_session(root, frames=12)
    gt_tools.run_object(root, root / "reference" / "object.ply")
    for name, cls in (("handle", "line_fixed_handle"), ("door", "hinge_door")):
        gt_tools.run_part(root, name, cls, gapartnet=root / "reference" / "link_annotation_gapartnet.json",
                          link=f"link_{name}")
    return root, truth


def _cov(sd_dir_m: float, direction_w: np.ndarray) -> np.ndarray:
    S = np.zeros((6, 6))
    S[:3, :3] = np.eye(3) * SMALL_SD_RAD ** 2
    u = direction_w / np.linalg.norm(direction_w)
    S[3:, 3:] = np.eye(3) * SMALL_SD_M ** 2 + (sd_dir_m ** 2 - SMALL_SD_M ** 2) * np.outer(u, u)
    return S


def _write_trajectory(root, truth, slide_w, amplitude_m, sd_dir_m):
    """recon/trajectory.json: the true poses in the recon world, each camera slid by
    amplitude * sin(phase) along ``slide_w`` (recon world), with a covariance whose sd along it is
    ``sd_dir_m``. Returns the true T_wc in the recon world."""
    T0_inv = inv_T(truth["T_wc"][0])
    frames, true = [], []
    for i, T in enumerate(truth["T_wc"]):
        T_true = T0_inv @ T
        d = amplitude_m * np.sin(1.3 * i + 0.4)
        T_est = make_T(t=d * slide_w) @ T_true
        frames.append({"index": i, "T_wc": T_est.tolist(), "used_for_fusion": True, "fitness": 1.0,
                       "inlier_rmse_m": 0.0, "pose_check": {"verdict": "ok", "reasons": [],
                                                            "T_wc_cov": _cov(sd_dir_m, slide_w).tolist()}})
        true.append(T_true)
    write_json_atomic(root / "recon" / "trajectory.json", {"frames": frames, "config": {"source": "test"}})
    return true


def _labels(root):
    return {p.stem: json.loads(p.read_text()) for p in (root / "gt" / "labels").glob("*.json")}


def _true_T_cp(truth, T_wc_true_recon, name, i):
    T_op = next(np.asarray(p[2]) for p in truth["parts"] if p[0] == name)
    return inv_T(T_wc_true_recon[i]) @ recon_T_wo(truth) @ T_op


def test_a_slide_along_the_table_gives_a_large_bound_along_it(session):
    root, truth = session
    R_rw = inv_T(truth["T_wc"][0])[:3, :3]  # true world -> recon world
    slide_w = R_rw @ np.array([1.0, 0.0, 0.0])  # along the table (the true world's x)
    true = _write_trajectory(root, truth, slide_w, 0.006, SLIDE_SD_M)
    cfg = LabelConfig()
    k_wc, s_t = cfg.uncertainty_scales[0], cfg.uncertainty_inflation[1]
    # along the slide: the scaled trajectory sd and the floor, inflated (the other terms add < 0.1 %)
    want_sd_mm = s_t * np.hypot(1000 * SLIDE_SD_M * k_wc, cfg.uncertainty_floor[1])
    gt_tools.run_labels(root, LabelConfig(write_bop=False, write_masks=False))
    n = 0
    for name, lab in _labels(root).items():
        for f in lab["frames"]:
            if not f["visible_px"]:
                continue
            n += 1
            u = f["uncertainty"]
            T_wc_est = np.asarray(json.loads((root / "recon" / "trajectory.json").read_text())["frames"][f["index"]]["T_wc"])
            slide_c = T_wc_est[:3, :3].T @ slide_w  # the slide seen from the camera
            # the label's worst translation direction is the slide (rotation sd adds a lever arm of ~0.1 mm)
            assert abs(np.dot(u["trans_worst_dir"], slide_c)) > 0.99
            assert u["trans_worst_sd_mm"] == pytest.approx(want_sd_mm, rel=0.02)
            e = U.pose_error(np.asarray(f["T_cp"]), _true_T_cp(truth, true, name, f["index"]))
            S = np.asarray(u["T_cp_cov"])
            assert U.within_bound(e, S, 0.95)[1], (name, f["index"], e)
            # the 95 % bound exceeds the flag limit (10 mm), so the label says it cannot serve 5deg2cm
            assert f["flagged"] and any(r.startswith("label uncertainty: translation") for r in f["reasons"])
    assert n >= 12


def test_a_well_constrained_trajectory_gets_a_small_bound_that_holds(session):
    root, truth = session
    true = _write_trajectory(root, truth, np.array([1.0, 0, 0]), 0.0, SMALL_SD_M)
    gt_tools.run_labels(root, LabelConfig(write_bop=False, write_masks=False))
    inside, n = 0, 0
    for name, lab in _labels(root).items():
        for f in lab["frames"]:
            if not f["visible_px"]:
                continue
            u = f["uncertainty"]
            # small enough for the tightest accuracy (5deg2cm): under the flag limits, so not flagged
            # (measured 2.1-2.4 mm / 0.18 deg: mostly the camera's scaled 0.02 deg acting over 0.75 m, and the floor)
            cfg = LabelConfig()
            assert u["trans_bound95_mm"] < cfg.uncertainty_flag_mm and u["rot_bound95_deg"] < cfg.uncertainty_flag_deg
            assert not any(r.startswith("label uncertainty") for r in f["reasons"])
            e = U.pose_error(np.asarray(f["T_cp"]), _true_T_cp(truth, true, name, f["index"]))
            inside += all(U.within_bound(e, np.asarray(u["T_cp_cov"]), 0.95))
            n += 1
    # T_wo's error is one draw shared by every frame: it is inside its bound or not, so all or none
    assert inside == n


def test_labels_without_recorded_covariances_say_unknown(session, tmp_path):
    """A trajectory from before the pose check: labels carry "uncertainty": null, nothing is flagged
    for it, and eval reports the class's uncertainty as unknown."""
    from eval.scoring import label_uncertainty_summary, score_frames

    root, truth = session
    traj = json.loads((root / "recon" / "trajectory.json").read_text())
    for f in traj["frames"]:
        f.pop("pose_check", None)
    write_json_atomic(root / "recon" / "trajectory.json", traj)
    gt_tools.run_labels(root, LabelConfig(write_bop=False, write_masks=False))
    labels = _labels(root)
    frames = [f for lab in labels.values() for f in lab["frames"] if f["visible_px"]]
    assert frames and all(f["uncertainty"] is None for f in frames)
    preds = {n: {int(f["index"]): np.asarray(f["T_cp"]) for f in lab["frames"] if f["visible_px"]}
             for n, lab in labels.items()}
    rows, _ = score_frames(labels, preds)
    summ = label_uncertainty_summary(labels, rows, 0.5)
    assert all(e["n_with_uncertainty"] == 0 and "resolves" not in e for e in summ["per_class"].values())


def _label(cls, bounds):
    return {"class": cls, "frames": [{"index": i, "T_cp": np.eye(4).tolist(), "visible_px": 100,
                                      "uncertainty": {"rot_bound95_deg": r, "trans_bound95_mm": t}}
                                     for i, (r, t) in enumerate(bounds)]}


def test_eval_marks_the_accuracies_the_labels_cannot_resolve():
    """Hand-computed: with resolve_fraction 0.5 a threshold (d deg, m cm) is resolved when the 95th
    percentile of the bounds is <= d/2 deg and <= m/2 cm."""
    from eval.report import _label_uncertainty_section, _table, _unresolved
    from eval.scoring import label_uncertainty_summary

    labels = {"a": _label("slider_drawer", [(0.5, 3.0)] * 10),
              "b": _label("hinge_door", [(4.0, 15.0)] * 10)}  # 4 deg, 15 mm
    rows = [{"part": p, "class": lab["class"], "index": i, "rot_err_deg": 3.0, "trans_err_m": 0.01, "flagged": False}
            for p, lab in labels.items() for i in range(10)]
    summ = label_uncertainty_summary(labels, rows, 0.5)
    a, b = summ["per_class"]["slider_drawer"], summ["per_class"]["hinge_door"]
    assert all(a["resolves"].values())
    # 5 deg limits need <= 2.5 deg: unresolved; 10deg5cm needs <= 5 deg and <= 25 mm: resolved
    assert b["resolves"] == {"acc_5deg2cm": False, "acc_5deg5cm": False, "acc_10deg5cm": True, "acc_10deg10cm": True}
    scores = {"label_uncertainty": summ}
    html = _label_uncertainty_section(scores)
    assert "hinge_door" in html and "5&deg;2cm, 5&deg;5cm" in html
    table = _table([("hinge_door", {"n": 10, "acc_5deg2cm": 0.5, "acc_5deg5cm": 0.5, "acc_10deg5cm": 0.9,
                                    "acc_10deg10cm": 1.0})], None, "class", None, _unresolved(scores))
    assert table.count("&dagger;") == 2


def _depth_fit_case(T_co_true, T_co_est, noise_m, seed=0):
    """The fixture's cabinet rendered at the true pose (+ noise) and at the estimate; the fit at
    the estimate, and the handle's label error it implies vs the true one."""
    from gt_fixture import CAM, cabinet
    from gt_tools import labels as L
    from gt_tools.uncertainty import depth_error

    mesh, _, parts = cabinet()
    T_op = next(np.asarray(p[2]) for p in parts if p[0] == "handle")
    d_true, _ = L.Renderer(mesh.vertices @ T_co_true[:3, :3].T + T_co_true[:3, 3], mesh.faces).render(CAM, np.eye(4))
    d_true = np.where(d_true > 0, d_true + np.random.default_rng(seed).normal(0, noise_m, d_true.shape), 0.0)
    rd, rf = L.Renderer(mesh.vertices @ T_co_est[:3, :3].T + T_co_est[:3, 3], mesh.faces).render(CAM, np.eye(4))
    fit = L.depth_fit(d_true, rd, rf, np.asarray(mesh.face_normals) @ T_co_est[:3, :3].T, CAM, 0.02)
    e_depth, C = depth_error(fit, T_co_est @ T_op)
    return e_depth, C, U.pose_error(T_co_est @ T_op, T_co_true @ T_op)


def test_the_frames_own_depth_measures_the_labels_error():
    """A label 3 mm / 0.4 deg off, seen with 1 mm depth noise (the fixture's): the frame's depth
    gives its error back. The cabinet seen obliquely holds all six directions."""
    from core.se3 import look_at_T_wc, rot_axis_angle

    T_cw = inv_T(look_at_T_wc(np.array([0.55, -0.5, 0.45]), np.array([0.0, 0.0, 0.15])))  # object at the origin
    D = make_T(rot_axis_angle([0.3, 1.0, 0.2], np.radians(0.4)), [0.002, -0.0015, 0.0017])
    e_depth, C, e_true = _depth_fit_case(T_cw, D @ T_cw, 0.001)
    assert np.linalg.norm(e_true[3:]) > 0.0025
    # one Gauss-Newton step on ~20k pixels: within 0.3 mm and 0.05 deg of the truth (second-order
    # terms of a 0.4 deg rotation over a 0.3 m object ~0.01 mm; edge pixels the rest)
    assert np.linalg.norm(e_depth[3:] - e_true[3:]) < 0.0003
    assert np.degrees(np.linalg.norm(e_depth[:3] - e_true[:3])) < 0.05
    # its own covariance is the noise over many pixels: far below the error it found
    assert 1000 * np.sqrt(np.trace(C[3:, 3:])) < 0.1


def test_a_slide_the_view_cannot_see_gets_no_depth_correction():
    """The cabinet's front seen head-on from 0.7 m: a 4 mm slide along the front is invisible to
    point-to-plane residuals except at the few edge pixels; the damped fit leaves it alone instead of
    inventing a correction, and still measures a 2 mm offset along the view."""
    from core.se3 import look_at_T_wc

    T_cw = inv_T(look_at_T_wc(np.array([0.0, -0.85, 0.15]), np.array([0.0, 0.0, 0.15])))
    R_co = T_cw[:3, :3]
    slide_c = R_co @ np.array([1.0, 0.0, 0.0])  # along the front, in the camera
    view_c = np.array([0.0, 0.0, 1.0])
    D = make_T(t=0.004 * slide_c + 0.002 * view_c)
    e_depth, _, e_true = _depth_fit_case(T_cw, D @ T_cw, 0.001)
    # the depth offset is found to 0.3 mm (noise and mixed pixels at the silhouette)
    assert abs(np.dot(e_depth[3:], view_c) - np.dot(e_true[3:], view_c)) < 0.0003
    # the slide stays with the other links' covariances: the damped fit moves < 0.5 mm of the 4 mm
    # along it (measured 0.002 mm; an undamped step on the silhouette's mixed pixels would guess)
    assert abs(np.dot(e_depth[3:], slide_c)) < 0.0005


def test_refining_to_depth_removes_what_the_view_holds(session):
    """The trajectory slid 6 mm x sin along the table (the cabinet, seen obliquely, holds that
    direction): with refine_to_depth each frame's labels move onto its depth, their true error falls
    from millimetres to the depth noise's share, and stays inside the refined bound."""
    root, truth = session
    R_rw = inv_T(truth["T_wc"][0])[:3, :3]
    slide_w = R_rw @ np.array([1.0, 0.0, 0.0])
    true = _write_trajectory(root, truth, slide_w, 0.006, SLIDE_SD_M)
    gt_tools.run_labels(root, LabelConfig(write_bop=False, write_masks=False, refine_to_depth=True))
    T_wc_recon = [np.asarray(f["T_wc"]) for f in json.loads((root / "recon" / "trajectory.json").read_text())["frames"]]
    T_wo = np.asarray(json.loads((root / "gt" / "object.json").read_text())["T_wo"])
    before, after, inside = [], [], 0
    for name, lab in _labels(root).items():
        for f in lab["frames"]:
            if not f["visible_px"]:
                continue
            assert f["refined_to_depth"]
            T_true = _true_T_cp(truth, true, name, f["index"])
            unrefined = inv_T(T_wc_recon[f["index"]]) @ T_wo @ np.asarray(lab["T_op"])
            before.append(np.linalg.norm(U.pose_error(unrefined, T_true)[3:]))
            e = U.pose_error(np.asarray(f["T_cp"]), T_true)
            after.append(np.linalg.norm(e[3:]))
            inside += U.within_bound(e, np.asarray(f["uncertainty"]["T_cp_cov"]), 0.95)[1]
    assert np.median(before) > 0.002  # the slide: |6 mm sin|, median ~4 mm
    # left after the fits: the 1 mm depth noise over thousands of pixels and the rendering's
    # discretisation; measured 0.006-0.19 mm, median 0.03 mm
    assert np.median(after) < 0.0003
    assert inside == len(after)
