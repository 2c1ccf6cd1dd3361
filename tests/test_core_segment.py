"""core.segment: the label's mask checked against the measured depth, against the scene's truth."""
import cv2
import numpy as np
import pytest

from core.errors import ShapeError
from core.formats import Session
from core.segment import part_points_from_mask, sample_points
from eval_scene import CAM_D, SIZE_M, make_session


def test_segmentation_matches_truth_and_drops_background_and_occluder(tmp_path):
    truth = make_session(tmp_path, n_frames=4, occlude=(1, 3), invisible=())
    s = Session.load(tmp_path)
    for i in range(4):
        mask = cv2.imread(str(tmp_path / f"gt/masks/drawer/{i:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
        pts, kept = part_points_from_mask(s.read_depth_m(i), mask, CAM_D, truth["T_cp"][i], SIZE_M, 0.01)
        part = truth["part_id"][i]
        assert len(pts) == kept.sum()
        # 1 mm depth noise against a 1 cm margin: every true part pixel is kept, nothing else is
        assert (kept & ~part).sum() == 0
        assert (kept & part).sum() == part.sum()
        assert (mask & ~part).sum() > 50  # the mask alone would have let background in (the check matters)
        if i in (1, 3):
            assert (mask & truth["occluder"][i]).sum() > 50  # ... and the occluder
        # the kept points are the measured surface: within noise of the box, inside it
        pts_p = (pts - truth["T_cp"][i][:3, 3]) @ truth["T_cp"][i][:3, :3]
        assert np.all(np.abs(pts_p) <= SIZE_M / 2 + 0.01)


def test_no_depth_or_empty_mask_gives_no_points_and_shapes_are_checked():
    depth = np.zeros((CAM_D.height_px, CAM_D.width_px), np.float32)
    mask = np.ones_like(depth, bool)
    pts, kept = part_points_from_mask(depth, mask, CAM_D, np.eye(4), SIZE_M, 0.01)
    assert pts.shape == (0, 3) and not kept.any()
    with pytest.raises(ShapeError):
        part_points_from_mask(depth, mask[:10], CAM_D, np.eye(4), SIZE_M, 0.01)


def test_sample_points():
    rng = np.random.default_rng(0)
    many = np.arange(3000 * 3, dtype=float).reshape(-1, 3)
    s = sample_points(many, 1024, rng)
    assert s.shape == (1024, 3) and s.dtype == np.float32
    assert len(np.unique(s[:, 0])) == 1024  # without replacement when there are enough
    few = many[:10]
    s = sample_points(few, 1024, rng)
    assert s.shape == (1024, 3) and set(s[:, 0]) <= set(few[:, 0].astype(np.float32))
    with pytest.raises(ShapeError):
        sample_points(np.zeros((0, 3)), 1024, rng)


def _render_alone(mesh, T_cp, cam):
    """Pixels the part covers when rendered alone at T_cp (what a mask that ignores the rest of the
    scene gives: occluded pixels included)."""
    import open3d as o3d
    import trimesh

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(trimesh.transform_points(mesh.vertices, T_cp).astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(cam.K), o3d.core.Tensor(np.eye(4)),
                                                              cam.width_px, cam.height_px)
    return np.isfinite(scene.cast_rays(rays)["t_hit"].numpy())


def test_segmentation_against_the_synthetic_truth(tmp_path):
    """A synthetic L515 scan (noise, missing and mixed edge readings): each part rendered alone at its
    true pose as the mask, checked against the truth part-id images."""
    import trimesh

    import synth
    from eval.truth import truth_part_poses

    s = synth.run(tmp_path / "s", "drawer_cabinet", frames=3, seed=1, cfg=synth.SynthConfig(resolution_scale=0.25))
    poses = truth_part_poses(s)
    parts = s.ground_truth["objects"][0]["parts"]
    tp = fp = fn = mask_fp = 0
    for i in range(len(s)):
        ids = cv2.imread(str(s.root / "truth" / "part_ids" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        depth = s.read_depth_m(i)
        for k, p in enumerate(parts):
            truth = (ids == 10 + k) & (depth > 0)  # part-id values: 10 + the part's position
            if truth.sum() < 100:  # a sliver at quarter resolution says little
                continue
            T_cp = poses[p["name"]][1][s.frames[i]["index"]]
            mask = _render_alone(trimesh.load(s.root / "reference" / "parts" / f"{p['name']}.ply", process=False),
                                 T_cp, s.depth_camera)
            _, kept = part_points_from_mask(depth, mask, s.depth_camera, T_cp, p["size_m"])
            tp += (kept & truth).sum()
            fp += (kept & ~truth).sum()
            fn += (truth & ~kept).sum()
            mask_fp += (mask & (depth > 0) & ~truth).sum()
    assert tp > 1000
    # measured at quarter resolution: precision 0.95, recall 0.97; the misses are edge pixels whose
    # readings the synthetic L515 mixes with the background, the extras the parts' own box corners
    assert tp / (tp + fp) > 0.92 and tp / (tp + fn) > 0.94
    assert mask_fp > 5 * fp  # the mask alone is mostly wrong here (drawer trays hidden in the cabinet)
