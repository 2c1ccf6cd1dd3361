"""Geometric post-steps on the network's pose, from all of the part's points (the network itself sees
only ``n_points`` of them).

1. **Surface-normal blend.** A flat part's visible face gives its normal to a fraction of a degree
   (a robust plane fit of every point, each weighted by the surface area its pixel covers so that
   the camera's perspective sampling does not tilt the fit), finer than the rotation head resolves
   (docs/model.md: the best of the 64 candidates is 2-5 deg off on lids whose plane normal is 0.5 deg
   off). The frame
   axis of ``R_cp`` nearest that normal is turned towards it by a weight that falls with the cloud's
   non-flatness ``f = s3 / s2`` (its third over its second singular value):
   ``w = 1 / (1 + (f / flatness_scale) ** flatness_power)``; the other two axes turn with it (the
   smallest rotation). A normal more than ``max_angle_deg`` from every axis is left alone: the
   network disagrees about which face is seen, and the network is right more often.
   **Face snap.** Past the training views (65 deg off the part's axis) the network can put a flat
   part's face on the wrong axis, so that the nearest axis is not z and the blend turns the wrong one
   (test_seen_oblique's lids: 36 deg after the ensemble). For the classes whose z is their front's
   normal (``face_classes``), a cloud flatter than ``face_flatness`` has z itself turned onto the
   normal, whatever the angle: towards the camera (a front is seen from the front), or for classes
   whose symmetry flips z (doors, hinged lids, knobs) the sign nearest the network's z. Step 1
   applies to ``normal_classes`` only: every class but the knob, where it raises the error.
2. **Hinge side of doors.** The network guesses a door's hinge side at chance (docs/model.md); a
   logistic regression on the door's point density near each edge (``hinge_features``: the handle
   and its depth shadow sit near the free edge) gets it right about 4 times in 5. Where it disagrees
   with the network's pose, the pose turns by pi about its z (the door's normal), which moves the
   hinge to the other edge. The probe is fitted on seen doors (``fit_hinge_probe``, train_seen's and
   the probe set's) and stored in the checkpoint.

3. **Drawer front.** A drawer's cloud holds its front and, when it is open, its tray, so the whole
   cloud is not flat and step 1 barely moves it. The front is its largest plane: a RANSAC plane's
   normal (Open3D) lies within 5 deg of the drawer's pull axis x in 213-214 of 250 train_seen drawers
   (median 0.1 deg; bench_safag.py --post-grid); the others are other faces, such as the tray's
   floor. Where that plane holds at least ``front_min_inliers`` of the points and is more than
   ``front_guard_deg`` from the pose's z (an up-facing plane is the tray's floor or the top), x turns onto the plane's normal, signed towards the camera (the front faces
   it), by the smallest rotation.

4. **Edge snap.** Lids, drawer fronts and bar handles have straight outlines, which give the in-plane
   axes to a degree or two, where the network's are tilted (train_seen's hinged lids: 3.95 deg after
   steps 1-3, 0.36 after this one; results/safag_post.md). Seen along the axis the front faces (z; a drawer's x, on its front plane's
   RANSAC inliers from step 3 only), the smallest rectangle around the points (OpenCV's
   ``minAreaRect``) gives the edge directions, and the pose turns about that axis onto the nearest
   one, by at most ``edge_max_turn_deg``. Past 45 deg off the nearest edge is the other one: the
   snap cannot fix a network that swapped the two in-plane axes. Applied to ``edge_classes``.

``PostConfig`` also holds the point-subset ensemble's size (safag/ensemble.py), which runs before
these steps. Settings were chosen on train_seen and train_seen_oblique, never a test set
(``benchmarks/bench_safag.py --post-grid``).
All functions are pure; rotations are (3, 3) float64, points (N, 3) camera-frame metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import ShapeError, ToolkitError
from core.gapart import CLASS_NAMES, get_class
from core.se3 import rot_axis_angle

CAMERA_UP = np.array([0.0, -1.0, 0.0])   # OpenCV camera axes: image-up is -y
HINGE_FEATURES = "edge-bands-1"                            # the hinge_features version a probe was fitted on
HINGE_EDGE_BINS_M = np.arange(0.0, 0.081, 0.01)            # hinge probe cells: 1 cm bands from each edge ...
HINGE_ALONG_BINS_M = (0.0, 0.03, 0.06, 0.10, 10.0)         # ... x distance from the door's middle along the hinge


NORMAL_WEIGHTINGS = ("area", "none")


@dataclass(frozen=True)
class PostConfig:
    """Inference settings after training (saved in the checkpoint; defaults chosen by bench_safag.py --post-grid)."""
    subsets: int = 4                 # point-subset ensemble (safag/ensemble.py): the network on up to this many disjoint draws
    max_points: int = 4096           # the steps read at most this many of a part's points (a seeded draw): a real segment
                                     # can hold 50k; 4096 give a plane's normal to ~0.1 deg at 2 mm noise over 10 cm
    normal_blend: bool = True        # step 1 on/off
    normal_classes: tuple = tuple(c for c in CLASS_NAMES if c != "hinge_knob")  # step 1's classes: where it helps
                                     # (--post-grid, per class: all but the knob)
    flatness_scale: float = 0.6      # f at which the plane normal gets half the weight
    flatness_power: float = 2.0      # how fast the weight falls with f
    max_angle_deg: float = 30.0      # normals further than this from every frame axis are ignored
    robust_iters: int = 2            # plane refits without the points > robust_k * MAD off the plane
    robust_k: float = 2.5
    normal_weighting: str = "area"   # "area": each point weighted by its pixel's surface area (pixel_area_weights); "none": plain
    normal_k: int = 16               # neighbours of the local normals the area weights use
    min_incidence_cos: float = 0.2   # the incidence cosine is clipped here (grazing pixels would get unbounded weight)
    face_flatness: float = 0.3       # step 1's face snap below this flatness f (0: off)
    face_classes: tuple = ("slider_button", "hinge_door", "slider_lid", "hinge_lid", "hinge_knob")  # z = the front's normal
    hinge_side: bool = True          # step 2 on/off (needs a fitted probe in the checkpoint)
    hinge_class: str = "hinge_door"  # the class step 2 applies to
    front_snap: bool = True          # step 3 on/off
    front_class: str = "slider_drawer"  # the class step 3 applies to (its x is its front's normal, CONVENTIONS.md)
    front_ransac_m: float = 0.004    # RANSAC inlier distance (about twice the L515's depth noise at 0.5 m)
    front_iterations: int = 500      # RANSAC iterations
    front_min_inliers: float = 0.3   # the plane must hold this share of the points
    front_guard_deg: float = 60.0    # and lie further than this from the pose's z
    edge_classes: tuple = ("hinge_lid", "slider_drawer", "line_fixed_handle", "hinge_handle")  # step 4's classes:
                                     # where it helps (--post-grid, per class: not the doors)
    edge_max_turn_deg: float = 45.0  # step 4 turns by at most this (45: always onto the nearest edge)

    def __post_init__(self):
        for name in ("subsets", "max_points"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ToolkitError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not self.face_flatness >= 0:
            raise ToolkitError(f"face_flatness must be >= 0 (0: off), got {self.face_flatness!r}")
        for name in (*self.face_classes, *self.normal_classes, *self.edge_classes):
            get_class(name)  # an unknown class name raises, naming the known ones
        if self.normal_weighting not in NORMAL_WEIGHTINGS:
            raise ToolkitError(f"normal_weighting must be one of {NORMAL_WEIGHTINGS}, got {self.normal_weighting!r}")


def _as_points(points_c) -> np.ndarray:
    p = np.asarray(points_c, float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ShapeError(f"points must be (N >= 3, 3), got {p.shape}")
    return p


def pixel_area_weights(points_c: np.ndarray, k: int = 16, min_incidence_cos: float = 0.2) -> np.ndarray:
    """(N,) surface area each point's pixel covers, up to one factor per cloud, for (N, 3) camera-frame
    points sampled uniformly from a depth image's pixels.

    A pixel at off-axis angle a sees solid angle ~ cos(a)^3 / f^2; a surface at range r = z / cos(a)
    met at incidence angle i fills it with area r^2 cos(a)^3 / (f^2 cos(i)) = z^2 cos(a) / (f^2 cos(i)).
    Pixel sampling therefore over-represents the near and the face-on parts of a surface (a dome lid's
    side towards the camera); weighting by this area makes a fit see the surface evenly. cos(i) comes
    from each point's local normal (PCA of its ``k`` nearest neighbours), clipped at
    ``min_incidence_cos``."""
    from scipy.spatial import cKDTree

    p = _as_points(points_c)
    _, nb = cKDTree(p).query(p, min(k, len(p)))
    q = p[nb] - p[nb].mean(1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))[1][:, :, 0]
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    cos_incidence = np.abs(np.einsum("ni,ni->n", normals, ray)).clip(min_incidence_cos, 1.0)
    return p[:, 2] ** 2 * ray[:, 2] / cos_incidence


def plane_normal(points_c: np.ndarray, robust_iters: int = 2, robust_k: float = 2.5, weights: np.ndarray | None = None) -> tuple:
    """(unit normal (3,), flatness s3/s2) of a robust (weighted) least-squares plane through (N, 3)
    points, ``weights`` (N,) >= 0 or None for equal. The normal's sign is arbitrary (callers align it).
    The flatness comes from the first, unweighted fit: it describes the cloud's shape."""
    p = _as_points(points_c)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, float)
    if w.shape != (len(p),):
        raise ShapeError(f"weights must be ({len(p)},), got {w.shape}")
    s = np.linalg.svd(p - p.mean(0), compute_uv=False)
    flatness = float(s[2] / max(s[1], 1e-12))

    def fit(keep):
        wk = w * keep
        c = (wk[:, None] * p).sum(0) / wk.sum()
        return c, np.linalg.eigh(((p - c) * wk[:, None]).T @ (p - c))[1][:, 0]

    keep = np.ones(len(p))
    c, n = fit(keep)
    for _ in range(robust_iters):
        r = (p - c) @ n
        med = np.median(r)
        mad = 1.4826 * np.median(np.abs(r - med)) + 1e-12
        new = (np.abs(r - med) < robust_k * mad).astype(float)
        if np.count_nonzero(new * w) < 3:
            break
        keep = new
        c, n = fit(keep)
    return n, flatness


def smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking unit vector ``a`` to unit vector ``b`` about their common normal
    (identity when they are parallel; ``a = -b`` is not handled, callers align signs first)."""
    v = np.cross(a, b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    return rot_axis_angle(v, np.arctan2(s, float(a @ b)))


def blend_toward_normal(R_cp: np.ndarray, normal_c: np.ndarray, flatness: float, cfg: PostConfig = PostConfig()) -> np.ndarray:
    """Step 1: ``R_cp`` with its axis nearest ``normal_c`` turned towards it by the flatness weight."""
    d = R_cp.T @ normal_c
    j = int(np.argmax(np.abs(d)))
    if np.degrees(np.arccos(min(1.0, abs(d[j])))) > cfg.max_angle_deg:
        return R_cp
    a = R_cp[:, j]
    w = 1.0 / (1.0 + (flatness / cfg.flatness_scale) ** cfg.flatness_power)
    target = (1 - w) * a + w * np.sign(d[j]) * normal_c
    return smallest_rotation(a, target / np.linalg.norm(target)) @ R_cp


def hinge_frame(points_c: np.ndarray) -> np.ndarray:
    """(3, 3) columns x, y, z from the points and the camera alone: z = least-variance axis towards
    the camera, x = the in-plane principal axis nearest camera-up (signed up), y = z cross x. A door
    hangs with its hinge axis roughly vertical, so its hinge edge is at +y or -y of this frame."""
    p = np.asarray(points_c, float)
    c = p.mean(0)
    vt = np.linalg.svd(p - c, full_matrices=False)[2]
    to_cam = -c / max(np.linalg.norm(c), 1e-12)
    z = vt[2] * (1.0 if vt[2] @ to_cam >= 0 else -1.0)
    x = vt[0] if abs(vt[0] @ CAMERA_UP) > abs(vt[1] @ CAMERA_UP) else vt[1]
    x = x * (1.0 if x @ CAMERA_UP >= 0 else -1.0)
    return np.stack([x, np.cross(z, x), z], 1)


def hinge_features(points_c: np.ndarray) -> tuple:
    """(features (33,), hinge frame (3, 3)) for the hinge-side probe.

    The handle sits 3.5-5 cm from a door's free edge, centred along the hinge, and hides the door
    behind it (its depth shadow too). So the features are the door's point density at metric
    distances from each edge: HINGE_EDGE_BINS_M from the edge x HINGE_ALONG_BINS_M from the door's
    middle along the hinge, each point weighted by its pixel's area (``pixel_area_weights``: the
    camera's perspective alone makes one edge denser) and the density normalised by the door's
    mean. The 32 cells are the +y edge's minus the -y edge's, then the view direction's y in the
    hinge frame: mirroring the door negates every feature, so a probe without bias is mirror-consistent.
    Points more than 3 MAD off the door's plane (its thin side faces) are left out."""
    p = _as_points(points_c)
    F = hinge_frame(p)
    q = (p - p.mean(0)) @ F
    r = q[:, 2] - np.median(q[:, 2])
    plane = np.abs(r) < 3 * 1.4826 * np.median(np.abs(r)) + 1e-9
    w = pixel_area_weights(p)[plane]
    w = w / w.mean()
    y, x = q[plane, 1], q[plane, 0]
    y_lo, y_hi = np.percentile(y, [0.5, 99.5])
    x_lo, x_hi = np.percentile(x, [0.5, 99.5])
    along = np.abs(x - (x_lo + x_hi) / 2)
    density = len(y) / max((y_hi - y_lo) * (x_hi - x_lo), 1e-6)   # points per m^2
    e, a = HINGE_EDGE_BINS_M, np.asarray(HINGE_ALONG_BINS_M)
    cell_area = np.diff(e)[:, None] * 2 * np.diff(np.minimum(a, (x_hi - x_lo) / 2))[None, :]
    cells = []
    for dist in (y_hi - y, y - y_lo):  # from the +y edge, from the -y edge
        h, _, _ = np.histogram2d(dist, along, bins=(e, a), weights=w)
        cells.append(h / (density * np.maximum(cell_area, 1e-4)))
    to_cam = -p.mean(0) / max(np.linalg.norm(p.mean(0)), 1e-12)
    return np.concatenate([(cells[0] - cells[1]).ravel(), [to_cam @ F[:, 1]]]), F


def logistic_regression(X: np.ndarray, y: np.ndarray, C: float = 1.0) -> tuple:
    """L2 logistic regression (LBFGS on standardised features): X (S, D), y (S,) bool ->
    (mu (D,), sd (D,), w (D,), b) with logit = ((x - mu) / sd) @ w + b."""
    import torch

    mu, sd = X.mean(0), X.std(0) + 1e-9
    A = torch.tensor((X - mu) / sd)
    t = torch.tensor(np.asarray(y, float))
    w = torch.zeros(A.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=500)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(A @ w[:-1] + w[-1], t) + (w[:-1] ** 2).sum() / (2 * C * len(t))
        loss.backward()
        return loss

    opt.step(closure)
    w = w.detach().numpy()
    return mu, sd, w[:-1], float(w[-1])


def fit_hinge_probe(points_list, R_cp_true: np.ndarray, C: float = 1.0) -> dict:
    """``logistic_regression`` of "the door's +y (its free edge, CONVENTIONS.md) points along the hinge
    frame's +y" from ``hinge_features``. C = 1 was the best of 0.1 / 1 / 10 in 5-fold cross-validation
    on the 2000 seen doors it is fitted on (bench_safag.py --post-grid). Returns plain lists and the
    feature version (checkpoint)."""
    X, F = zip(*[hinge_features(p) for p in points_list])
    X, F = np.array(X), np.array(F)
    y = np.einsum("si,si->s", np.asarray(R_cp_true)[:, :, 1], F[:, :, 1]) > 0
    mu, sd, w, b = logistic_regression(X, y, C)
    return {"mu": mu.tolist(), "sd": sd.tolist(), "w": w.tolist(), "b": b, "n_train": int(len(y)), "C": C,
            "features": HINGE_FEATURES}


def hinge_logit(points_c: np.ndarray, probe: dict) -> tuple:
    """(logit that the free edge is at the hinge frame's +y, hinge frame (3, 3))."""
    x, F = hinge_features(points_c)
    return float(((x - np.asarray(probe["mu"])) / np.asarray(probe["sd"])) @ np.asarray(probe["w"]) + probe["b"]), F


def hinge_side_fix(R_cp: np.ndarray, points_c: np.ndarray, probe: dict) -> np.ndarray:
    """Step 2: ``R_cp`` turned by pi about its own z where its free edge (+y) is on the side the probe rejects."""
    logit, F = hinge_logit(points_c, probe)
    if (R_cp[:, 1] @ F[:, 1] > 0) != (logit > 0):
        return R_cp @ np.diag([-1.0, -1.0, 1.0])
    return R_cp


def ransac_plane(points_c: np.ndarray, distance_m: float = 0.004, iterations: int = 500, seed: int = 0) -> tuple:
    """(unit normal (3,) signed towards the camera at the origin, offset_m, inlier mask (N,)) of the
    largest plane RANSAC (Open3D) finds in (N, 3) points: the plane is ``normal @ x = offset_m``.
    Seeded, so the same input gives the same plane."""
    import open3d as o3d

    p = _as_points(points_c)
    o3d.utility.random.seed(seed)
    plane, inliers = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).segment_plane(distance_m, 3, iterations)
    scale = float(np.linalg.norm(plane[:3]))
    n, offset = np.asarray(plane[:3], float) / scale, -float(plane[3]) / scale
    mask = np.zeros(len(p), bool)
    mask[np.asarray(inliers, int)] = True
    return (n, offset, mask) if n @ p.mean(0) < 0 else (-n, -offset, mask)


def dominant_plane(points_c: np.ndarray, distance_m: float = 0.004, iterations: int = 500, seed: int = 0) -> tuple:
    """(unit normal (3,) signed towards the camera at the origin, share of the points within
    ``distance_m`` of it) of the largest plane RANSAC finds in (N, 3) points (``ransac_plane``)."""
    n, _, mask = ransac_plane(points_c, distance_m, iterations, seed)
    return n, float(mask.mean())


def front_snap(R_cp: np.ndarray, normal_c: np.ndarray, inlier_share: float, cfg: PostConfig = PostConfig()) -> np.ndarray:
    """Step 3: ``R_cp`` with its x turned onto the front's ``normal_c`` (camera-facing) by the smallest
    rotation, where the plane is big enough and not near the pose's z; else ``R_cp``."""
    if inlier_share < cfg.front_min_inliers:
        return R_cp
    if np.degrees(np.arccos(min(1.0, abs(float(normal_c @ R_cp[:, 2]))))) <= cfg.front_guard_deg:
        return R_cp
    if R_cp[:, 0] @ normal_c < -0.999:  # x points straight into the cabinet: no unique smallest rotation
        return R_cp
    return smallest_rotation(R_cp[:, 0], normal_c) @ R_cp


def face_snap(R_cp: np.ndarray, normal_c: np.ndarray, centroid_c: np.ndarray, z_flips: bool) -> np.ndarray:
    """Step 1's face snap: ``R_cp`` with its z turned onto the face normal ``normal_c``, signed towards
    the camera (from ``centroid_c``), or with ``z_flips`` (the class's symmetry maps z to -z) the sign
    nearest the current z; by the smallest rotation (pi about x where z points exactly away)."""
    n = normal_c if normal_c @ -centroid_c > 0 else -normal_c
    if z_flips and R_cp[:, 2] @ n < 0:
        n = -n
    if R_cp[:, 2] @ n < -1 + 1e-9:
        return rot_axis_angle(R_cp[:, 0], np.pi) @ R_cp
    return smallest_rotation(R_cp[:, 2], n) @ R_cp


def edge_angle_deg(R_cp: np.ndarray, points_c: np.ndarray, axis: int = 2) -> float:
    """The turn about the pose's ``axis`` (deg, in [-45, 45)) that puts the next axis (y about x,
    x about z) on the nearest edge of the smallest rectangle (OpenCV's minAreaRect) around the points
    seen along ``axis``: a rectangular part's outline gives its in-plane axes to a degree or two where
    the network's are tilted."""
    import cv2

    p = _as_points(points_c)
    a, b = (axis + 1) % 3, (axis + 2) % 3  # right-handed: a turn about ``axis`` takes a towards b
    uv = ((p - p.mean(0)) @ R_cp[:, [a, b]]).astype(np.float32)
    (_, _), (_, _), angle = cv2.minAreaRect(uv)
    return float((angle + 45.0) % 90.0 - 45.0)


def edge_snap(R_cp: np.ndarray, points_c: np.ndarray, axis: int = 2, max_turn_deg: float = 45.0) -> np.ndarray:
    """``R_cp`` turned about its ``axis`` by ``edge_angle_deg`` where that is at most ``max_turn_deg``."""
    ang = edge_angle_deg(R_cp, points_c, axis)
    if abs(ang) > max_turn_deg:
        return R_cp
    return R_cp @ rot_axis_angle(np.eye(3)[axis], np.radians(ang))


def edge_step(R_cp: np.ndarray, points_c: np.ndarray, cls_name: str, front_mask: np.ndarray | None,
              cfg: PostConfig = PostConfig()) -> np.ndarray:
    """Step 4 for one part: the edge snap about the axis its front is seen along (a drawer's x, on
    its front plane's points ``front_mask`` where step 3 found one; z for the others)."""
    if cls_name == cfg.front_class:
        if front_mask is None or front_mask.sum() < 3:
            return R_cp
        return edge_snap(R_cp, points_c[front_mask], 0, cfg.edge_max_turn_deg)
    return edge_snap(R_cp, points_c, 2, cfg.edge_max_turn_deg)


def flips_z(cls_name: str) -> bool:
    """Whether the class's symmetry group holds a rotation taking z to -z (CONVENTIONS.md table)."""
    c = get_class(cls_name)
    if c.continuous_axis is not None:
        return c.axis_flip
    return any(S[2, 2] < 0 for S in c.discrete_syms)


def normal_step(R_cp: np.ndarray, normal_c: np.ndarray, flatness: float, centroid_c: np.ndarray, cls_name: str,
                cfg: PostConfig = PostConfig()) -> np.ndarray:
    """Step 1 for one part: the face snap for a flat part of ``cfg.face_classes``, else the blend."""
    if cls_name in cfg.face_classes and flatness < cfg.face_flatness:
        return face_snap(R_cp, normal_c, centroid_c, flips_z(cls_name))
    return blend_toward_normal(R_cp, normal_c, flatness, cfg)


def refine_poses(T_cp: np.ndarray, points_list, class_names, cfg: PostConfig = PostConfig(), hinge_probe: dict | None = None) -> np.ndarray:
    """The four steps on (B, 4, 4) poses of B parts (``points_list[i]`` (N_i, 3), ``class_names[i]``); a copy."""
    T = np.array(T_cp, float, copy=True)
    if len(T) != len(points_list) or len(T) != len(class_names):
        raise ShapeError(f"{len(T)} poses, {len(points_list)} point sets, {len(class_names)} classes")
    for i, (p, name) in enumerate(zip(points_list, class_names)):
        p = np.asarray(p, float)
        if len(p) > cfg.max_points:
            p = p[np.random.default_rng(0).choice(len(p), cfg.max_points, replace=False)]
        if cfg.hinge_side and hinge_probe is not None and name == cfg.hinge_class:
            T[i, :3, :3] = hinge_side_fix(T[i, :3, :3], p, hinge_probe)
        if cfg.normal_blend and name in cfg.normal_classes:
            w = pixel_area_weights(p, cfg.normal_k, cfg.min_incidence_cos) if cfg.normal_weighting == "area" else None
            n, f = plane_normal(p, cfg.robust_iters, cfg.robust_k, w)
            T[i, :3, :3] = normal_step(T[i, :3, :3], n, f, p.mean(0), name, cfg)
        front = None
        if cfg.front_snap and name == cfg.front_class:
            n, _, front = ransac_plane(p, cfg.front_ransac_m, cfg.front_iterations)
            T[i, :3, :3] = front_snap(T[i, :3, :3], n, float(front.mean()), cfg)
        if name in cfg.edge_classes:
            T[i, :3, :3] = edge_step(T[i, :3, :3], p, name, front, cfg)
    return T
