"""The gt commands end to end on a small synthetic session with known truth (gt_fixture), through
the CLI, plus bad input: each a clear error, exit code 1, nothing already written lost."""
import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

import cli
from core.io import write_json_atomic
from core.pose_errors import pose_errors
from core.se3 import inv_T, make_T, rot_axis_angle, transform_points
from gt_fixture import make_session, recon_T_wo, simulated_picks

runner = CliRunner()


def invoke(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


@pytest.fixture(scope="module")
def sess(tmp_path_factory):
    root = tmp_path_factory.mktemp("gt") / "s"
    truth = make_session(root)
    return root, truth


def _hinge_hint(tmp, T_op, size):
    ends = transform_points(T_op, np.array([[-size[0] / 2, -size[1] / 2, 0], [size[0] / 2, -size[1] / 2, 0]]))
    p = tmp / "hints.json"
    write_json_atomic(p, {"hinge": ends.tolist()})
    return p


@pytest.fixture(scope="module")
def labelled(sess, tmp_path_factory):
    """object (automatic), the three parts three ways, labels: the normal flow."""
    root, truth = sess
    tmp = tmp_path_factory.mktemp("in")
    r = invoke("gt", "object", root, "--reference", root / "reference/object.ply")
    assert r.exit_code == 0, r.output
    door, handle, knob = truth["parts"]
    r = invoke("gt", "part", root, "--name", "door", "--class", "hinge_door", "--mesh", root / "reference/parts/door.ply",
               "--picks", _part_picks(tmp, door), "--hints", _hinge_hint(tmp, door[2], door[3]))
    assert r.exit_code == 0, r.output
    r = invoke("gt", "part", root, "--name", "handle", "--class", "line_fixed_handle",
               "--gapartnet-annotation", root / "reference/link_annotation_gapartnet.json", "--link", "link_handle")
    assert r.exit_code == 0, r.output
    ex = tmp / "extract.json"
    top = transform_points(knob[2], np.array([[0.015, 0, 0.01], [-0.01, 0.012, 0.01], [-0.01, -0.012, 0.01]]))
    write_json_atomic(ex, {"points": top.tolist(), "margin_m": 0.02, "depth_band_m": 0.025, "normal_tol_deg": 95})
    r = invoke("gt", "part", root, "--name", "knob", "--class", "hinge_knob", "--extract", ex)
    assert r.exit_code == 0, r.output
    r = invoke("gt", "labels", root)
    assert r.exit_code == 0, r.output
    return root, truth


def _part_picks(tmp, part):
    _, _, T_op, _, m = part
    rng = np.random.default_rng(7)
    v = np.asarray(m.vertices)
    sel = np.array([v[np.argmax(v @ d)] for d in ([1, 1, 1], [-1, 1, 1], [1, -1, 1], [1, 1, -1], [-1, -1, -1])])
    p = tmp / f"picks_{part[0]}.json"
    write_json_atomic(p, {"pairs": [{"reference": a.tolist(), "scene": {"object": (transform_points(T_op, a[None])[0]
                                                                                    + rng.normal(0, 0.0017, 3)).tolist()}}
                                    for a in sel]})
    return p


def test_object_automatic_matches_truth(labelled):
    root, truth = labelled
    obj = json.loads((root / "gt/object.json").read_text())
    e = pose_errors(np.asarray(obj["T_wo"]), recon_T_wo(truth), "slider_drawer")
    # 1 mm depth noise, perfect trajectory: registration is well inside the 2 deg / 5 mm success bar
    assert e["rot_err_deg"] < 0.5 and e["trans_err_m"] < 0.002, e
    assert obj["suspect"] is False and obj["fitness"] > 0.95


def test_part_definitions_match_truth(labelled):
    root, truth = labelled
    for name, cls, T_op, size, _ in truth["parts"]:
        p = json.loads((root / f"gt/parts/{name}.json").read_text())
        e = pose_errors(np.asarray(p["T_op"]), T_op, cls)
        # exact geometry: SVD+ICP / annotation / extraction each recover the box to < 0.5 deg, 1 mm
        assert e["rot_err_deg"] < 0.5 and e["trans_err_m"] < 0.001, (name, p["method"], e)
        if p["method"] != "extract":  # an extracted top face cannot know the knob's height
            assert np.allclose(p["size_m"], size, atol=0.001), (name, p["size_m"], size)


def test_labels_compose_to_truth_and_check_depth(labelled):
    root, truth = labelled
    for name, cls, T_op, _, _ in truth["parts"]:
        lab = json.loads((root / f"gt/labels/{name}.json").read_text())
        assert len(lab["frames"]) == len(truth["T_wc"])
        for f in lab["frames"]:
            T_gt = inv_T(truth["T_wc"][f["index"]]) @ truth["T_wo"] @ T_op  # frame-invariant truth
            e = pose_errors(np.asarray(f["T_cp"]), T_gt, cls)
            assert e["rot_err_deg"] < 0.5 and e["trans_err_m"] < 0.002, (name, f["index"], e)
            if f["visible_px"] >= 50:  # 1 mm noise: median |diff| ~0.7 mm, far under the 4 mm flag
                assert f["depth_residual_mm"] < 2.0 and not f["flagged"], (name, f)
        vis = [f["visible_px"] for f in lab["frames"]]
        assert max(vis) > 200
        assert (min(vis) == 0) == (name != "knob")  # front parts hide from the back; the top knob never
        assert lab["summary"]["flagged_frames"] == []


def test_masks_and_bop_export_read_back(labelled):
    root, truth = labelled
    bop = root / "gt/bop"
    cam = json.loads((bop / "scene_camera.json").read_text())
    sg = json.loads((bop / "scene_gt.json").read_text())
    info = json.loads((bop / "scene_gt_info.json").read_text())
    ids = json.loads((bop / "obj_ids.json").read_text())
    names = {v["part"]: int(k) for k, v in ids.items()}
    assert set(names) == {"door", "handle", "knob"}
    for im, entries in sg.items():
        i = int(im)
        K = np.asarray(cam[im]["cam_K"]).reshape(3, 3)
        assert np.allclose(K[0, 0], 280.0) and cam[im]["depth_scale"] == pytest.approx(0.25)  # mm per unit
        T_cw = make_T(np.asarray(cam[im]["cam_R_w2c"]).reshape(3, 3), np.asarray(cam[im]["cam_t_w2c"]) / 1000)
        T_wc_recon = inv_T(truth["T_wc"][0]) @ truth["T_wc"][i]
        assert np.allclose(inv_T(T_cw), T_wc_recon, atol=1e-6)
        for e, inf in zip(entries, info[im]):
            name = next(n for n, k in names.items() if k == e["obj_id"])
            part = next(p for p in truth["parts"] if p[0] == name)
            T_m2c = make_T(np.asarray(e["cam_R_m2c"]).reshape(3, 3), np.asarray(e["cam_t_m2c"]) / 1000)
            T_gt = inv_T(truth["T_wc"][i]) @ truth["T_wo"] @ part[2]
            assert pose_errors(T_m2c, T_gt, part[1])["trans_err_m"] < 0.002
            mask = cv2.imread(str(root / f"gt/masks/{name}/{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert int((mask > 0).sum()) == inf["px_count_visib"]
            assert inf["px_count_visib"] <= inf["px_count_all"]
            if inf["px_count_visib"]:
                x, y, w, h = inf["bbox_visib"]
                ys, xs = np.nonzero(mask)
                assert (xs.min(), ys.min(), xs.max() - x + 1, ys.max() - y + 1) == (x, y, w, h)


def test_object_with_picks_and_pixel_picks(sess, tmp_path):
    root, truth = sess
    work = tmp_path / "s"
    shutil.copytree(root, work)
    picks = simulated_picks(truth, n=5, seed=1)
    # replace two world picks by pixel picks in frame 0 (its camera is the recon world)
    d0 = cv2.imread(str(work / "depth/000000.png"), cv2.IMREAD_UNCHANGED) * 0.00025
    from gt_fixture import CAM

    pts_c, pix = CAM.back_project(d0, stride=7)
    dist = __import__("gt_tools.register", fromlist=["x"]).SurfaceDistance(truth["mesh"])
    on_obj = dist(transform_points(inv_T(recon_T_wo(truth)), pts_c)) < 0.002
    for k, j in enumerate(np.nonzero(on_obj)[0][[10, -10]]):
        p_o = transform_points(inv_T(recon_T_wo(truth)), pts_c[j][None])[0]
        picks["pairs"][k] = {"reference": p_o.tolist(), "scene": {"frame": 0, "pixel": pix[j].tolist()}}
    write_json_atomic(tmp_path / "p.json", picks)
    r = invoke("gt", "object", work, "--reference", work / "reference/object.ply", "--picks", tmp_path / "p.json")
    assert r.exit_code == 0, r.output
    obj = json.loads((work / "gt/object.json").read_text())
    assert obj["method"] == "picks_svd+icp"
    e = pose_errors(np.asarray(obj["T_wo"]), recon_T_wo(truth), "slider_drawer")
    assert e["rot_err_deg"] < 0.5 and e["trans_err_m"] < 0.002, e
    # the residual separates a wrong pose from a right one: tilt T_wo by 3 deg about the object's x
    # (the front-top handle moves ~11 mm along its surface normal; depth only sees normal motion)
    T_bad = np.asarray(obj["T_wo"]) @ make_T(rot_axis_angle([1, 0, 0], np.radians(3)))
    write_json_atomic(work / "gt/object.json", {**obj, "T_wo": T_bad.tolist()})
    r = invoke("gt", "part", work, "--name", "handle", "--class", "line_fixed_handle",
               "--gapartnet-annotation", work / "reference/link_annotation_gapartnet.json", "--link", "link_handle")
    assert r.exit_code == 0, r.output
    r = invoke("gt", "labels", work)
    assert r.exit_code == 0 and "are flagged (their reasons are in" in r.output, r.output
    lab = json.loads((work / "gt/labels/handle.json").read_text())
    res = [f["depth_residual_mm"] for f in lab["frames"] if f["visible_px"] >= 50]
    assert np.median(res) > 4.0 and lab["summary"]["flagged_frames"], res  # vs ~0.7 mm when right


def test_wrong_reference_is_flagged(sess, tmp_path):
    """A reference that is not the object: the tool says the registration looks wrong."""
    root, _ = sess
    work = tmp_path / "s"
    shutil.copytree(root, work, ignore=shutil.ignore_patterns("gt"))
    wrong = trimesh.creation.cylinder(radius=0.12, height=0.2)
    wrong.apply_translation([0, 0, 0.1])
    wrong.export(tmp_path / "wrong.ply")
    r = invoke("gt", "object", work, "--reference", tmp_path / "wrong.ply")
    assert r.exit_code == 0
    assert "registration looks wrong" in r.output and "--picks" in r.output
    assert json.loads((work / "gt/object.json").read_text())["suspect"] is True


# ---- bad input --------------------------------------------------------------------------------

@pytest.fixture()
def done(labelled, tmp_path):
    """A copy of the labelled session; returns (root, snapshot of gt/ files)."""
    work = tmp_path / "s"
    shutil.copytree(labelled[0], work)
    snap = {p: p.read_bytes() for p in (work / "gt").rglob("*") if p.is_file()}
    return work, snap


def _fails(result, *words):
    assert result.exit_code == 1, result.output
    for w in words:
        assert w in result.output, result.output


def _unchanged(snap):
    for p, b in snap.items():
        assert p.read_bytes() == b, f"{p} changed"


def test_too_few_and_collinear_picks(done, tmp_path):
    work, snap = done
    write_json_atomic(tmp_path / "two.json", {"pairs": [{"reference": [0, 0, 0], "scene": {"world": [0, 0, 0]}}] * 2})
    _fails(invoke("gt", "object", work, "--reference", work / "reference/object.ply", "--picks", tmp_path / "two.json"),
           "at least 3")
    line = {"pairs": [{"reference": [0.1 * k, 0, 0], "scene": {"world": [0.1 * k, 0.2, 0.5]}} for k in range(4)]}
    write_json_atomic(tmp_path / "line.json", line)
    _fails(invoke("gt", "object", work, "--reference", work / "reference/object.ply", "--picks", tmp_path / "line.json"),
           "collinear")
    (tmp_path / "bad.json").write_text("{not json")
    _fails(invoke("gt", "object", work, "--reference", work / "reference/object.ply", "--picks", tmp_path / "bad.json"),
           "bad.json", "not valid JSON")
    _unchanged(snap)


def test_mesh_without_faces_unknown_class_missing_link(done, tmp_path):
    work, snap = done
    pc = trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3)))
    pc.export(tmp_path / "cloud.ply")
    _fails(invoke("gt", "object", work, "--reference", tmp_path / "cloud.ply"), "cloud.ply", "no faces")
    _fails(invoke("gt", "part", work, "--name", "x", "--class", "hinge_door", "--mesh", tmp_path / "cloud.ply"), "no faces")
    _fails(invoke("gt", "part", work, "--name", "x", "--class", "door_thing", "--gapartnet-annotation",
                  work / "reference/link_annotation_gapartnet.json", "--link", "link_door"), "unknown GAPart class", "hinge_door")
    _fails(invoke("gt", "part", work, "--name", "x", "--class", "hinge_door", "--gapartnet-annotation",
                  work / "reference/link_annotation_gapartnet.json", "--link", "link_nope"), "no link named", "link_door")
    _fails(invoke("gt", "part", work, "--name", "x", "--class", "slider_drawer", "--gapartnet-annotation",
                  work / "reference/link_annotation_gapartnet.json", "--link", "link_door"), "is a 'hinge_door'")
    _fails(invoke("gt", "part", work, "--name", "x", "--class", "hinge_door", "--mesh", work / "reference/parts/door.ply"),
           "hinge hint")
    assert not (work / "gt/parts/x.json").exists()
    _unchanged(snap)


def test_session_without_reconstruction(sess, tmp_path):
    root, _ = sess
    work = tmp_path / "s"
    shutil.copytree(root, work, ignore=shutil.ignore_patterns("recon", "gt"))
    _fails(invoke("gt", "object", work, "--reference", work / "reference/object.ply"), "no reconstruction yet", "recon")
    _fails(invoke("gt", "labels", work), "no reconstruction yet")
    assert not (work / "gt").exists()


def test_labels_need_object_and_parts_and_pick_needs_display(done, tmp_path, monkeypatch):
    work, snap = done
    no_parts = tmp_path / "np"
    shutil.copytree(work, no_parts, ignore=shutil.ignore_patterns("parts"))
    _fails(invoke("gt", "labels", no_parts), "no parts defined")
    (no_parts / "gt/object.json").unlink()
    _fails(invoke("gt", "labels", no_parts), "gt object")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _fails(invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "p.json"),
           "no display", "pairs")
    _unchanged(snap)


def test_pick_writes_picks_and_extract_files(done, tmp_path, monkeypatch):
    """Under a display the viewer's picked points become a picks / extract file (viewer stubbed:
    the editing window needs a person)."""
    import gt_tools.pick as pick

    work, _ = done
    pts = {"object.ply": np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.05]]),
           "mesh.ply": np.array([[1, 0, 0], [1.1, 0, 0], [1, 0.1, 0.05]])}
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(pick, "pick_points", lambda path, title: pts[path.name])
    (work / "recon/mesh.ply").write_bytes(b"")  # the stub never reads it
    r = invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "p.json")
    assert r.exit_code == 0, r.output
    d = json.loads((tmp_path / "p.json").read_text())
    assert [p["scene"]["world"] for p in d["pairs"]] == pts["mesh.ply"].tolist()
    from gt_tools.picks import load_picks

    assert len(load_picks(tmp_path / "p.json")) == 3  # a valid picks file
    r = invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "e.json",
               "--mode", "extract")
    assert r.exit_code == 0 and json.loads((tmp_path / "e.json").read_text())["points"] == pts["object.ply"].tolist()
    pts["mesh.ply"] = pts["mesh.ply"][:2]
    _fails(invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "q.json"),
           "same order")
    assert not (tmp_path / "q.json").exists()


def test_pick_part_mode(done, tmp_path, monkeypatch):
    import gt_tools.pick as pick

    work, _ = done
    pts = {"door.ply": np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0.0]]),
           "object.ply": np.array([[1, 0, 0], [1.1, 0, 0], [1, 0.1, 0.0]])}
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(pick, "pick_points", lambda path, title: pts[path.name])
    _fails(invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "p.json",
                  "--mode", "part"), "--part-mesh")
    r = invoke("gt", "pick", work, "--reference", work / "reference/object.ply", "--out", tmp_path / "p.json",
               "--mode", "part", "--part-mesh", work / "reference/parts/door.ply")
    assert r.exit_code == 0, r.output
    from gt_tools.picks import load_picks, resolve_object

    src, dst = resolve_object(load_picks(tmp_path / "p.json"), tmp_path / "p.json")
    assert np.allclose(src, pts["door.ply"]) and np.allclose(dst, pts["object.ply"])


def test_part_and_pick_without_their_options_are_one_line(tmp_path):
    """--name/--class (gt part) and --reference/--out (gt pick) are optional only for --web."""
    r = CliRunner().invoke(cli.app, ["gt", "part", str(tmp_path), "--extract", str(tmp_path / "e.json")])
    assert r.exit_code == 1 and "give --name and --class" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli.app, ["gt", "pick", str(tmp_path)])
    assert r.exit_code == 1 and "give --reference MESH and --out FILE.json" in r.output
