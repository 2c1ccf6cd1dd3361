"""recon's cost and memory stay bounded on long sessions (docs/recon.md, Bounded cost and memory):
global registration at most once per relocalise_global_every frames while tracking is lost, the
re-localisation tried against the spatially nearest keyframes, loop candidates from a KD-tree, the
fusion pass re-reading each frame's depth from the session, non-keyframes without their fine
cloud, and the synthetic camera's multi-orbit sessions. No verdict depends on the CPU's speed."""
import json
import shutil

import numpy as np
import open3d as o3d
import pytest

import recon
from core.repeatable import repeatable_open3d
from core.se3 import look_at_T_wc, make_T
from core.formats import Session
from recon import fuse_session, odometry, poses_after_loop_closure, track_session
from recon.config import ReconConfig
from recon.loop_closure import loop_candidates
from recon.odometry import Keyframe, Tracker, nearest_keyframes, spread_keyframe
from recon.preprocess import TrackingCloud, crop_depth
from synth import SynthConfig
from synth import run as synth_run
from synth.render import scan_trajectory

FRAMES = 32  # quarter-resolution storage box, 11 deg a frame: about one frame in three a keyframe


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("bounded") / "box"
    synth_run(root, "storage_box", FRAMES, seed=1, cfg=SynthConfig(resolution_scale=0.25))
    return root


def _cloud(pts: np.ndarray) -> TrackingCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return TrackingCloud(pc, pc.voxel_down_sample(0.008), None, 0.0, 0.015, 0.004)


def _box_points(rng, centre, n=3000) -> np.ndarray:
    """Points on the five visible faces of a 20 cm box (camera frame, ~0.6 m ahead): ICP locks on."""
    u = rng.uniform(-0.1, 0.1, (n, 2))
    face = rng.integers(0, 3, n)
    p = np.zeros((n, 3))
    p[face == 0] = np.c_[u[face == 0], np.full((face == 0).sum(), -0.1)]
    p[face == 1] = np.c_[u[face == 1, 0], np.full((face == 1).sum(), -0.1), u[face == 1, 1]]
    p[face == 2] = np.c_[np.full((face == 2).sum(), -0.1), u[face == 2]]
    return p + centre


@pytest.mark.parametrize("every", [1, 4, 10])
def test_global_registration_runs_at_most_once_per_budget_while_lost(monkeypatch, every):
    """Tracking lost for 23 frames in a row (a sphere where the keyframe saw a box): every frame is
    retried against the keyframes, but FPFH + RANSAC runs only on frames 1, 1 + every, ... of the
    stretch; every frame is dropped with its reason."""
    cfg = ReconConfig(relocalise_global_every=every, relocalise_every=1)  # every frame re-localised
    rng = np.random.default_rng(0)
    calls = []  # FPFH + RANSAC itself is not needed to count it (seconds a call)
    monkeypatch.setattr(odometry, "global_register", lambda s, t, c: calls.append(1) or np.eye(4))
    tracker = Tracker(cfg)
    with repeatable_open3d():
        assert tracker.track(0, _cloud(_box_points(rng, [0, 0, 0.6]))).is_keyframe
        d = rng.normal(size=(3000, 3))
        sphere = _cloud(0.3 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, 2.5])  # nothing alike
        lost = [tracker.track(pos, sphere) for pos in range(1, 24)]
    assert all(t.T_wc is None and "re-localisation failed" in t.dropped_reason for t in lost)
    expected = len(range(1, 24, every))  # frames 1, 1 + every, ...: 23 / 6 / 3
    assert len(calls) == tracker.global_registrations == expected


def _lost_stretch(monkeypatch, cfg, n_lost=23):
    """Keyframe 0 of a box, then ``n_lost`` frames for which every registration fails. Returns (the
    lost frames' tracks, positions of the frames that ran ``_relocalise``)."""
    tracker = Tracker(cfg)
    with repeatable_open3d():
        tracker.track(0, _cloud(_box_points(np.random.default_rng(0), [0, 0, 0.6])))
    monkeypatch.setattr(odometry, "register", lambda src, tgt, T_init, T_prior, c: odometry.IcpResult(
        T_init.copy(), 0.05, 0.01, 0.0, False))
    monkeypatch.setattr(odometry, "global_register", lambda s, t, c: np.eye(4))
    ran, real = [], Tracker._relocalise
    monkeypatch.setattr(Tracker, "_relocalise", lambda self, c, T: ran.append(self._pos) or real(self, c, T))
    lost = [tracker.track(pos, _cloud(np.zeros((600, 3)))) for pos in range(1, n_lost + 1)]
    return lost, ran


@pytest.mark.parametrize("every", [1, 5])
def test_relocalisation_pauses_after_a_failure(monkeypatch, every):
    """The first relocalise_every frames of a loss are all re-localised; while tracking stays lost
    after that, only one frame in relocalise_every is (each retries every candidate keyframe); the
    others are dropped as paused, after their own registration."""
    lost, ran = _lost_stretch(monkeypatch, ReconConfig(relocalise_every=every))
    assert ran == list(range(1, every + 1)) + list(range(2 * every, 24, every))  # 5: 1-5, 10, 15, 20
    assert all(t.T_wc is None for t in lost)
    paused = [i + 1 for i, t in enumerate(lost) if "re-localisation paused" in t.dropped_reason]
    assert paused == [p for p in range(1, 24) if p not in ran]


def test_resuming_after_dropped_frames_needs_a_relocalisation_fitness(monkeypatch):
    """A frame after dropped ones (the prediction is the last good pose) that registers with a
    doubtful fitness (0.4: above min_fitness, below relocalise_min_fitness) is a failure, dropped
    when its re-localisation fails; the same fitness right after a tracked frame is kept."""
    doubtful = odometry.IcpResult(np.eye(4), 0.4, 0.004, 0.05, False)
    monkeypatch.setattr(odometry, "register", lambda src, tgt, T_init, T_prior, c: doubtful)
    monkeypatch.setattr(odometry, "global_register", lambda s, t, c: np.eye(4))
    tracker = Tracker(ReconConfig(relocalise_every=1))
    box = _cloud(_box_points(np.random.default_rng(0), [0, 0, 0.6]))
    tracker.track(0, box)
    assert tracker.track(1, box).T_wc is not None  # doubtful, right after a tracked frame: kept
    out = tracker.track(4, box)  # frames 2 and 3 dropped
    assert out.T_wc is None and "re-localisation failed" in out.dropped_reason


def test_global_registration_budget_counts_frames_not_failures(monkeypatch):
    """Failures further apart than relocalise_global_every frames each get their global registration,
    as before the budget; one sooner after the last tries only the keyframes."""
    cfg = ReconConfig(relocalise_global_every=5)
    tracker = Tracker(cfg)
    tracker.keyframes.append(Keyframe(0, np.eye(4), _cloud(np.random.default_rng(1).uniform(-0.1, 0.1, (600, 3)))))
    monkeypatch.setattr(odometry, "register", lambda src, tgt, T_init, T_prior, c: odometry.IcpResult(
        T_init.copy(), 0.0, 1.0, 0.0, False))  # every ICP fails
    monkeypatch.setattr(odometry, "global_register", lambda s, t, c: np.eye(4))
    ran = []
    for pos in (3, 5, 7, 8, 20, 24, 25):
        tracker._pos = pos
        before = tracker.global_registrations
        assert tracker._relocalise(tracker.keyframes[0].cloud, np.eye(4)) == (None, None)
        ran.append(tracker.global_registrations > before)
    assert ran == [True, False, False, True, True, False, True]


def test_nearest_keyframes_order():
    eyes = np.array([[0, 0, 0], [1, 0, 0], [0.2, 0, 0], [5, 5, 5], [0.2, 0, 0], [0.5, 0, 0]], float)
    assert nearest_keyframes(eyes, np.array([0.21, 0, 0]), 3) == [4, 2, 0]  # equal distances: newer first
    assert nearest_keyframes(eyes, np.array([0.21, 0, 0]), 100) == [4, 2, 0, 5, 1, 3]
    assert nearest_keyframes(np.zeros((0, 3)), np.zeros(3), 6) == []


def test_relocalisation_tries_the_spatially_nearest_keyframes(monkeypatch):
    """Twenty keyframes on three loops of a circle; a frame lost near keyframes 2, 9 and 16 (one
    per loop) is retried against those and their neighbours, nearest first, not against the most
    recent ones; the global registration goes to the nearest."""
    cfg = ReconConfig(relocalise_keyframes=4)
    tracker = Tracker(cfg)
    a = np.arange(21) * 2 * np.pi / 7  # 7 keyframes a loop
    for k in range(20):
        eye = [0.6 * np.cos(a[k]), 0.6 * np.sin(a[k]), 0.3 + 0.001 * k]  # later loops 7 / 14 mm higher
        tracker.keyframes.append(Keyframe(k, look_at_T_wc(np.array(eye), np.zeros(3)), _cloud(np.full((600, 3), k, float))))
    tried = []

    def fail(src, tgt, T_init, T_prior, c):
        tried.append(int(np.asarray(tgt.fine.points)[0, 0]))  # which keyframe's cloud this is
        return odometry.IcpResult(T_init.copy(), 0.0, 1.0, 0.0, False)

    monkeypatch.setattr(odometry, "register", fail)
    globals_to = []
    monkeypatch.setattr(odometry, "global_register",
                        lambda s, t, c: globals_to.append(int(np.asarray(t.fine.points)[0, 0])) or np.eye(4))
    T_prior = look_at_T_wc(np.array([0.6 * np.cos(a[2]), 0.6 * np.sin(a[2]), 0.3085]), np.zeros(3))
    assert tracker.relocalise_candidates(T_prior) == [9, 2, 16, 8]  # 0.5, 6.5, 7.5 mm; then a neighbour
    assert tracker._relocalise(_cloud(np.zeros((600, 3))), T_prior) == (None, None)
    # each candidate from the prediction and from its own pose, then the last ICP after the global one
    assert tried == [9, 9, 2, 2, 16, 16, 8, 8, 9] and globals_to == [9]


def test_loop_candidates_match_all_pairs():
    """The KD-tree search gives exactly the pairs the all-pairs loop gave (oldest and nearest per
    keyframe), on 300 keyframes of eight noisy loops."""
    cfg = ReconConfig()

    def all_pairs(T_wk):
        pos, axis = np.array([T[:3, 3] for T in T_wk]), np.array([T[:3, 2] for T in T_wk])
        cos_max, out = np.cos(np.radians(cfg.loop_max_angle_deg)), []
        for j in range(len(T_wk)):
            ok = [i for i in range(j - cfg.loop_min_gap + 1)
                  if np.linalg.norm(pos[i] - pos[j]) < cfg.loop_max_dist_m and axis[i] @ axis[j] > cos_max]
            if ok:
                nearest = min(ok, key=lambda i: np.linalg.norm(pos[i] - pos[j]))
                out += [(i, j) for i in sorted({ok[0], nearest})]
        return out

    rng = np.random.default_rng(3)
    a = np.linspace(0, 16 * np.pi, 300) + rng.normal(0, 0.05, 300)
    eyes = np.c_[0.6 * np.cos(a), 0.6 * np.sin(a), 0.3 + 0.1 * np.sin(2 * a)] + rng.normal(0, 0.05, (300, 3))
    T_wk = [look_at_T_wc(e, rng.normal(0, 0.1, 3)) for e in eyes]
    expected = all_pairs(T_wk)
    assert len(expected) > 300 and loop_candidates(T_wk, cfg) == expected
    assert loop_candidates([], cfg) == [] and loop_candidates(T_wk[:5], cfg) == []


def _meshes_equal(a, b):
    for attr in ("vertices", "vertex_normals", "vertex_colors", "triangles"):
        assert np.array_equal(np.asarray(getattr(a, attr)), np.asarray(getattr(b, attr))), attr


def test_fusion_rereads_the_depth_tracking_cropped(session):
    """The fusion pass gets each frame's cropped depth kept from tracking while depth_cache_mb lasts
    and read from the session again after (``recon.CroppedDepth``; the budget here holds about half
    of the frames): the same cropped raw depth tracking used, and the same mesh, vertex for vertex,
    as fusing every frame's depth kept in memory (as before) or every frame read again.
    Non-keyframes keep no fine cloud; keyframes keep theirs."""
    s = Session.load(session)
    frame_mb = s.depth_camera.width_px * s.depth_camera.height_px * 2 / 2**20
    cfg = ReconConfig(depth_cache_mb=frame_mb * (FRAMES // 2 + 0.5))
    with repeatable_open3d():
        tracks, tracker, _, depths = track_session(s, cfg)
        poses, _ = poses_after_loop_closure(tracks, tracker, cfg)
        used = [T is not None for T in poses]
        kept = []
        for i in range(len(s)):  # what the tracking pass kept before
            raw = s.read_depth_raw(i)
            kept.append(np.where(crop_depth(raw.astype(np.float32) * np.float32(s.depth_scale_m),
                                            s.depth_camera, cfg) > 0, raw, np.uint16(0)))
        assert isinstance(depths, recon.CroppedDepth) and len(depths) == len(s)
        assert sorted(depths.kept) == list(range(FRAMES // 2))  # the first frames, while the budget lasted
        assert all(np.array_equal(depths[i], kept[i]) and depths[i].dtype == np.uint16 for i in range(len(s)))
        mesh_a, surf_a, _ = fuse_session(s, poses, used, cfg, depths)
        mesh_b, surf_b, _ = fuse_session(s, poses, used, cfg, kept)
        mesh_c, _, _ = fuse_session(s, poses, used, cfg)  # default: every frame read from the session
    assert len(mesh_a.triangles) > 1000
    _meshes_equal(mesh_a, mesh_b)
    _meshes_equal(mesh_a, mesh_c)
    assert np.array_equal(np.asarray(surf_a.points), np.asarray(surf_b.points))
    assert sum(t.is_keyframe for t in tracks) < len(tracks)
    for t, T in zip(tracks, poses):
        assert T is not None and (t.cloud.fine is not None) == t.is_keyframe
        assert len(t.cloud.coarse.points) > 0
    assert {kf.frame for kf in tracker.keyframes} == {i for i, t in enumerate(tracks) if t.is_keyframe}
    assert all(kf.cloud.fine is not None for kf in tracker.keyframes)


def test_dropping_fine_clouds_changes_nothing(session, tmp_path, monkeypatch):
    """recon with the non-keyframes' fine clouds dropped after tracking writes the same trajectory
    and mesh, bit for bit, as with every cloud kept: the later passes do not read them."""
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(session, d, ignore=shutil.ignore_patterns("recon"))
    recon.run(a)
    monkeypatch.setattr(TrackingCloud, "for_refinement", lambda self: self)
    recon.run(b)
    ta, tb = [json.loads((d / "recon" / "trajectory.json").read_text()) for d in (a, b)]
    assert ta["frames"] == tb["frames"] and ta["loops"] == tb["loops"]
    assert (a / "recon" / "mesh.ply").read_bytes() == (b / "recon" / "mesh.ply").read_bytes()


def test_synthetic_orbits():
    """SynthConfig.orbits: the default one orbit is unchanged bit for bit; with three, the camera
    comes back to where it was one orbit earlier (within the hand-held jitter)."""
    def traj(cfg, n):
        return scan_trajectory(n, np.random.default_rng(5), cfg, target_w=(0, 0, 0.15), object_radius_m=0.2)

    one = traj(SynthConfig(), 120)
    assert np.array_equal(one, traj(SynthConfig(orbits=1.0), 120))
    three = traj(SynthConfig(orbits=3), 360)
    d = np.linalg.norm(three[:240, :3, 3] - three[120:, :3, 3], axis=1)
    assert d.max() < 0.05  # jitter 4 mm position + 1 cm aim, smooth
    step = np.linalg.norm(np.diff(three[:, :3, 3], axis=0), axis=1)
    assert np.median(step) > 0.02  # it does move: ~3 cm a frame at 3 deg
    assert SynthConfig(orbits=0).problem() is not None and SynthConfig(orbits=2.5).problem() is None


def test_global_registration_spreads_over_the_map_while_lost(monkeypatch):
    """Lost for good (the camera moved on while the prediction stayed at the last pose): the first
    global registration goes to the keyframe nearest the prediction, the later ones to keyframes
    spread over the whole map, so one that sees where the camera really is (keyframes 12-15, on
    the far side of a 30-keyframe orbit) is found after a few tries, not when the camera happens
    to come back; tracking then resumes there."""
    cfg = ReconConfig(relocalise_every=1, relocalise_global_every=1)
    tracker = Tracker(cfg)
    a = np.arange(30) * 2 * np.pi / 30
    for k in range(30):
        eye = [0.6 * np.cos(a[k]), 0.6 * np.sin(a[k]), 0.3]
        tracker.keyframes.append(Keyframe(k, look_at_T_wc(np.array(eye), np.zeros(3)), _cloud(np.full((600, 3), k, float))))
    tracker._last = (29, tracker.keyframes[29].T_wc)
    good = odometry.IcpResult(np.eye(4), 0.9, 0.003, 0.05, False)
    bad = odometry.IcpResult(np.eye(4), 0.0, 1.0, 0.0, False)
    seen_from_here = {12, 13, 14, 15}
    targets = []

    def fake_global(s, t, c):
        targets.append(int(np.asarray(t.fine.points)[0, 0]))
        return np.full((4, 4), float(targets[-1]))  # marks the target for the ICP after it

    def fake_register(src, tgt, T_init, T_prior, c):  # only a global registration to a keyframe that sees it works
        k = int(np.asarray(tgt.fine.points)[0, 0])
        return good if T_init[0, 0] == k and k in seen_from_here else bad

    monkeypatch.setattr(odometry, "global_register", fake_global)
    monkeypatch.setattr(odometry, "register", fake_register)
    frame = _cloud(np.zeros((600, 3)))
    out = []
    while not out or out[-1].T_wc is None:
        out.append(tracker.track(30 + len(out), frame))
    assert targets[0] == 29  # the nearest to the last pose
    assert targets[1:] == [spread_keyframe(k, 30) for k in range(1, len(targets))]
    assert targets[-1] in seen_from_here and len(out) == len(targets) <= 6  # measured: 5 (29, 18, 7, 25, 14)
    assert f"keyframe {targets[-1]}" in out[-1].relocalised
    ids = {spread_keyframe(k, 30) for k in range(1, 31)}
    assert max(np.diff(sorted(ids))) <= 3 and min(ids) <= 2 and max(ids) >= 27  # 30 tries leave no wide gap
