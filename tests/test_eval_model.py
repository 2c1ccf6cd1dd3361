"""The model path of `eval`: segmented parts through a SAFAG checkpoint, its predictions written in
the predictions format and scoring the same as when they are given back with --predictions."""
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from eval_scene import make_session

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A small randomly initialised SAFAG (the plumbing is under test, not the accuracy)."""
    import torch

    from safag.checkpoint import save_checkpoint
    from safag.config import SafagConfig
    from safag.net import SAFAG

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, SAFAG(SafagConfig(widths=(16, 16, 32, 32, 64), head_dim=64, n_candidates=8)))
    return path


def test_model_predictions_round_trip_through_predictions_file(tmp_path, tiny_checkpoint):
    root = tmp_path / "s"
    make_session(root, n_frames=4, invisible=(3,))
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint)])
    assert r.exit_code == 0, r.output
    scores = json.loads((root / "eval" / "scores.json").read_text())
    preds = json.loads((root / "eval" / "predictions.json").read_text())
    assert preds["format"] == "gapart-predictions" and sorted(preds["parts"]) == ["drawer"]
    assert [p["index"] for p in preds["parts"]["drawer"]] == [0, 1, 2]  # frame 3 is labelled invisible
    for p in preds["parts"]["drawer"]:
        R = np.asarray(p["T_cp"])[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)  # a rotation, whatever the weights
    assert scores["summary"]["overall"]["n"] == 3 and scores["skipped"] == []
    r = runner.invoke(app, ["eval", str(root), "--predictions", str(root / "eval" / "predictions.json"),
                            "--out", str(tmp_path / "again")])
    assert r.exit_code == 0, r.output
    again = json.loads((tmp_path / "again" / "scores.json").read_text())
    for a, b in zip(scores["frames"], again["frames"]):
        assert a["index"] == b["index"]
        assert a["rot_err_deg"] == pytest.approx(b["rot_err_deg"], abs=1e-6)
        assert a["trans_err_m"] == pytest.approx(b["trans_err_m"], abs=1e-9)


def test_too_few_points_is_skipped_and_counted_as_a_miss(tmp_path, tiny_checkpoint):
    root = tmp_path / "s"
    make_session(root, n_frames=2, invisible=())
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"min_points": 100000}))  # more than any frame has
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "eval" / "scores.json").read_text())
    assert len(s["skipped"]) == 2 and s["summary"]["overall"]["n_missing"] == 2
    assert s["summary"]["overall"]["acc_10deg10cm"] == 0.0


def test_model_subsets_overrides_the_checkpoint_ensemble(tiny_checkpoint):
    """EvalConfig.model_subsets = 1 runs the network on one draw (the fast setting); 0 keeps the
    checkpoint's ensemble."""
    import safag
    from safag.predictor import load_predictor, network_predictions

    rng = np.random.default_rng(0)
    items = [{"part": "knob", "class": "hinge_knob", "index": i,
              "points_c": rng.normal(scale=0.03, size=(4096, 3)) + [0, 0, 0.6]} for i in range(3)]
    model = safag.load_model(tiny_checkpoint)  # reads 1024 points: 4096 hold its 4 draws
    pts, cls = [it["points_c"] for it in items], [it["class"] for it in items]
    for subsets in (1, 4):
        model.subsets = subsets
        want = safag.predict_batch(model, pts, cls, refine=False)
        got = network_predictions(load_predictor(tiny_checkpoint, subsets if subsets == 1 else 0), items)
        for i, T in enumerate(want):
            np.testing.assert_allclose(got["knob"][i], T, atol=1e-6)
    # the two settings really differ: the ensemble's translation is the mean over its draws
    one, four = (network_predictions(load_predictor(tiny_checkpoint, m), items)["knob"] for m in (1, 0))
    assert not all(np.allclose(one[i], four[i], atol=1e-6) for i in range(3))


def _labels_as_predictions(root, path, method, turn_deg=0.0):
    """The session's labels written as a predictions file, turned by ``turn_deg`` about each part's x."""
    from core.se3 import make_T, rot_axis_angle

    parts = {}
    for f in sorted((root / "gt" / "labels").glob("*.json")):
        lab = json.loads(f.read_text())
        turn = make_T(rot_axis_angle([1.0, 0.0, 0.0], np.radians(turn_deg)))
        parts[lab["part"]] = [{"index": fr["index"], "T_cp": (np.asarray(fr["T_cp"]) @ turn).tolist()}
                              for fr in lab["frames"] if fr.get("visible_px") and fr.get("T_cp") is not None]
    path.write_text(json.dumps({"format": "gapart-predictions", "version": 1, "method": method, "parts": parts}))
    return path


def test_methods_are_scored_side_by_side_through_one_path(tmp_path, tiny_checkpoint):
    """The box-fit baseline, SAFAG, SAFAG + refiner and two predictions files in one run: each named, each
    scored on the same frames; a file of the labels themselves scores zero error, one turned by 7 deg scores 7 deg."""
    root = tmp_path / "s"
    make_session(root, n_frames=4, invisible=(3,))
    exact = _labels_as_predictions(root, tmp_path / "exact.json", "labels")
    turned = _labels_as_predictions(root, tmp_path / "turned.json", "labels turned 7 deg", 7.0)
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--model",
                            "--predictions", str(exact), "--predictions", str(turned)])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "eval" / "scores.json").read_text())
    names = [m["name"] for m in s["methods"]]
    assert names == ["box-fit baseline (rules)", "SAFAG (tiny.pt)", "SAFAG (tiny.pt) + refiner", "labels",
                     "labels turned 7 deg"]
    for m in s["methods"]:
        assert [(f["part"], f["index"]) for f in m["frames"]] == [("drawer", 0), ("drawer", 1), ("drawer", 2)]
    by = {m["name"]: m["summary"]["mean_over_classes"] for m in s["methods"]}
    # exact labels: zero up to float rounding of the JSON round trip
    assert by["labels"]["rot_err_deg"] < 1e-3 and by["labels"]["trans_err_cm"] < 1e-6
    # a turn about x of a drawer (no symmetry) is that angle; arccos near 7 deg is good to ~1e-6
    assert by["labels turned 7 deg"]["rot_err_deg"] == pytest.approx(7.0, abs=1e-4)
    assert s["method"] == "labels turned 7 deg" and s["summary"]["mean_over_classes"] == by["labels turned 7 deg"]
    # the refiner acts on the random network's drawer poses (its front plane sets x): the two model methods differ
    assert abs(by["SAFAG (tiny.pt)"]["rot_err_deg"] - by["SAFAG (tiny.pt) + refiner"]["rot_err_deg"]) > 1.0
    # the refiner's record names what set each of its part-frames
    assert {(r["part"], r["index"]) for r in s["refiner"]["records"]} == {("drawer", i) for i in range(3)}
    html = (root / "eval" / "report.html").read_text()
    assert "Methods side by side" in html and all(n in html for n in names)
    # refining a file's poses: the same path as SAFAG's, named "NAME + refiner"
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"refine_predictions": True}))
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--predictions", str(turned),
                            "--config", str(cfg), "--out", str(tmp_path / "refined")])
    assert r.exit_code == 0, r.output
    s2 = json.loads((tmp_path / "refined" / "scores.json").read_text())
    # the refiner segments the parts, so the baseline is scored on those points too
    assert [m["name"] for m in s2["methods"]] == ["box-fit baseline (rules)", "labels turned 7 deg",
                                                  "labels turned 7 deg + refiner"]
    assert not (tmp_path / "refined" / "predictions.json").exists()  # no model ran
    # two files under one method name cannot be told apart: refused before anything is written
    r = runner.invoke(app, ["eval", str(root), "--predictions", str(exact), "--predictions", str(exact),
                            "--out", str(tmp_path / "dup")])
    assert r.exit_code == 1 and "method name" in r.output and not (tmp_path / "dup").exists()


def test_refine_config_overrides_the_checkpoint_s_refiner(tmp_path, tiny_checkpoint):
    """--refine-config sets the refiner's knobs from a file: with every rule off for the drawer the
    refined method equals the network's; a wrong key is refused naming the file and the key."""
    root = tmp_path / "s"
    make_session(root, n_frames=3, invisible=())
    off = tmp_path / "off.json"
    off.write_text(json.dumps({"rules": ["slider_drawer:"]}))
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--refine-config", str(off)])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "eval" / "scores.json").read_text())
    _, net, refined = s["methods"]  # the baseline first
    assert [f["rot_err_deg"] for f in net["frames"]] == [f["rot_err_deg"] for f in refined["frames"]]
    assert s["refiner"]["config"]["rules"] == ["slider_drawer:"]
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--refine-config", str(off)[:-5] + "x.json"])
    assert r.exit_code == 1 and "offx.json" in r.output
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"flatness_scal": 0.5}))
    before = (root / "eval" / "scores.json").read_bytes()
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--refine-config", str(bad)])
    assert r.exit_code == 1 and "bad.json [flatness_scal]" in r.output
    assert (root / "eval" / "scores.json").read_bytes() == before  # nothing written


def test_box_fit_baseline_is_scored_beside_the_model_on_the_same_points(tmp_path, tiny_checkpoint):
    """The baseline is one more method, on the oracle segmentation the model gets: its scored errors are
    exactly those of safag/baseline.py's pose on those points; it is named as rules in scores.json, the
    report and the CLI summary; EvalConfig.baseline = False leaves it out."""
    import eval as evaluation
    from core.formats import Session, load_labels
    from core.pose_errors import pose_errors
    from core.gapart import get_class
    from safag.baseline import obb_pose

    root = tmp_path / "s"
    make_session(root, n_frames=4, invisible=(3,))
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint)])
    assert r.exit_code == 0, r.output
    s = json.loads((root / "eval" / "scores.json").read_text())
    assert [m["name"] for m in s["methods"]][0] == "box-fit baseline (rules)"
    base = s["methods"][0]
    assert base["rules"] == "safag/baseline.py" and s["method"] == "SAFAG (tiny.pt) + refiner"  # headline unchanged
    session = Session.load(root)
    labels = load_labels(session)
    items, _ = evaluation.oracle_segmentation(session, labels, evaluation.EvalConfig())
    truth = {int(f["index"]): np.asarray(f["T_cp"]) for f in labels["drawer"]["frames"]}
    assert [(f["part"], f["index"]) for f in base["frames"]] == [(it["part"], it["index"]) for it in items]
    for f, it in zip(base["frames"], items):
        want = pose_errors(obb_pose(it["points_c"], it["class"]), truth[it["index"]], get_class(it["class"]))
        assert np.isfinite(f["rot_err_deg"]) and f["rot_err_deg"] == pytest.approx(want["rot_err_deg"], abs=1e-9)
        assert f["trans_err_m"] == pytest.approx(want["trans_err_m"], abs=1e-12)
        # the visible face's box centre: within the part's half-depth (3 cm) and the mask's slack
        assert f["trans_err_m"] < 0.05
    assert "box-fit baseline (rules)" in r.output and "segmentation: oracle" in r.output
    html = (root / "eval" / "report.html").read_text()
    assert "box-fit baseline (rules)" in html and "no network" in html and "segmentation: oracle" in html
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"baseline": False}))
    r = runner.invoke(app, ["eval", str(root), "--checkpoint", str(tiny_checkpoint), "--config", str(cfg),
                            "--out", str(tmp_path / "off")])
    assert r.exit_code == 0, r.output
    off = json.loads((tmp_path / "off" / "scores.json").read_text())
    assert [m["name"] for m in off["methods"]] == ["SAFAG (tiny.pt)", "SAFAG (tiny.pt) + refiner"]
