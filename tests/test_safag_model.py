"""SAFAG end to end: a short training run learns, resume works, the predict API, the bundled
checkpoint reproduces its model card's accuracy, and bad input through the CLI."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import safag
from core.errors import ShapeError, ToolkitError
from core.se3 import is_rigid
from safag.config import SafagConfig, TrainConfig
from safag.data import DataConfig, generate, save_npz
from safag import train


REPO = Path(__file__).resolve().parents[1]
TINY = SafagConfig(n_points=64, widths=(8, 8, 16, 16, 32), head_dim=32, n_candidates=8, noise_dim=4, support_num=2)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("safag") / "tiny.npz"
    save_npz(path, generate(2, "seen", seed=5, cfg=DataConfig(n_points=128),
                            classes=("slider_drawer", "hinge_knob", "hinge_door")))
    return path


def test_short_training_loss_falls_and_resumes(tmp_path, tiny_data):
    tc = TrainConfig(steps=80, batch_size=6, lr=3e-3, log_every=1, ckpt_every=40, warmup_axis_steps=10)
    res = train.run(tmp_path / "run", tiny_data, TINY, tc)
    assert res["steps"] == 80
    log = [json.loads(l) for l in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    first = np.mean([r["rot"] + r["trans"] for r in log[:10]])
    last = np.mean([r["rot"] + r["trans"] for r in log[-10:]])
    assert last < 0.7 * first, (first, last)  # overfitting 6 samples: the pose loss must fall
    cfg_saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg_saved["model"]["widths"] == [8, 8, 16, 16, 32] and cfg_saved["train"]["steps"] == 80
    # a second run into the same folder without --resume is refused (nothing overwritten)
    before = (tmp_path / "run" / "safag.pt").read_bytes()
    with pytest.raises(ToolkitError, match="--resume"):
        train.run(tmp_path / "run", tiny_data, TINY, tc)
    assert (tmp_path / "run" / "safag.pt").read_bytes() == before
    # resume continues from the last checkpoint to the new step count
    res2 = train.run(tmp_path / "run", tiny_data, TINY, TrainConfig(steps=90), resume=True)
    assert res2["steps"] == 90


def test_init_fine_tunes_from_a_checkpoint_and_refuses_another_architecture(tmp_path, tiny_data):
    """--init: the run starts from the checkpoint's weights (its first logged loss is the trained
    model's, not a fresh one's) and records where it started; a checkpoint with other widths is
    refused naming the field, before anything is written."""
    tc = TrainConfig(steps=60, batch_size=6, lr=3e-3, log_every=1, ckpt_every=60, warmup_axis_steps=10)
    train.run(tmp_path / "a", tiny_data, TINY, tc)
    res = train.run(tmp_path / "b", tiny_data, TINY, TrainConfig(steps=5, batch_size=6, lr=1e-4, log_every=1),
                    init=tmp_path / "a" / "safag.pt")
    assert res["steps"] == 5
    log_a = [json.loads(l) for l in (tmp_path / "a" / "train_log.jsonl").read_text().splitlines()]
    log_b = [json.loads(l) for l in (tmp_path / "b" / "train_log.jsonl").read_text().splitlines()]
    # the fine-tuning run begins near where the first one ended, far below a fresh start
    assert np.mean([r["rot"] + r["trans"] for r in log_b]) < 0.7 * np.mean([r["rot"] + r["trans"] for r in log_a[:5]])
    assert json.loads((tmp_path / "b" / "config.json").read_text())["init"] == str(tmp_path / "a" / "safag.pt")
    other = SafagConfig(**{**TINY.__dict__, "widths": (8, 8, 16, 16, 16)})
    with pytest.raises(ToolkitError, match="widths"):
        train.run(tmp_path / "c", tiny_data, other, tc, init=tmp_path / "a" / "safag.pt")
    assert not (tmp_path / "c").exists()


def test_predict_api(tmp_path):
    torch.manual_seed(0)
    from safag.checkpoint import save_checkpoint
    from safag.net import SAFAG

    save_checkpoint(tmp_path / "m.pt", SAFAG(TINY))
    model = safag.load_model(tmp_path / "m.pt")
    rng = np.random.default_rng(0)
    pts = rng.normal(scale=0.02, size=(500, 3)) + [0, 0, 0.5]
    T = safag.predict(model, pts, "hinge_knob")
    assert T.shape == (4, 4) and is_rigid(T)
    assert np.allclose(T, safag.predict(model, pts, "hinge_knob"))  # deterministic
    Tb = safag.predict_batch(model, [pts, pts[:100]], ["hinge_knob", 5])
    assert Tb.shape == (2, 4, 4) and np.allclose(Tb[0], T, atol=1e-6)
    with pytest.raises(ShapeError):
        safag.predict(model, pts[:, :2], "hinge_knob")
    with pytest.raises(ToolkitError, match="unknown GAPart class"):
        safag.predict(model, pts, "teapot")


def test_bundled_checkpoint_matches_model_card():
    """The bundled checkpoint loads by default and reproduces the accuracy its model card states
    on the small fixed set (regenerated here from its seed)."""
    from safag import evaluate

    card = json.loads((REPO / "safag" / "checkpoints" / "safag_default.json").read_text())
    fs = card["fixed_set"]
    model = safag.load_model()
    data = generate(fs["per_class"], fs["split"], fs["seed"], DataConfig(n_points=fs["n_points"]))
    T, axis = evaluate.predict_dataset(model, data)
    res = evaluate.score(T, data, axis)["mean"]
    # same code, same seeds: only float summation order differs between machines
    assert res["rot_err_deg"] == pytest.approx(fs["rot_err_deg"], abs=0.5)
    assert res["trans_err_cm"] == pytest.approx(fs["trans_err_cm"], abs=0.1)


def test_cli_bad_input(tmp_path):
    from cli import app

    r = CliRunner().invoke(app, ["model", "test", "--checkpoint", str(tmp_path / "nope.pt")])
    assert r.exit_code == 1 and "checkpoint not found" in r.output
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    r = CliRunner().invoke(app, ["model", "test", "--checkpoint", str(tmp_path / "bad.pt")])
    assert r.exit_code == 1 and "not a readable checkpoint" in r.output
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    r = CliRunner().invoke(app, ["model", "train", "--out", str(tmp_path / "run"), "--data", str(tmp_path / "bad.npz")])
    assert r.exit_code == 1 and "bad.npz" in r.output
    assert not (tmp_path / "run" / "last.pt").exists()
    (tmp_path / "cfg.json").write_text('{"model": {"widthz": [1]}}')
    r = CliRunner().invoke(app, ["model", "train", "--out", str(tmp_path / "run"), "--config", str(tmp_path / "cfg.json")])
    assert r.exit_code == 1 and "widthz" in r.output
    r = CliRunner().invoke(app, ["model", "test", "--split", "sideways"])
    assert r.exit_code == 1 and "unknown split" in r.output
