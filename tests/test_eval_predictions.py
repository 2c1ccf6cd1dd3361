"""External predictions through `cli.py eval --predictions`, and bad input: exit 1, message, nothing lost."""
import json
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from cli import app
from core.se3 import make_T
from eval_scene import make_session, write_predictions_file

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("evsession")
    return root, make_session(root, n_frames=6, invisible=(4,))


def eval_cli(*args):
    return runner.invoke(app, ["eval", *map(str, args)])


def scores_of(root, out):
    return json.loads((out / "scores.json").read_text())


def test_labels_as_predictions_score_zero(scene, tmp_path):
    root, truth = scene
    write_predictions_file(tmp_path / "p.json", {"drawer": dict(enumerate(truth["T_cp"]))})
    r = eval_cli(root, "--predictions", tmp_path / "p.json", "--out", tmp_path / "o")
    assert r.exit_code == 0, r.output
    s = scores_of(root, tmp_path / "o")
    o = s["summary"]["overall"]
    assert o["n"] == 5 and o["n_missing"] == 0  # frame 4 is labelled invisible: not scored
    assert o["rot_err_deg"] < 1e-4 and o["trans_err_cm"] < 1e-9  # arccos resolves ~1e-6 deg
    assert all(o[k] == 1.0 for k in ("acc_5deg2cm", "acc_5deg5cm", "acc_10deg5cm", "acc_10deg10cm"))
    assert (tmp_path / "o" / "report.html").stat().st_size > 10_000


@pytest.mark.parametrize("deg,cm,acc", [(3.0, 1.5, (1, 1, 1, 1)), (7.0, 3.0, (0, 0, 1, 1)), (12.0, 8.0, (0, 0, 0, 0))])
def test_known_noise_gives_known_errors(scene, tmp_path, deg, cm, acc):
    root, truth = scene
    rng = np.random.default_rng(1)
    preds = {}
    for i, T in enumerate(truth["T_cp"]):
        axis = rng.normal(size=3)
        d = rng.normal(size=3)
        P = T @ make_T(Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix())
        P[:3, 3] += cm / 100 * d / np.linalg.norm(d)
        preds[i] = P
    write_predictions_file(tmp_path / "p.json", {"drawer": preds})
    assert eval_cli(root, "--predictions", tmp_path / "p.json", "--out", tmp_path).exit_code == 0
    s = scores_of(root, tmp_path)
    rows = s["frames"]
    # slider_drawer has no symmetry: the error is exactly the rotation applied, any axis
    np.testing.assert_allclose([r["rot_err_deg"] for r in rows], deg, atol=1e-6)
    np.testing.assert_allclose([r["rot_err_safag_deg"] for r in rows], deg, atol=1e-6)
    np.testing.assert_allclose([r["trans_err_m"] for r in rows], cm / 100, atol=1e-9)
    o = s["summary"]["per_class"]["slider_drawer"]
    assert (o["acc_5deg2cm"], o["acc_5deg5cm"], o["acc_10deg5cm"], o["acc_10deg10cm"]) == acc


def test_partial_predictions_count_misses(scene, tmp_path):
    root, truth = scene
    write_predictions_file(tmp_path / "p.json", {"drawer": {0: truth["T_cp"][0], 2: truth["T_cp"][2]}})
    assert eval_cli(root, "--predictions", tmp_path / "p.json", "--out", tmp_path).exit_code == 0
    o = scores_of(root, tmp_path)["summary"]["overall"]
    assert o["n"] == 2 and o["n_missing"] == 3 and o["acc_10deg10cm"] == pytest.approx(2 / 5)


def _bad(root, args, *needles):
    """Run eval with bad input: exit 1, every needle in the message, the earlier eval/ untouched."""
    before = {p.name: p.read_bytes() for p in (root / "eval").iterdir()}
    r = eval_cli(root, *args)
    assert r.exit_code == 1, r.output
    for n in needles:
        assert n in r.output, r.output
    assert "Traceback" not in r.output
    assert {p.name: p.read_bytes() for p in (root / "eval").iterdir()} == before


def test_bad_input_is_refused_and_nothing_is_lost(scene, tmp_path):
    root, truth = scene
    good = tmp_path / "good.json"
    write_predictions_file(good, {"drawer": dict(enumerate(truth["T_cp"]))})
    assert eval_cli(root, "--predictions", good).exit_code == 0  # an earlier result in SESSION/eval
    p = tmp_path / "p.json"
    write_predictions_file(p, {"lid": {0: truth["T_cp"][0]}})
    _bad(root, ["--predictions", p], "'lid'", "no labels", "drawer")
    write_predictions_file(p, {"drawer": {99: truth["T_cp"][0]}})
    _bad(root, ["--predictions", p], "frame 99", "does not have")
    write_predictions_file(p, {"drawer": {0: np.diag([2.0, 1, 1, 1])}})
    _bad(root, ["--predictions", p], "T_cp", "not a rigid transform")
    p.write_text("{not json")
    _bad(root, ["--predictions", p], "not valid JSON")
    p.write_text(json.dumps({"parts": {}}))
    _bad(root, ["--predictions", p], "not a predictions file", "docs/eval.md")
    _bad(root, ["--predictions", tmp_path / "none.json"], "not found")
    _bad(root, ["--checkpoint", tmp_path / "none.pt"], "none.pt", "checkpoint not found")


def test_session_without_labels(scene, tmp_path):
    root, _ = scene
    bare = tmp_path / "bare"
    shutil.copytree(root, bare, ignore=shutil.ignore_patterns("gt", "eval"))
    r = eval_cli(bare)
    assert r.exit_code == 1 and "no labels" in r.output and "gt labels" in r.output
    assert not (bare / "eval").exists()
