"""synth, in-situ setting: a cabinet on the floor against a wall, scanned along arcs in front of it.
A short quarter-resolution capture checked against its own known truth (poses, scaled reference
meshes, the room's floor and wall), the sweep trajectory, the settings, and the tabletop default
left unchanged."""
import json

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from synth import IN_SITU_SCALE, SynthConfig, build_scene, object_scale, run
from synth.render import ID_BODY, ID_PART0, ID_TABLE, noise_sigma_m, scan_trajectory
from core.config import load_config
from core.errors import ToolkitError
from core.formats import Session
from core.se3 import inv_T, is_rigid, transform_points
from gt_tools.register import SurfaceDistance

IN_SITU = SynthConfig(resolution_scale=0.25, setting="in-situ")  # 256x192 depth: 6 frames in ~2 s
FRAMES, SEED = 6, 3


def part_ids(root, i) -> np.ndarray:
    return cv2.imread(str(root / "truth" / "part_ids" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("insitu") / "s"
    return out, run(out, "drawer_cabinet", FRAMES, seed=SEED, cfg=IN_SITU)


def world_points(s, i):
    """Frame i's measured depth back-projected into the world with the true T_wc: (N, 3), z (N,),
    pixels (N, 2)."""
    p_c, pix = s.depth_camera.back_project(s.read_depth_m(i))
    return transform_points(np.array(s.ground_truth["T_wc"][i]), p_c), p_c[:, 2], pix


def test_setting_is_validated():
    assert SynthConfig().setting == "tabletop" and SynthConfig().problem() is None
    assert IN_SITU.problem() is None
    assert "setting" in SynthConfig(setting="kitchen").problem()
    assert "object_scale" in SynthConfig(object_scale=0.0).problem()
    assert "sweep_deg" in SynthConfig(setting="in-situ", sweep_deg=95).problem()
    assert "room_size_m" in SynthConfig(setting="in-situ", room_size_m=(4.0, 0.2, 2.5)).problem()
    # the default scale: 1 on the table, the scene's own in-situ, or the one asked for
    assert object_scale(SynthConfig(), "drawer_cabinet") == 1.0
    assert object_scale(IN_SITU, "drawer_cabinet") == IN_SITU_SCALE["drawer_cabinet"]
    assert object_scale(SynthConfig(setting="in-situ", object_scale=1.5), "drawer_cabinet") == 1.5
    with pytest.raises(ToolkitError, match="tabletop object"):  # a laptop does not stand against a wall
        run("/nonexistent/never_written", "laptop", 1, cfg=IN_SITU)


def test_default_scale_makes_a_kitchen_cabinet():
    """Over 20 seeds the in-situ drawer cabinet is ~0.8 m tall on average (0.63-0.95 m)."""
    h = [build_scene("drawer_cabinet", np.random.default_rng(s)).object_mesh.bounds[1, 2] for s in range(20)]
    h = np.array(h) * IN_SITU_SCALE["drawer_cabinet"]
    assert 0.75 < h.mean() < 0.85 and h.min() > 0.6 and h.max() < 1.0, h


def test_ground_truth_is_scaled_consistently(capture):
    out, s = capture
    gt = s.ground_truth
    ob = gt["objects"][0]
    scale = s.data["synthetic"]["object_scale"]
    assert s.data["synthetic"]["setting"] == "in-situ" and scale == IN_SITU_SCALE["drawer_cabinet"]
    ref = trimesh.load(out / ob["mesh"], process=False)
    T_wo = np.array(ob["T_wo"])
    assert is_rigid(T_wo) and T_wo[2, 3] == 0 and np.allclose(T_wo[:3, 2], [0, 0, 1])
    lo, hi = ref.bounds
    assert abs(lo[2]) < 1e-9, "stands on the floor, z = 0"
    assert 0.6 < hi[2] < 1.0, hi  # a kitchen base cabinet, ~0.8 m (this seed's H x 2.1)
    # the unscaled cabinet of this seed (the same scene stream as run's) is 1 / scale the size
    streams = np.random.default_rng(SEED).integers(1 << 63, size=4)
    small = build_scene("drawer_cabinet", np.random.default_rng(streams[0]))
    np.testing.assert_allclose(ref.vertices, small.object_mesh.vertices * scale, atol=1e-5)  # (PLY float32)
    ann = {a["link_name"]: np.array(a["bbox"]) for a in json.loads((out / "reference" / "link_annotation_gapartnet.json").read_text())}
    np.testing.assert_allclose(ann["body"][:, 2].max() - ann["body"][:, 2].min(), hi[2], atol=1e-6)
    for p, q in zip(ob["parts"], small.parts):
        T = np.array(p["T_op"])
        np.testing.assert_allclose(T[:3, :3], q.T_op[:3, :3], atol=1e-12)  # axes unchanged ...
        np.testing.assert_allclose(T[:3, 3], q.T_op[:3, 3] * scale, atol=1e-12)  # ... origins and sizes scaled
        np.testing.assert_allclose(p["size_m"], q.size_m * scale, atol=1e-12)
        m = trimesh.load(out / "reference" / "parts" / f"{p['name']}.ply", process=False)
        np.testing.assert_allclose(m.vertices.max(0) - m.vertices.min(0), p["size_m"], atol=1e-5)
        np.testing.assert_allclose(ann[p["name"]].mean(0), T[:3, 3], atol=1e-9)


def test_floor_and_wall_are_seen_and_there_is_no_table(capture):
    """Every measured point lies on the floor (z = 0), the wall (its plane from session.json) or
    the object, nothing below the floor or behind the wall; both floor and wall fill much of the
    view; no pixel is labelled table."""
    out, s = capture
    room = s.data["synthetic"]["room"]
    n, d = np.array(room["wall_normal_w"]), room["wall_offset_m"]
    ob = s.ground_truth["objects"][0]
    obj = trimesh.load(out / ob["mesh"], process=False)
    obj.apply_transform(np.array(ob["T_wo"]))
    near_obj = SurfaceDistance(obj)
    # 3 cm: noise at up to 3.5 m is <= 6 mm (x4 oblique at worst), flying pixels at depth edges lie
    # between surfaces and are the few unexplained ones; a table top would be a whole plane far off
    tol = 0.03
    floor_n = wall_n = 0
    for i in range(len(s)):
        ids = part_ids(out, i)
        assert not np.any(ids == ID_TABLE)
        p, z, pix = world_points(s, i)
        on_floor = np.abs(p[:, 2]) < tol
        on_wall = np.abs(p @ n - d) < tol
        on_obj = near_obj(p) < tol
        assert np.mean(on_floor | on_wall | on_obj) > 0.97, i
        assert np.mean(p[:, 2] < -tol) < 0.005 and np.mean(p @ n - d < -tol) < 0.005, i  # nothing under or behind
        floor_n += (on_floor & ~on_obj).sum()
        wall_n += (on_wall & ~on_obj & ~on_floor).sum()
        # the object's pixels (truth) are the ones near the object; the rest are the room
        room_pix = ids[pix[:, 1], pix[:, 0]] == 0
        assert np.mean(on_floor[room_pix] | on_wall[room_pix]) > 0.97, i
    total = sum((s.read_depth_m(i) > 0).sum() for i in range(len(s)))
    assert floor_n > 0.15 * total and wall_n > 0.10 * total, (floor_n, wall_n, total)


def test_object_depth_matches_the_scaled_reference_at_the_true_poses(capture):
    """Object pixels (eroded: no edge pixels) back-projected with the true T_wc and T_wo lie on the
    scaled reference mesh, each part's pixels on its own part mesh at T_wo @ T_op, within the
    noise; against the unscaled mesh they miss by centimetres."""
    out, s = capture
    ob = s.ground_truth["objects"][0]
    T_wo = np.array(ob["T_wo"])
    ref = trimesh.load(out / ob["mesh"], process=False)
    near = SurfaceDistance(ref)
    unscaled = ref.copy()
    unscaled.apply_scale(1 / s.data["synthetic"]["object_scale"])
    near_unscaled = SurfaceDistance(unscaled)
    parts = {k: (SurfaceDistance(trimesh.load(out / "reference" / "parts" / f"{p['name']}.ply", process=False)),
                 np.array(p["T_op"])) for k, p in enumerate(ob["parts"])}
    cam = s.depth_camera
    checked_parts = set()
    for i in range(len(s)):
        ids = part_ids(out, i)
        inner = cv2.erode((ids >= ID_BODY).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        d = np.where(inner, s.read_depth_m(i), 0)
        p_c, pix = cam.back_project(d)
        p_o = transform_points(inv_T(T_wo) @ np.array(s.ground_truth["T_wc"][i]), p_c)
        dist = near(p_o)
        # Tolerance: the model's range noise std at each pixel's depth, sigma(z) = 0.5 mm + 1.5 mm/m
        # (1.8-3.5 mm at these 0.9-2 m). The point-to-surface distance is the depth error times
        # cos(incidence) x |ray| (<= 1.1), and the oblique-incidence gain 1 + 0.5 (1/cos - 1) times
        # cos stays <= 1, so only the dark-surface gain (<= 1.5) and flying pixels (some edges
        # survive the erosion) widen it: a median within 1.2 sigma (measured ~0.8), 95 % within 4 sigma + 1 mm.
        sig = noise_sigma_m(p_c[:, 2], 1.0, IN_SITU)
        assert len(dist) > 500, i
        assert np.median(dist / sig) < 1.2, (i, np.median(dist / sig))
        assert np.mean(dist < 4 * sig + 0.001) > 0.95, (i, np.mean(dist < 4 * sig + 0.001))
        assert np.median(near_unscaled(p_o)) > 0.02  # the truth is the scaled mesh
        k_img = ids[pix[:, 1], pix[:, 0]].astype(int) - ID_PART0
        for k, (part_sc, T_op) in parts.items():
            on = k_img == k
            if on.sum() < 20:
                continue
            dk = part_sc(transform_points(inv_T(T_op), p_o[on]))
            assert np.median(dk / sig[on]) < 1.5, (i, ob["parts"][k]["name"], np.median(dk))
            checked_parts.add(k)
    assert {k for k, p in enumerate(ob["parts"]) if p["class"] == "slider_drawer"} <= checked_parts


def test_depth_range_and_the_camera_in_front_of_the_wall(capture):
    out, s = capture
    z = np.concatenate([s.read_depth_m(i)[s.read_depth_m(i) > 0] for i in range(len(s))])
    assert 1.2 <= np.median(z) <= 2.5, np.median(z)
    assert z.max() <= IN_SITU.max_range_m and np.percentile(z, 99) < 4.0
    room = s.data["synthetic"]["room"]
    n, d = np.array(room["wall_normal_w"]), room["wall_offset_m"]
    T = np.array(s.ground_truth["T_wc"])
    assert np.all(T[:, :3, 3] @ n - d > 0.5) and np.all(T[:, 2, 3] > 0.3)


def test_sweep_trajectory():
    """Arcs of +-70 deg about the wall's normal (one sweep from end to end, a second one back), 1.3-2.3
    m from the target, elevation 10-40 deg, aimed at the target, hand-held steps."""
    cfg = SynthConfig(setting="in-situ")
    target, front = np.array([0.05, -0.02, 0.4]), np.array([np.cos(0.2), np.sin(0.2), 0.0])
    T = scan_trajectory(120, np.random.default_rng(3), cfg, target_w=target, object_radius_m=0.5, front_w=front)
    eye = T[:, :3, 3] - target
    side = np.cross([0, 0, 1], front)
    az = np.degrees(np.arctan2(eye @ side, eye @ front))
    assert abs(abs(az[-1] - az[0]) - 140) < 5 and np.abs(az).max() < 72  # end to end, never past 70 deg (+ jitter)
    elev = np.degrees(np.arcsin(eye[:, 2] / np.linalg.norm(eye, axis=1)))
    assert elev.min() > 8 and elev.max() < 42 and elev.max() - elev.min() > 20
    r = np.linalg.norm(eye, axis=1)
    assert r.min() > 1.28 and r.max() < 2.32
    for Ti in T:
        ray = target - Ti[:3, 3]
        assert np.degrees(np.arccos(Ti[:3, 2] @ ray / np.linalg.norm(ray))) < 6 and is_rigid(Ti)
    # hand-held: a 140 deg arc at ~1.8 m over 120 frames is ~4.5 cm a frame, up to ~7 cm mid-sweep
    assert np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).max() < 0.08
    two = scan_trajectory(120, np.random.default_rng(3), SynthConfig(setting="in-situ", orbits=2), target_w=target,
                          object_radius_m=0.5, front_w=front)
    assert np.linalg.norm(two[0, :3, 3] - two[-1, :3, 3]) < 0.05  # there and back
    # a big object pushes the camera out: at least fit_radius_factor x its radius
    far = scan_trajectory(30, np.random.default_rng(3), cfg, target_w=target, object_radius_m=1.0, front_w=front)
    assert np.linalg.norm(far[:, :3, 3] - target, axis=1).min() > 1.79


def test_tabletop_default_is_unchanged(tmp_path):
    """Tabletop ignores every in-situ field: passing setting="tabletop", object_scale 1 and other
    in-situ values explicitly renders the very same arrays as the defaults; in-situ differs."""
    kw = dict(resolution_scale=0.25)
    a = run(tmp_path / "a", "storage_box", 2, seed=5, cfg=SynthConfig(**kw))
    b = run(tmp_path / "b", "storage_box", 2, seed=5, cfg=SynthConfig(setting="tabletop", object_scale=1.0, sweep_deg=30,
                                                                         room_size_m=(6, 6, 3), room_yaw_deg=40, **kw))
    c = run(tmp_path / "c", "storage_box", 1, seed=5, cfg=SynthConfig(setting="in-situ", **kw))
    for i in range(2):
        np.testing.assert_array_equal(a.read_depth_raw(i), b.read_depth_raw(i))
        np.testing.assert_array_equal(a.read_color(i), b.read_color(i))
        np.testing.assert_array_equal(part_ids(a.root, i), part_ids(b.root, i))
    assert a.ground_truth == b.ground_truth
    assert "room" not in a.data["synthetic"] and "object_scale" not in a.data["synthetic"]
    assert not np.array_equal(a.read_depth_raw(0), c.read_depth_raw(0))


def test_cli_config_file_in_situ(tmp_path):
    from cli import app

    cfg = tmp_path / "insitu.json"
    cfg.write_text(json.dumps({"setting": "in-situ", "resolution_scale": 0.25}))
    assert load_config(SynthConfig, cfg).setting == "in-situ"
    out = tmp_path / "s"
    r = CliRunner().invoke(app, ["capture", "synth", str(out), "--scene", "storage_box", "--frames", "2", "--seed", "4",
                                 "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    s = Session.load(out)
    assert s.data["synthetic"]["setting"] == "in-situ" and len(s.ground_truth["T_wc"]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"setting": "garden"}))
    r = CliRunner().invoke(app, ["capture", "synth", str(tmp_path / "u"), "--config", str(bad)])
    assert r.exit_code == 1 and "setting" in r.output and not (tmp_path / "u").exists()
    r = CliRunner().invoke(app, ["capture", "synth", str(tmp_path / "v"), "--scene", "bucket", "--config", str(cfg)])
    assert r.exit_code == 1 and "tabletop object" in r.output and not (tmp_path / "v").exists()
