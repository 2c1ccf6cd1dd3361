"""Closed triangle-mesh primitives for the synthetic scenes (metres, outward normals).

Each returns a watertight ``trimesh.Trimesh`` (boxes, cylinders, convex hulls); a compound shape is
a list of them concatenated, so every component stays closed.
"""
from __future__ import annotations

import numpy as np
import trimesh

from core.se3 import make_T

SECTIONS = 32  # facets around a cylinder: smooth enough at 1-3 cm radii for mm-level depth


def box(extents, center=(0.0, 0.0, 0.0), R=None) -> trimesh.Trimesh:
    """Box with ``extents`` (3,) centred at ``center``, axes rotated by ``R`` (3x3)."""
    return trimesh.creation.box(extents=np.asarray(extents, float), transform=make_T(R, center))


def box_between(lo, hi) -> trimesh.Trimesh:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (both (3,))."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return box(hi - lo, (lo + hi) / 2)


def cylinder(radius: float, p0, p1, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Solid cylinder of ``radius`` from point ``p0`` to ``p1``."""
    return trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], float), sections=sections)


def frustum(r0: float, r1: float, z0: float, z1: float, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Truncated cone about the z axis: radius ``r0`` at z0, ``r1`` at z1."""
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    pts = np.vstack([np.c_[ring * r0, np.full(sections, z0)], np.c_[ring * r1, np.full(sections, z1)]])
    return hull(pts)


def rounded_slab(sx: float, sy: float, z0: float, z1: float, r: float, sections: int = 8) -> trimesh.Trimesh:
    """Slab sx x sy (centred in x, y) from z0 to z1 with vertical corner radius ``r``."""
    a = np.linspace(0, np.pi / 2, sections)
    pts = []
    for cx, cy, a0 in ((1, 1, 0), (-1, 1, np.pi / 2), (-1, -1, np.pi), (1, -1, 1.5 * np.pi)):
        c = np.array([cx * (sx / 2 - r), cy * (sy / 2 - r)])
        for t in a + a0:
            for z in (z0, z1):
                pts.append([c[0] + r * np.cos(t), c[1] + r * np.sin(t), z])
    return hull(np.array(pts))


def spherical_cap(radius: float, height: float, z0: float, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Cap of a sphere: base disc of ``radius`` at z0, apex ``height`` above it."""
    R = (radius ** 2 + height ** 2) / (2 * height)  # sphere radius through rim and apex
    pts = []
    for zr in np.linspace(0, 1, 7):
        z = zr * height
        r = np.sqrt(max(R ** 2 - (R - height + z) ** 2, 0.0))
        a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
        pts.append(np.c_[r * np.cos(a), r * np.sin(a), np.full(sections, z0 + z)])
    return hull(np.vstack(pts))


def lathe(r, z, sections: int = SECTIONS) -> trimesh.Trimesh:
    """Solid of revolution about the z axis: the profile (r[k], z[k]) (r >= 0, walked from the bottom
    outwards, up and back in, without crossing itself) swept around z; an open end (r > 0) is closed
    by a flat disc on the axis. Unlike ``hull`` it keeps grooves, steps and waists."""
    r, z = np.asarray(r, float), np.asarray(z, float)
    r = np.where(r < 1e-9, 0.0, r)  # sin(pi) is 1e-16, not 0: that end is a pole
    if r[0] > 0:
        r, z = np.r_[0.0, r], np.r_[z[0], z]
    if r[-1] > 0:
        r, z = np.r_[r, 0.0], np.r_[z, z[-1]]
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)  # a vertex at 0 and 90 deg: equal x, y extents
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    verts = [[0.0, 0.0, z[0]]] + [[*(ring[j] * r[k]), z[k]] for k in range(1, len(r) - 1) for j in range(sections)]
    verts.append([0.0, 0.0, z[-1]])
    top = len(verts) - 1
    j, j1 = np.arange(sections), (np.arange(sections) + 1) % sections

    def idx(k):  # vertex ids of profile point k: a ring, or the pole at either end
        if k in (0, len(r) - 1):
            return np.full(sections, 0 if k == 0 else top)
        return 1 + (k - 1) * sections + j

    faces = []
    for k in range(len(r) - 1):  # the band between profile points k and k + 1, wound outwards
        lo, hi = idx(k), idx(k + 1)
        lo1, hi1 = lo[j1], hi[j1]
        if k > 0:
            faces.append(np.stack([lo, lo1, hi1], 1))
        if k < len(r) - 2:
            faces.append(np.stack([lo, hi1, hi], 1))
    return trimesh.Trimesh(np.array(verts), np.vstack(faces))


def hull(pts) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(pts, float))


def tube(points, radius: float, sections: int = 12) -> list[trimesh.Trimesh]:
    """A bent rod along a polyline (K, 3): one cylinder per segment plus a ball at each joint."""
    points = np.asarray(points, float)
    out = [cylinder(radius, a, b, sections) for a, b in zip(points[:-1], points[1:]) if np.linalg.norm(b - a) > 1e-6]
    for p in points[1:-1]:
        out.append(trimesh.creation.icosphere(subdivisions=1, radius=radius).apply_translation(p))
    return out


def coloured(meshes, rgb) -> list[trimesh.Trimesh]:
    """Give every face of each mesh the colour ``rgb`` (3 floats in [0, 1]); returns the list."""
    if isinstance(meshes, trimesh.Trimesh):
        meshes = [meshes]
    c = np.r_[np.clip(np.asarray(rgb, float), 0, 1) * 255, 255].astype(np.uint8)
    for m in meshes:
        m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile(c, (len(m.faces), 1)))
    return list(meshes)


def concat(meshes) -> trimesh.Trimesh:
    return trimesh.util.concatenate(list(meshes))
