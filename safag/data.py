"""Training, validation and test samples for SAFAG from the synthetic camera (synth).

One sample: a procedurally varied host object (synth.scenes.build_scene) on the table, one
of its parts viewed from a random viewpoint (occlusion by the host included), L515-like depth noise
(synth.render.l515_noise), the part's points segmented as eval segments a labelled frame (the label's
mask, a pixel or two off, and its box, core.segment), sampled to N points, and the truth T_cp
(CONVENTIONS.md canonical part frame).

Splits by shape family and host (as GAPartNet holds out categories): a part is *unseen* (the test
split) when its family is its class's UNSEEN_FAMILY or it sits on UNSEEN_HOST; *unseen_val* when its
family is VAL_FAMILY (held out for choosing settings); *seen* otherwise (four families per class).
Training uses seen parts only. Every scene of a set comes from the seed (set seed, class, attempt), so
sets with different seeds share no scene.

Rendering is a 192x192 window aimed at the part: the L515's own full-resolution pixels around the
part where it fits, else the same view at a lower resolution (big doors and lids).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import L515_DEPTH, PinholeCamera
from core.errors import ToolkitError
from core.gapart import CLASS_NAMES, get_class
from core.io import write_bytes_atomic
from core.se3 import inv_T, look_at_T_wc, make_T, rot_axis_angle
from core.segment import BOX_GROW_M, DEPTH_MARGIN_M
from synth.parts import ALL_FAMILIES, FAMILIES

HOSTS = {"slider_drawer": ("drawer_cabinet",), "round_fixed_handle": ("drawer_cabinet", "storage_box", "bucket"),
         "line_fixed_handle": ("drawer_cabinet", "storage_box"), "hinge_door": ("storage_box",),
         "hinge_lid": ("laptop",), "slider_button": ("button_panel", "laptop"), "slider_lid": ("bucket",),
         "hinge_handle": ("bucket",), "hinge_knob": ("button_panel",)}
UNSEEN_FAMILY = {"slider_drawer": "overlay_front", "round_fixed_handle": "cylinder", "line_fixed_handle": "u_bar",
                 "hinge_door": "framed", "hinge_lid": "rounded", "slider_button": "box", "slider_lid": "dome",
                 "hinge_handle": "arc", "hinge_knob": "cylinder"}
UNSEEN_HOST = {"round_fixed_handle": "bucket", "slider_button": "laptop"}
# the validation split's own held-out family: the last of each class's six (synth.parts.ALL_FAMILIES)
VAL_FAMILY = {cls: fams[-1] for cls, fams in ALL_FAMILIES.items()}
SPLITS = ("seen", "unseen", "unseen_val")
FAMILY_SETS = {"all": ALL_FAMILIES, "classic": FAMILIES}  # classic: the first checkpoints' two per class
SEGMENTATIONS = ("label", "pixels")


@dataclass(frozen=True)
class DataConfig:
    n_points: int = 1024
    crop_px: int = 192                  # rendered window around the part
    distance_m: tuple = (0.35, 0.85)    # camera distance to the part centre
    max_view_deg: float = 65.0          # view direction within this angle of the part's outward axis
    min_view_deg: float = 0.0           # ... and at least this far from it (an oblique-view set)
    max_depth_error_m: float = 0.02     # part pixels whose noisy depth is further off are dropped
    min_points: int = 64                # fewer valid part pixels: draw another view
    views_per_scene: int = 2
    families: str = "all"               # FAMILY_SETS: "all" six per class, "classic" the first sets' two
    segmentation: str = "label"         # "label": as eval segments (a label's mask and box); "pixels": the part's own pixels
    mask_grow_px: tuple = (-1, 2)       # "label": the mask's edge is this many pixels off (uniform integer; < 0 erodes)
    label_error: tuple = (0.001, 0.2)   # "label": the label pose's error, sd in metres and degrees (our labels', docs/uncertainty.md)
    depth_margin_m: float = DEPTH_MARGIN_M  # "label": eval's depth gate about the label's box
    box_grow_m: float = BOX_GROW_M      # "label": eval's box growth for the pixel test

    def __post_init__(self):
        if not 0.0 <= self.min_view_deg < self.max_view_deg <= 180.0:
            raise ToolkitError(f"view range {self.min_view_deg}..{self.max_view_deg} deg: need 0 <= min < max <= 180")
        if self.families not in FAMILY_SETS:
            raise ToolkitError(f"families {self.families!r}: choose one of {', '.join(FAMILY_SETS)}")
        if self.segmentation not in SEGMENTATIONS:
            raise ToolkitError(f"segmentation {self.segmentation!r}: choose one of {', '.join(SEGMENTATIONS)}")


def split_of(cls: str, family: str, host: str) -> str:
    if family == UNSEEN_FAMILY.get(cls) or host == UNSEEN_HOST.get(cls):
        return "unseen"
    return "unseen_val" if family == VAL_FAMILY.get(cls) else "seen"


def _crop_camera(cfg: DataConfig, window_m: float, distance_m: float) -> PinholeCamera:
    """A crop_px window aimed at the part: the L515's own pixels where the part fits in it, else
    the same view at a lower resolution (so a door is seen whole, a button at full detail)."""
    f = min(L515_DEPTH.fx_px, cfg.crop_px * distance_m / window_m)
    c = (cfg.crop_px - 1) / 2
    return PinholeCamera(cfg.crop_px, cfg.crop_px, f, f * L515_DEPTH.fy_px / L515_DEPTH.fx_px, c, c)


# the canonical axis that points out of the host, per CONVENTIONS.md: z for every class but the
# drawer, whose x is the pull direction (its z is up: viewing around z saw drawers from above, where
# the cabinet hides them, and trained the model on their top edges only)
OUTWARD_AXIS = {"slider_drawer": 0}


def outward_axis(cls: str) -> int:
    return OUTWARD_AXIS.get(cls, 2)


def _random_view(rng, p_center_w, z_part_w, cfg: DataConfig) -> np.ndarray:
    for _ in range(50):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if not cfg.min_view_deg <= np.degrees(np.arccos(np.clip(d @ z_part_w, -1, 1))) <= cfg.max_view_deg:
            continue
        eye = p_center_w + d * rng.uniform(*cfg.distance_m)
        if eye[2] < 0.05:  # keep the camera above the table top
            continue
        target = p_center_w + rng.normal(scale=0.005, size=3)
        return look_at_T_wc(eye, target, up_w=(0, 0, 1) if abs(d[2]) < 0.95 else (1, 0, 0))
    return None


def render_part_views(scene, part_index: int, rng, cfg: DataConfig, n_views: int) -> list:
    """Up to ``n_views`` samples of one part: dicts points_c (n_points, 3) float32, T_cp (4, 4),
    class, family, host, visible (number of part pixels before sampling)."""
    from synth.render import (OBJECT, SynthConfig, depth_edges, incidence_cos, l515_noise,
                                      make_raycaster, place_object, render_depth, table_meshes)

    scfg = SynthConfig()
    T_wo = place_object(rng, scfg)
    table, floor = table_meshes(scfg)
    obj = scene.object_mesh.copy()
    obj.apply_transform(T_wo)
    raycaster, _ = make_raycaster([table, floor, obj])
    part = scene.parts[part_index]
    T_wp = T_wo @ part.T_op
    window_m = 1.3 * float(np.linalg.norm(part.size_m))
    out = []
    for _ in range(4 * n_views):
        if len(out) == n_views:
            break
        T_wc = _random_view(rng, T_wp[:3, 3], T_wp[:3, outward_axis(part.cls)], cfg)
        if T_wc is None:
            continue
        cam = _crop_camera(cfg, window_m, float(np.linalg.norm(T_wc[:3, 3] - T_wp[:3, 3])))
        depth, gid, tid, normal_w = render_depth(raycaster, cam, T_wc)
        edges = depth_edges(depth, scfg.edge_jump_m, scfg.edge_width_px)
        noisy = l515_noise(depth, incidence_cos(cam, T_wc, normal_w), edges, rng, scfg)
        part_px = gid == OBJECT
        part_px[part_px] = scene.face_part[tid[part_px]] == part_index
        T_cp = inv_T(T_wc) @ T_wp
        if cfg.segmentation == "label":
            pts = label_segmentation(noisy, part_px, cam, T_cp, part.size_m, rng, cfg)
        else:  # flying pixels far off the surface are what a depth-aware segmentation drops
            vs, us = np.nonzero(part_px & (noisy > 0) & (np.abs(noisy - depth) < cfg.max_depth_error_m))
            pts = cam.back_project_pixels(np.stack([us, vs], 1), noisy[vs, us])
        if len(pts) < cfg.min_points:
            continue
        sel = rng.choice(len(pts), cfg.n_points, replace=len(pts) < cfg.n_points)
        out.append({"points_c": pts[sel].astype(np.float32), "T_cp": T_cp,
                    "class": part.cls, "family": part.family, "host": scene.host, "visible": int(len(pts)),
                    "size_m": np.asarray(part.size_m, float)})
    return out


def label_segmentation(depth_m, part_px, cam, T_cp, size_m, rng, cfg: DataConfig) -> np.ndarray:
    """The part's points as eval takes them from a labelled frame (eval.oracle_segmentation): the
    part's pixels grown or shrunk by a pixel or two (a label mask's edge), gated by the box of a label
    pose off the truth by the labels' own error (core.segment). Neighbouring surfaces inside the box's
    margin come along, as they do in eval. depth_m (H, W) noisy metres; part_px (H, W) bool -> (N, 3)."""
    from scipy.ndimage import binary_dilation, binary_erosion

    from core.segment import part_points_from_mask

    grow = int(rng.integers(cfg.mask_grow_px[0], cfg.mask_grow_px[1] + 1))
    mask = binary_dilation(part_px, iterations=grow) if grow > 0 else \
        binary_erosion(part_px, iterations=-grow) if grow < 0 else part_px
    sd_m, sd_deg = cfg.label_error
    axis = rng.normal(size=3)
    T_err = make_T(rot_axis_angle(axis / np.linalg.norm(axis), np.radians(rng.normal(scale=sd_deg))),
                   rng.normal(scale=sd_m, size=3))
    pts, _ = part_points_from_mask(depth_m, mask, cam, T_cp @ T_err, size_m, cfg.depth_margin_m, cfg.box_grow_m)
    return pts


def generate(n_per_class: int, split: str, seed: int, cfg: DataConfig = DataConfig(), classes=CLASS_NAMES,
             progress=None, workers: int = 1) -> dict:
    """A class-balanced set of ``n_per_class`` samples of each class from ``split``.

    Scene attempt k of class c draws everything (host, shapes, part, views) from the seed
    (seed, c, k), so the set is the same whatever ``workers`` (processes rendering attempts side by
    side) and sets with different seeds share no scene. ``cfg.families == "classic"``: the first
    sets' generator (one stream from ``seed``), kept so their fixed check set regenerates.

    Returns arrays: points (S, N, 3) float32 camera frame, T_cp (S, 4, 4), cls (S,) class index
    (GAPart id - 1), visible (S,) segmented points, size_m (S, 3) box extents, scene_seed (S, 3)
    (the attempt's seed; -1 for "classic"), and lists family, host."""
    if split not in SPLITS:
        raise ToolkitError(f"unknown split {split!r}; choose one of {SPLITS}")
    attempts = _classic_attempts(seed, cfg) if cfg.families == "classic" else None
    samples, total = [], n_per_class * len(classes)
    pool = _pool(workers)
    try:
        for cls in classes:
            got, k, c = [], 0, get_class(cls).id - 1
            while len(got) < n_per_class:
                if k > 50 * n_per_class + 200:
                    raise ToolkitError(f"could not draw {split} samples of {cls} from the synthetic scenes")
                chunk = range(k, k + (1 if pool is None else 8 * workers))
                jobs = [(cls, split, (seed, c, kk), cfg) for kk in chunk]
                results = (attempts(*j, n_per_class - len(got)) for j in jobs) if attempts else \
                    (map(_attempt, *zip(*jobs)) if pool is None else pool.map(_attempt, *zip(*jobs)))
                for r in results:
                    got += r[:n_per_class - len(got)]
                k += len(chunk)
                if progress:
                    progress(len(samples) + len(got), total)
            samples += got
    finally:
        if pool is not None:
            pool.shutdown()
    return {"points": np.stack([s["points_c"] for s in samples]),
            "T_cp": np.stack([s["T_cp"] for s in samples]),
            "cls": np.array([get_class(s["class"]).id - 1 for s in samples], np.int64),
            "visible": np.array([s["visible"] for s in samples]),
            "size_m": np.stack([s["size_m"] for s in samples]),
            "scene_seed": np.array([s["scene_seed"] for s in samples], np.int64),
            "family": [s["family"] for s in samples], "host": [s["host"] for s in samples]}


def _pool(workers: int):
    if workers <= 1:
        return None
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(workers)


def _scene_attempt(cls: str, split: str, rng, cfg: DataConfig, scene_seed, n_views: int) -> list:
    """One host object drawn from ``rng``; up to ``n_views`` views of one of its parts of ``cls`` in
    ``split`` (none when it has no such part)."""
    from synth.scenes import build_scene

    host = HOSTS[cls][int(rng.integers(len(HOSTS[cls])))]
    scene = build_scene(host, np.random.default_rng(int(rng.integers(2 ** 31))) if scene_seed is None else rng,
                        families=FAMILY_SETS[cfg.families])
    idx = [i for i, p in enumerate(scene.parts) if p.cls == cls and split_of(cls, p.family, scene.host) == split]
    if not idx:
        return []
    views = render_part_views(scene, idx[int(rng.integers(len(idx)))], rng, cfg, n_views)
    return [{**v, "scene_seed": scene_seed if scene_seed is not None else (-1, -1, -1)} for v in views]


def _attempt(cls: str, split: str, scene_seed: tuple, cfg: DataConfig) -> list:
    return _scene_attempt(cls, split, np.random.default_rng(list(scene_seed)), cfg, tuple(scene_seed), cfg.views_per_scene)


def _classic_attempts(seed: int, cfg: DataConfig):
    """The first sets' generator: every attempt draws from one stream seeded by ``seed``."""
    rng = np.random.default_rng(seed)
    return lambda cls, split, scene_seed, cfg, remaining: \
        _scene_attempt(cls, split, rng, cfg, None, min(cfg.views_per_scene, remaining))


def subset(data: dict, idx: np.ndarray) -> dict:
    """The samples ``idx`` (indices) of a dataset dict (arrays and lists alike)."""
    return {k: (v[idx] if hasattr(v, "shape") else [v[i] for i in idx]) for k, v in data.items()}


def per_class_subset(data: dict, per_class: int) -> dict:
    """The first ``per_class`` samples of each class of a dataset dict (arrays and lists alike)."""
    return subset(data, np.concatenate([np.nonzero(data["cls"] == c)[0][:per_class] for c in np.unique(data["cls"])]))


def save_npz(path, data: dict) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in data.items()})
    write_bytes_atomic(path, buf.getvalue())


def load_npz(path) -> dict:
    """A dataset cache written by ``save_npz`` (or in the same layout)."""
    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: dataset not found (generate it with `python cli.py model data`)")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / value errors from a truncated or foreign file
        raise ToolkitError(f"{path}: not a readable dataset .npz ({e}); delete it and regenerate") from None
    for key, shape in (("points", 3), ("T_cp", 3), ("cls", 1)):
        if key not in d or d[key].ndim != shape:
            raise ToolkitError(f"{path}: missing or malformed '{key}'; delete it and regenerate")
    if not (len(d["points"]) == len(d["T_cp"]) == len(d["cls"])):
        raise ToolkitError(f"{path}: points, T_cp and cls have different lengths")
    return d


DATA_DIR = Path(__file__).resolve().parents[1] / "runs" / "safag_data"


@dataclass(frozen=True)
class DataSet:
    """One fixed set that `model data` writes and the model card reports."""
    per_class: int                      # samples of each class
    split: str                          # one of SPLITS
    seed: int
    classes: tuple | None = None        # None: all nine
    max_view_deg: float = 65.0          # DataConfig's view range about the part's outward axis
    min_view_deg: float = 0.0

    def data_config(self, n_points: int = 1024) -> DataConfig:
        return DataConfig(n_points=n_points, max_view_deg=self.max_view_deg, min_view_deg=self.min_view_deg)


# test_*: >= 200 per class, views within 65 deg of the part's outward axis, or (*_oblique) 65 to 88 deg
# (a scan that orbits an object sees most of its parts so: the eval benchmark's drawers at a median
# 75 deg, benchmarks/bench_eval.py). train and val_*: the whole 0-88 deg range. val_seen: seen parts of
# other scenes; val_unseen: the validation family (VAL_FAMILY). Every choice is made on train or val;
# the test sets are scored once per release (`model release`).
OBLIQUE_VIEW_DEG = (65.0, 88.0)
FULL_VIEW_DEG = 88.0
SETS = {"train": DataSet(2500, "seen", 7, max_view_deg=FULL_VIEW_DEG),
        "val_seen": DataSet(100, "seen", 11, max_view_deg=FULL_VIEW_DEG),
        "val_unseen": DataSet(100, "unseen_val", 12, max_view_deg=FULL_VIEW_DEG),
        "test_seen": DataSet(200, "seen", 101), "test_unseen": DataSet(200, "unseen", 202),
        "test_seen_oblique": DataSet(200, "seen", 303, min_view_deg=OBLIQUE_VIEW_DEG[0], max_view_deg=OBLIQUE_VIEW_DEG[1]),
        "test_unseen_oblique": DataSet(200, "unseen", 404, min_view_deg=OBLIQUE_VIEW_DEG[0], max_view_deg=OBLIQUE_VIEW_DEG[1])}
TEST_SPLITS = ("seen", "unseen")
PROBE_SET = "probe_doors"  # an optional extra set of doors for the hinge probe, beside the training set


def probe_path(train_path) -> Path:
    """Where an extra probe set is looked for: beside the training set."""
    return Path(train_path).parent / f"{PROBE_SET}.npz"


def test_set_paths() -> dict:
    """The four fixed test sets by name: seen, unseen (front views), seen_oblique, unseen_oblique."""
    return {f"{split}{'_oblique' if oblique else ''}": default_test_path(split, oblique)
            for oblique in (False, True) for split in TEST_SPLITS}


def val_set_paths() -> dict:
    """The validation sets by name: seen, unseen (the validation family)."""
    return {split: DATA_DIR / f"val_{split}.npz" for split in TEST_SPLITS}


def default_test_path(split: str, oblique: bool = False) -> Path:
    """The fixed test set of ``split``: its front views (0 to 65 deg), or with ``oblique`` its
    oblique views (65 to 88 deg)."""
    if split not in TEST_SPLITS:
        raise ToolkitError(f"unknown split {split!r}; choose one of {TEST_SPLITS}")
    return DATA_DIR / f"test_{split}{'_oblique' if oblique else ''}.npz"
