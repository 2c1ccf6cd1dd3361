"""synth: scenes and their canonical part frames, the L515-like noise, a short capture
checked against its own truth, determinism, interruption and the CLI."""
import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from synth import BOX_SIGNS, SynthConfig, build_scene, run
from synth.parts import FAMILIES
from synth.render import (ID_BODY, ID_PART0, ID_TABLE, l515_noise, noise_sigma_m, place_object,
                                  scan_trajectory, table_meshes)
from synth.scenes import SCENE_NAMES
from core.gapart import CLASS_NAMES
from core.se3 import inv_T, is_rigid, transform_points
from core.formats import Session
from gt_tools.register import SurfaceDistance

SMALL = SynthConfig(resolution_scale=0.25)  # 256x192 depth, 320x180 colour: a few frames in seconds
SEEDS = range(8)
MOUNTED = ("line_fixed_handle", "round_fixed_handle", "slider_button", "hinge_knob", "hinge_handle")


def without_part(scene, k) -> trimesh.Trimesh:
    """The object mesh minus part k (the surfaces the part is mounted on)."""
    m = scene.object_mesh
    return trimesh.Trimesh(m.vertices, m.faces[scene.face_part != k], process=False)


@pytest.fixture(scope="module")
def scenes():
    return {(n, s): build_scene(n, np.random.default_rng(s)) for n in SCENE_NAMES for s in SEEDS}


def test_all_classes_and_families_covered(scenes):
    seen = {}
    for (name, _), sc in scenes.items():
        assert len(sc.face_part) == len(sc.object_mesh.faces)
        assert set(np.unique(sc.face_part)) <= {-1, *range(len(sc.parts))}
        assert len({p.name for p in sc.parts}) == len(sc.parts)
        for p in sc.parts:
            assert p.cls in CLASS_NAMES and p.family in FAMILIES[p.cls]
            seen.setdefault(p.cls, set()).add(p.family)
    assert set(seen) == set(CLASS_NAMES)
    for cls, fams in seen.items():  # over 8 seeds every class shows at least two shape families
        assert len(fams) >= 2, (cls, fams)


def test_scene_required_classes_and_sizes(scenes):
    required = {"drawer_cabinet": {"slider_drawer"}, "storage_box": {"hinge_door"}, "laptop": {"hinge_lid", "slider_button"},
                "bucket": {"slider_lid", "round_fixed_handle", "hinge_handle"}, "button_panel": {"slider_button", "hinge_knob"}}
    for (name, _), sc in scenes.items():
        assert required[name] <= {p.cls for p in sc.parts}
        ext = sc.object_mesh.bounds
        assert abs(ext[0, 2]) < 1e-9, "object stands on z = 0"
        assert np.all(np.abs(ext[:, :2]) < 0.6), "fits the 1.2 x 0.8 m table"
        for p in sc.parts:
            if p.cls in ("line_fixed_handle", "hinge_handle"):
                assert 0.05 <= p.size_m[0] <= 0.35  # bars 5-15 cm, bucket bails up to 30 cm
            if p.cls == "line_fixed_handle":
                assert 0.019 <= p.size_m[2] <= 0.031  # 2-3 cm standoff
            if p.cls == "slider_button":
                assert 0.009 <= max(p.size_m[:2]) <= 0.031  # buttons 1-3 cm


def test_object_meshes_are_closed_with_outward_normals(scenes):
    for name in SCENE_NAMES:
        comps = scenes[(name, 0)].object_mesh.split(only_watertight=False)
        assert len(comps) > 3
        for c in comps:  # every component closed; a positive signed volume means outward normals
            assert c.is_watertight and c.volume > 0, name


def test_part_meshes_inside_their_boxes(scenes):
    for sc in scenes.values():
        for p in sc.parts:
            assert is_rigid(p.T_op)
            v = transform_points(inv_T(p.T_op), p.mesh.vertices)
            assert np.all(np.abs(v) <= p.size_m / 2 + 1e-6), p.name
            # the box is tight: every face of it is touched (the size is the part's true extent)
            np.testing.assert_allclose(v.max(0) - v.min(0), p.size_m, atol=1e-6)


def test_mounted_parts_sit_on_their_surface_and_face_out(scenes):
    """Handles, buttons, knobs, carry handles: the mounting surface is at -z (touching the host)
    and +z points away from it."""
    for sc in scenes.values():
        for k, p in enumerate(sc.parts):
            if p.cls not in MOUNTED:
                continue
            host = SurfaceDistance(without_part(sc, k))
            sx, sy, sz = p.size_m
            if p.cls == "hinge_handle":  # a bail is mounted at its two pivots, the bar's ends
                mount = [[-sx / 2, 0, -sz / 2], [sx / 2, 0, -sz / 2]]
            else:
                mount = [[0, 0, -sz / 2]]
            d_mount = host(transform_points(p.T_op, np.array(mount)))
            # 5 mm: a bail pivot sits on its boss 1-4 mm from the box edge (rod radius, boss end)
            assert d_mount.max() < 0.005, (sc.name, p.name, d_mount)
            out = transform_points(p.T_op, np.array([[0, 0, sz / 2 + 0.005]]))
            assert host(out)[0] > 0.005 + 0.3 * sz, (sc.name, p.name)  # (a bail: the lid is near)


def test_hinged_parts_hinge_at_minus_y_and_close_onto_the_body(scenes):
    """hinge_door / hinge_lid: rotating back about the canonical x axis through the -y edge brings
    the panel flat onto the body with z pointing out (door: +x_o, laptop lid: +z_o)."""
    from synth.parts import hinge_motion

    for sc in scenes.values():
        for k, p in enumerate(sc.parts):
            if p.cls not in ("hinge_door", "hinge_lid"):
                continue
            closed_normal = np.array([1.0, 0, 0]) if p.cls == "hinge_door" else np.array([0, 0, 1.0])
            x, z = p.T_op[:3, 0], p.T_op[:3, 2]
            assert abs(x @ closed_normal) < 1e-9  # the hinge axis lies in the closed front plane
            angle = np.arctan2(np.cross(closed_normal, z) @ x, z @ closed_normal)  # rotation closed -> now
            assert np.radians(10) < angle < np.radians(135), (sc.name, np.degrees(angle))
            M = hinge_motion(p, -angle)
            T_closed = M @ p.T_op
            np.testing.assert_allclose(T_closed[:3, 2], closed_normal, atol=1e-9)
            m = sc.object_mesh
            body = SurfaceDistance(trimesh.Trimesh(m.vertices, m.faces[sc.face_part < 0], process=False))
            sx, sy, sz = p.size_m
            # near the corners (4 mm in): over the box's walls (>= 12 mm thick) or the laptop's base
            inner = [[a * (sx / 2 - 0.004), b * (sy / 2 - 0.004), -sz / 2] for a in (-1, 1) for b in (-1, 1)]
            d = body(transform_points(T_closed, np.array(inner)))
            assert d.max() < 0.002, (sc.name, d)  # the closed panel's inner face lies on the body
            # and while open, the free edge (+y) is well away from the body, the hinge edge (-y) on it
            free = body(transform_points(p.T_op, np.array([[0, sy / 2, 0]])))[0]
            hinge = body(transform_points(p.T_op, np.array([[0, -sy / 2, -sz / 2]])))[0]
            # (opened >= 15 deg: the free edge is >= sy sin(15 deg) = 0.26 sy out)
            assert hinge < 0.003 and free > 0.2 * sy, (sc.name, hinge, free)


def test_drawers_and_lids_slide_along_their_axes(scenes):
    for (name, _), sc in scenes.items():
        body = sc.object_mesh.vertices[np.unique(sc.object_mesh.faces[sc.face_part < 0])]
        for p in sc.parts:
            if p.cls == "slider_drawer":
                np.testing.assert_allclose(p.T_op[:3, 0], [1, 0, 0], atol=1e-12)  # x out (front = +x_o)
                np.testing.assert_allclose(p.T_op[:3, 2], [0, 0, 1], atol=1e-12)  # z up
                front_x = p.T_op[0, 3] + p.size_m[0] / 2
                assert front_x >= body[:, 0].max() - 0.0045  # at or out of the front (the top overhangs 4 mm)
                assert p.T_op[0, 3] - p.size_m[0] / 2 < body[:, 0].max()  # its back is still inside
            if p.cls == "slider_lid":
                np.testing.assert_allclose(p.T_op[:3, 2], [0, 0, 1], atol=1e-12)  # z along the axis, up
                assert p.T_op[2, 3] - p.size_m[2] / 2 >= body[:, 2].max() - 1e-9  # resting on (or lifted off) the rim


def test_seed_varies_scene_and_state():
    a = build_scene("drawer_cabinet", np.random.default_rng(1))
    b = build_scene("drawer_cabinet", np.random.default_rng(2))
    c = build_scene("drawer_cabinet", np.random.default_rng(1))
    assert not np.allclose(a.object_mesh.extents, b.object_mesh.extents)
    np.testing.assert_array_equal(a.object_mesh.vertices, c.object_mesh.vertices)


def test_noise_grows_with_range_and_grazing_readings_go_missing():
    rng = np.random.default_rng(0)
    cfg = SynthConfig(speckle_drop_prob=0.0)
    shape = (200, 200)
    no_edges = np.zeros(shape, bool)
    stds = []
    for z in (0.3, 1.0, 2.0):
        d = l515_noise(np.full(shape, z, np.float32), np.ones(shape), no_edges, rng, cfg)
        assert np.all(d > 0)
        stds.append(np.std(d - z))
        # 40000 samples: the sample std is within 2 % of the model's (5 % allowed)
        assert abs(stds[-1] / noise_sigma_m(z, 1.0, cfg) - 1) < 0.05
    assert stds[0] < stds[1] < stds[2] and stds[2] > 3 * stds[0]
    cos = np.cos(np.radians(np.array([0, 60, 69, 76, 83, 88])))
    inc = np.broadcast_to(cos[:, None], (6, 5000))
    d = l515_noise(np.full(inc.shape, 0.6, np.float32), inc, np.zeros(inc.shape, bool), rng, cfg)
    missing = (d == 0).mean(1)
    assert missing[0] == 0 and missing[1] == 0 and missing[2] == 0  # below grazing_start_deg
    assert 0.3 < missing[3] < 0.7  # half-way up the ramp (76 of 70..82 deg)
    assert missing[4] == 1 and missing[5] == 1  # beyond grazing_full_deg
    # edges: about edge_drop_prob of the edge pixels are missing, some of the rest fly
    edge = np.zeros(shape, bool)
    edge[:, 100:102] = True
    dd = np.full(shape, 0.5, np.float32)
    dd[:, 101:] = 0.9  # a step from 0.5 to 0.9 m
    out = l515_noise(dd, np.ones(shape), edge, rng, cfg)
    assert abs((out[edge] == 0).mean() - cfg.edge_drop_prob) < 0.1
    assert np.all(out[~edge] > 0)
    fly = out[:, 100][(out[:, 100] > 0.52) & (out[:, 100] < 0.88)]
    assert len(fly) > 5  # flying pixels between foreground and background


def test_trajectory_orbits_the_target():
    cfg = SynthConfig()
    target = np.array([0.05, -0.02, 0.15])
    T = scan_trajectory(120, np.random.default_rng(3), cfg, target_w=target, object_radius_m=0.2)
    eye = T[:, :3, 3] - target
    az = np.unwrap(np.arctan2(eye[:, 1], eye[:, 0]))
    assert abs(abs(az[-1] - az[0]) - 2 * np.pi * 119 / 120) < 0.15  # one full turn
    elev = np.degrees(np.arcsin(eye[:, 2] / np.linalg.norm(eye, axis=1)))
    assert elev.min() > 17 and elev.max() < 53 and elev.max() - elev.min() > 20  # 20-50 deg, +- jitter
    r = np.linalg.norm(eye, axis=1)
    assert r.min() > 0.43 and r.max() < 0.72
    for Ti in T:  # the optical axis points at the target within the aim jitter (~1-3 degrees)
        ray = target - Ti[:3, 3]
        assert np.degrees(np.arccos(Ti[:3, 2] @ ray / np.linalg.norm(ray))) < 6
        assert is_rigid(Ti)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.05  # hand-held: a few cm per frame at 120 frames


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "s"
    s = run(out, "storage_box", 4, seed=5, cfg=SMALL)
    return out, s


def test_capture_writes_a_valid_session_with_truth(capture):
    out, _ = capture
    s = Session.load(out)
    assert len(s) == 4 and s.data["device"]["name"] == "synthetic L515"
    assert s.data["synthetic"]["scene"] == "storage_box" and s.data["synthetic"]["seed"] == 5
    assert (s.depth_camera.width_px, s.color_camera.width_px) == (256, 320)
    assert s.depth_scale_m == 0.00025
    gt = s.ground_truth
    assert len(gt["T_wc"]) == 4
    ob = gt["objects"][0]
    assert ob["mesh"] == "reference/object.ply" and (out / ob["mesh"]).is_file()
    classes = {p["class"] for p in ob["parts"]}
    assert "hinge_door" in classes
    for i in range(4):
        assert s.read_color(i).shape == (180, 320, 3)
        ids = __import__("cv2").imread(str(out / "truth" / "part_ids" / f"{i:06d}.png"), -1)
        assert ids.dtype == np.uint16 and ids.shape == (192, 256)
        assert {ID_TABLE, ID_PART0} <= set(np.unique(ids))  # table and the door in view
    # reference files: each part mesh in its own frame within its box; the annotation's boxes
    ann = json.loads((out / "reference" / "link_annotation_gapartnet.json").read_text())
    assert {a["link_name"] for a in ann} == {p["name"] for p in ob["parts"]} | {"body"}
    for p in ob["parts"]:
        m = trimesh.load(out / "reference" / "parts" / f"{p['name']}.ply", process=False)
        assert np.all(np.abs(m.vertices) <= np.array(p["size_m"]) / 2 + 1e-5)
        a = next(a for a in ann if a["link_name"] == p["name"])
        assert a["is_gapart"] and a["category"] == p["class"]
        v = np.array(a["bbox"])
        T = np.array(p["T_op"])
        # CONVENTIONS.md: x = dir(v1 - v0), y = dir(v1 - v2), z = dir(v0 - v4)
        for axis, (i, j) in enumerate(((1, 0), (1, 2), (0, 4))):
            e = v[i] - v[j]
            np.testing.assert_allclose(e / np.linalg.norm(e), T[:3, axis], atol=1e-9)
            assert abs(np.linalg.norm(e) - p["size_m"][axis]) < 1e-9
        np.testing.assert_allclose(v.mean(0), T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(v, transform_points(T, BOX_SIGNS * np.array(p["size_m"]) / 2), atol=1e-12)
    ref = trimesh.load(out / "reference" / "object.ply", process=False)
    assert len(ref.faces) > 100


def test_depth_agrees_with_the_true_geometry(capture):
    """Back-projected with the true T_wc, the measured points lie on the true table and object."""
    out, s = capture
    gt = s.ground_truth
    ob = gt["objects"][0]
    obj = trimesh.load(out / ob["mesh"], process=False)
    obj.apply_transform(np.array(ob["T_wo"]))
    table, _ = table_meshes(SMALL)
    near = SurfaceDistance(trimesh.util.concatenate([obj, table]))
    cam = s.depth_camera
    for i in range(len(s)):
        d = s.read_depth_m(i)
        p_c, _ = cam.back_project(d)
        keep = p_c[:, 2] < 1.2  # the object and table (the floor is past 1.2 m)
        dist = near(transform_points(np.array(gt["T_wc"][i]), p_c[keep]))
        assert keep.sum() > 0.3 * d.size
        # noise std at 0.5-1.2 m is 1.2-2.3 mm (x up to 4 when oblique); flying pixels are a few %
        assert np.median(dist) < 0.002, np.median(dist)
        assert np.mean(dist < 0.01) > 0.95
        assert 0.0 < np.mean(d == 0)  # some readings are missing (edges, grazing, sky)


def test_colour_is_seen_from_the_colour_camera(tmp_path):
    """Object pixels of the depth image, moved into the colour camera with T_kc, land on the
    object's colour; with T_kc taken as identity (a 1.4 cm error) many miss along one side."""
    import cv2

    s = run(tmp_path / "s", "drawer_cabinet", 2, seed=1, cfg=SMALL)
    np.testing.assert_allclose(np.array(s.data["synthetic"]["config"]["T_kc"]), s.T_kc)
    ref = trimesh.load(tmp_path / "s" / "reference" / "object.ply", process=False)
    rgb = np.median(ref.visual.face_colors[:, :3].astype(float), axis=0)
    assert rgb[1] > 1.2 * rgb[0] and rgb[1] > 1.2 * rgb[2], "this seed's cabinet is green (the table is brown)"
    cam, camk = s.depth_camera, s.color_camera
    misses = {"T_kc": 0, "identity": 0}
    for i in range(len(s)):
        ids = cv2.imread(str(tmp_path / "s" / "truth" / "part_ids" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        inner = cv2.erode((ids == ID_BODY).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # no edge pixels
        d = np.where(inner, s.read_depth_m(i), 0)
        p_c, _ = cam.back_project(d)
        col = s.read_color(i).astype(float)
        for name, T in (("T_kc", s.T_kc), ("identity", np.eye(4))):
            uv, _ = camk.project(transform_points(T, p_c))
            u = np.clip(np.round(uv).astype(int), 0, [camk.width_px - 1, camk.height_px - 1])
            b, g, r = col[u[:, 1], u[:, 0]].T
            misses[name] += int(np.sum(~((g > 1.1 * r) & (g > 1.1 * b))))
    # right: (almost) none miss; wrong: a ~4 px band along the silhouette's top and bottom
    assert misses["identity"] >= 15 and misses["T_kc"] <= 0.25 * misses["identity"], misses


def test_capture_is_deterministic_per_seed(capture, tmp_path):
    out, s = capture
    again = run(tmp_path / "a", "storage_box", 4, seed=5, cfg=SMALL)  # (the orbit spans the frame count)
    for i in range(4):
        np.testing.assert_array_equal(again.read_depth_raw(i), s.read_depth_raw(i))
        np.testing.assert_array_equal(again.read_color(i), s.read_color(i))
    other = run(tmp_path / "b", "storage_box", 1, seed=6, cfg=SMALL)
    assert not np.array_equal(other.read_depth_raw(0), s.read_depth_raw(0))


def test_interrupted_capture_leaves_a_valid_session(tmp_path):
    out = tmp_path / "s"

    def stop_after_two(i, n):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(out, "laptop", 5, seed=1, cfg=SMALL, progress=stop_after_two)
    s = Session.load(out)
    assert len(s) == 2 and len(s.ground_truth["T_wc"]) == 2
    # a re-run with overwrite redoes it cleanly, fewer frames leave no stale images
    s = run(out, "laptop", 1, seed=1, cfg=SMALL, overwrite=True)
    assert len(s) == 1 and sorted(p.name for p in (out / "depth").iterdir()) == ["000000.png"]
    assert sorted(p.name for p in (out / "truth" / "part_ids").iterdir()) == ["000000.png"]


def test_cli_capture_synth_and_bad_input(tmp_path):
    from cli import app

    runner = CliRunner()
    cfg = tmp_path / "small.json"
    cfg.write_text(json.dumps({"resolution_scale": 0.25}))
    out = tmp_path / "s"
    r = runner.invoke(app, ["capture", "synth", str(out), "--scene", "bucket", "--frames", "2", "--seed", "3",
                            "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert "2 frames of bucket" in r.output and "hinge_handle" in r.output
    before = (out / "session.json").read_text()
    r = runner.invoke(app, ["capture", "synth", str(out), "--frames", "1", "--config", str(cfg)])
    assert r.exit_code == 1 and "--overwrite" in r.output
    assert (out / "session.json").read_text() == before  # nothing lost
    r = runner.invoke(app, ["capture", "synth", str(tmp_path / "t"), "--scene", "sofa"])
    assert r.exit_code == 1 and "sofa" in r.output and "drawer_cabinet" in r.output
    assert not (tmp_path / "t").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"resolution": 0.5}))
    r = runner.invoke(app, ["capture", "synth", str(tmp_path / "u"), "--config", str(bad)])
    assert r.exit_code == 1 and "resolution_scale" in r.output
    bad.write_text(json.dumps({"resolution_scale": 0, "elevation_range_deg": [20, 50]}))
    r = runner.invoke(app, ["capture", "synth", str(tmp_path / "u"), "--config", str(bad)])
    assert r.exit_code == 1 and "resolution_scale = 0" in r.output and not (tmp_path / "u").exists()
    r = runner.invoke(app, ["capture", "synth", str(tmp_path / "u"), "--frames", "0"])
    assert r.exit_code == 1 and "frames" in r.output
    r = runner.invoke(app, ["capture", "synth", str(cfg), "--config", str(cfg)])  # OUT is a file
    assert r.exit_code == 1 and "not a folder" in r.output
    user = tmp_path / "mine" / "reference"  # a folder with the user's own reference files
    user.mkdir(parents=True)
    (user / "cad.ply").write_text("ply")
    r = runner.invoke(app, ["capture", "synth", str(tmp_path / "mine"), "--overwrite", "--config", str(cfg)])
    assert r.exit_code == 1 and "not written by `capture synth`" in r.output
    assert (user / "cad.ply").read_text() == "ply"


def test_object_placement_on_the_table():
    cfg = SynthConfig()
    for seed in range(5):
        T = place_object(np.random.default_rng(seed), cfg)
        assert is_rigid(T) and T[2, 3] == 0 and np.allclose(T[:3, 2], [0, 0, 1])
        assert np.all(np.abs(T[:2, 3]) <= cfg.object_offset_m)


@pytest.mark.slow
@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_every_part_is_seen_during_the_scan(scene, tmp_path):
    """Half resolution, 24 frames of the orbit: each part shows up in the part-id images (the
    scan sees every handle, button and knob; about 10 s per scene)."""
    import cv2

    s = run(tmp_path / "s", scene, 24, seed=2, cfg=SynthConfig(resolution_scale=0.5))
    parts = s.ground_truth["objects"][0]["parts"]
    seen = np.zeros(len(parts), int)
    for i in range(len(s)):
        ids = cv2.imread(str(tmp_path / "s" / "truth" / "part_ids" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        k, n = np.unique(ids[ids >= ID_PART0] - ID_PART0, return_counts=True)
        seen[k] = np.maximum(seen[k], n)
    # a 1 cm button at 0.7 m covers ~25 pixels at half resolution
    assert np.all(seen >= 15), dict(zip([p["name"] for p in parts], seen))
