"""SAFAG's refiner (safag/refine): the pixel-area weights and the robust plane normal, the
flatness-weighted blend towards it and the face snap, the hinge-side probe, the drawer front, the
outline, each applied where the class table says, and their round trip through a checkpoint."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from core.errors import ShapeError, ToolkitError
from core.se3 import geodesic_angle_deg, is_rigid
from safag.config import SafagConfig
from core.config import checked_config
from safag.refine import RefineConfig, refine_poses
from safag.refine.geometry import edge_angle_deg, edge_snap, flips_z, pixel_area_weights, plane_normal, ransac_plane
from safag.refine.hinge import HINGE_FEATURES, fit_hinge_probe, hinge_frame
from safag.refine.solve import blend_toward_normal, face_snap

TINY = SafagConfig(n_points=64, widths=(8, 8, 16, 16, 32), head_dim=32, n_candidates=8, noise_dim=4, support_num=2)


def _posed(R_cp, n=1):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R_cp
    return T


def _only(*rules):
    """A RefineConfig whose named classes use only the given rules ("class:rule+rule")."""
    return RefineConfig(rules=rules)


def _side_fix(R_cp, points_c, probe):
    """The hinge-side step alone on a door."""
    return refine_poses(_posed(R_cp), [points_c], ["hinge_door"], _only("hinge_door:hinge"), probe)[0, :3, :3]


def _angle(a, b):
    return np.degrees(np.arccos(min(1.0, abs(float(a @ b)))))


def _disc(R_cp, n=1500, radius=0.1, noise_m=0.0005, seed=0, centre=(0.0, 0.0, 0.6)):
    """A flat disc of radius ``radius`` in the part's xy plane, posed by R_cp at ``centre``."""
    rng = np.random.default_rng(seed)
    r, a = radius * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * np.pi, n)
    p = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(scale=noise_m, size=n)]
    return p @ R_cp.T + centre


def _facing(seed):
    """A part rotation whose z points roughly back at a camera at the origin (the part is at +z)."""
    R = Rotation.from_euler("xyz", np.random.default_rng(seed).uniform(-0.5, 0.5, 3)).as_matrix()
    return R @ np.diag([1.0, -1.0, -1.0])


def test_robust_plane_normal_ignores_edge_outliers():
    R = _facing(1)
    p = _disc(R)
    # mixed depth-edge pixels: 5 % of the points pushed 2-4 cm back along the view ray
    rng = np.random.default_rng(2)
    k = rng.choice(len(p), 75, replace=False)
    p[k] *= 1 + rng.uniform(0.03, 0.07, (75, 1))
    n_plain, flat = plane_normal(p, robust_iters=0)
    n_robust, _ = plane_normal(p, robust_iters=2)
    # 0.5 mm noise over a 10 cm disc: a clean fit is within ~0.05 deg; the outliers tilt the plain fit
    assert _angle(n_robust, R[:, 2]) < 0.2
    assert _angle(n_plain, R[:, 2]) > 2 * _angle(n_robust, R[:, 2])
    # flatness s3/s2 comes from the first (plain) fit: outliers raise it, a clean flat disc is its noise over its radius
    assert plane_normal(_disc(R))[1] < 0.05 < flat
    with pytest.raises(ShapeError):
        plane_normal(p[:, :2])


F_PX = 600.0  # focal length of the pixel grids below


def _pixel_rays(half_px=200):
    """Unit rays (P, 3) of a (2 half_px + 1)^2 pinhole pixel grid, focal F_PX, principal point at the centre."""
    u, v = np.meshgrid(np.arange(-half_px, half_px + 1), np.arange(-half_px, half_px + 1))
    d = np.c_[u.ravel() / F_PX, v.ravel() / F_PX, np.ones(u.size)]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _dome_pixels(tilt_deg, radius=0.1, height=0.03, dist=0.5, n=1024, noise_m=0.001, seed=0):
    """(n, 3) points of a spherical-cap lid (a dome) hit by the pixel grid's rays, sampled uniformly from
    those pixels as the data's rendering does, and the lid's axis: the apex at ``dist`` on the optical
    axis, the axis ``tilt_deg`` away from the view direction."""
    R = (radius ** 2 + height ** 2) / (2 * height)
    axis = Rotation.from_rotvec([np.radians(tilt_deg), 0, 0]).apply([0.0, 0.0, -1.0])
    centre = np.array([0.0, 0.0, dist]) - R * axis
    d = _pixel_rays()
    b = d @ centre
    disc = b * b - (centre @ centre - R * R)
    hit = disc > 0
    p = d[hit] * (b[hit] - np.sqrt(disc[hit]))[:, None]
    p = p[(p - centre) @ axis > R - height]
    rng = np.random.default_rng(seed)
    p = p[rng.choice(len(p), n, replace=False)]
    p[:, 2] += rng.normal(scale=noise_m, size=n)
    return p, axis


def test_pixel_area_weights_integrate_to_the_surface_area():
    """Summed over every pixel a tilted square fills, weight / f^2 is the square's area."""
    side, tilt = 0.2, np.radians(50.0)
    n = np.array([0.0, np.sin(tilt), -np.cos(tilt)])          # the square's normal, 50 deg off the view
    e1, e2 = np.array([1.0, 0, 0]), np.cross(n, [1.0, 0, 0])
    c = np.array([0.0, 0.0, 0.6])
    d = _pixel_rays(half_px=300)
    p = d * ((c @ n) / (d @ n))[:, None]
    inside = (np.abs((p - c) @ e1) < side / 2) & (np.abs((p - c) @ e2) < side / 2)
    w = pixel_area_weights(p[inside])
    # the edge pixels make the count +-1 px of perimeter: about 1 %
    assert w.sum() / F_PX ** 2 == pytest.approx(side ** 2, rel=0.02)
    # near pixels cover less area than far ones: ~z^2, the square spans about 0.52-0.68 m in depth
    z = p[inside][:, 2]
    near, far = z < np.quantile(z, 0.1), z > np.quantile(z, 0.9)
    assert w[far].mean() > 1.4 * w[near].mean()


def test_area_weights_remove_the_perspective_tilt_of_a_dome():
    """Pixel sampling over-represents a dome's side facing the camera, which tilts a plain plane fit
    towards the view; the area-weighted fit finds the lid's axis."""
    p, axis = _dome_pixels(tilt_deg=40.0)
    plain = _angle(plane_normal(p)[0], axis)
    weighted = _angle(plane_normal(p, weights=pixel_area_weights(p))[0], axis)
    # measured 2.55 deg plain against 0.37 weighted (1 mm depth noise); the rest is the pixel grid's sampling
    assert plain > 2.0
    assert weighted < 0.6
    # face-on there is no bias to remove: both fits agree with the axis
    p0, axis0 = _dome_pixels(tilt_deg=0.0)
    assert _angle(plane_normal(p0, weights=pixel_area_weights(p0))[0], axis0) < 0.3
    with pytest.raises(ShapeError):
        plane_normal(p, weights=np.ones(5))
    with pytest.raises(ToolkitError):
        RefineConfig(normal_weighting="bogus")


def test_blend_snaps_a_flat_part_and_leaves_a_round_one():
    R_true = _facing(3)
    p = _disc(R_true, noise_m=0.0003)
    off = Rotation.from_rotvec([np.radians(5.0), 0, 0]).as_matrix()
    R_pred = off @ R_true
    n, flat = plane_normal(p)
    R_new = blend_toward_normal(R_pred, n, flat)
    assert is_rigid(np.r_[np.c_[R_new, np.zeros(3)], [[0, 0, 0, 1]]])
    # weight ~1 for a flat disc: the z axis lands on the plane normal (5 deg -> < 0.3 deg)
    assert _angle(R_new[:, 2], R_true[:, 2]) < 0.3
    # it turns by the smallest rotation: the whole frame moves by about the z-axis error, no more
    assert geodesic_angle_deg(R_new, R_pred) == pytest.approx(_angle(R_pred[:, 2], R_true[:, 2]), abs=0.3)
    # a ball (flatness ~1) keeps almost all of the network's axis
    ball = np.random.default_rng(4).normal(size=(800, 3))
    ball = 0.05 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [0, 0, 0.6]
    nb, fb = plane_normal(ball)
    assert fb > 0.8
    R_ball = blend_toward_normal(R_pred, nb, fb)
    assert geodesic_angle_deg(R_ball, R_pred) < 0.2 * _angle(R_pred[:, 2], nb) + 1e-6
    # a normal far (> max_angle_deg) from every frame axis: the network's pose is kept
    far = Rotation.from_rotvec([np.radians(50.0), np.radians(40.0), 0]).as_matrix() @ R_true
    assert np.allclose(blend_toward_normal(far, n, flat, RefineConfig(max_angle_deg=20.0)), far)


def test_blend_is_rotation_equivariant():
    """Step 1 uses no camera cue: rotating the points and the prediction together rotates the result."""
    R_true = _facing(5)
    p = _disc(R_true, seed=6)
    R_pred = Rotation.from_rotvec([0.05, -0.04, 0.02]).as_matrix() @ R_true
    Q = Rotation.random(random_state=8).as_matrix()
    a = blend_toward_normal(R_pred, *plane_normal(p))
    b = blend_toward_normal(Q @ R_pred, *plane_normal(p @ Q.T))
    assert np.allclose(b, Q @ a, atol=1e-9)


def _door_cloud(free_edge_plus_y: bool, seed: int):
    """A 30 x 60 cm door facing the camera, hinge axis vertical, with fewer points along a band
    near the free edge (the handle's shadow): the cue the probe has to learn."""
    rng = np.random.default_rng(seed)
    q = rng.uniform([-0.3, -0.15], [0.3, 0.15], (4000, 2))  # (along the hinge, across)
    shadow = (q[:, 1] > 0.09) & (q[:, 1] < 0.12)
    q = q[~shadow | (rng.uniform(size=len(q)) < 0.2)]
    yaw = rng.uniform(-0.3, 0.3)
    # part frame: x along the hinge, y across (free edge at +y), z to the camera (-z_c); the free edge
    # is on the camera's left (x = up) or right (x = down, the frame turned by pi about z)
    R_cp = Rotation.from_rotvec([0, yaw, 0]).as_matrix() @ np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]])
    if not free_edge_plus_y:
        R_cp = R_cp @ np.diag([-1.0, -1.0, 1.0])
    p = np.c_[q, rng.normal(scale=0.001, size=len(q))] @ R_cp.T + [0.0, 0.0, 1.0]
    return p, R_cp


def test_hinge_probe_learns_the_side_and_the_fix_flips_only_wrong_poses():
    train = [_door_cloud(s % 2 == 0, s) for s in range(40)]
    probe = fit_hinge_probe([p for p, _ in train], np.array([R for _, R in train]))
    assert probe["n_train"] == 40 and len(probe["w"]) == 33
    hits = 0
    for s in range(100, 120):
        p, R_true = _door_cloud(s % 2 == 0, s)
        wrong = R_true @ np.diag([-1.0, -1.0, 1.0])  # the hinge on the other edge
        fixed_wrong, fixed_right = _side_fix(wrong, p, probe), _side_fix(R_true, p, probe)
        hits += np.allclose(fixed_wrong, R_true) and np.allclose(fixed_right, R_true)
    # the shadow band is a clean cue in these clouds: every held-out door is told apart
    assert hits == 20
    # the frame the probe reads is built from the points and camera-up alone
    p, R_true = _door_cloud(True, 7)
    F = hinge_frame(p)
    assert np.allclose(F.T @ F, np.eye(3), atol=1e-9) and _angle(F[:, 2], R_true[:, 2]) < 1.0


def test_face_snap_puts_z_on_a_flat_face_the_network_put_on_another_axis():
    R_true = _facing(5)
    p = _disc(R_true, noise_m=0.0003)
    # the network's face on x (an oblique view's failure): 75 deg about y, so x lies 15 deg from the normal
    R_pred = R_true @ Rotation.from_rotvec([0, np.radians(75.0), 0]).as_matrix()
    T = np.tile(np.eye(4), (1, 1, 1))
    T[0, :3, :3] = R_pred
    lid = refine_poses(T, [p], ["slider_lid"])[0, :3, :3]
    assert _angle(lid[:, 2], R_true[:, 2]) < 0.3 and lid[:, 2] @ R_true[:, 2] > 0  # z found, facing the camera
    # without the snap the blend turns x, the nearest axis, onto the normal, and z stays 75 deg off
    off = refine_poses(T, [p], ["slider_lid"], RefineConfig(face_flatness=0.0))[0, :3, :3]
    assert _angle(off[:, 2], R_true[:, 2]) > 70
    # a class whose rules leave the plane out keeps the network's pose
    assert np.allclose(refine_poses(T, [p], ["slider_lid"], _only("slider_lid:"))[0], T[0])
    # a handle is not a face class: the blend, not the snap
    assert np.allclose(refine_poses(T, [p], ["line_fixed_handle"])[0],
                       refine_poses(T, [p], ["line_fixed_handle"], RefineConfig(face_flatness=0.0))[0])
    # a door seen from behind: its z points away from the camera and, as the door's symmetry flips z,
    # keeps the sign nearest the network's z (the hinge side y is untouched)
    R_back = R_true @ np.diag([-1.0, 1.0, -1.0])  # pi about y: the same door
    tilt = Rotation.from_rotvec([np.radians(20.0), 0, 0]).as_matrix()
    R_d = face_snap(tilt @ R_back, plane_normal(p)[0], p.mean(0), flips_z("hinge_door"))
    assert _angle(R_d[:, 2], R_back[:, 2]) < 0.3 and R_d[:, 2] @ R_back[:, 2] > 0
    assert flips_z("hinge_door") and flips_z("hinge_knob") and not flips_z("slider_lid") and not flips_z("slider_button")
    # exactly away from the camera, for a class that keeps z's sign: pi about x
    R_away = R_true @ np.diag([1.0, -1.0, -1.0])
    assert _angle(face_snap(R_away, R_true[:, 2], p.mean(0), False)[:, 2], R_true[:, 2]) < 1e-6
    for bad in ("slider_lidd:plane", "knob:"):
        with pytest.raises(ToolkitError, match="unknown GAPart class"):
            _only(bad)
    with pytest.raises(ToolkitError, match="unknown rule 'blend'"):
        _only("slider_lid:plane+blend")
    with pytest.raises(ToolkitError, match="class:rule"):
        _only("slider_lid")


def test_refine_poses_applies_each_step_where_it_belongs():
    p, R_true = _door_cloud(True, 3)
    probe = fit_hinge_probe(*zip(*[(q, R) for q, R in (_door_cloud(s % 2 == 0, s) for s in range(40))]))
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, :3] = R_true @ np.diag([-1.0, -1.0, 1.0])
    out = refine_poses(T, [p, p], ["hinge_door", "hinge_lid"], _only("hinge_door:hinge", "hinge_lid:"), probe)
    assert np.allclose(out[0, :3, :3], R_true)    # the door's side is fixed
    assert np.allclose(out[1], T[1])              # a class without rules keeps the network's pose
    # the side is a turn about z: with or without the probe, z ends where the plane put it
    assert np.allclose(refine_poses(T, [p, p], ["hinge_door"] * 2, RefineConfig(), None)[:, :3, :3][:, :, 2],
                       refine_poses(T, [p, p], ["hinge_door"] * 2, RefineConfig(), probe)[:, :3, :3][:, :, 2], atol=1e-9)
    assert np.allclose(refine_poses(T, [p, p], ["hinge_door"] * 2, _only("hinge_door:"), probe), T)
    assert not np.shares_memory(refine_poses(T, [p, p], ["hinge_lid"] * 2, _only("hinge_lid:")), T)
    with pytest.raises(ShapeError, match="2 poses, 1 point sets"):
        refine_poses(T, [p], ["hinge_door"] * 2)


def test_refine_poses_reads_at_most_max_points():
    """A large segment is thinned to max_points before the steps; the blended pose barely moves."""
    R_true = _facing(11)
    p = _disc(R_true, n=30000, noise_m=0.002, seed=12)
    T = np.eye(4)[None].copy()
    T[0, :3, :3] = Rotation.from_rotvec([np.radians(4.0), 0, 0]).as_matrix() @ R_true
    thin = refine_poses(T, [p], ["slider_lid"], RefineConfig())
    full = refine_poses(T, [p], ["slider_lid"], RefineConfig(max_points=len(p)))
    # 2 mm noise over a 10 cm disc: 4096 points pin the normal to ~0.05 deg, all 30000 to ~0.02 (the
    # lid's axis z: a disc's outline gives no in-plane angle, and the class is symmetric about z)
    assert _angle(thin[0, :3, 2], full[0, :3, 2]) < 0.2
    assert _angle(thin[0, :3, 2], R_true[:, 2]) < 0.3
    with pytest.raises(ToolkitError, match=r"\[max_points\]"):
        checked_config(RefineConfig, {"max_points": 0}, "refine.json")


def test_checkpoint_carries_the_refiner(tmp_path):
    from safag.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
    from safag.net import SAFAG

    torch.manual_seed(0)
    m = SAFAG(TINY)
    m.refine_cfg, m.subsets = RefineConfig(flatness_scale=0.3, rules=("hinge_knob:plane",)), 3
    m.hinge_probe = {"mu": [0.0] * 33, "sd": [1.0] * 33, "w": [0.5] * 33, "b": 0.1, "n_train": 3, "C": 1.0,
                     "features": HINGE_FEATURES}
    save_checkpoint(tmp_path / "m.pt", m)
    m2, _ = load_checkpoint(tmp_path / "m.pt")
    assert m2.refine_cfg == m.refine_cfg and m2.subsets == 3 and m2.hinge_probe == m.hinge_probe
    # a probe fitted on other (older) door features: dropped with a warning naming the fix, not misapplied
    m.hinge_probe = {k: v for k, v in m.hinge_probe.items() if k != "features"}
    save_checkpoint(tmp_path / "old_probe.pt", m)
    with pytest.warns(UserWarning, match="model calibrate"):
        m4, _ = load_checkpoint(tmp_path / "old_probe.pt")
    assert m4.hinge_probe is None
    # a checkpoint older than the post-steps: default settings, no probe (step 2 off)
    obj = read_checkpoint(tmp_path / "m.pt")
    del obj["post"]
    torch.save(obj, tmp_path / "old.pt")
    m3, _ = load_checkpoint(tmp_path / "old.pt")
    assert m3.refine_cfg == RefineConfig() and m3.subsets == 4 and m3.hinge_probe is None
    # saved before the refiner: its post-step class lists and switches become the same rules
    obj["post"] = {"config": {"subsets": 2, "flatness_scale": 0.5, "normal_blend": True,
                              "normal_classes": ["hinge_door", "slider_lid"], "face_classes": ["slider_lid"],
                              "edge_classes": [], "front_snap": False, "hinge_side": False}}
    torch.save(obj, tmp_path / "legacy.pt")
    m5, _ = load_checkpoint(tmp_path / "legacy.pt")
    table = m5.refine_cfg.rule_table()
    assert m5.subsets == 2 and m5.refine_cfg.flatness_scale == 0.5
    assert table["slider_lid"] == {"plane", "face"} and table["hinge_door"] == {"plane", "handle_side"}
    assert table["slider_drawer"] == {"handle_front"} and table["line_fixed_handle"] == {"mounted"}
    for post, key in (({"config": {"flatness_scal": 1.0}}, "flatness_scal"), ({"refine": {"robust_k": -1.0}}, "robust_k"),
                      ({"refine": {}, "subsets": 0}, "post.subsets")):
        obj["post"] = post
        torch.save(obj, tmp_path / "bad.pt")
        with pytest.raises(ToolkitError, match=f"inference settings|{key}") as e:
            load_checkpoint(tmp_path / "bad.pt")
        assert key in str(e.value)


def test_calibrate_fits_the_probe_into_a_checkpoint(tmp_path):
    """`model calibrate` gives a trained checkpoint the default refiner and a probe fitted on its
    training set; a set with too few doors is refused naming the file, the checkpoint untouched."""
    from typer.testing import CliRunner

    from cli import app
    from core.gapart import get_class
    from safag.checkpoint import load_checkpoint, save_checkpoint
    from safag.data import save_npz
    from safag.net import SAFAG

    torch.manual_seed(0)
    m = SAFAG(TINY)
    m.refine_cfg = RefineConfig(flatness_scale=9.0)
    save_checkpoint(tmp_path / "m.pt", m)
    door = get_class("hinge_door").id - 1
    clouds = [_door_cloud(s % 2 == 0, s) for s in range(24)]
    pts = np.stack([p[np.random.default_rng(s).choice(len(p), 512, replace=False)] for s, (p, _) in enumerate(clouds)])
    T = np.tile(np.eye(4), (24, 1, 1))
    T[:, :3, :3] = [R for _, R in clouds]
    save_npz(tmp_path / "few.npz", {"points": pts[:10], "T_cp": T[:10], "cls": np.full(10, door)})
    before = (tmp_path / "m.pt").read_bytes()
    r = CliRunner().invoke(app, ["model", "calibrate", "--checkpoint", str(tmp_path / "m.pt"), "--data", str(tmp_path / "few.npz")])
    assert r.exit_code == 1 and "few.npz" in r.output and "fewer than 20" in r.output
    assert (tmp_path / "m.pt").read_bytes() == before
    save_npz(tmp_path / "doors.npz", {"points": pts, "T_cp": T, "cls": np.full(24, door)})
    r = CliRunner().invoke(app, ["model", "calibrate", "--checkpoint", str(tmp_path / "m.pt"), "--data", str(tmp_path / "doors.npz")])
    assert r.exit_code == 0, r.output
    m2, _ = load_checkpoint(tmp_path / "m.pt")
    assert m2.refine_cfg == RefineConfig() and m2.hinge_probe["n_train"] == 24
    # the probe set beside the training set (as `model data` writes it) adds its doors
    save_npz(tmp_path / "probe_doors.npz", {"points": pts[:10], "T_cp": T[:10], "cls": np.full(10, door)})
    r = CliRunner().invoke(app, ["model", "calibrate", "--checkpoint", str(tmp_path / "m.pt"), "--data", str(tmp_path / "doors.npz")])
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "m.pt")[0].hinge_probe["n_train"] == 34
    r = CliRunner().invoke(app, ["model", "calibrate", "--checkpoint", str(tmp_path / "m.pt"), "--data", str(tmp_path / "doors.npz"),
                                 "--probe-data", str(tmp_path / "missing.npz")])
    assert r.exit_code == 1 and "missing.npz" in r.output


def _drawer(R_cp, floor_share, seed=0, n=2000):
    """A drawer 0.6 m in front of the camera: its front (0.30 x 0.12 m, normal = the part's x) and an
    open tray's floor behind it (normal = the part's z), ``floor_share`` of the points on the floor."""
    rng = np.random.default_rng(seed)
    nf = int(n * floor_share)
    front = np.c_[np.zeros(n - nf), rng.uniform(-0.15, 0.15, n - nf), rng.uniform(-0.06, 0.06, n - nf)]
    floor = np.c_[rng.uniform(-0.25, -0.02, nf), rng.uniform(-0.14, 0.14, nf), np.full(nf, -0.05)]
    p = np.r_[front, floor] + rng.normal(scale=0.001, size=(n, 3))
    return p @ R_cp.T + [0.0, 0.05, 0.6]


def test_front_snap_turns_a_drawer_onto_its_front_and_skips_the_floor():
    # part x (pull) towards the camera, z up (camera -y), seen a little from above and the side
    R_true = Rotation.from_euler("xy", [-20.0, 15.0], degrees=True).as_matrix() @ np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    yaw = Rotation.from_rotvec(R_true[:, 2] * np.radians(25.0)).as_matrix()  # the network's error: 25 deg about z
    R_pred = yaw @ R_true
    p = _drawer(R_true, floor_share=0.3)
    n, _, inliers = ransac_plane(p)
    assert _angle(n, R_true[:, 0]) < 0.5 and n @ R_true[:, 0] > 0 and inliers.mean() > 0.6
    # x lands on the front's normal; the turn is about z, which stays where it was
    front_only = _only("slider_drawer:front")
    out = refine_poses(_posed(R_pred), [p], ["slider_drawer"], front_only)
    assert geodesic_angle_deg(out[0, :3, :3], R_true) < 0.5
    # a mostly-floor cloud: RANSAC finds the floor, whose normal is the pose's z, and the step stays out
    q = _drawer(R_true, floor_share=0.75, seed=1)
    assert _angle(ransac_plane(q)[0], R_true[:, 2]) < 1.0
    assert np.allclose(refine_poses(_posed(R_pred), [q], ["slider_drawer"], front_only)[0, :3, :3], R_pred)
    # too small a plane for front_min_inliers: left alone
    strict = RefineConfig(front_min_inliers=0.95, rules=("slider_drawer:front",))
    assert np.allclose(refine_poses(_posed(R_pred), [p], ["slider_drawer"], strict)[0, :3, :3], R_pred)


def _about(R, axis, deg):
    return R @ Rotation.from_rotvec(np.eye(3)[axis] * np.radians(deg)).as_matrix()


def test_edge_snap_puts_the_in_plane_axes_on_a_rectangle_s_edges():
    rng = np.random.default_rng(20)
    R_true = _facing(21)
    # a 30 x 20 cm lid (2 mm noise), part of it hidden: the outline's straight edges still give the axes
    q = np.c_[rng.uniform(-0.15, 0.15, 3000), rng.uniform(-0.10, 0.10, 3000), rng.normal(0, 0.002, 3000)]
    q = q[~((q[:, 0] > 0.05) & (q[:, 1] > 0.0))]  # an occluded corner
    p = q @ R_true.T + [0.0, 0.0, 0.7]
    for tilt in (-30.0, -8.0, 12.0, 40.0):
        R = _about(R_true, 2, tilt)
        assert abs(edge_angle_deg(R, p) + tilt) < 1.0, tilt  # the turn back, to the sampling's ~0.5 deg
        assert geodesic_angle_deg(edge_snap(R, p), R_true) < 1.0, tilt
    # past 45 deg the nearest edge is the other one: the snap lands 90 deg off, which max_turn_deg guards
    assert abs(geodesic_angle_deg(edge_snap(_about(R_true, 2, 60.0), p), R_true) - 90) < 1.0
    R = _about(R_true, 2, 12.0)
    assert np.allclose(edge_snap(R, p, max_turn_deg=10.0), R)
    # about x, for a drawer front seen along its pull axis (front: part y-z plane)
    front = np.c_[rng.normal(0, 0.001, 2000), rng.uniform(-0.15, 0.15, 2000), rng.uniform(-0.05, 0.05, 2000)] @ R_true.T
    assert geodesic_angle_deg(edge_snap(_about(R_true, 0, 15.0), front, axis=0), R_true) < 1.0


def test_refine_poses_edge_step_on_its_classes_and_a_drawer_s_front_only():
    R_true = Rotation.from_euler("xy", [-20.0, 15.0], degrees=True).as_matrix() @ np.array([[0.0, 1, 0], [0, 0, -1], [-1, 0, 0]])
    p = _drawer(R_true, floor_share=0.3)
    T = np.stack([np.eye(4)] * 2)
    T[:, :3, :3] = _about(R_true, 0, 20.0)  # x right, the front's edges 20 deg off
    out = refine_poses(T, [p, p], ["slider_drawer", "hinge_knob"], _only("slider_drawer:front+outline"))
    assert geodesic_angle_deg(out[0, :3, :3], R_true) < 1.0  # on the front's points: the tray floor is left out
    assert np.allclose(out[1], T[1])  # the knob's rules hold no outline
    without = _only("slider_drawer:front")
    assert geodesic_angle_deg(refine_poses(T[:1], [p], ["slider_drawer"], without)[0, :3, :3], R_true) > 19
    # a drawer's outline needs its front's points: without the front plane there is none to read
    assert np.allclose(refine_poses(T[:1], [p], ["slider_drawer"], _only("slider_drawer:outline"))[0], T[0])
