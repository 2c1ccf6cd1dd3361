"""recon: tracking and fusion on a short synthetic scan and on the real tote recording (against their
known poses), the degeneracy constraint, re-localisation, loop closure, colour registration and bad
input through the CLI."""
import json
import shutil

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

import cli
from capture.importers import import_tsdf_fusion
from synth import SynthConfig
from synth import run as synth_run
from core.camera import PinholeCamera
from core.se3 import inv_T, is_rigid, make_T, rotation_angle_rad, transform_points
from core.formats import Session
from recon import fuse_session, poses_after_loop_closure, refine_session, run, track_session
from recon.config import ReconConfig
from recon.evaluate import ate, chamfer_m
from recon.fusion import ColorToDepth, color_in_depth
from recon.odometry import FrameTrack, Keyframe, Tracker, constrain_weak_directions, point_to_plane_hessian
from recon.preprocess import crop_depth, plane_to_frame, tracking_cloud

runner = CliRunner()
FRAMES = 40  # one 360-degree orbit in 40 frames: 9 degrees and ~9 cm per frame, a hard, fast scan
SMALL = SynthConfig(resolution_scale=0.25)  # 256x192 depth: the test renders in ~10 s


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A quarter-resolution drawer-cabinet orbit (seed 1), reconstructed once through the CLI."""
    root = tmp_path_factory.mktemp("recon") / "cab"
    synth_run(root, "drawer_cabinet", FRAMES, seed=1, cfg=SMALL)
    res = runner.invoke(cli.app, ["recon", str(root)])
    assert res.exit_code == 0, res.output
    return root, res.output


def _traj(root):
    return json.loads((root / "recon" / "trajectory.json").read_text())


def _poses(traj):
    return [None if f["T_wc"] is None else np.array(f["T_wc"]) for f in traj["frames"]]


def test_synthetic_scan_trajectory(synth):
    root, output = synth
    assert "tracked 40/40 frames" in output
    traj = _traj(root)
    assert [f["index"] for f in traj["frames"]] == list(range(FRAMES))
    for f in traj["frames"]:
        assert {"index", "T_wc", "used_for_fusion", "fitness", "inlier_rmse_m", "dropped_reason"} <= set(f)
        assert is_rigid(np.array(f["T_wc"])) and f["used_for_fusion"] and f["dropped_reason"] is None
    assert traj["config"] == json.loads(json.dumps(ReconConfig().__dict__))  # resolved defaults saved
    poses = _poses(traj)
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)  # world frame = first camera frame
    err, _, per_frame = ate(poses, Session.load(root).gt_T_wc())
    # 256x192 depth and 9-degree steps: measured 5-6 mm loop-closed, 3.2 mm refined; the full-resolution
    # 120-frame benchmark is the 3 mm target. 12 mm leaves room for thread-order differences and still
    # fails on real drift.
    assert err < 0.012, f"ATE {err * 1000:.1f} mm"
    assert per_frame.max() < 0.025


def test_synthetic_mesh(synth):
    root, _ = synth
    s = Session.load(root)
    mesh = o3d.io.read_triangle_mesh(str(root / "recon" / "mesh.ply"))
    assert len(mesh.triangles) > 1000 and mesh.has_vertex_normals() and mesh.has_vertex_colors()
    colors = np.asarray(mesh.vertex_colors)
    assert colors.std(0).max() > 0.05  # real colour, not a constant
    # align the recon world to the truth world (ATE alignment), crop to the object, compare
    gt = s.ground_truth
    _, T_align, _ = ate(_poses(_traj(root)), s.gt_T_wc())
    T_wo = np.array(gt["objects"][0]["T_wo"])
    obj = o3d.io.read_triangle_mesh(str(root / gt["objects"][0]["mesh"]))
    lo, hi = np.asarray(obj.vertices).min(0), np.asarray(obj.vertices).max(0)
    pts_o = transform_points(inv_T(T_wo) @ T_align, np.asarray(mesh.vertices))
    near = np.all((pts_o > lo - [0.01, 0.01, -0.01]) & (pts_o < hi + 0.01), axis=1)  # above the table
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj))
    d = scene.compute_distance(o3d.core.Tensor(pts_o[near].astype(np.float32))).numpy()
    assert near.sum() > 500
    # accuracy of the fused surface at quarter resolution (4 mm voxels, 2.5 mm pixels at 0.6 m):
    # measured median ~1.5 mm; 4 mm fails on a mis-tracked or mis-fused scan
    assert np.median(d) < 0.004, f"median {np.median(d) * 1000:.1f} mm"


def _aim_point(T_wc: np.ndarray) -> np.ndarray:
    """The point nearest to every camera's optical axis: the synthetic orbit aims each camera at the
    object centre (up to its hand-held jitter), so this is a point on the orbit's axis."""
    P = [np.eye(3) - np.outer(T[:3, 2], T[:3, 2]) for T in T_wc]
    return np.linalg.solve(sum(P), sum(Pi @ T[:3, 3] for Pi, T in zip(P, T_wc)))


def test_loop_closure_corrects_the_orbit(synth):
    """A keyframe chain of the synthetic orbit whose odometry is exact except for a known, injected
    drift: the real loop closure (pose graph, loop and skip edges by ICP on the real clouds) finds
    the loop where the end meets the start and takes most of the drift out.

    The drift is injected, not the tracker's own: the tracker's natural drift on this orbit is only
    13-18 mm and depends on the CPU (Open3D's ICP takes a different floating-point path per CPU), the
    size of what loop closure leaves behind at quarter resolution, so ratios of the two passed on one
    machine and failed 3/3 on an AMD EPYC (loop drift 12.9 -> 9.1 mm, 0.71 against 0.6; ATE 5.6 ->
    7.0 mm against "+ 1 mm"). Here the chain's error is ~50 mm by construction and the loop-closed
    error is set by the loop edge's ICP on the data, so floating point cannot swing the verdict."""
    root, _ = synth
    s = Session.load(root)
    cfg = ReconConfig()
    gt = s.gt_T_wc()  # synthetic world: z up, the orbit goes round the object
    T_true = [inv_T(gt[0]) @ T for T in gt]  # recon's world: the first camera
    kf_frames = list(range(0, FRAMES, 2))  # where the tracker puts keyframes on this orbit (~18 cm apart)
    n = len(kf_frames)

    # odometry drift that grows along the chain (as an ICP chain's does): at keyframe k a turn of
    # 4 deg x k / (n - 1) about the orbit's axis and a rise of 10 mm x k / (n - 1), so the chain
    # reaches the start again 48.5 mm off; each odometry edge is 0.21 deg (2.7 mm at the camera, 0.74 m
    # from the axis) and 0.5 mm of height off
    c = _aim_point(gt)

    def drift_w(f):
        R = Rotation.from_euler("z", 4.0 * f, degrees=True).as_matrix()
        return make_T(R, c - R @ c + [0.0, 0.0, 0.010 * f])

    T_kf = [inv_T(gt[0]) @ drift_w(k / (n - 1)) @ gt[f] for k, f in enumerate(kf_frames)]
    clouds, plane_w = [], None  # the tracking clouds, table plane found as tracking finds it
    for f in kf_frames:
        depth_m = crop_depth(s.read_depth_raw(f).astype(np.float32) * np.float32(s.depth_scale_m),
                             s.depth_camera, cfg)
        hint = None if plane_w is None else plane_to_frame(plane_w, inv_T(T_true[f]))
        clouds.append(tracking_cloud(depth_m, s.depth_camera, cfg, hint))
        plane_w = clouds[0].plane  # frame 0's camera frame is the world
    tracker = Tracker(cfg, keyframes=[
        Keyframe(f, T_kf[k], clouds[k], None if k == 0 else k - 1, None if k == 0 else inv_T(T_kf[k - 1]) @ T_kf[k])
        for k, f in enumerate(kf_frames)])
    tracks = []  # every frame tracked exactly against the latest keyframe before it
    for f in range(FRAMES):
        k = f // 2
        T_kc = inv_T(T_true[kf_frames[k]]) @ T_true[f]
        tracks.append(FrameTrack(T_kf[k] @ T_kc, 1.0, 0.0, 1.0, keyframe=k, T_kf_c=T_kc))

    chain, _ = poses_after_loop_closure(tracks, tracker, ReconConfig(loop_closure=False))
    closed, loops = poses_after_loop_closure(tracks, tracker, cfg)
    assert loops and all(j - i >= cfg.loop_min_gap for i, j in (lp["keyframes"] for lp in loops))
    i, j = next(lp["frames"] for lp in loops if lp["frames"][0] == 0 and lp["frames"][1] >= FRAMES - 5)  # end meets start

    def drift_m(P):  # the error of the relative pose between the two frames the loop links
        E = inv_T(inv_T(gt[i]) @ gt[j]) @ inv_T(np.asarray(P[i])) @ np.asarray(P[j])
        return float(np.linalg.norm(E[:3, 3]))

    # the chain carries exactly the injected drift (arithmetic, no ICP involved)
    assert 0.045 < drift_m(chain) < 0.052, drift_m(chain)
    # what a loop closure corrects is the drift between the frames it links: measured 48.5 -> 1.7 mm.
    # What is left is the loop edge's own ICP error on 256x192 depth (3 mm started at the truth, up to
    # 8 mm started far off): injections of 24-73 mm in other directions and sizes left 1-11 mm.
    # 0.3 x (14.6 mm) is above all of that, and far below the 48.5 mm a missing or wrong loop leaves;
    # floating-point differences between CPUs move these results by a millimetre or so
    assert drift_m(closed) < 0.3 * drift_m(chain), (drift_m(closed), drift_m(chain))
    # ... and the orbit as a whole gets better, not only its ends: ATE measured 11.7 -> 3.6 mm (the
    # injections above, keyframes only: 5.7-17.7 -> 3.1-4.8 mm). 0.5 x fails when the correction is not spread along
    # the chain; the chain's ATE is all injected drift, so it does not depend on the CPU
    e_chain, e_closed = ate(chain, gt)[0], ate(closed, gt)[0]
    assert e_closed < 0.5 * e_chain, (e_closed, e_chain)


def test_refinement_reduces_the_scan_error(synth):
    """The quarter-resolution drawer-cabinet orbit of test_recon: the refined trajectory is closer to
    the truth than the loop-closed one it starts from, and the world stays on the first camera."""
    root, _ = synth
    s = Session.load(root)
    cfg = ReconConfig()
    tracks, tracker, _, depths = track_session(s, cfg)
    closed, _ = poses_after_loop_closure(tracks, tracker, cfg)
    mesh, surface, _ = fuse_session(s, closed, [T is not None for T in closed], cfg, depths)
    refined, moved, _ = refine_session(tracks, closed, surface, mesh, cfg)
    e_closed, e_refined = ate(closed, s.gt_T_wc())[0], ate(refined, s.gt_T_wc())[0]
    assert np.allclose(refined[0], np.eye(4), atol=1e-9)
    assert sum(m is not None for m in moved) >= 0.9 * len(moved)
    # measured 5.6 -> 3.2 mm (three runs alike); 0.8 x fails when the refinement does little or nothing
    assert e_refined < 0.8 * e_closed, (e_closed, e_refined)


def test_relocalisation_and_dropped_frames(synth, tmp_path):
    """A camera jump (three frames cut from the session: 27 degrees and ~27 cm between neighbours)
    breaks the constant-velocity prediction: the frame is re-localised against a keyframe and
    tracking goes on. An empty depth frame is dropped with its reason."""
    root, _ = synth
    work = tmp_path / "cab"
    shutil.copytree(root, work, ignore=shutil.ignore_patterns("recon"))
    data = json.loads((work / "session.json").read_text())
    keep = [i for i in range(FRAMES) if i not in (11, 12, 13)]
    data["frames"] = [data["frames"][i] for i in keep]
    data["ground_truth"]["T_wc"] = [data["ground_truth"]["T_wc"][i] for i in keep]
    (work / "session.json").write_text(json.dumps(data))
    s = Session.load(work)
    cv2.imwrite(str(work / s.frames[20]["depth"]), np.zeros((192, 256), np.uint16))
    run(work, ReconConfig(loop_closure=False))
    frames = _traj(work)["frames"]
    assert frames[11]["index"] == 14 and frames[11]["relocalised"]  # the frame after the jump
    assert "from the prediction" in frames[11]["relocalised"]
    assert frames[20]["T_wc"] is None and not frames[20]["used_for_fusion"]
    assert "too few points" in frames[20]["dropped_reason"]
    assert sum(f["T_wc"] is None for f in frames) == 1
    poses = _poses(_traj(work))
    err, _, per_frame = ate(poses, s.gt_T_wc())
    # measured 8.4-9.1 mm without loop closure (the intact scan: 8.9 mm), so no drift from the jump
    assert err < 0.015 and per_frame[10:13].max() < 0.02, (err, per_frame[10:13])


def test_tote_recording(tote, tmp_path):
    """16 frames of the real, sparse RealSense recording against its reference poses (the paper's
    10 mm target; measured 2.0 mm, so a CPU's floating-point path cannot move it across)."""
    root = tmp_path / "tote"
    import_tsdf_fusion(tote, root)
    summary = run(root)
    assert summary["tracked"] == 16 and summary["fused"] == 16
    assert summary["tracking"]["verdict"] == "ok"
    err, _, _ = ate(_poses(_traj(root)), Session.load(root).gt_T_wc())
    assert err < 0.010, f"ATE {err * 1000:.1f} mm"


@pytest.mark.slow
def test_tote_recording_full(shared_data, tmp_path):
    """All 50 frames of the recording (../shared/data): the 10 mm target (measured 4.7-6 mm)."""
    root = tmp_path / "tote"
    import_tsdf_fusion(shared_data / "realsense_tote", root)
    summary = run(root)
    assert summary["tracked"] == 50 and summary["fused"] == 50
    err, _, _ = ate(_poses(_traj(root)), Session.load(root).gt_T_wc())
    assert err < 0.010, f"ATE {err * 1000:.1f} mm"


def test_degenerate_plane_follows_the_prior():
    """A single plane constrains only z and two tilts: ICP's 5 cm slide along x must be undone while
    its 2 mm correction along the normal is kept."""
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.2, 0.2, (2000, 2)), np.zeros(2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    H, c, L = point_to_plane_hessian(pts, pts, normals, 0.02)
    T_icp = make_T(None, [0.05, 0.0, 0.002])
    T, ratio, degenerate = constrain_weak_directions(T_icp, np.eye(4), H, c, L, 0.001)
    assert degenerate and ratio < 1e-6
    # the soft prior (weight 0.001 x the largest eigenvalue) shrinks the strong direction by 0.1 %
    assert abs(T[0, 3]) < 1e-4 and abs(T[2, 3] - 0.002) < 1e-5
    T2, _, degenerate2 = constrain_weak_directions(T_icp, np.eye(4), np.eye(6), c, L, 0.001)
    assert not degenerate2 and np.allclose(T2, T_icp)  # well conditioned: ICP's answer stands


def test_color_registered_to_depth():
    """A plane at 1 m seen by a colour camera 10 cm to the right: colour column u + fx * (-0.1) / 1."""
    cam = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    depth = np.ones((48, 64), np.float32)
    color = np.zeros((48, 64, 3), np.uint8)
    color[:, :, 1] = (np.arange(64) * 4)[None, :]  # green ramp along u
    T_kc = make_T(None, [-0.1, 0.0, 0.0])  # colour camera at x = +0.1 in the depth frame
    rgb = color_in_depth(color, depth, cam, cam, T_kc)
    u = 20
    assert rgb[10, u, 1] == color[10, u - 5, 1]  # shifted by fx * 0.1 / 1 m = 5 px
    assert (rgb[:, :5] == 0).all()  # outside the colour image: black


def test_color_registration_matches_projection():
    """Different intrinsics and sizes, a rotated and shifted colour camera, uneven depth with holes:
    each registered pixel samples the colour camera where core.camera projects its 3D point. The colour
    image encodes its own coordinates (R = 3 u, G = 3 v), so the sample tells where it was taken."""
    cam_d = PinholeCamera(64, 48, 50.0, 52.0, 30.0, 25.0)
    cam_k = PinholeCamera(80, 60, 60.0, 61.0, 41.0, 28.0)
    rng = np.random.default_rng(0)
    depth = (0.6 + 0.3 * rng.random((48, 64))).astype(np.float32)
    depth[rng.random((48, 64)) < 0.2] = 0.0
    T_kc = make_T(Rotation.from_euler("xyz", [2.0, -3.0, 1.5], degrees=True).as_matrix(), [0.015, -0.01, 0.004])
    vk, uk = np.mgrid[0:60, 0:80]
    color = np.zeros((60, 80, 3), np.uint8)
    color[..., 2], color[..., 1] = 3 * uk, 3 * vk  # BGR: red = 3 u, green = 3 v
    rgb = ColorToDepth(cam_d, cam_k, T_kc)(color, depth)
    pts_c, pix = cam_d.back_project(depth)
    uv, _ = cam_k.project(transform_points(T_kc, pts_c))
    inside = (uv[:, 0] > 1) & (uv[:, 0] < 78) & (uv[:, 1] > 1) & (uv[:, 1] < 58)
    got = rgb[pix[inside, 1], pix[inside, 0], :2].astype(float) / 3.0
    assert inside.sum() > 1000
    assert np.abs(got - uv[inside]).max() < 0.5  # bilinear of a linear ramp, uint8 steps of 1/3 px
    assert (rgb[depth == 0] == 0).all()  # no reading: black
    assert np.array_equal(rgb, color_in_depth(color, depth, cam_d, cam_k, T_kc))


def _cli(*args):
    return runner.invoke(cli.app, ["recon", *map(str, args)])


def test_bad_input(synth, tmp_path):
    root, _ = synth
    work = tmp_path / "cab"
    shutil.copytree(root, work)
    before = (work / "recon" / "trajectory.json").read_bytes()

    bad_cfg = tmp_path / "bad.json"
    bad_cfg.write_text('{"voxel_size": 0.01}')
    res = _cli(work, "--config", bad_cfg)
    assert res.exit_code == 1 and "unknown setting" in res.output and "voxel_size_m" in res.output

    s = Session.load(work)
    depth5 = work / s.frames[5]["depth"]
    good = depth5.read_bytes()
    depth5.write_bytes(b"not a png")
    res = _cli(work)
    assert res.exit_code == 1 and "000005.png" in res.output and "readable" in res.output
    cv2.imwrite(str(depth5), np.zeros((100, 100), np.uint16))
    res = _cli(work)
    assert res.exit_code == 1 and "100x100" in res.output
    depth5.write_bytes(good)
    assert (work / "recon" / "trajectory.json").read_bytes() == before  # nothing lost

    crop = tmp_path / "crop.json"
    crop.write_text('{"depth_max_m": 0.2}')  # nothing of the scene is that close
    res = _cli(work, "--config", crop)
    assert res.exit_code == 1 and "could be tracked" in res.output and "depth_max_m" in res.output
    assert (work / "recon" / "trajectory.json").read_bytes() == before  # the good run's outputs are kept ...
    failed = json.loads((work / "recon" / "last_failure" / "trajectory.json").read_text())  # ... beside the reasons
    assert all(f["T_wc"] is None and "too few points" in f["dropped_reason"] for f in failed["frames"])

    empty = tmp_path / "empty"
    empty.mkdir()
    data = json.loads((work / "session.json").read_text())
    data["frames"], data["ground_truth"] = [], None
    (empty / "session.json").write_text(json.dumps(data))
    res = _cli(empty)
    assert res.exit_code == 1 and "no frames" in res.output

    res = _cli(tmp_path / "missing")
    assert res.exit_code == 1 and "not found" in res.output


def test_fusion_raw_depth_matches_metres():
    """Raw uint16 depth with its units (Open3D's uint16 + uint8 path) fuses the same surface and colour
    as float metres (its float + float path); wrong units would put the surface elsewhere."""
    from recon.fusion import TSDFFusion

    cam = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    v, u = np.mgrid[0:48, 0:64]
    raw = (2000 + 4 * u + 2 * v).astype(np.uint16)  # a tilted plane ~0.5 m away in 0.25 mm units
    rgb = np.dstack([u * 4, v * 5, np.full_like(u, 90)]).astype(np.uint8)
    meshes = []
    for depth, units in ((raw, 4000.0), (raw.astype(np.float32) / 4000.0, 1.0)):
        f = TSDFFusion(cam, ReconConfig(weight_threshold=1.0))
        for dx in (0.0, 0.004):  # two views so the surface has weight
            f.integrate(depth, rgb, make_T(None, [dx, 0.0, 0.0]), units)
        meshes.append(f.mesh())
    (va, ca), (vb, cb) = [(np.asarray(m.vertices), np.asarray(m.vertex_colors)) for m in meshes]
    assert len(va) > 100 and len(va) == len(vb)
    from scipy.spatial import cKDTree

    d, j = cKDTree(va).query(vb)
    assert d.max() < 1e-6 and np.abs(ca[j] - cb).max() < 1e-5
    assert abs(np.median(va[:, 2]) - 0.55) < 0.05  # at the plane's depth in metres


def test_skip_edges_agree_with_the_truth(synth):
    """Skip edges (keyframe k + 2 -> k, recon.loop_closure.register_skip, coarse clouds, 10
    iterations) started 8 mm / 0.5 deg off the tracked relative pose come back to the truth."""
    from recon.loop_closure import register_skip

    root, _ = synth
    s = Session.load(root)
    cfg = ReconConfig()
    gt = s.gt_T_wc()
    tracks, tracker, _, _ = track_session(s, cfg)
    kfs = tracker.keyframes
    kick = make_T(Rotation.from_euler("xyz", [0.3, -0.3, 0.25], degrees=True).as_matrix(), [0.006, -0.004, 0.003])

    def err_mm(T_est, i, j):
        D = inv_T(inv_T(gt[kfs[i].frame]) @ gt[kfs[j].frame]) @ T_est
        return 1000 * np.linalg.norm(D[:3, 3])

    start, skip = [], []
    for i in range(len(kfs) - 2):
        T_init = inv_T(kfs[i].T_wc) @ kfs[i + 2].T_wc @ kick
        T, fit, rmse, eig = register_skip(kfs[i + 2], kfs[i], T_init, cfg)
        if fit >= cfg.loop_min_fitness and rmse <= cfg.max_inlier_rmse_m and eig >= cfg.loop_min_eig_ratio:
            start.append(err_mm(T_init, i, i + 2))
            skip.append(err_mm(T, i, i + 2))
    assert len(skip) >= 3  # measured 12 of 18 pairs accepted (the rest: fitness < 0.8)
    # quarter resolution, 8 mm coarse clouds, two keyframes apart: measured median 9.3 -> 4.9 mm;
    # 0.6 x fails when the edge ICP does little or slides off
    assert np.median(skip) < 0.6 * np.median(start), (start, skip)
    # none slides off: an edge that starts within the coarse clouds' 8 mm voxel may end a few mm
    # either side (measured worst 6.8 mm; one went 3.7 -> 6.6); the refused ones had slid to 10-29 mm
    assert max(skip) < 8.0, (start, skip)


def test_point_to_plane_information_leaves_a_flat_view_free():
    """A view of the plane z = 0.5 constrains only z and the tilts about x and y: the edge's
    point-to-plane information has exactly those three directions (Open3D's point-to-point matrix
    also trusts the slide along the plane, which ICP cannot see), and a box corner fixes all six."""
    from recon.loop_closure import point_to_plane_information

    g = np.arange(-0.1, 0.1, 0.005)
    u, v = [a.ravel() for a in np.meshgrid(g, g)]
    plane = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[u, v, np.full_like(u, 0.5)]))
    plane.normals = o3d.utility.Vector3dVector(np.tile([0, 0, 1.0], (len(u), 1)))
    info = point_to_plane_information(plane, plane, 0.015, np.eye(4))
    lam, vec = np.linalg.eigh(info)
    assert np.allclose(lam[:3], 0, atol=1e-9 * lam[-1]) and lam[3] > 1e-3 * lam[-1]
    free = vec[:, :3]  # rotation about z, translation along x and y (Open3D order: rx ry rz tx ty tz)
    assert np.allclose(np.linalg.norm(free[[2, 3, 4]], axis=1), 1, atol=1e-6)
    reg_info = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        plane, plane, 0.015, np.eye(4))
    assert np.linalg.eigvalsh(reg_info)[0] > 1.0  # point-to-point: nothing is free
    pts = np.vstack([np.c_[u, v, np.full_like(u, 0.5)], np.c_[u, np.full_like(u, 0.1), 0.5 + v + 0.1],
                     np.c_[np.full_like(u, 0.1), u, 0.5 + v + 0.1]])
    nrm = np.vstack([np.tile(n, (len(u), 1)) for n in ([0, 0, 1.0], [0, -1.0, 0], [-1.0, 0, 0])])
    box = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    box.normals = o3d.utility.Vector3dVector(nrm)
    lam = np.linalg.eigvalsh(point_to_plane_information(box, box, 0.015, np.eye(4)))
    assert lam[0] > 1e-3 * lam[-1]  # measured 0.0036 (rotations about the camera 0.5 m away); the plane: 0


@pytest.mark.parametrize("reloc_offset_m, switched", [(0.02, True), (0.45, False)])
def test_doubtful_frame_does_not_jump_to_a_far_relocalisation(monkeypatch, reloc_offset_m, switched):
    """A frame whose tracking is only doubtful (fitness below relocalise_min_fitness, pose at the
    prediction) takes a better-fitting re-localisation only if it lies within the step limits of the
    prediction; a 45 cm jump (as one on the flat laptop scan with 10 cm keyframes, which derailed the
    rest of the scan) is refused and the tracked pose kept."""
    from recon import odometry
    from recon.preprocess import TrackingCloud

    cfg = ReconConfig()
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, (cfg.min_points + 10, 3)) + [0, 0, 0.6]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud = TrackingCloud(pc, pc, None, 0.0, 0.01, 0.004)
    tracker = odometry.Tracker(cfg)
    tracker.track(0, cloud)  # keyframe 0 at the origin
    far = make_T(np.eye(3), [reloc_offset_m, 0, 0])
    # tracking returns the prediction (identity: no motion yet) with a doubtful fitness of 0.5
    monkeypatch.setattr(odometry, "register", lambda src, tgt, T_init, T_prior, c: odometry.IcpResult(
        T_init.copy(), 0.5, 0.004, 0.05, False))
    monkeypatch.setattr(odometry.Tracker, "_relocalise", lambda self, c, T_prior: (
        0, odometry.IcpResult(far, 0.9, 0.003, 0.05, False)))
    out = tracker.track(1, cloud)
    assert (out.relocalised is not None) == switched
    expected_x = reloc_offset_m if switched else 0.0
    assert out.T_wc[0, 3] == pytest.approx(expected_x, abs=1e-9)  # exactly the pose that was chosen
