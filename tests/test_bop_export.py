"""`gt export bop` on two small labelled synthetic sessions with known truth (gt_fixture): every file
read back with readers written here from docs/bop.md (json, cv2, trimesh), not the exporter's own,
and checked against the truth; then re-export, stable ids, a session without labels."""
import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from typer.testing import CliRunner

import cli
from core.camera import PinholeCamera
from core.gapart import get_class
from core.io import write_json_atomic, write_png_atomic
from core.se3 import inv_T, make_T
from gt_fixture import CAM, DEPTH_SCALE_M, make_session, recon_T_wo
from gt_tools import run_labels
from gt_tools.bop import register_color_to_depth, stable_ids

runner = CliRunner()


def invoke(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


def _label(root, truth, pattern=False):
    """gt/object.json and gt/parts/ from the truth (door and knob with their meshes, the handle box
    only), then `gt labels`: a labelled session without the registration's run time."""
    write_json_atomic(root / "gt/object.json", {"reference_mesh": "reference/object.ply", "T_wo": recon_T_wo(truth)})
    for name, cls, T_op, size, _ in truth["parts"]:
        mesh = None if name == "handle" else f"reference/parts/{name}.ply"  # part meshes: in the part frame
        write_json_atomic(root / f"gt/parts/{name}.json", {"name": name, "class": cls, "T_op": T_op, "size_m": list(size),
                                                            "mesh": mesh, "T_o_mesh": T_op})
    if pattern:  # a colour that varies per pixel, to see where the rgb images come from
        u, v = np.meshgrid(np.arange(CAM.width_px), np.arange(CAM.height_px))
        img = np.stack([u % 256, v % 256, (u + v) % 200 + 30], -1).astype(np.uint8)
        for f in sorted((root / "color").glob("*.png")):
            write_png_atomic(f, img)
    run_labels(root)


def _tree_digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    base = tmp_path_factory.mktemp("bop")
    a, b, bare = base / "a", base / "b", base / "bare"
    ta = make_session(a, frames=6, seed=0, yaw_deg=35.0)
    tb = make_session(b, frames=5, seed=1, yaw_deg=-20.0)
    make_session(bare, frames=3, seed=2)
    _label(a, ta)
    _label(b, tb, pattern=True)
    door = json.loads((a / "gt/labels/door.json").read_text())  # a flagged frame, as `gt labels` writes one
    door["frames"][0].update(flagged=True, reasons=["depth residual 9.0 mm > 4.0 mm"])
    write_json_atomic(a / "gt/labels/door.json", door)
    sessions_before = {s: _tree_digest(s) for s in (a, b)}
    out = base / "out"
    r = invoke("gt", "export", "bop", out, a, b)
    assert r.exit_code == 0, r.output
    return {"a": a, "b": b, "bare": bare, "truth": {a: ta, b: tb}, "out": out, "base": base,
            "sessions_before": sessions_before}


def _json(path):
    return json.loads(path.read_text())


def _png(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def _scene_dirs(data):
    """{session root: scene folder} from the ids file (scene id -> session path)."""
    ids = _json(data["out"] / "gapart_ids.json")["scenes"]
    root = {str(s.resolve()): s for s in (data["a"], data["b"])}
    return {root[v["session"]]: data["out"] / "test" / f"{int(k):06d}" for k, v in ids.items() if v["in_dataset"]}


def _T_m2c(e):
    return make_T(np.asarray(e["cam_R_m2c"], float).reshape(3, 3), np.asarray(e["cam_t_m2c"], float))  # mm


def test_layout_models_and_ids(data):
    out = data["out"]
    for f in ("camera.json", "dataset_info.json", "artic_info.json", "gapart_ids.json", "test_targets_bop19.json",
              "models/models_info.json", "models_eval/models_info.json"):
        assert (out / f).is_file(), f
    ids = _json(out / "gapart_ids.json")
    assert [v["session"] for v in ids["scenes"].values()] == [str(data["a"].resolve()), str(data["b"].resolve())]
    objects = ids["objects"]  # both sessions hold the same cabinet: three objects, shared by both scenes
    assert sorted((v["class"], v["model"]) for v in objects.values()) == [
        ("hinge_door", "mesh"), ("hinge_knob", "mesh"), ("line_fixed_handle", "box")]
    info = _json(out / "models/models_info.json")
    box_ids = _json(out / "dataset_info.json")["box_models"]
    sizes_mm = {n: np.asarray(s) * 1000 for n, _, _, s, _ in data["truth"][data["a"]]["parts"]}
    for k, v in objects.items():
        ply = out / f"models/obj_{int(k):06d}.ply"
        assert (out / f"models_eval/{ply.name}").read_bytes() == ply.read_bytes()
        verts = np.asarray(trimesh.load(ply, process=False).vertices)
        name = {"hinge_door": "door", "hinge_knob": "knob", "line_fixed_handle": "handle"}[v["class"]]
        # the fixture's meshes fill their boxes exactly: the model spans its box in mm, centred
        # (1e-3 mm: the PLY's 0.1 um rounding)
        assert np.allclose(verts.min(0), -sizes_mm[name] / 2, atol=1e-3)
        assert np.allclose(verts.max(0), sizes_mm[name] / 2, atol=1e-3)
        e = info[k]
        assert np.allclose([e["min_x"], e["min_y"], e["min_z"]], verts.min(0), atol=1e-6)
        assert np.allclose([e["size_x"], e["size_y"], e["size_z"]], np.ptp(verts, 0), atol=1e-6)
        d = np.linalg.norm(verts[:, None] - verts[None], axis=-1).max()
        assert e["diameter"] == pytest.approx(d, abs=1e-6)
        assert (k in box_ids) == (v["model"] == "box")
    cam = _json(out / "camera.json")
    assert (cam["width"], cam["height"], cam["fx"], cam["depth_scale"]) == (320, 240, 280.0, pytest.approx(0.25))


def _ray_depth_mm(model, T_m2c, K, pixels):
    """z (mm) where the rays through (N, 2) pixel centres first meet the model posed by T_m2c (mm), inf
    where they miss: Moeller-Trumbore against every triangle, in the model frame."""
    d_c = np.linalg.solve(K, np.concatenate([pixels, np.ones((len(pixels), 1))], 1).T).T  # z = 1
    R, t = T_m2c[:3, :3], T_m2c[:3, 3]
    o, d = -R.T @ t, d_c @ R  # camera centre and ray directions in the model frame (d = R^T d_c)
    tri = np.asarray(model.vertices)[np.asarray(model.faces)]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d[:, None], e2[None])
    det = np.einsum("nmk,mk->nm", p, e1)
    s = o - tri[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.einsum("nmk,mk->nm", p, s) / det
        q = np.cross(s, e1)
        v = np.einsum("nk,mk->nm", d, q) / det
        z = np.einsum("mk,mk->m", q, e2)[None] / det  # the ray parameter: camera z, as d has z = 1
    hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (z > 0)
    return np.where(hit, z, np.inf).min(1)


def test_poses_project_onto_masks_and_depth(data):
    """Each model, posed by cam_R_m2c / cam_t_m2c (mm) and cam_K, is the truth's pose, its vertices
    project into its full mask, its silhouette is that mask, and where the part is visible its
    surface lies on the stored depth."""
    names = {p["obj_id"]: p["part"] for sc in _json(data["out"] / "artic_info.json").values() for p in sc["parts"]}
    checked = 0
    for root, sdir in _scene_dirs(data).items():
        truth = data["truth"][root]
        cams, gts, infos = (_json(sdir / f"{n}.json") for n in ("scene_camera", "scene_gt", "scene_gt_info"))
        assert sorted(map(int, gts)) == list(range(len(truth["T_wc"])))
        for im, entries in gts.items():
            i = int(im)
            K = np.asarray(cams[im]["cam_K"]).reshape(3, 3)
            depth_mm = _png(sdir / f"depth/{i:06d}.png").astype(float) * cams[im]["depth_scale"]
            for k, (e, inf) in enumerate(zip(entries, infos[im])):
                _, cls, T_op, _, _ = next(p for p in truth["parts"] if p[0] == names[e["obj_id"]])
                T_true = inv_T(truth["T_wc"][i]) @ truth["T_wo"] @ T_op  # true T_cp (m)
                T = _T_m2c(e)
                assert np.allclose(T[:3, :3], T_true[:3, :3], atol=1e-9)  # labels from the true poses: fp error only
                assert np.allclose(T[:3, 3], T_true[:3, 3] * 1000, atol=1e-6)
                model = trimesh.load(data["out"] / f"models/obj_{e['obj_id']:06d}.ply", process=False)
                full = _png(sdir / f"mask/{i:06d}_{k:06d}.png") > 0
                visib = _png(sdir / f"mask_visib/{i:06d}_{k:06d}.png") > 0
                assert int(full.sum()) == inf["px_count_all"] and int(visib.sum()) == inf["px_count_visib"]
                uvw = (np.asarray(model.vertices) @ T[:3, :3].T + T[:3, 3]) @ K.T
                uv = np.rint(uvw[:, :2] / uvw[:, 2:]).astype(int)
                inside = (uv[:, 0] >= 0) & (uv[:, 0] < CAM.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] < CAM.height_px)
                grown = cv2.dilate(full.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # vertices sit on the rim
                assert grown[uv[inside, 1], uv[inside, 0]].all(), (names[e["obj_id"]], i)
                near = cv2.dilate(full.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
                vs, us = np.nonzero(near)
                z = _ray_depth_mm(model, T, K, np.stack([us, vs], 1).astype(float))
                ours = np.zeros_like(full)
                ours[vs, us] = np.isfinite(z)
                # the silhouette is the mask, up to pixel centres on its edges (two ray casters)
                assert (ours ^ full).sum() <= max(3, 0.03 * full.sum()), (names[e["obj_id"]], i)
                on = visib[vs, us] & np.isfinite(z)
                if on.sum() < 30:
                    continue
                diff = np.abs(depth_mm[vs[on], us[on]] - z[on])
                # the fixture's depth noise is 1 mm (median |n| 0.67 mm, |n| > 4 mm: 6e-5) plus 0.25 mm steps;
                # rim pixels may see a side face: 95 % within 4 mm
                assert np.median(diff) < 1.0 and np.mean(diff < 4.0) > 0.95, (names[e["obj_id"]], i, np.median(diff))
                checked += 1
    assert checked >= 12


def test_depth_rgb_and_masks_are_the_sessions(data):
    from core.formats import Session

    for root, sdir in _scene_dirs(data).items():
        s = Session.load(root)
        gts, infos = _json(sdir / "scene_gt.json"), _json(sdir / "scene_gt_info.json")
        cams = _json(sdir / "scene_camera.json")
        for im, entries in gts.items():
            i = int(im)
            raw = _png(root / f"depth/{i:06d}.png")
            depth = _png(sdir / f"depth/{i:06d}.png")
            assert depth.dtype == np.uint16
            # the same millimetres (up to float rounding of the scale: 1e-9 mm)
            assert np.allclose(depth * cams[im]["depth_scale"], raw * s.depth_scale_m * 1000, rtol=0, atol=1e-9)
            rgb, color = _png(sdir / f"rgb/{i:06d}.png"), _png(root / f"color/{i:06d}.png")
            has = raw > 0  # T_kc is the identity here: the colour where there is depth, black elsewhere
            assert np.array_equal(rgb[has], color[has]) and not rgb[~has].any()
            assert np.allclose(cams[im]["depth_scale"], DEPTH_SCALE_M * 1000)
            for k, (e, inf) in enumerate(zip(entries, infos[im])):
                part = next(p["part"] for sc in _json(data["out"] / "artic_info.json").values()
                            for p in sc["parts"] if p["obj_id"] == e["obj_id"])
                ours = _png(sdir / f"mask_visib/{i:06d}_{k:06d}.png")
                theirs = _png(root / f"gt/masks/{part}/{i:06d}.png")
                assert np.array_equal(ours > 0, theirs > 0)
                if inf["px_count_visib"]:
                    ys, xs = np.nonzero(ours)
                    assert inf["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]


def test_symmetries_match_the_class_table(data):
    out = data["out"]
    info = _json(out / "models/models_info.json")
    for k, rec in _json(out / "gapart_ids.json")["objects"].items():
        cls = get_class(rec["class"])
        verts = np.asarray(trimesh.load(out / f"models/obj_{int(k):06d}.ply", process=False).vertices)
        tree = cKDTree(verts)
        disc = [np.asarray(S, float).reshape(4, 4) for S in info[k].get("symmetries_discrete", [])]
        want = [S for S in cls.discrete_syms if not np.allclose(S, np.eye(3))]
        if cls.axis_flip:
            want.append(np.diag([1.0, -1.0, -1.0]))  # the knob's flip about x (with z continuous: every in-plane flip)
        assert len(disc) == len(want) and all(np.allclose(S[:3, :3], W) for S, W in zip(disc, want))
        for S in disc:
            assert np.allclose(S[3], [0, 0, 0, 1]) and np.allclose(S[:3, 3], 0)
            # maps the model onto itself: every moved vertex on a vertex (1e-3 mm: the PLY's 0.1 um rounding)
            assert tree.query(verts @ S[:3, :3].T + S[:3, 3])[0].max() < 1e-3
        cont = info[k].get("symmetries_continuous", [])
        if cls.continuous_axis is None:
            assert cont == []
            continue
        assert len(cont) == 1 and np.allclose(cont[0]["axis"], np.eye(3)[cls.continuous_axis])
        assert np.allclose(cont[0]["offset"], 0)
        # a body of revolution about that axis: (distance to the axis, height) of every vertex recurs
        # after any turn; the 48-sided cylinder maps onto itself after 1/48 of a turn
        a = np.radians(7.5)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        assert tree.query(verts @ R.T)[0].max() < 1e-3


def test_articulation_and_quality_files(data):
    out = data["out"]
    artic = _json(out / "artic_info.json")
    dirs = _scene_dirs(data)
    for sid, sc in artic.items():
        assert {p["part"]: p["class"] for p in sc["parts"]} == {"door": "hinge_door", "handle": "line_fixed_handle",
                                                                "knob": "hinge_knob"}
        door = next(p for p in sc["parts"] if p["part"] == "door")
        assert door["joint"] == {"type": "revolute", "axis": [1.0, 0.0, 0.0], "origin_mm": [0.0, -150.0, 0.0]}
        gt = _json(out / f"test/{int(sid):06d}/scene_gt.json")
        assert {e["obj_id"] for es in gt.values() for e in es} == {p["obj_id"] for p in sc["parts"]}
    qa = _json(dirs[data["a"]] / "scene_gt_quality.json")
    gta = _json(dirs[data["a"]] / "scene_gt.json")
    for im in gta:
        assert [q["obj_id"] for q in qa[im]] == [e["obj_id"] for e in gta[im]]  # same order as scene_gt
    door0 = next(q for q in qa["0"] if q["part"] == "door")
    assert door0["flagged"] and door0["reasons"] == ["depth residual 9.0 mm > 4.0 mm"]
    assert all(not q["flagged"] for im, qs in qa.items() for q in qs if (im, q["part"]) != ("0", "door"))
    sid_a = int(dirs[data["a"]].name)
    targets = _json(out / "test_targets_bop19.json")
    clean = _json(out / "test_targets_bop19_unflagged.json")
    assert (sid_a, 0) in {(t["scene_id"], t["im_id"]) for t in targets}
    assert clean == [t for t in targets if (t["scene_id"], t["im_id"]) != (sid_a, 0)]


def test_reexport_same_bytes_stable_ids_sessions_untouched(data):
    a, b, base = data["a"], data["b"], data["base"]
    out2 = base / "out2"
    r = invoke("gt", "export", "bop", out2, a)
    assert r.exit_code == 0, r.output
    first = _json(out2 / "gapart_ids.json")
    r = invoke("gt", "export", "bop", out2, b, a)  # a session added (given first): a keeps its scene id
    assert r.exit_code == 0, r.output
    ids = _json(out2 / "gapart_ids.json")
    assert ids["scenes"]["1"]["session"] == str(a.resolve()) and ids["scenes"]["2"]["session"] == str(b.resolve())
    assert ids["objects"] == first["objects"]  # b brings no new part geometry
    snap = _tree_digest(out2)
    r = invoke("gt", "export", "bop", out2, a, b)
    assert r.exit_code == 0, r.output
    assert _tree_digest(out2) == snap  # same inputs: same bytes, whatever the order on the command line
    assert _tree_digest(data["out"] / "test/000001") == _tree_digest(out2 / "test/000001")
    assert not list(base.glob(".staging-*"))
    for s in (a, b):
        assert _tree_digest(s) == data["sessions_before"][s]  # nothing in a session changed


def test_session_without_labels_is_one_line_and_keeps_the_export(data):
    out = data["out"]
    before = _tree_digest(out)
    r = invoke("gt", "export", "bop", out, data["a"], data["bare"])
    assert r.exit_code == 1
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.output
    assert str(data["bare"]) in lines[0] and "gt labels" in lines[0]
    assert _tree_digest(out) == before
    r = invoke("gt", "export", "bop", data["base"] / "x", data["a"], "--split", "Test-1")
    assert r.exit_code == 1 and "--split" in r.output
    r = invoke("gt", "export", "bop", data["a"] / "bop", data["a"])
    assert r.exit_code == 1 and "outside every session" in r.output


def test_full_disk_keeps_the_previous_export(data):
    """A write that fails half-way (file size limit: as a full disk) is one line, and OUT is the
    previous export byte for byte (the new one was written aside)."""
    from conftest import run_cli

    out = data["out"]
    before = _tree_digest(out)
    r = run_cli("gt", "export", "bop", out, data["a"], data["b"], fsize_limit=20_000)  # a depth PNG is larger
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln[ln.index("error:"):] for ln in r.stderr.replace("\r", "\n").splitlines() if "error:" in ln]
    assert len(lines) == 1 and "File too large" in lines[0], r.stderr  # (the progress bar shares stderr)
    assert str(out) in lines[0] and ".staging" not in lines[0]  # names the output, not its staging copy
    assert _tree_digest(out) == before and not list(data["base"].glob(".staging-*"))


def test_register_color_to_depth_through_T_kc():
    """A wall at 1 m and a patch at 0.5 m seen by a depth camera and by a colour camera 5 cm to its
    right with other intrinsics; the colour image is painted from the scene's geometry."""
    cam_c = PinholeCamera(160, 120, 150.0, 150.0, 79.5, 59.5)
    cam_k = PinholeCamera(200, 150, 180.0, 180.0, 99.5, 74.5)
    t_kc = np.array([-0.05, 0.0, 0.0])  # p_k = p_c + t_kc: the colour camera's centre is at x = +5 cm in c
    (x0, x1), (y0, y1) = (-0.05, 0.03), (-0.04, 0.02)  # the patch at z = 0.5 m, depth-camera frame (m)

    def in_patch(x, y, margin=0.0):  # margin > 0: well inside; < 0: the patch grown
        return (x > x0 + margin) & (x < x1 - margin) & (y > y0 + margin) & (y < y1 - margin)

    def wall_colour(x_c, y_c):  # smooth: nearest-pixel sampling moves it by < 1 level
        return np.stack([np.zeros_like(x_c), 128 + 200 * y_c, 128 + 200 * x_c], -1)

    # the colour image: each colour pixel's ray from the colour camera's centre meets the patch or the wall
    uk, vk = np.meshgrid(np.arange(cam_k.width_px), np.arange(cam_k.height_px))
    dx, dy = (uk - cam_k.cx_px) / cam_k.fx_px, (vk - cam_k.cy_px) / cam_k.fy_px
    on_patch = in_patch(-t_kc[0] + 0.5 * dx, 0.5 * dy)
    color = np.where(on_patch[..., None], np.array([255.0, 0, 0]), wall_colour(-t_kc[0] + dx, dy))
    color = np.clip(np.rint(color), 0, 255).astype(np.uint8)
    # the depth image
    u, v = np.meshgrid(np.arange(cam_c.width_px), np.arange(cam_c.height_px))
    rx, ry = (u - cam_c.cx_px) / cam_c.fx_px, (v - cam_c.cy_px) / cam_c.fy_px  # the wall point: (rx, ry, 1)
    patch = in_patch(0.5 * rx, 0.5 * ry)
    depth = np.where(patch, 0.5, 1.0)
    depth[:, :10] = 0.0  # no reading
    out = register_color_to_depth(depth, color, cam_c, cam_k, make_T(t=t_kc))
    assert not out[:, :10].any()
    # a wall point is hidden from the colour camera when its segment to that camera's centre crosses
    # z = 0.5 m inside the patch; one colour pixel at 0.5 m is ~2.8 mm: leave 4 mm rims out
    mx, my = (rx - t_kc[0]) / 2, ry / 2
    uk_w = cam_k.fx_px * (rx + t_kc[0]) + cam_k.cx_px  # the wall point's colour pixel column
    wall = (depth == 1.0) & (uk_w > 1) & (uk_w < cam_k.width_px - 2)
    hidden = wall & in_patch(mx, my, 0.004)
    assert hidden.sum() > 40 and not out[hidden].any()
    clear = wall & ~in_patch(mx, my, -0.004)
    assert np.abs(out[clear].astype(int) - np.rint(wall_colour(rx, ry)[clear])).max() <= 2
    inner = patch & in_patch(0.5 * rx, 0.5 * ry, 0.004)
    assert inner.sum() > 100 and (out[inner] == [255, 0, 0]).all()


def test_stable_ids_keep_paths_then_digests():
    prev = {1: {"session": "/s/a", "digest": "x"}, 2: {"session": "/s/b", "digest": "y"},
            5: {"session": "/s/c", "digest": "z"}}  # 5: a session left out of the last export; 3, 4 retired
    wanted = [{"session": "/s/new", "digest": "n"}, {"session": "/moved/b", "digest": "y"},
              {"session": "/s/a", "digest": "x2"}]  # new; b moved (same digest); a re-labelled (same path)
    assert stable_ids(prev, wanted, (("session",), ("digest",))) == [6, 2, 1]  # new after the largest ever given
    assert stable_ids({}, wanted, (("session",),)) == [1, 2, 3]


def test_review_decisions_reach_the_export_and_the_sessions_bop_files(data, tmp_path):
    """gt/review.json (`gt review`): a rejected image leaves both target lists (its labels stay in
    scene_gt, marked in the quality file), an accepted flagged one becomes unflagged; `gt labels`
    leaves rejected frames out of the session's own gt/bop files."""
    from core import formats

    b = tmp_path / "b"
    shutil.copytree(data["b"], b)
    formats.write_review(formats.Session.load(b), {1: {"decision": "reject", "note": "handle box off"},
                                                   2: {"decision": "accept"}})
    out = tmp_path / "out"
    r = invoke("gt", "export", "bop", out, b)
    assert r.exit_code == 0, r.output
    scene = out / "test" / "000001"
    quality = _json(scene / "scene_gt_quality.json")
    assert all(q["review"] == "rejected" and q["flagged"] for q in quality["1"])
    assert all(q["review"] == "accepted" and not q["flagged"] for q in quality["2"])
    assert "1" in _json(scene / "scene_gt.json")  # the labels are still there, for whoever wants to see them
    for name in ("test_targets_bop19.json", "test_targets_bop19_unflagged.json"):
        ims = {t["im_id"] for t in _json(out / name)}
        assert 1 not in ims and {0, 2, 3, 4} <= ims, name
    run_labels(b)
    assert "1" not in _json(b / "gt" / "bop" / "scene_gt.json") and "2" in _json(b / "gt" / "bop" / "scene_gt.json")
