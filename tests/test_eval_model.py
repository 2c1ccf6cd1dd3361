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
    from dataclasses import replace

    import safag
    from safag.predictor import predict_items

    rng = np.random.default_rng(0)
    items = [{"part": "knob", "class": "hinge_knob", "index": i,
              "points_c": rng.normal(scale=0.03, size=(4096, 3)) + [0, 0, 0.6]} for i in range(3)]
    model = safag.load_model(tiny_checkpoint)  # reads 1024 points: 4096 hold its 4 draws
    pts, cls = [it["points_c"] for it in items], [it["class"] for it in items]
    for subsets in (1, 4):
        model.post_cfg = replace(model.post_cfg, subsets=subsets)
        want = safag.predict_batch(model, pts, cls)
        got = predict_items(items, tiny_checkpoint, model_subsets=subsets if subsets == 1 else 0)
        for i, T in enumerate(want):
            np.testing.assert_allclose(got["knob"][i], T, atol=1e-6)
    # the two settings really differ: the ensemble's translation is the mean over its draws
    one, four = (predict_items(items, tiny_checkpoint, model_subsets=m)["knob"] for m in (1, 0))
    assert not all(np.allclose(one[i], four[i], atol=1e-6) for i in range(3))
