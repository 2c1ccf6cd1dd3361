"""Bad input found by user tests, through the real CLI (a subprocess, so a traceback would show):
each is exit code 1, one `error: FILE ...` line on stderr, no traceback, nothing already written lost.
Also the score table's columns, which must never run together."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli as cli
from core.io import write_json_atomic
from eval_scene import make_session as make_eval_session
from eval_scene import write_predictions_file

REPO = Path(__file__).resolve().parents[1]


def cli_in_process(*args):
    """The same through typer's CliRunner (no interpreter start, torch already imported); an exception
    other than the CLI's own exit fails the test, as a traceback would."""
    from types import SimpleNamespace

    from typer.testing import CliRunner

    from cli import app

    r = CliRunner(mix_stderr=False).invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return SimpleNamespace(returncode=r.exit_code, stdout=r.stdout, stderr=r.stderr)


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in re.split(r"[\r\n]+", stderr) if ln.strip()]


def assert_one_error(r, file, *needles, only: bool = True) -> str:
    """Exit 1, exactly one stderr line starting with 'error:' that names ``file`` (and every needle),
    no traceback. ``only``: that line is all stderr holds (False: progress bars may precede it)."""
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    lines = _error_lines(r.stderr)
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert len(errors) == 1, r.stderr
    if only:
        assert lines == errors, r.stderr
    else:
        assert lines[-1] == errors[0], r.stderr
    line = errors[0]
    assert str(file) in line, line
    for n in needles:
        assert n in line, line
    return line


def snapshot(folder: Path) -> dict:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} if folder.exists() else {}


# ---- eval: a small analytic session (tests/eval_scene.py) with an earlier result in SESSION/eval ------------

@pytest.fixture(scope="module")
def ev(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad_eval") / "s"
    truth = make_eval_session(root, n_frames=6, invisible=(4,))
    good = root.parent / "good.json"
    write_predictions_file(good, {"drawer": dict(enumerate(truth["T_cp"]))})
    r = cli("eval", root, "--predictions", good)
    assert r.returncode == 0, r.stderr
    return root, truth, good


def test_millimetre_predictions_are_refused(ev, tmp_path):
    root, truth, _ = ev
    before = snapshot(root / "eval")
    mm = {}
    for i, T in enumerate(truth["T_cp"]):
        T = T.copy()
        T[:3, 3] *= 1000.0  # the same poses written in millimetres
        mm[i] = T
    p = tmp_path / "mm_preds.json"
    write_predictions_file(p, {"drawer": mm})
    line = assert_one_error(cli("eval", root, "--predictions", p), p, "[parts.drawer]", "millimetres", "metres",
                            "docs/eval.md")
    assert "20 m" in line
    assert snapshot(root / "eval") == before
    # the same poses in metres, one of them a wild 700 m outlier: scored (a part's median is in range)
    wild = {i: T.copy() for i, T in enumerate(truth["T_cp"])}
    wild[0][:3, 3] = [700.0, 0.0, 0.0]
    write_predictions_file(p, {"drawer": wild})
    r = cli("eval", root, "--predictions", p, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "o" / "scores.json").read_text())["frames"]
    assert next(r for r in rows if r["index"] == 0)["trans_err_m"] > 600


def _table(stdout: str) -> list[list[str]]:
    lines = stdout.splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("class"))
    rows = []
    for ln in lines[k:]:
        if ln.startswith("report:"):
            break
        rows.append(ln)
    return rows


def test_score_table_columns_never_run_together(ev, tmp_path, capsys):
    """Huge errors (a 15 m translation error is 1500 cm; 70000 cm in the direct call) keep a space between cells."""
    root, truth, _ = ev
    far = {i: T.copy() for i, T in enumerate(truth["T_cp"])}
    for T in far.values():
        T[:3, :3] = T[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # a 180 deg turn about the part's y
        T[:3, 3] += [15.0, 0.0, 0.0]
    p = tmp_path / "far.json"
    write_predictions_file(p, {"drawer": far})
    r = cli("eval", root, "--predictions", p, "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    header, *rows = _table(r.stdout)
    assert header.split() == ["class", "n", "Re", "deg", "Te", "cm", "5d2cm", "5d5cm", "10d5cm", "10d10cm"]
    for row in rows:
        cells = row.split()
        assert len(cells) >= 7, row
        assert float(cells[-6]) > 179 and float(cells[-5]) > 1400, row  # Re deg, Te cm: each its own cell
    # the printer itself with values far wider than any column: every number stays its own cell
    import cli as cli_module

    big = {"n": 12345, "rot_err_deg": 179.99, "trans_err_cm": 70000.0, "acc_5deg2cm": 1.0, "acc_5deg5cm": 1.0,
           "acc_10deg5cm": 1.0, "acc_10deg10cm": 1.0}
    scores = {"method": "m", "skipped": [], "summary": {"overall": {"n": 1}, "per_class": {
        "a_class_name_longer_than_twenty": {**big, "trans_err_cm": 1234567.89}, "slider_drawer": big},
        "mean_over_classes": {**big, "n_classes": 2}}}
    capsys.readouterr()
    cli_module._print_scores(scores)
    out = capsys.readouterr().out.splitlines()
    rows = out[2:]
    assert len(rows) == 3
    assert rows[0].split()[1:] == ["12345", "179.99", "1234567.89", "100.0", "100.0", "100.0", "100.0"]
    assert rows[1].split()[1:] == ["12345", "179.99", "70000.00", "100.0", "100.0", "100.0", "100.0"]
    assert rows[2].startswith("mean over classes ") and rows[2].split()[3:] == rows[1].split()[1:]


def test_out_is_an_existing_file(ev, tmp_path):
    root, truth, good = ev
    before = snapshot(root / "eval")
    f = tmp_path / "scores_out.txt"
    f.write_text("keep me")
    assert_one_error(cli("eval", root, "--predictions", good, "--out", f), f, "[--out]", "existing file",
                     "not a folder")
    assert f.read_text() == "keep me"
    assert_one_error(cli("eval", root, "--predictions", good, "--out", f / "sub"), f, "[--out]", "existing file")
    assert f.read_text() == "keep me" and snapshot(root / "eval") == before


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Broken checkpoints: no config, an unknown config key, a config but no weights, a list, not torch."""
    import torch

    from core.config import config_dict
    from safag.config import SafagConfig

    d = tmp_path_factory.mktemp("ckpt")
    cfg = config_dict(SafagConfig())
    torch.save({"format": "safag-checkpoint", "version": 1, "state_dict": {}, "meta": {}}, d / "no_config.pt")
    torch.save({"format": "safag-checkpoint", "version": 1, "config": {**cfg, "n_heads": 8}, "state_dict": {},
                "meta": {}}, d / "unknown_key.pt")
    torch.save({"format": "safag-checkpoint", "version": 1, "config": cfg, "meta": {}}, d / "no_weights.pt")
    torch.save([1, 2, 3], d / "a_list.pt")
    (d / "text.pt").write_text("not a checkpoint\n")
    return d


@pytest.mark.parametrize("name,needles,run", [("no_config.pt", ("[config]", "missing"), cli),
                                              ("unknown_key.pt", ("[config.n_heads]", "unknown setting"), cli),
                                              ("no_weights.pt", ("[state_dict]", "missing"), cli_in_process),
                                              ("a_list.pt", ("not a SAFAG checkpoint",), cli_in_process),
                                              ("text.pt", ("not a readable checkpoint", "not a torch file"),
                                               cli_in_process)])
def test_bad_checkpoint(ev, checkpoints, tmp_path, name, needles, run):
    root, _, _ = ev
    before = snapshot(root / "eval")
    ck = checkpoints / name
    # progress bars of the segmentation may come before the error line (the model loads after it)
    assert_one_error(run("eval", root, "--checkpoint", ck, "--out", tmp_path / "o"), ck, *needles, only=False)
    assert not (tmp_path / "o").exists() and snapshot(root / "eval") == before


# ---- gt object --picks: the gt fixture session (tests/gt_fixture.py), small --------------------------------

@pytest.fixture(scope="module")
def gt_sess(tmp_path_factory):
    from gt_fixture import make_session

    root = tmp_path_factory.mktemp("bad_picks") / "s"
    truth = make_session(root, frames=4)
    return root, truth


def _picks_with(truth, scene: dict) -> dict:
    from gt_fixture import simulated_picks

    picks = simulated_picks(truth, n=4, seed=1)
    picks["pairs"][1]["scene"] = scene
    return picks


@pytest.mark.parametrize("scene,needles", [
    ({"frame": 0, "pixel": ["a", 3]}, ("[pairs[1].scene.pixel]", "must be 2 numbers")),
    ({"frame": 0, "pixel": [float("nan"), 5]}, ("NaN",)),  # refused by the JSON reader (core/io.py) already
    ({"frame": 0, "pixel": [float("inf"), 5]}, ("[pairs[1].scene.pixel]", "non-finite")),
    ({"frame": 0, "pixel": [True, 5]}, ("[pairs[1].scene.pixel]", "must be 2 numbers")),
    ({"frame": "0", "pixel": [10, 5]}, ("[pairs[1].scene.frame]", "integer frame index")),
    ({"frame": 1.0, "pixel": [10, 5]}, ("[pairs[1].scene.frame]", "integer frame index")),
    ({"frame": True, "pixel": [10, 5]}, ("[pairs[1].scene.frame]", "integer frame index")),
    ({"world": [0.1, float("inf"), 0.2]}, ("[pairs[1].scene.world]", "non-finite")),
    ({"world": [0.1, "x", 0.2]}, ("[pairs[1].scene.world]", "must be 3 numbers")),
])
def test_bad_pick_values(gt_sess, tmp_path, scene, needles):
    root, truth = gt_sess
    p = tmp_path / "bad_picks.json"
    # NaN as Python's json writes it; inf as 1e999, which every JSON reader parses to inf
    p.write_text(json.dumps(_picks_with(truth, scene)).replace("Infinity", "1e999"))
    before = snapshot(root / "gt")
    assert_one_error(cli("gt", "object", root, "--reference", root / "reference/object.ply", "--picks", p), p,
                     *needles)
    assert snapshot(root / "gt") == before


def test_pick_pixel_outside_the_image(gt_sess, tmp_path):
    root, truth = gt_sess
    p = tmp_path / "outside_picks.json"
    write_json_atomic(p, _picks_with(truth, {"frame": 0, "pixel": [400, 12]}))  # the images are 320x240
    before = snapshot(root / "gt")
    assert_one_error(cli("gt", "object", root, "--reference", root / "reference/object.ply", "--picks", p), p,
                     "[pairs[1].scene.pixel]", "outside the 320x240", "frame 0", only=False)
    assert snapshot(root / "gt") == before


# ---- capture import tsdf-fusion: a NaN in the intrinsics ----------------------------------------------------

@pytest.mark.parametrize("name", ["intrinsics.K.txt", "camera-intrinsics.txt"])
def test_nan_in_intrinsics(tote, tmp_path, name):
    src = tmp_path / "tote"
    src.mkdir()
    for kind in ("color.png", "depth.png", "pose.txt"):
        shutil.copy(tote / f"frame-000015.{kind}", src)
    K = np.loadtxt(tote / "intrinsics.K.txt")
    K[1, 2] = np.nan
    np.savetxt(src / name, K)
    out = tmp_path / "s"
    line = assert_one_error(cli("capture", "import", "tsdf-fusion", src, out), src / name, "non-finite",
                            "[row 2, column 3]")
    assert "got shape" not in line
    assert not out.exists()
