"""Training and test samples for SAFAG from the synthetic camera (synth).

One sample: a procedurally varied host object (synth.scenes.build_scene) on the table, one
of its parts viewed from a random viewpoint in front of it (occlusion by the host included), L515-like
depth noise (synth.render.l515_noise), the part's pixels taken by triangle id, back-projected,
sampled to N points, and the truth T_cp (CONVENTIONS.md canonical part frame).

Splits (as GAPartNet holds out categories): a part is *unseen* when its shape family is the held-out
family of its class (UNSEEN_FAMILY) or, for classes found on several hosts, it sits on the held-out
host (UNSEEN_HOST); everything else is *seen*. Training uses seen parts only.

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
from core.se3 import inv_T, look_at_T_wc

HOSTS = {"slider_drawer": ("drawer_cabinet",), "round_fixed_handle": ("drawer_cabinet", "storage_box", "bucket"),
         "line_fixed_handle": ("drawer_cabinet", "storage_box"), "hinge_door": ("storage_box",),
         "hinge_lid": ("laptop",), "slider_button": ("button_panel", "laptop"), "slider_lid": ("bucket",),
         "hinge_handle": ("bucket",), "hinge_knob": ("button_panel",)}
UNSEEN_FAMILY = {"slider_drawer": "overlay_front", "round_fixed_handle": "cylinder", "line_fixed_handle": "u_bar",
                 "hinge_door": "framed", "hinge_lid": "rounded", "slider_button": "box", "slider_lid": "dome",
                 "hinge_handle": "arc", "hinge_knob": "cylinder"}
UNSEEN_HOST = {"round_fixed_handle": "bucket", "slider_button": "laptop"}
SPLITS = ("seen", "unseen")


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

    def __post_init__(self):
        if not 0.0 <= self.min_view_deg < self.max_view_deg <= 180.0:
            raise ToolkitError(f"view range {self.min_view_deg}..{self.max_view_deg} deg: need 0 <= min < max <= 180")


def split_of(cls: str, family: str, host: str) -> str:
    return "unseen" if family == UNSEEN_FAMILY.get(cls) or host == UNSEEN_HOST.get(cls) else "seen"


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
        # flying pixels far off the surface are what a depth-aware segmentation drops
        mask = (gid == OBJECT) & (noisy > 0) & (np.abs(noisy - depth) < cfg.max_depth_error_m)
        mask[mask] = scene.face_part[tid[mask]] == part_index
        vs, us = np.nonzero(mask)
        if len(vs) < cfg.min_points:
            continue
        pts = cam.back_project_pixels(np.stack([us, vs], 1), noisy[vs, us])
        sel = rng.choice(len(pts), cfg.n_points, replace=len(pts) < cfg.n_points)
        out.append({"points_c": pts[sel].astype(np.float32), "T_cp": inv_T(T_wc) @ T_wp,
                    "class": part.cls, "family": part.family, "host": scene.host, "visible": int(len(vs)),
                    "size_m": np.asarray(part.size_m, float)})
    return out


def generate(n_per_class: int, split: str, seed: int, cfg: DataConfig = DataConfig(), classes=CLASS_NAMES,
             progress=None) -> dict:
    """A class-balanced set of ``n_per_class`` samples of each class from ``split``.

    Returns arrays: points (S, N, 3) float32 camera frame, T_cp (S, 4, 4), cls (S,) class index
    (GAPart id - 1), visible (S,) part pixels, size_m (S, 3) box extents, and lists family, host."""
    from synth.scenes import build_scene

    if split not in SPLITS:
        raise ToolkitError(f"unknown split {split!r}; choose one of {SPLITS}")
    rng = np.random.default_rng(seed)
    samples = []
    total = n_per_class * len(classes)
    for cls in classes:
        got, tries = [], 0
        while len(got) < n_per_class:
            tries += 1
            if tries > 50 * n_per_class + 200:
                raise ToolkitError(f"could not draw {split} samples of {cls} from the synthetic scenes")
            host = HOSTS[cls][int(rng.integers(len(HOSTS[cls])))]
            scene = build_scene(host, np.random.default_rng(int(rng.integers(2 ** 31))))
            idx = [i for i, p in enumerate(scene.parts) if p.cls == cls and split_of(cls, p.family, scene.host) == split]
            if not idx:
                continue
            k = min(cfg.views_per_scene, n_per_class - len(got))
            got += render_part_views(scene, idx[int(rng.integers(len(idx)))], rng, cfg, k)
            if progress:
                progress(len(samples) + len(got), total)
        samples += got[:n_per_class]
    return {"points": np.stack([s["points_c"] for s in samples]),
            "T_cp": np.stack([s["T_cp"] for s in samples]),
            "cls": np.array([get_class(s["class"]).id - 1 for s in samples], np.int64),
            "visible": np.array([s["visible"] for s in samples]),
            "size_m": np.stack([s["size_m"] for s in samples]),
            "family": [s["family"] for s in samples], "host": [s["host"] for s in samples]}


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
    split: str                          # seen or unseen
    seed: int
    classes: tuple | None = None        # None: all nine
    max_view_deg: float = 65.0          # DataConfig's view range about the part's outward axis
    min_view_deg: float = 0.0

    def data_config(self, n_points: int = 1024) -> DataConfig:
        return DataConfig(n_points=n_points, max_view_deg=self.max_view_deg, min_view_deg=self.min_view_deg)


# the *_oblique test sets: a scan that orbits an object sees most of its parts far off their axis (the
# eval benchmark's drawers at a median 75 deg, benchmarks/bench_eval.py), so these hold only views the
# training set never shows (65 to 88 deg). train_seen_oblique: the same views of other seen parts, not
# trained on; the inference settings for such views are chosen on it (bench_safag.py --post-grid).
# probe_doors: extra doors for the hinge-side probe (safag/refine), which the training set's 250
# leave short (its accuracy still rises up to ~1000 doors)
OBLIQUE_VIEW_DEG = (65.0, 88.0)
SETS = {"train_seen": DataSet(250, "seen", 7), "test_seen": DataSet(40, "seen", 101), "test_unseen": DataSet(40, "unseen", 202),
        "test_seen_oblique": DataSet(40, "seen", 303, min_view_deg=OBLIQUE_VIEW_DEG[0], max_view_deg=OBLIQUE_VIEW_DEG[1]),
        "test_unseen_oblique": DataSet(40, "unseen", 404, min_view_deg=OBLIQUE_VIEW_DEG[0], max_view_deg=OBLIQUE_VIEW_DEG[1]),
        "train_seen_oblique": DataSet(100, "seen", 505, min_view_deg=OBLIQUE_VIEW_DEG[0], max_view_deg=OBLIQUE_VIEW_DEG[1]),
        "probe_doors": DataSet(1750, "seen", 13, ("hinge_door",))}
PROBE_SET = "probe_doors"


def probe_path(train_path) -> Path:
    """Where `model data` puts the probe set: beside the training set."""
    return Path(train_path).parent / f"{PROBE_SET}.npz"


def test_set_paths() -> dict:
    """The four fixed test sets by name: seen, unseen (front views), seen_oblique, unseen_oblique."""
    return {f"{split}{'_oblique' if oblique else ''}": default_test_path(split, oblique)
            for oblique in (False, True) for split in SPLITS}


def default_test_path(split: str, oblique: bool = False) -> Path:
    """The fixed test set of ``split``: its front views (0 to 65 deg), or with ``oblique`` its
    oblique views (65 to 88 deg)."""
    if split not in SPLITS:
        raise ToolkitError(f"unknown split {split!r}; choose one of {SPLITS}")
    return DATA_DIR / f"test_{split}{'_oblique' if oblique else ''}.npz"
