"""eval.truth: labels and predictions scored against session.json's ground_truth (reporting only)."""
import json

import numpy as np

import eval as evaluation
from core.se3 import inv_T
from core.formats import Session
from core import formats
from eval.truth import label_errors, scores_against_truth, truth_part_poses
from eval_scene import make_session, perturb


def with_truth(root, truth):
    """Give the fixture session a ground_truth that reproduces its poses: T_wc[i] = inv(T_cp[i]),
    object and part frames at the world origin, so inv(T_wc) @ T_wo @ T_op = T_cp."""
    s = Session.load(root)
    s.data["ground_truth"] = {"T_wc": [inv_T(T).tolist() for T in truth["T_cp"]],
                              "objects": [{"name": "o", "mesh": "x.ply", "T_wo": np.eye(4).tolist(),
                                           "parts": [{"name": "drawer", "class": "slider_drawer",
                                                      "T_op": np.eye(4).tolist(), "size_m": [0.2, 0.1, 0.06]}]}]}
    s.save()
    return Session.load(root)


def test_label_and_prediction_errors_against_the_truth(tmp_path):
    truth = make_session(tmp_path, n_frames=4, invisible=(3,))
    s = with_truth(tmp_path, truth)
    np.testing.assert_allclose(truth_part_poses(s)["drawer"][1][2], truth["T_cp"][2], atol=1e-12)
    labels = formats.load_labels(s)
    le = label_errors(s, labels)
    assert le["overall"]["n"] == 3 and le["overall"]["rot_err_deg"] < 1e-4 and le["overall"]["trans_err_cm"] < 1e-9
    # labels that are 2 deg / 5 mm off: the labelling pipeline's error is exactly that
    lab_path = tmp_path / "gt" / "labels" / "drawer.json"
    lab = json.loads(lab_path.read_text())
    for f in lab["frames"]:
        f["T_cp"] = perturb(np.asarray(f["T_cp"]), 2.0, 0.005).tolist()
    lab_path.write_text(json.dumps(lab))
    labels = formats.load_labels(s)
    le = label_errors(s, labels)
    np.testing.assert_allclose([r["rot_err_deg"] for r in le["frames"]], 2.0, atol=1e-6)
    np.testing.assert_allclose([r["trans_err_m"] for r in le["frames"]], 0.005, atol=1e-9)
    # predictions equal to the truth: zero against the truth, the label's error against the labels
    preds = {"drawer": {i: truth["T_cp"][i] for i in range(3)}}
    vt = scores_against_truth(s, labels, preds)
    assert vt["overall"]["rot_err_deg"] < 1e-4
    assert len(vt["frames"]) == 3


def test_no_ground_truth_gives_none(tmp_path):
    make_session(tmp_path, n_frames=2)
    s = Session.load(tmp_path)
    labels = formats.load_labels(s)
    assert label_errors(s, labels) is None and scores_against_truth(s, labels, {}) is None
