"""The free-space check of re-localised poses (recon.odometry.free_space_violation, Tracker._sees_map)."""
import numpy as np
import open3d as o3d

from recon import odometry
from recon.config import ReconConfig
from recon.odometry import Keyframe, Tracker, free_space_violation
from recon.preprocess import TrackingCloud


def _square(half_m: float, z_m: float, step_m: float = 0.004) -> np.ndarray:
    """A square of side 2 * half_m facing the camera at depth z_m (camera frame), on a grid."""
    g = np.arange(-half_m, half_m + 1e-9, step_m)
    x, y = np.meshgrid(g, g)
    return np.c_[x.ravel(), y.ravel(), np.full(x.size, z_m)]


def _in_shadow(pts: np.ndarray, half_m: float, z_m: float) -> np.ndarray:
    """Points hidden from the camera (at the origin) behind a square of ``half_m`` at ``z_m``."""
    return np.all(np.abs(pts[:, :2] / pts[:, 2:3]) <= half_m / z_m, axis=1)


def _cloud(pts: np.ndarray) -> TrackingCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return TrackingCloud(pc, pc.voxel_down_sample(0.008), None, 0.0, 0.015, 0.004)


def test_free_space_violation_counts_only_model_points_in_front():
    """A wall seen at 1 m: the same wall as the model leaves nothing in front (0), a model 20 cm
    nearer is all in front (1), one 20 cm farther is hidden behind what was seen and not counted (0),
    and a half-wall model nearer over half the view is in front for exactly its share."""
    seen = _square(0.3, 1.0)
    bin_rad, tol = 0.008, 0.024
    assert free_space_violation(seen, seen, bin_rad, tol) == 0.0
    assert free_space_violation(seen, _square(0.2, 0.8), bin_rad, tol) == 1.0
    assert free_space_violation(seen, _square(0.3, 1.2), bin_rad, tol) == 0.0
    left_nearer = seen.copy()
    left_nearer[left_nearer[:, 0] < 0, 2] = 0.8  # scaled along its rays: still inside the view
    left_nearer[left_nearer[:, 0] < 0] *= [0.8, 0.8, 1.0]
    share = np.mean(seen[:, 0] < 0)
    # the two halves have the same number of points: bins keep the split up to one column (1.4 %)
    assert abs(free_space_violation(seen, left_nearer, bin_rad, tol) - share) < 0.02


def test_a_relocalisation_that_leaves_map_surface_in_front_is_rejected(monkeypatch):
    """The keyframe saw a wall at 1 m with a 25 cm plate 15 cm in front of it; a frame that sees the
    wall alone fits it well (registration stubbed: fitness 0.9 at the keyframe's own pose) but the
    keyframe's plate lies where the frame saw through to the wall, ~19 % of the keyframe's
    comparable points: that resume after dropped frames is refused. The same frame with the plate
    in view is taken."""
    wall, plate = _square(0.3, 1.0), _square(0.125, 0.85)
    keyframe_pts = np.r_[wall[~_in_shadow(wall, 0.125, 0.85)], plate]
    good = odometry.IcpResult(np.eye(4), 0.9, 0.003, 0.05, False)
    monkeypatch.setattr(odometry, "register", lambda src, tgt, T_init, T_prior, cfg: good)
    monkeypatch.setattr(odometry, "global_register", lambda src, tgt, cfg: np.eye(4))

    def resume(frame_pts, **cfg):
        tracker = Tracker(ReconConfig(**cfg))
        tracker.keyframes.append(Keyframe(0, np.eye(4), _cloud(keyframe_pts)))
        tracker._last = (0, np.eye(4))
        return tracker.track(5, _cloud(frame_pts))  # 4 frames dropped since: a resume

    assert resume(wall).T_wc is None
    assert resume(wall, relocalise_max_violation=1.0).T_wc is not None  # refused by the check alone
    assert np.allclose(resume(keyframe_pts).T_wc, np.eye(4))


def test_the_fittest_relocalisation_wins_not_the_nearest_keyframe(monkeypatch):
    """Lost, three keyframes near the prediction: the nearest fits at 0.81 (a box's flat faces seen
    turned 90 deg), a farther one at 0.99 (registration stubbed, fitness by target keyframe): the
    frame is re-localised against the farther one."""
    tracker = Tracker(ReconConfig())
    for k, x in enumerate((0.0, 0.05, 0.10)):
        T = np.eye(4)
        T[0, 3] = x
        tracker.keyframes.append(Keyframe(k, T, _cloud(np.full((600, 3), k, float))))
    tracker._last = (0, np.eye(4))
    fitness = {0: 0.81, 1: 0.5, 2: 0.99}
    lost = odometry.IcpResult(np.eye(4), 0.1, 0.02, 0.05, False)

    def fake_register(src, tgt, T_init, T_prior, cfg):
        k = int(np.asarray(tgt.fine.points)[0, 0])
        return lost if T_prior is not None else odometry.IcpResult(np.eye(4), fitness[k], 0.003, 0.05, False)

    monkeypatch.setattr(odometry, "register", fake_register)
    out = tracker.track(1, _cloud(np.zeros((600, 3))))  # at the camera: no depth for the free-space check
    assert "keyframe 2 " in out.relocalised and out.fitness == 0.99
