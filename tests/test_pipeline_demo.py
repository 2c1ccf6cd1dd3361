"""`cli.py demo` end to end (slow: the whole pipeline on a 120-frame synthetic scan)."""
import json
import time

import pytest
from typer.testing import CliRunner

from cli import app
from core import formats

runner = CliRunner()


@pytest.mark.slow
def test_demo_end_to_end_then_everything_current(tmp_path):
    out = tmp_path / "demo"
    r = runner.invoke(app, ["demo", str(out)])
    assert r.exit_code == 0, r.output
    for stage in ("capture synth", "recon", "gt object", "gt labels", "eval"):
        assert stage in r.output
    assert "labels against the synthetic truth" in r.output and "report:" in r.output
    labels = sorted(p.stem for p in (out / "gt" / "labels").glob("*.json"))
    ann = json.loads((out / "reference" / "link_annotation_gapartnet.json").read_text())
    assert labels == sorted(e["link_name"] for e in ann if e["is_gapart"])  # every part of the scene labelled
    scores = json.loads((out / "eval" / "scores.json").read_text())
    assert scores["summary"]["overall"]["n"] > 100
    from core.formats import Session
    import eval as evaluation
    from eval.truth import label_errors

    le = label_errors(Session.load(out), formats.load_labels(Session.load(out)))
    # the labelling pipeline on a clean synthetic scan: gt_tools measured ~0.3 deg / ~2 mm
    assert le["overall"]["rot_err_median_deg"] < 1.0 and le["overall"]["trans_err_median_cm"] < 0.5
    t0 = time.perf_counter()
    r = runner.invoke(app, ["demo", str(out)])
    assert r.exit_code == 0, r.output
    assert sum(line.endswith(" current") for line in r.output.splitlines()) >= 5  # nothing redone
    assert time.perf_counter() - t0 < 60
