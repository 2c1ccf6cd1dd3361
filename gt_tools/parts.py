"""A part's canonical box in the object frame (``T_op``, ``size_m``), three ways:

1. a GAPartNet ``link_annotation_gapartnet.json`` box (8 vertices, CONVENTIONS.md order);
2. a part mesh aligned to the reference mesh (SVD from picks, then multi-stage ICP), framed by its
   oriented box and the class rules;
3. a region extracted from the reference mesh around picked surface points, framed the same way.

Class rules (CONVENTIONS.md) need an "outward" direction, and hinged parts the hinge line. Hints, all
in the object frame: ``{"outward": [dx, dy, dz], "hinge": [[x, y, z], [x, y, z]], "up": [..]}``.
Without an outward hint, outward is away from the box face the part is mounted by: the face whose
outgoing rays are most blocked by the rest of the reference mesh (a drawer: out of its most exposed
side).
"""
from __future__ import annotations

import numpy as np

from core.errors import ToolkitError
from core.gapart import GAPartClass
from core.se3 import make_T, transform_points

_BAR = {"line_fixed_handle", "hinge_handle"}
_AXIS = {"round_fixed_handle", "slider_button", "slider_lid", "hinge_knob"}
_HINGED = {"hinge_door", "hinge_lid"}


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ToolkitError(f"direction {v.tolist()} has no length")
    return v / n


def box_from_gapartnet(bbox) -> tuple[np.ndarray, np.ndarray]:
    """(T_op, size_m) from 8 box vertices in GAPartNet order: x = v1 - v0, y = v1 - v2, z = v0 - v4."""
    v = np.asarray(bbox, np.float64)
    if v.shape != (8, 3) or not np.all(np.isfinite(v)):
        raise ToolkitError(f"a GAPartNet bbox is 8 x [x, y, z], got shape {v.shape}")
    ex, ey, ez = v[1] - v[0], v[1] - v[2], v[0] - v[4]
    size = np.array([np.linalg.norm(ex), np.linalg.norm(ey), np.linalg.norm(ez)])
    if size.min() <= 0:
        raise ToolkitError("degenerate GAPartNet bbox (an edge of zero length)")
    U, _, Vt = np.linalg.svd(np.stack([ex / size[0], ey / size[1], ez / size[2]], axis=1))
    R = U @ Vt  # nearest rotation: annotation boxes are orthogonal up to rounding
    if np.linalg.det(R) < 0:
        raise ToolkitError("the GAPartNet bbox vertices are in mirrored order (left-handed box)")
    return make_T(R, v.mean(0)), size


def find_link(annotation, link: str, path) -> dict:
    """The entry of ``link`` in a parsed link_annotation_gapartnet.json (a list of link dicts)."""
    if not isinstance(annotation, list):
        raise ToolkitError(f"{path}: expected a list of links [{{\"link_name\", \"is_gapart\", \"category\", \"bbox\"}}]")
    names = [a.get("link_name") for a in annotation if isinstance(a, dict)]
    for a in annotation:
        if isinstance(a, dict) and a.get("link_name") == link:
            if not a.get("is_gapart", False):
                raise ToolkitError(f"{path}: link {link!r} is not a GAPart (is_gapart false); GAParts here: "
                                   f"{[x.get('link_name') for x in annotation if isinstance(x, dict) and x.get('is_gapart')]}")
            if "bbox" not in a:
                raise ToolkitError(f"{path}: link {link!r} has no bbox")
            return a
    raise ToolkitError(f"{path}: no link named {link!r}; links in the file: {names}")


def oriented_box(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimal oriented box of (N, 3) points: (axes 3x3 as columns, centre (3,), extents (3,)).
    Planar point sets (an extracted face) get a minimal 2-D rectangle and zero thickness."""
    import trimesh

    pts = np.asarray(pts, np.float64)
    if len(pts) < 4:
        raise ToolkitError(f"{len(pts)} points are too few to fit a part box")
    c = pts.mean(0)
    _, s, Vt = np.linalg.svd(pts - c, full_matrices=False)
    if s[2] < 1e-6 * max(s[0], 1e-12) * np.sqrt(len(pts)) or s[2] / s[0] < 1e-3:
        n, b1, b2 = Vt[2], Vt[0], np.cross(Vt[2], Vt[0])
        uv = np.stack([(pts - c) @ b1, (pts - c) @ b2], axis=1)
        T2, ext2 = trimesh.bounds.oriented_bounds_2D(uv)
        R2 = T2[:2, :2].T  # rectangle axes in (b1, b2) coordinates
        centre2 = -R2 @ T2[:2, 2]
        a0, a1 = R2[0, 0] * b1 + R2[1, 0] * b2, R2[0, 1] * b1 + R2[1, 1] * b2
        centre = c + centre2[0] * b1 + centre2[1] * b2 + n * float(np.mean((pts - c) @ n))
        return np.stack([a0, a1, n], axis=1), centre, np.array([ext2[0], ext2[1], float(np.ptp((pts - c) @ n))])
    to_origin, ext = trimesh.bounds.oriented_bounds(pts)
    T = np.linalg.inv(to_origin)
    best = (T[:3, :3], T[:3, 3], np.asarray(ext, np.float64))
    # a box about a principal axis follows the shape's symmetry planes; the minimal box of a
    # symmetric but faceted or tubular shape can be tilted for a 0.1 % smaller volume
    for k in (2, 0, 1):  # the thinnest direction first: the normal of a plate or an arc's plane
        cand = box_about_axis(pts, Vt[k])
        if np.prod(cand[2]) <= 1.01 * np.prod(ext):
            return cand
    return best


def symmetry_axis(pts: np.ndarray, max_gap_ratio: float = 0.3) -> np.ndarray | None:
    """Axis of a body of revolution (knob, button, lid): the eigenvector of the points' covariance
    whose eigenvalue stands apart from the other two. None when no eigenvalue does (a cube)."""
    lam, vec = np.linalg.eigh(np.cov(np.asarray(pts, np.float64).T))
    lo, hi = lam[1] - lam[0], lam[2] - lam[1]
    if min(lo, hi) > max_gap_ratio * max(lo, hi):
        return None
    return vec[:, 0] if lo > hi else vec[:, 2]


def revolution_axis(verts: np.ndarray, faces: np.ndarray, tol_fraction: float = 0.05,
                    min_area_fraction: float = 0.8, rounds: int = 3) -> np.ndarray | None:
    """Axis direction (3,) of a surface of revolution from its (V, 3) vertices and (F, 3) faces, or
    None when the shape is not one. Every normal line of such a surface meets the axis (or runs
    parallel to it): with Pluecker coordinates, r(p) = a . (p x n) + abar . n = 0 at each surface
    point p with normal n, linear in the axis' direction a (|a| = 1) and moment abar (Pottmann &
    Randrup's line-geometry fit). Minimises the surface integral of r^2, exactly: r is linear on a
    triangle, so three rows at its edge midpoints, each weighted area / 3 (triangle centroids alone
    are biased: on a frustum's side quad its two triangles differ in area). Then points whose
    residual exceeds ``tol_fraction`` of the part's size (a knob's pointer ridge, a lever) are
    dropped and the fit redone: unlike the vertices' covariance, a small asymmetric feature does not
    tilt the axis. None unless the kept points hold ``min_area_fraction`` of the area (a box: each
    axis explains only its own pair of faces)."""
    v = np.asarray(verts, np.float64)
    tri = v[np.asarray(faces, np.int64)]
    if len(tri) < 4:
        return None
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(cr, axis=1) / 2
    ok = area > 1e-12
    tri, n, area = tri[ok], cr[ok] / (2 * area[ok, None]), area[ok]
    if area.sum() <= 0:
        return None
    pts = np.concatenate([(tri[:, 0] + tri[:, 1]) / 2, (tri[:, 1] + tri[:, 2]) / 2, (tri[:, 2] + tri[:, 0]) / 2])
    n, area = np.tile(n, (3, 1)), np.tile(area / 3, 3)
    pts = pts - (pts * area[:, None]).sum(0) / area.sum()  # conditioning: moments about the centroid
    rows = np.concatenate([np.cross(pts, n), n], axis=1)
    tol = tol_fraction * float(np.ptp(v, 0).max())
    w = area
    for _ in range(rounds + 1):
        M = (rows * w[:, None]).T @ rows
        Ci = np.linalg.pinv(M[3:, 3:])  # abar eliminated in closed form: abar = -C^-1 B^T a
        a = np.linalg.eigh(M[:3, :3] - M[:3, 3:] @ Ci @ M[3:, :3])[1][:, 0]
        keep = np.abs(rows @ np.r_[a, -Ci @ M[3:, :3] @ a]) <= tol
        w = area * keep
    return a if w.sum() >= min_area_fraction * area.sum() else None


def box_about_axis(pts: np.ndarray, z: np.ndarray):
    """(axes, centre, extents) of the tightest box with one axis along ``z``."""
    import trimesh

    z = _unit(z)
    b1 = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(z, b1)
    c = pts.mean(0)
    T2, ext2 = trimesh.bounds.oriented_bounds_2D(np.stack([(pts - c) @ b1, (pts - c) @ b2], 1))
    R2 = T2[:2, :2].T
    a0, a1 = R2[0, 0] * b1 + R2[1, 0] * b2, R2[0, 1] * b1 + R2[1, 1] * b2
    axes = np.stack([a0, a1, z], axis=1)
    local = (pts - c) @ axes
    lo, hi = local.min(0), local.max(0)
    return axes, c + axes @ ((lo + hi) / 2), hi - lo


def face_exposure(ref_mesh, axes: np.ndarray, centre: np.ndarray, ext: np.ndarray, grid: int = 7,
                  inset_m: float = 0.0005) -> np.ndarray:
    """(3, 2) exposure of each box face (axis k, sign -/+): the mean free distance of rays leaving
    the face along its normal through the rest of the reference mesh (faces inside the box, the
    part's own, left out), clipped to a reach of twice the part's size (>= 3 cm), over the reach.
    The face a part is mounted by is blocked at once (~0); free faces are ~1: a handle's back vs
    its grip, a lid's underside, a drawer's inner end vs its front."""
    import open3d as o3d

    loc = (ref_mesh.triangles_center - centre) @ axes
    own = np.all(np.abs(loc) <= ext / 2 + 0.001, axis=1)
    faces = np.asarray(ref_mesh.faces)[~own]
    out = np.ones((3, 2))
    if len(faces) == 0:
        return out
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(ref_mesh.vertices, np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    reach = max(2.0 * float(np.max(ext)), 0.03)
    g = (np.arange(grid) + 0.5) / grid - 0.5  # inset grid over the face, in [-0.5, 0.5)
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        uu, vv = np.meshgrid(g * ext[i], g * ext[j])
        for si, sign in enumerate((-1.0, 1.0)):
            n = sign * axes[:, k]
            p = (centre + n * (ext[k] / 2 - inset_m) + uu.reshape(-1, 1) * axes[:, i] + vv.reshape(-1, 1) * axes[:, j])
            rays = np.concatenate([p, np.broadcast_to(n, p.shape)], 1).astype(np.float32)
            t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            out[k, si] = float(np.mean(np.minimum(t, reach) / reach))
    return out


def _pick_axis(axes: np.ndarray, candidates, direction: np.ndarray) -> tuple[int, np.ndarray]:
    k = max(candidates, key=lambda i: abs(axes[:, i] @ direction))
    a = axes[:, k]
    return k, (a if a @ direction >= 0 else -a)


def canonical_box(pts_o: np.ndarray, cls: GAPartClass, hints: dict | None, ref_mesh,
                  faces: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(T_op, size_m) of the part whose points (N, 3) in the object frame are ``pts_o``: its oriented
    box, axes assigned by the class rules (module docstring). ``faces`` (F, 3) into ``pts_o`` (the
    part's mesh) lets an axis class find its axis of revolution from the surface normals."""
    hints = hints or {}
    axis = None
    if cls.name in _AXIS:
        axis = revolution_axis(pts_o, faces) if faces is not None and len(faces) else None
        if axis is None:  # no mesh, or not a body of revolution: the covariance's distinct axis
            axis = symmetry_axis(pts_o)
    if axis is not None:  # a body of revolution: its axis, not a (tilted) minimal box
        axes, centre, ext = box_about_axis(np.asarray(pts_o, np.float64), axis)
    else:
        axes, centre, ext = oriented_box(pts_o)
    out = hints.get("outward")
    out = None if out is None else _unit(out)
    expo = face_exposure(ref_mesh, axes, centre, ext) if out is None else None

    def outward_of(cands):
        """z: the hinted direction, else away from the least exposed (mounting) face."""
        if out is not None:
            return _pick_axis(axes, cands, out)
        k, si = min(((k, si) for k in cands for si in (0, 1)), key=lambda ks: expo[ks])
        return k, -axes[:, k] if si == 1 else axes[:, k]

    rest = [0, 1, 2]
    name = cls.name
    if name in _BAR:
        kx = int(np.argmax(ext))
        x = axes[:, kx]
        kz, z = outward_of([i for i in rest if i != kx])
    elif name in _AXIS:
        kz, z = outward_of([2] if axis is not None else rest)
        kx = max((i for i in rest if i != kz), key=lambda i: ext[i])
        x = axes[:, kx]
    elif name in _HINGED:
        if "hinge" not in hints:
            raise ToolkitError(f"class {name} needs a hinge hint: two points on the hinge line, "
                               '"hinge": [[x, y, z], [x, y, z]] in the object frame (see docs/gt.md)')
        h = np.asarray(hints["hinge"], np.float64)
        if h.shape != (2, 3) or np.linalg.norm(h[1] - h[0]) < 1e-6:
            raise ToolkitError('the "hinge" hint must be two distinct points [[x, y, z], [x, y, z]]')
        kz, z = outward_of([int(np.argmin(ext))])  # thin: z is the slab's normal, out of its front
        kx, x = _pick_axis(axes, [i for i in rest if i != kz], h[1] - h[0])
        y = np.cross(z, x)
        if (h.mean(0) - centre) @ y > 0:  # the hinge edge sits at y = -sy/2
            x = -x
    elif name == "slider_drawer":
        up = _unit(hints.get("up", [0.0, 0.0, 1.0]))
        kz, z = _pick_axis(axes, rest, up)
        horiz = [i for i in rest if i != kz]
        if out is not None:
            kx, x = _pick_axis(axes, horiz, out - (out @ z) * z)
        else:  # pulled out through its most exposed side (the front; the rest is inside the body)
            kx, si = max(((k, si) for k in horiz for si in (0, 1)), key=lambda ks: expo[ks])
            x = axes[:, kx] if si == 1 else -axes[:, kx]
    else:
        raise ToolkitError(f"no frame rule for class {name}")
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    # extents along the new axes: project the points (the box is the same, axes relabelled)
    local = (pts_o - centre) @ R
    lo, hi = local.min(0), local.max(0)
    centre = centre + R @ ((lo + hi) / 2)
    return make_T(R, centre), hi - lo


def extract_faces(ref_mesh, points_o: np.ndarray, margin_m: float, depth_band_m: float,
                  normal_tol_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Faces of the reference mesh for an extracted part: the plane fitted to the picked surface
    points (N, 3), the convex region they bound in that plane grown by ``margin_m``; faces whose
    centroid falls inside, within ``depth_band_m`` of the plane, with normal within ``normal_tol_deg``
    of the plane normal. Returns (face indices, plane normal (3,) pointing out of the surface)."""
    from scipy.spatial import ConvexHull, QhullError

    from .register import check_pick_geometry

    pts = np.asarray(points_o, np.float64)
    check_pick_geometry(pts, 0.003, "extract points")
    c = pts.mean(0)
    _, _, Vt = np.linalg.svd(pts - c)
    b1, b2, n = Vt[0], Vt[1], Vt[2]
    cen, fn = ref_mesh.triangles_center, ref_mesh.face_normals
    # orient the plane normal like the surface the points lie on
    near = np.abs((cen - c) @ n) < depth_band_m
    if near.any() and (fn[near] * ref_mesh.area_faces[near][:, None]).sum(0) @ n < 0:
        n = -n
    uv = np.stack([(pts - c) @ b1, (pts - c) @ b2], axis=1)
    try:
        hull = ConvexHull(uv)
        eq = hull.equations  # a.x + b <= 0 inside
    except QhullError as e:
        raise ToolkitError(f"extract points do not bound a region in their plane ({e.args[0].splitlines()[0]})") from None
    fuv = np.stack([(cen - c) @ b1, (cen - c) @ b2], axis=1)
    inside = np.all(fuv @ eq[:, :2].T + eq[:, 2] <= margin_m, axis=1)
    band = np.abs((cen - c) @ n) <= depth_band_m
    facing = fn @ n >= np.cos(np.radians(normal_tol_deg))
    return np.nonzero(inside & band & facing)[0], n


def submesh(mesh, faces: np.ndarray):
    import trimesh

    m = trimesh.Trimesh(mesh.vertices, mesh.faces[faces], process=False)
    m.remove_unreferenced_vertices()
    return m
