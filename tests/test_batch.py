"""`batch`: the manifest, the summary's pooling, and a real run on a 2-worker LocalCluster over three
tiny synthetic sessions, one of them broken."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner
from pathlib import Path

from cli import app
from core.errors import ToolkitError
from pipeline import run as pipeline
from pipeline.batch_summary import pool_methods
from pipeline.manifest import load_manifest

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]
# a 24-frame orbit at quarter resolution (~20 s per session): 15 deg a frame; at 16 frames (22.5 deg, past
# max_step_deg) tracking failed on most frames and seed 2 went through only by repeated global registration
SCENE, FRAMES, SCALE = "storage_box", 24, 0.25


def _capture(root, seed):
    import synth

    synth.run(root, scene=SCENE, frames=FRAMES, seed=seed, cfg=synth.SynthConfig(resolution_scale=SCALE))


@pytest.fixture(scope="module")
def captured(tmp_path_factory):
    base = tmp_path_factory.mktemp("captures")
    for seed in (1, 2):
        _capture(base / f"s{seed}", seed)
    return base


def _minimal_session(root):
    """A folder that passes the manifest's checks (session.json, a reference, an annotation)."""
    (root / "reference").mkdir(parents=True)
    (root / "session.json").write_text("{}")
    (root / "reference" / "object.ply").write_text("ply")
    (root / "reference" / "link_annotation_gapartnet.json").write_text(json.dumps(
        [{"link_name": "drawer_0", "category": "slider_drawer", "is_gapart": True},
         {"link_name": "base", "category": "none", "is_gapart": False}]))


def test_manifest_json_yaml_csv_give_the_same_items(tmp_path):
    for name in ("a", "b"):
        _minimal_session(tmp_path / name)
    (tmp_path / "mesh.ply").write_text("ply")
    (tmp_path / "m.json").write_text(json.dumps({
        "defaults": {"config": {"labels": {"residual_flag_mm": 5.0}}},
        "sessions": [{"session": "a"}, {"session": "b", "name": "bee", "reference": "mesh.ply",
                                        "parts": ["h:line_fixed_handle:mesh=reference/object.ply"],
                                        "config": {"labels": {"frame_stride": 2}}}]}))
    (tmp_path / "m.yaml").write_text(
        "defaults:\n  config: {labels: {residual_flag_mm: 5.0}}\nsessions:\n  - session: a\n"
        "  - {session: b, name: bee, reference: mesh.ply, parts: ['h:line_fixed_handle:mesh=reference/object.ply'],\n"
        "     config: {labels: {frame_stride: 2}}}\n")
    a, b = load_manifest(tmp_path / "m.json")
    assert a.name == "a" and a.reference == tmp_path / "a" / "reference" / "object.ply"
    assert [(p.name, p.cls, p.link) for p in a.parts] == [("drawer_0", "slider_drawer", "drawer_0")]  # from the annotation
    assert b.name == "bee" and b.reference == tmp_path / "mesh.ply"
    assert b.parts[0].mesh == tmp_path / "b" / "reference" / "object.ply"  # part paths: relative to the session
    # defaults and the entry's own settings merge per field
    assert (a.configs["labels"].residual_flag_mm, a.configs["labels"].frame_stride) == (5.0, 1)
    assert (b.configs["labels"].residual_flag_mm, b.configs["labels"].frame_stride) == (5.0, 2)
    assert load_manifest(tmp_path / "m.yaml") == [a, b]
    (tmp_path / "m.csv").write_text("session,name,parts\na,,\nb,bee,h:line_fixed_handle:mesh=reference/object.ply\n")
    c_a, c_b = load_manifest(tmp_path / "m.csv")
    assert c_a.parts == a.parts and c_b.parts == b.parts and c_b.name == "bee"


@pytest.mark.parametrize("doc, message", [
    ({"sessions": [{"session": "a", "colour": 1}]}, "unknown key(s) ['colour']"),
    ({"sessions": [{"session": "a"}, {"session": "a", "name": "again"}]}, "have the same session"),
    ({"sessions": [{"session": "a"}, {"session": "nope"}]}, "[session 2] [session]"),
    ({"sessions": [{"session": "a", "config": {"recon": {"voxel": 1}}}]}, "[config.recon.voxel]: unknown setting"),
    ({"sessions": [{"session": "a", "config": {"labels": {"residual_flag_mm": "big"}}}]}, "residual_flag_mm"),
    ({"sessions": [{"session": "a", "parts": ["x:no_such_class"]}]}, "no_such_class"),
    ({"sessions": []}, "lists no session"),
    ({"defaults": {"session": "a"}, "sessions": [{"session": "a"}]}, "[defaults]"),
])
def test_bad_manifests_name_the_entry_and_key(tmp_path, doc, message):
    _minimal_session(tmp_path / "a")
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ToolkitError) as e:
        load_manifest(path)
    assert message in str(e.value) and str(path) in str(e.value)


def test_bad_manifest_files(tmp_path):
    (tmp_path / "m.yaml").write_text("sessions: [unclosed\n")
    with pytest.raises(ToolkitError, match="not valid YAML"):
        load_manifest(tmp_path / "m.yaml")
    (tmp_path / "m.txt").write_text("{}")
    with pytest.raises(ToolkitError, match="json, .yaml/.yml or .csv"):
        load_manifest(tmp_path / "m.txt")
    with pytest.raises(ToolkitError, match="manifest not found"):
        load_manifest(tmp_path / "none.json")
    _minimal_session(tmp_path / "a")
    (tmp_path / "a" / "reference" / "link_annotation_gapartnet.json").unlink()
    (tmp_path / "m.json").write_text(json.dumps([{"session": "a"}]))
    with pytest.raises(ToolkitError, match=r"\[session 1\].*link_annotation_gapartnet.json not found"):
        load_manifest(tmp_path / "m.json")


def _method(name, rows):
    """A scores.json method from (part, class, rot_err_deg) rows (translation 1 cm each)."""
    from eval.scoring import summarize_scores

    frames = [{"part": p, "class": c, "index": i, "flagged": False, "rot_err_deg": r, "rot_err_safag_deg": r,
               "trans_err_m": 0.01} for i, (p, c, r) in enumerate(rows)]
    return {"name": name, "summary": summarize_scores(frames, []), "frames": frames, "missing": []}


def test_pooling_over_sessions_and_the_spread():
    scored = {"s1": [_method("M", [("d", "slider_drawer", 2.0), ("d", "slider_drawer", 4.0), ("h", "line_fixed_handle", 1.0)])],
              "s2": [_method("M", [("d", "slider_drawer", 12.0)])],
              "s3": [_method("M", [("d", "slider_drawer", 30.0)]), _method("other", [("d", "slider_drawer", 7.0)])]}
    pooled = pool_methods(scored)
    m = pooled["M"]
    assert m["sessions"] == ["s1", "s2", "s3"] and pooled["other"]["sessions"] == ["s3"]
    # pooled: the 4 drawer frames together (mean 12), not the mean of the session means (3, 12, 30 -> 15)
    assert m["per_class"]["slider_drawer"]["n"] == 4
    assert m["per_class"]["slider_drawer"]["rot_err_deg"] == pytest.approx(12.0)
    assert m["spread"]["slider_drawer"]["sessions"] == 3
    assert m["spread"]["slider_drawer"]["rot_err_deg"] == {"min": 3.0, "median": 12.0, "max": 30.0}
    assert m["spread"]["line_fixed_handle"]["sessions"] == 1
    assert m["mean_over_classes"]["rot_err_deg"] == pytest.approx((12.0 + 1.0) / 2)


def _outputs(root):
    """What the chain computed: every label's per-frame poses and flags, and the scores of every method."""
    labels = {p.stem: json.loads(p.read_text()) for p in sorted((root / "gt" / "labels").glob("*.json"))}
    poses = {n: [(f["index"], f["T_cp"], f["flagged"]) for f in lab["frames"]] for n, lab in labels.items()}
    scores = json.loads((root / "eval" / "scores.json").read_text())
    return poses, [(m["name"], m["summary"]["per_class"]) for m in scores["methods"]]


def _pose_gaps(A, B) -> tuple[float, float]:
    """Largest rotation angle (deg) and translation distance (mm) between paired poses (4, 4)."""
    A, B = np.asarray([T for T in A if T is not None]), np.asarray([T for T in B if T is not None])
    cos = (np.einsum("nij,nij->n", A[:, :3, :3], B[:, :3, :3]) - 1) / 2
    return (float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()),
            float(1000 * np.linalg.norm(A[:, :3, 3] - B[:, :3, 3], axis=1).max()))


def test_batch_on_two_workers_matches_sequential_runs_and_reports_the_broken_session(captured, tmp_path):
    work = tmp_path / "batch"
    shutil.copytree(captured, work)
    broken = work / "s3"
    shutil.copytree(captured / "s1", broken)
    (broken / "depth" / "000005.png").write_bytes(b"\x89PNG truncated")  # a corrupt depth file
    manifest = work / "m.yaml"
    manifest.write_text("sessions:\n  - session: s1\n  - session: s2\n  - session: s3\n")

    r = runner.invoke(app, ["batch", str(manifest), "--workers", "2", "--out", str(work / "out")])
    assert r.exit_code == 1, r.output
    summary = json.loads((work / "out" / "summary.json").read_text())
    assert summary["cluster"]["workers"] == 2 and len(summary["worker_peak_rss_mb"]) == 2  # both workers took tasks
    assert [(f["name"], f["stage"]) for f in summary["failed"]] == [("s3", "recon")]
    assert "000005.png" in summary["failed"][0]["error"] and "FAILED s3 (recon)" in r.output
    ok = {s["name"]: s for s in summary["sessions"] if s["ok"]}
    assert sorted(ok) == ["s1", "s2"] and all(st["ran"] for s in ok.values() for st in s["stages"])
    assert "s3" in (work / "out" / "summary.html").read_text()

    for name in ("s1", "s2"):  # the same chain, one session after the other, as `run` on one thread (a worker's)
        seq = tmp_path / "seq" / name
        shutil.copytree(captured / name, seq)
        done = subprocess.run([sys.executable, "cli.py", "run", str(seq), "--reference", str(seq / "reference" / "object.ply"),
                               *[a for p in pipeline.parts_from_annotation(seq) for a in ("--part", f"{p.name}:{p.cls}")]],
                              cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-2000:]
        (b_poses, b_scores), (s_poses, s_scores) = _outputs(work / name), _outputs(seq)
        assert b_poses.keys() == s_poses.keys()
        for part in b_poses:
            assert [(i, fl) for i, _, fl in b_poses[part]] == [(i, fl) for i, _, fl in s_poses[part]]
            rot_deg, trans_mm = _pose_gaps([T for _, T, _ in b_poses[part]], [T for _, T, _ in s_poses[part]])
            # the stages run Open3D on one thread (core/repeatable.py), so a session repeats bit for
            # bit wherever it runs; 1e-4 deg absorbs arccos near 1 (1 ulp of the cosine is ~1e-6 deg)
            assert trans_mm < 1e-6 and rot_deg < 1e-4, (name, part, trans_mm, rot_deg)
        assert [n for n, _ in b_scores] == [n for n, _ in s_scores]
        for (_, b), (_, s) in zip(b_scores, s_scores):
            assert b.keys() == s.keys() and all(b[c]["n"] == s[c]["n"] for c in s)

    stamps = {p: p.stat().st_mtime_ns for p in work.glob("s[12]/**/.stamp-*.json")}
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:  # a running cluster
        r = runner.invoke(app, ["batch", str(manifest), "--scheduler", cluster.scheduler_address,
                                "--out", str(work / "out")])
    assert r.exit_code == 1, r.output  # s3 is still broken
    again = json.loads((work / "out" / "summary.json").read_text())
    assert again["ran_stages"] == 0 and "stages run: 0" in r.output  # the re-run redid nothing
    assert again["cluster"]["scheduler"] == cluster.scheduler_address
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["methods"].keys() == summary["methods"].keys()
