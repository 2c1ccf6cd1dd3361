"""SAFAG data: synthetic samples with their true canonical pose, splits, caches, GAPartNet reader."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from core.errors import ToolkitError
from core.gapart import CLASS_NAMES
from safag.data import (SETS, SPLITS, UNSEEN_FAMILY, UNSEEN_HOST, VAL_FAMILY, DataConfig, generate, load_npz,
                        outward_axis, save_npz, split_of)
from synth.parts import ALL_FAMILIES
from safag.gapartnet import read_folder, read_sample, umeyama


@pytest.fixture(scope="module")
def seen():
    return generate(1, "seen", seed=11, cfg=DataConfig(n_points=256))


def test_samples_lie_in_their_true_part_box(seen):
    assert seen["points"].shape == (9, 256, 3) and seen["T_cp"].shape == (9, 4, 4)
    assert sorted(seen["cls"].tolist()) == list(range(9))
    for p, T, c, size in zip(seen["points"], seen["T_cp"], seen["cls"], seen["size_m"]):
        q = (p - T[:3, 3]) @ T[:3, :3]  # points in the canonical part frame
        # the true box holds the part's points up to the depth noise (a few mm at these ranges) and
        # the 2 cm flying-pixel gate: at least 95% within the box grown by 1 cm
        inside = np.all(np.abs(q) <= size / 2 + 0.01, axis=1)
        assert inside.mean() >= 0.95, (CLASS_NAMES[c], inside.mean())
        # handles, buttons, knobs are seen from their outward side: z_part points to the camera
        if CLASS_NAMES[c] in ("round_fixed_handle", "slider_button", "hinge_knob", "line_fixed_handle"):
            assert T[:3, 2] @ (-T[:3, 3]) > 0, CLASS_NAMES[c]
        # a drawer is seen from the front: its pull direction x points to the camera (not its z, up)
        if CLASS_NAMES[c] == "slider_drawer":
            assert T[:3, 0] @ (-T[:3, 3]) / np.linalg.norm(T[:3, 3]) > np.cos(np.radians(70)), "slider_drawer"


def _view_angle_deg(data) -> np.ndarray:
    """Angle between each sample's direction to the camera and its part's outward axis: the camera
    looks from the part's origin plus that direction, so in the camera frame the direction is -t_cp."""
    t = data["T_cp"][:, :3, 3]
    axes = np.stack([T[:3, outward_axis(CLASS_NAMES[c])] for T, c in zip(data["T_cp"], data["cls"])])
    return np.degrees(np.arccos(np.einsum("si,si->s", -t, axes) / np.linalg.norm(t, axis=1)))


def test_view_range_of_front_and_oblique_sets(seen):
    assert np.all(_view_angle_deg(seen) <= 65.0 + 1e-6)
    spec = SETS["test_seen_oblique"]
    obl = generate(1, "seen", seed=12, cfg=spec.data_config(n_points=64))
    ang = _view_angle_deg(obl)
    # every class still renders (min_points visible) at 65 to 88 deg, and only there
    assert sorted(obl["cls"].tolist()) == list(range(9))
    assert np.all((ang >= spec.min_view_deg - 1e-6) & (ang <= spec.max_view_deg + 1e-6)), ang


def test_wrong_truth_fails_the_box_check(seen):
    # the check above can fail: the same points against a pose rotated 90 degrees about x
    R90 = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    i = int(np.nonzero(seen["cls"] == CLASS_NAMES.index("hinge_door"))[0][0])  # a flat slab: y and z differ most
    T = seen["T_cp"][i].copy()
    T[:3, :3] = T[:3, :3] @ R90
    q = (seen["points"][i] - T[:3, 3]) @ T[:3, :3]
    assert np.all(np.abs(q) <= seen["size_m"][i] / 2 + 0.01, axis=1).mean() < 0.95


def test_split_rules():
    assert split_of("hinge_door", UNSEEN_FAMILY["hinge_door"], "storage_box") == "unseen"
    assert split_of("slider_button", "cylinder", UNSEEN_HOST["slider_button"]) == "unseen"
    assert split_of("slider_button", "cylinder", "panel") == "seen"
    assert split_of("hinge_door", VAL_FAMILY["hinge_door"], "storage_box") == "unseen_val"
    for split in ("unseen", "unseen_val"):
        un = generate(1, split, seed=3, cfg=DataConfig(n_points=64), classes=("hinge_door", "slider_button"))
        for fam, host, c in zip(un["family"], un["host"], un["cls"]):
            assert split_of(CLASS_NAMES[c], fam, host) == split


def test_splits_are_disjoint_by_family_and_scene():
    for cls, fams in ALL_FAMILIES.items():
        by_split = {sp: {f for f in fams if split_of(cls, f, "any_host") == sp} for sp in SPLITS}
        # four families to train on; the validation and the test family are one each, and differ
        assert len(by_split["seen"]) >= 4 and by_split["unseen_val"] == {VAL_FAMILY[cls]}, cls
        assert by_split["unseen"] == {UNSEEN_FAMILY[cls]} and VAL_FAMILY[cls] != UNSEEN_FAMILY[cls], cls
    # no two fixed sets share a seed, so no two share a scene (each scene's seed is (set seed, class, attempt))
    seeds = [spec.seed for spec in SETS.values()]
    assert len(set(seeds)) == len(seeds)
    d = generate(2, "seen", seed=21, cfg=DataConfig(n_points=32), classes=("hinge_knob", "hinge_door"))
    assert d["scene_seed"].shape == (4, 3) and set(d["scene_seed"][:, 0]) == {21}
    assert set(map(tuple, d["scene_seed"][:, 1:])) <= {(c, k) for c in (1, 3, 7) for k in range(400)}


def test_the_set_does_not_depend_on_the_worker_count():
    cfg = DataConfig(n_points=32)
    one = generate(2, "seen", seed=4, cfg=cfg, classes=("slider_lid", "hinge_lid"))
    two = generate(2, "seen", seed=4, cfg=cfg, classes=("slider_lid", "hinge_lid"), workers=2)
    np.testing.assert_array_equal(one["points"], two["points"])
    np.testing.assert_array_equal(one["scene_seed"], two["scene_seed"])


def test_label_segmentation_takes_what_eval_would():
    # eval's box gate lets neighbouring surfaces within its margins in and keeps the part's own points:
    # most points (>= 80 %) lie in the part's true box grown by eval's 3 mm and 1 cm depth margin
    # plus 3 sd of the labels' 1 mm error
    lab = generate(3, "seen", seed=8, cfg=DataConfig(n_points=256), classes=("line_fixed_handle", "slider_drawer"))
    for p, T, size in zip(lab["points"], lab["T_cp"], lab["size_m"]):
        q = (p - T[:3, 3]) @ T[:3, :3]
        assert np.all(np.abs(q) <= size / 2 + 0.003 + 0.011 + 0.003, axis=1).mean() >= 0.8


def test_cache_round_trip_and_bad_files(tmp_path, seen):
    save_npz(tmp_path / "d.npz", seen)
    d = load_npz(tmp_path / "d.npz")
    np.testing.assert_array_equal(d["points"], seen["points"])
    with pytest.raises(ToolkitError, match="not found"):
        load_npz(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ToolkitError, match="not a readable"):
        load_npz(tmp_path / "bad.npz")


def _write_gapartnet(root, R, t, s):
    """One sample in GAPartNet's sampled-data layout: a hinge_knob (id 8) and background points."""
    rng = np.random.default_rng(0)
    npcs = rng.uniform(-0.5, 0.5, (300, 3)) * [0.8, 0.8, 0.3]
    part_c = s * npcs @ R.T + t
    bg = rng.uniform(-0.3, 0.3, (200, 3)) + [0, 0, 0.8]
    pts = np.concatenate([part_c, bg])
    center, radius = (pts.max(0) + pts.min(0)) / 2, 0.7
    sem = np.r_[np.full(300, 8), np.zeros(200)].astype(np.int32)
    ins = np.r_[np.zeros(300), np.full(200, -100)].astype(np.int32)
    (root / "pth").mkdir(parents=True)
    (root / "meta").mkdir()
    torch.save((((pts - center) / radius).astype(np.float32), np.zeros((500, 3), np.float32), sem, ins,
                np.r_[npcs, np.zeros((200, 3))].astype(np.float32), np.zeros((500, 2), np.int32)),
               root / "pth" / "Remote_0001_00_000.pth")
    np.savetxt(root / "meta" / "Remote_0001_00_000.txt", np.r_[radius, center], delimiter=",")


def test_gapartnet_reader_recovers_the_pose(tmp_path):
    R = Rotation.random(random_state=4).as_matrix()
    t, s = np.array([0.05, -0.02, 0.7]), 0.06
    _write_gapartnet(tmp_path, R, t, s)
    parts = read_sample(tmp_path / "pth" / "Remote_0001_00_000.pth")
    assert len(parts) == 1 and parts[0]["class"] == "hinge_knob"
    np.testing.assert_allclose(parts[0]["T_cp"][:3, :3], R, atol=1e-5)  # float32 storage
    np.testing.assert_allclose(parts[0]["T_cp"][:3, 3], t, atol=1e-5)
    assert parts[0]["npcs_scale_m"] == pytest.approx(s, rel=1e-4)
    d = read_folder(tmp_path, n_points=128)
    assert d["points"].shape == (1, 128, 3) and d["cls"].tolist() == [7]


def test_gapartnet_reader_errors(tmp_path):
    with pytest.raises(ToolkitError, match="no pth"):
        read_folder(tmp_path)
    (tmp_path / "pth").mkdir()
    (tmp_path / "pth" / "x.pth").write_bytes(b"not torch")
    with pytest.raises(ToolkitError, match="not a GAPartNet sample"):
        read_sample(tmp_path / "pth" / "x.pth")


def test_umeyama_exact():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 3))
    R = Rotation.random(random_state=9).as_matrix()
    s, R2, t2 = umeyama(a, 0.3 * a @ R.T + [1, 2, 3])
    assert s == pytest.approx(0.3) and np.allclose(R2, R) and np.allclose(t2, [1, 2, 3])
