"""`cli.py run`: the stages' wiring and stamps, with the heavy stages replaced by recorders that
write their outputs (the real chain runs in the demo test); bad input to run/demo."""
import itertools
import json
import os

import pytest
from typer.testing import CliRunner

import eval as evaluation
import gt_tools
import recon
from cli import app
from eval_scene import make_session

runner = CliRunner()


@pytest.fixture()
def fake_stages(monkeypatch):
    calls = []
    serial = itertools.count()

    def write(path, obj):  # each run writes new content, as a real stage would from changed inputs
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**obj, "run": next(serial)}))

    def fake_recon(root, cfg=None, progress=None):
        calls.append("recon")
        write(root / "recon" / "trajectory.json", {"frames": []})
        write(root / "recon" / "mesh.ply", {})

    def fake_object(root, reference, picks=None, cfg=None, progress=None):
        calls.append("object")
        write(root / "gt" / "object.json", {"reference_mesh": str(reference)})

    def fake_part(root, name, cls, **kw):
        calls.append(f"part {name}")
        write(root / "gt" / "parts" / f"{name}.json", {"name": name, "class": cls, "size_m": [0.1, 0.1, 0.1]})

    def fake_labels(root, cfg=None, progress=None):
        calls.append("labels")
        for p in sorted((root / "gt" / "parts").glob("*.json")):
            write(root / "gt" / "labels" / p.name, {"part": p.stem, "class": "slider_drawer", "frames": []})

    def fake_eval(root, cfg=None, checkpoint=None, progress=None, **kw):
        calls.append("eval")
        write(root / "eval" / "scores.json", {"summary": {"per_class": {}, "mean_over_classes": {}, "overall": {"n": 0}},
                                              "method": "fake", "skipped": []})
        write(root / "eval" / "report.html", {})
        for name in ("predictions.json", "predictions_network.json"):  # the model's poses (eval's outputs)
            write(root / "eval" / name, {})

    monkeypatch.setattr(recon, "run", fake_recon)
    monkeypatch.setattr(gt_tools, "run_object", fake_object)
    monkeypatch.setattr(gt_tools, "run_part", fake_part)
    monkeypatch.setattr(gt_tools, "run_labels", fake_labels)
    monkeypatch.setattr(evaluation, "run", fake_eval)
    return calls


def later(path, text=None):
    """Rewrite a file (new content: stamps compare contents) with a visibly later modification time."""
    st = path.stat()
    if text is not None:
        path.write_text(text)
    else:
        path.write_bytes(path.read_bytes() + b"\0")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def test_run_skips_current_stages_and_redoes_what_changed(tmp_path, fake_stages, monkeypatch):
    root = tmp_path / "s"
    make_session(root, n_frames=3)
    (root / "reference").mkdir()
    ref = root / "reference" / "object.ply"
    ref.write_text("mesh")
    ann = root / "reference" / "link_annotation_gapartnet.json"
    ann.write_text("[]")
    (root / "reference" / "parts").mkdir()
    (root / "reference" / "parts" / "knob.ply").write_text("part mesh")
    args = ["run", str(root), "--reference", str(ref), "--part", "drawer:slider_drawer",
            "--part", "knob:hinge_knob:mesh=reference/parts/knob.ply"]

    def go(*extra):
        fake_stages.clear()
        r = runner.invoke(app, args + list(extra))
        assert r.exit_code == 0, r.output
        return list(fake_stages), r.output

    everything = ["recon", "object", "part drawer", "part knob", "labels", "eval"]
    assert go()[0] == everything
    calls, out = go()
    assert calls == [] and sum(l.endswith(" current") for l in out.splitlines()) == 6  # nothing redone
    # the evaluator's code changed (a digest of eval/, safag/, core/): eval redoes, nothing before it
    import pipeline.run as pipeline_run

    digest = pipeline_run.code_digest
    with monkeypatch.context() as m:
        m.setattr(pipeline_run, "code_digest", lambda *pkgs: digest(*pkgs) + ("x" if "eval" in pkgs else ""))
        assert go()[0] == ["eval"]
        assert go()[0] == []
    assert go()[0] == ["eval"]  # and back
    later(root / "depth" / "000001.png")
    # a captured frame changed: everything that depends on it redoes (not the annotation's box)
    assert go()[0] == ["recon", "object", "part knob", "labels", "eval"]
    later(ref, "mesh v2")
    # a new reference: the object, the part placed through it (mesh) and what follows; not the
    # part whose box comes from the annotation file
    assert go()[0] == ["object", "part knob", "labels", "eval"]
    later(ann, "[ ]")
    assert go()[0] == ["part drawer", "labels", "eval"]
    cfg = tmp_path / "eval.json"
    cfg.write_text(json.dumps({"n_gallery": 2}))
    assert go("--eval-config", str(cfg))[0] == ["eval"]  # a setting of eval only
    assert go("--eval-config", str(cfg))[0] == []
    (root / "gt" / "labels" / "knob.json").unlink()
    assert go("--eval-config", str(cfg))[0] == ["labels", "eval"]  # an output went missing
    assert go("--eval-config", str(cfg), "--force")[0] == everything


def test_run_and_demo_bad_input(tmp_path, fake_stages):
    root = tmp_path / "s"
    make_session(root, n_frames=2)
    ref = tmp_path / "ref.ply"
    ref.write_text("mesh")
    cases = [
        (["--reference", str(tmp_path / "no.ply"), "--part", "d:slider_drawer:mesh=" + str(ref)], "reference mesh not found"),
        (["--reference", str(ref), "--part", "d:no_such_class:mesh=" + str(ref)], "unknown GAPart class"),
        (["--reference", str(ref), "--part", "d"], "NAME:CLASS"),
        (["--reference", str(ref), "--part", "d:slider_drawer:colour=red"], "key=value"),
        (["--reference", str(ref), "--part", "d:slider_drawer"], "not found"),  # no reference/ files to default to
        (["--reference", str(ref), "--part", "d:slider_drawer:mesh=" + str(ref), "--checkpoint", str(tmp_path / "x.pt")],
         "checkpoint not found"),
    ]
    for extra, needle in cases:
        r = runner.invoke(app, ["run", str(root), *extra])
        assert r.exit_code == 1 and needle in r.output and "Traceback" not in r.output, (extra, r.output)
    assert fake_stages == [] and not (root / "recon").exists()  # refused before any stage ran
    r = runner.invoke(app, ["demo", str(root)])  # a session demo did not make is not overwritten
    assert r.exit_code == 1 and "did not make" in r.output
    assert (root / "session.json").is_file() and len(list((root / "depth").iterdir())) == 2
