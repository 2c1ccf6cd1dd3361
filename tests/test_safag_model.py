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


def test_an_interrupted_run_resumes_to_the_uninterrupted_weights(tmp_path, tiny_data):
    """Ctrl-C at step 12 saves last.pt; --resume from it ends where a run that was never stopped
    ends: the step, the optimiser, both random streams and the lr schedule all carry over."""
    tc = TrainConfig(steps=24, batch_size=6, lr=3e-3, log_every=1, ckpt_every=100, warmup_axis_steps=5)
    train.run(tmp_path / "whole", tiny_data, TINY, tc)

    def stop_at_12(step, total, parts):
        if step == 12:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        train.run(tmp_path / "cut", tiny_data, TINY, tc, progress=stop_at_12)
    # a training set that is not the one the run started on is refused before anything is written
    from safag.data import load_npz
    other = load_npz(tiny_data)
    other["points"] = other["points"] + np.float32(0.001)
    save_npz(tmp_path / "other.npz", other)
    last = (tmp_path / "cut" / "last.pt").read_bytes()
    with pytest.raises(ToolkitError, match="not the training set"):
        train.run(tmp_path / "cut", tmp_path / "other.npz", TINY, TrainConfig(steps=24), resume=True)
    assert (tmp_path / "cut" / "last.pt").read_bytes() == last
    # no steps given: the run's own planned 24 (not TrainConfig's default)
    assert train.run(tmp_path / "cut", tiny_data, TINY, None, resume=True)["steps"] == 24
    whole = torch.load(tmp_path / "whole" / "safag.pt", weights_only=True)["state_dict"]
    cut = torch.load(tmp_path / "cut" / "safag.pt", weights_only=True)["state_dict"]
    for k, v in whole.items():  # the same float operations in the same order: equal up to rounding
        assert torch.allclose(v.float(), cut[k].float(), atol=1e-6), k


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
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    assert saved["init"] == str(tmp_path / "a" / "safag.pt")
    # the start's record is kept with the run (a release may overwrite the file it came from)
    assert saved["init_meta"]["steps"] == 60
    other = SafagConfig(**{**TINY.__dict__, "widths": (8, 8, 16, 16, 16)})
    with pytest.raises(ToolkitError, match="widths"):
        train.run(tmp_path / "c", tiny_data, other, tc, init=tmp_path / "a" / "safag.pt")
    assert not (tmp_path / "c").exists()


def test_modules_new_to_the_init_checkpoint_learn_at_their_own_rate(tmp_path, tiny_data):
    """--init from a checkpoint without mean_pool: mean_embed starts silenced and is recorded as
    such; with new_module_lr_scale 0 it stays exactly silent while the rest of the network trains."""
    old = SafagConfig(**{**TINY.__dict__, "mean_pool": False})
    train.run(tmp_path / "a", tiny_data, old, TrainConfig(steps=3, batch_size=6, log_every=1))
    res = train.run(tmp_path / "b", tiny_data, TINY, TrainConfig(steps=4, batch_size=6, lr=1e-3, new_module_lr_scale=0.0),
                    init=tmp_path / "a" / "safag.pt")
    assert json.loads((tmp_path / "b" / "config.json").read_text())["silenced"] == ["mean_embed"]
    a = torch.load(tmp_path / "a" / "safag.pt", weights_only=True)["state_dict"]
    b = torch.load(res["checkpoint"], weights_only=True)["state_dict"]
    assert torch.count_nonzero(b["mean_embed.weight"]) == 0 and torch.count_nonzero(b["mean_embed.bias"]) == 0
    assert not torch.allclose(a["embed.0.weight"], b["embed.0.weight"])


def test_class_weights_set_each_class_share_of_the_batches():
    """train.class_weights: class k gets the share w_k / sum(w) of the drawn samples whatever its
    sample count; () is uniform over samples; a weight list too short for the data is refused."""
    cls = np.array([0] * 50 + [1] * 150 + [2] * 100)
    p = train.sample_weights(cls, (1, 1, 2))
    assert train.sample_weights(cls, ()) is None
    idx = np.random.default_rng(0).choice(len(cls), 20000, p=p)
    share = np.bincount(cls[idx], minlength=3) / len(idx)
    # 20000 draws: the binomial standard deviation of a 25-50% share is <= 0.0036, so 0.015 is > 4 sigma
    assert np.allclose(share, [0.25, 0.25, 0.5], atol=0.015), share
    with pytest.raises(ToolkitError, match="class_weights"):
        train.sample_weights(cls, (1, 1))


def test_release_records_every_stage_and_the_total_time():
    """A checkpoint fine-tuned from an already fine-tuned one: the card lists each earlier stage
    (newest first) and the total time of all of them."""
    from safag.release import _stage_lines, chain_stages

    m1 = {"steps": 10, "train_time_s": 3600.0, "train": {"lr": 1}, "data": "runs/safag_data/train_seen.npz"}
    m2 = chain_stages({"steps": 20, "train_time_s": 1800.0, "train": {"lr": 2}, "data": "runs/safag_data/train_wide.npz"}, "a.pt", m1)
    m3 = chain_stages({"steps": 30, "train_time_s": 900.0, "train": {"lr": 3}}, "b.pt", m2)
    assert m2["total_train_time_s"] == 5400.0 and m3["total_train_time_s"] == 6300.0
    lines = _stage_lines(m3)
    # each stage names the set it trained on (the last stages may see wider views than the first)
    assert len(lines) == 3 and "`b.pt` (20 steps, 0.50 h, on train_wide" in lines[0]
    assert "`a.pt` (10 steps, 1.00 h, on train_seen" in lines[1]
    assert lines[2].endswith("1.75 h")
    # a start that is not fine-tuned itself: one earlier stage
    assert len(_stage_lines(m2)) == 2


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
    # cards written before the families and segmentation settings used the first generator's
    data = generate(fs["per_class"], fs["split"], fs["seed"],
                    DataConfig(n_points=fs["n_points"], families=fs.get("families", "classic"),
                               segmentation=fs.get("segmentation", "pixels")))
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


def test_cli_data_overrides(tmp_path):
    """`model data` writes a fixed set with its seed and view range overridden, and refuses an
    impossible range before writing anything."""
    from cli import app
    from core.gapart import CLASS_NAMES
    from safag.data import load_npz, outward_axis

    r = CliRunner().invoke(app, ["model", "data", "--set", "test_seen", "--per-class", "1", "--seed", "3",
                                 "--min-view-deg", "70", "--max-view-deg", "85", "--n-points", "64", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    d = load_npz(tmp_path / "test_seen.npz")
    assert d["points"].shape == (9, 64, 3)
    cos = [T[:3, outward_axis(CLASS_NAMES[c])] @ -T[:3, 3] / np.linalg.norm(T[:3, 3]) for T, c in zip(d["T_cp"], d["cls"])]
    assert np.all((np.degrees(np.arccos(cos)) >= 70 - 1e-6) & (np.degrees(np.arccos(cos)) <= 85 + 1e-6))
    r = CliRunner().invoke(app, ["model", "data", "--set", "test_unseen", "--min-view-deg", "70", "--max-view-deg", "60",
                                 "--out", str(tmp_path)])
    assert r.exit_code == 1 and "view range" in r.output and not (tmp_path / "test_unseen.npz").exists()


def test_the_long_recipe_resume_checkpoint_can_be_committed():
    """training/safag_long/last.pt is committed between sessions (docs/model.md): its weights and the
    optimiser's two moments, fp32, stay under 20 MB (12 bytes a parameter; 0.3 MB for the rest:
    buffers, noise, RNG states, measured 0.15 MB on the bundled model)."""
    from safag.net import SAFAG

    cfg, tcfg = train.load_recipe(REPO / "safag" / "configs" / "cpu_long.json")
    assert tcfg.candidate_loss == "mean" and tcfg.rot_distance == "angle"
    n = sum(p.numel() for p in SAFAG(cfg).parameters())
    assert 12 * n + 0.3e6 <= 20e6, n


def test_the_val_curve_is_logged_from_the_val_sets(tmp_path, tiny_data, monkeypatch):
    """With val sets where `model data` puts them, every val_every steps the log gets the network's
    mean errors on their first val_per_class samples of each class (what the model card plots)."""
    import safag.data as sd

    monkeypatch.setattr(sd, "DATA_DIR", tmp_path / "data")
    d = sd.load_npz(tiny_data)
    for split in ("seen", "unseen"):
        save_npz(tmp_path / "data" / f"val_{split}.npz", d)
    tc = TrainConfig(steps=6, batch_size=6, log_every=3, val_every=3, val_per_class=1, ckpt_every=100)
    train.run(tmp_path / "run", tiny_data, TINY, tc)
    lines = [json.loads(l) for l in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    val = [l for l in lines if "val" in l]
    assert [l["step"] for l in val] == [3, 6]
    for l in val:
        for split in ("seen", "unseen"):
            assert 0.0 <= l["val"][split]["rot_err_safag_deg"] <= l["val"][split]["rot_err_deg"] <= 180.0
    assert sum("loss" in l for l in lines) == 2  # the loss lines are unchanged


def test_release_scores_the_test_sets_once_and_writes_the_card(tmp_path, tiny_data, monkeypatch):
    """`model release` on a finished run: the checkpoint bundled, the test sets scored for both named
    methods with intervals, the val figures and the run's val curve in the card (nothing in the repo touched)."""
    import safag.checkpoint as sc
    import safag.data as sd
    from safag import release

    monkeypatch.setattr(sd, "DATA_DIR", tmp_path / "data")
    monkeypatch.setattr(sc, "DEFAULT_CHECKPOINT", tmp_path / "bundled" / "safag_default.pt")
    monkeypatch.setattr(release, "HERE", tmp_path / "bundled")
    d = sd.load_npz(tiny_data)
    for name in ("val_seen", "val_unseen", "test_seen", "test_unseen", "test_seen_oblique", "test_unseen_oblique"):
        save_npz(tmp_path / "data" / f"{name}.npz", d)
    train.run(tmp_path / "run", tiny_data, TINY, TrainConfig(steps=4, batch_size=6, val_every=2, val_per_class=1))
    card = release.run(tmp_path / "run", command="python cli.py model train ...")
    assert set(card["tables"]) == {"seen", "unseen", "seen_oblique", "unseen_oblique"}
    for res in card["tables"].values():
        assert {"network", "network_refiner", "obb_baseline", "network_one_draw"} <= set(res)
        lo, hi = res["network"]["mean"]["rot_err_deg_ci"]
        assert lo <= res["network"]["mean"]["rot_err_deg"] <= hi
    assert [r["step"] for r in card["val_curve"]] == [2, 4]
    text = (tmp_path / "bundled" / "MODEL_CARD.md").read_text()
    assert "## Validation" in text and "## Gap to the paper" in text and "SAFAG network + ensemble" in text
    assert (tmp_path / "bundled" / "safag_default.json").is_file()


def test_sigterm_saves_the_run_like_ctrl_c(tmp_path, tiny_data):
    """A run started in the background (where SIGINT is ignored) and stopped with SIGTERM, as a
    scheduler or `kill` stops it, leaves last.pt and safag.pt, and --resume continues it."""
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "recipe.json").write_text(json.dumps({"model": {k: list(v) if isinstance(v, tuple) else v
                                                                for k, v in TINY.__dict__.items()},
                                                      "train": {"steps": 100000, "batch_size": 6, "ckpt_every": 100000}}))
    cmd = [sys.executable, "cli.py", "model", "train", "--out", str(tmp_path / "run"), "--data", str(tiny_data),
           "--config", str(tmp_path / "recipe.json")]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    log = tmp_path / "run" / "train_log.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.is_file() and log.read_text().count("\n") >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=120)
    assert proc.returncode != 0  # stopped, not finished
    step = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["train"]["step"]
    assert step >= 20 and (tmp_path / "run" / "safag.pt").is_file()
    res = train.run(tmp_path / "run", tiny_data, TINY, TrainConfig(steps=step + 2), resume=True)
    assert res["steps"] == step + 2
