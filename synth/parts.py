"""Part shapes built directly in their GAPart canonical axes (CONVENTIONS.md).

Every builder returns meshes in a "build frame" whose axes ARE the canonical axes (x, y, z of the
class rule); only its origin differs from the box centre. Handles, buttons and knobs are built with
their mounting surface at z = 0 and extending to +z (outward). ``finish_part`` then moves the origin
to the box centre, so the part's vertices lie within +-size/2 and the mounting surface is at -sz/2.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from core.se3 import make_T, rot_axis_angle
from . import shapes as S

FAMILIES = {
    "line_fixed_handle": ("u_bar", "box_bar"),
    "round_fixed_handle": ("mushroom", "cylinder"),
    "slider_button": ("cylinder", "box"),
    "hinge_door": ("flat", "framed"),
    "slider_drawer": ("inset_front", "overlay_front"),
    "slider_lid": ("flat_disc", "dome"),
    "hinge_lid": ("flat", "rounded"),
    "hinge_knob": ("cylinder", "cone"),
    "hinge_handle": ("arc", "u_bar"),
}


@dataclass
class SynthPart:
    """One GAPart of a synthetic object.

    name: unique within the scene; cls: GAPart class name (core/gapart.py);
    T_op: (4, 4) canonical part frame -> object frame, in the captured articulation state;
    size_m: (3,) box extents along canonical x, y, z; mesh: the part alone, OBJECT frame;
    family: shape family (for seen/unseen splits).
    """
    name: str
    cls: str
    T_op: np.ndarray
    size_m: np.ndarray
    mesh: trimesh.Trimesh
    family: str


def finish_part(name: str, cls: str, family: str, meshes, T_ob: np.ndarray, rgb) -> SynthPart:
    """Centre the part's box on its origin. ``T_ob``: build frame -> object frame (4, 4).
    ``rgb`` paints the whole part; None keeps the meshes' own face colours."""
    m = S.concat(S.coloured(meshes, rgb) if rgb is not None else meshes)
    lo, hi = m.bounds
    c = (lo + hi) / 2
    m.apply_translation(-c)  # now in the canonical part frame
    T_op = T_ob @ make_T(None, c)
    mesh_o = m.copy()
    mesh_o.apply_transform(T_op)
    return SynthPart(name, cls, T_op, hi - lo, mesh_o, family)


def move_part(part: SynthPart, M_o: np.ndarray) -> None:
    """Apply an articulation motion ``M_o`` (4, 4, object frame -> object frame) to a part in place."""
    part.T_op = M_o @ part.T_op
    part.mesh.apply_transform(M_o)


def hinge_motion(part: SynthPart, angle_rad: float) -> np.ndarray:
    """Object-frame motion opening a hinge_door / hinge_lid by ``angle_rad``: rotation about the
    canonical x axis through the hinge edge (y = -sy/2) on the inner face (z = -sz/2), so the free
    edge swings towards +z (outwards)."""
    sy, sz = part.size_m[1], part.size_m[2]
    pivot = make_T(None, [0.0, -sy / 2, -sz / 2])
    local = pivot @ make_T(rot_axis_angle([1, 0, 0], angle_rad)) @ np.linalg.inv(pivot)
    return part.T_op @ local @ np.linalg.inv(part.T_op)


# ---- handles, buttons, knobs (mounting surface at z = 0, outward +z) -----------------------------

def line_handle(rng, family: str, max_len_m: float) -> list:
    """A pull bar: x along the bar. 8-15 cm long, 2-3 cm standoff."""
    L = float(np.clip(rng.uniform(0.08, 0.15), 0.05, max_len_m))
    h = rng.uniform(0.02, 0.03)  # standoff: mounting surface to the bar's outer face
    inset = rng.uniform(0.008, 0.02)
    if family == "u_bar":
        rb, rp = rng.uniform(0.004, 0.006), rng.uniform(0.004, 0.0055)
        out = [S.cylinder(rb, [-L / 2, 0, h - rb], [L / 2, 0, h - rb])]
        out += [S.cylinder(rp, [sx, 0, 0], [sx, 0, h - rb]) for sx in (-L / 2 + inset, L / 2 - inset)]
        return out
    w, t = rng.uniform(0.01, 0.016), rng.uniform(0.005, 0.008)  # flat bar on two blocks
    out = [S.box_between([-L / 2, -w / 2, h - t], [L / 2, w / 2, h])]
    out += [S.box_between([sx - 0.005, -w / 2 * 0.8, 0], [sx + 0.005, w / 2 * 0.8, h - t + 1e-4])
            for sx in (-L / 2 + inset + 0.005, L / 2 - inset - 0.005)]
    return out


def round_handle(rng, family: str) -> list:
    """A knob-like pull, axis z."""
    h = rng.uniform(0.02, 0.035)
    if family == "mushroom":
        rs, rc = rng.uniform(0.005, 0.007), rng.uniform(0.012, 0.02)
        tc = rng.uniform(0.006, 0.01)
        return [S.cylinder(rs, [0, 0, 0], [0, 0, h - tc]), S.frustum(rs, rc, h - tc - 0.006, h - tc * 0.6),
                S.frustum(rc, rc * 0.8, h - tc * 0.6, h)]
    r = rng.uniform(0.008, 0.014)
    return [S.cylinder(r * 1.35, [0, 0, 0], [0, 0, 0.003]), S.frustum(r, r * 0.92, 0.0, h)]


def button(rng, family: str, max_size_m: float = 0.03) -> list:
    """A push button protruding 4-9 mm, 1-3 cm across (at most ``max_size_m``)."""
    h = rng.uniform(0.004, 0.009)
    top = max(min(0.03, max_size_m), 0.01)
    if family == "cylinder":
        r = rng.uniform(0.005, top / 2)
        return [S.frustum(r, r * 0.9, 0.0, h)]
    sx, sy = rng.uniform(0.01, top, size=2)
    return [S.box_between([-sx / 2, -sy / 2, 0], [sx / 2, sy / 2, h])]


def knob(rng, family: str) -> list:
    """A rotary knob (axis z) with a pointer ridge along +x on its top, so its angle is visible."""
    h = rng.uniform(0.015, 0.028)
    r = rng.uniform(0.012, 0.024)
    if family == "cylinder":
        body = [S.cylinder(r * 1.15, [0, 0, 0], [0, 0, 0.003]), S.cylinder(r, [0, 0, 0], [0, 0, h])]
        r_top = r
    else:
        r_top = r * 0.65
        body = [S.frustum(r, r_top, 0.0, h)]
    ridge = S.box_between([0.0, -0.0015, h - 0.001], [r_top * 0.9, 0.0015, h + 0.0025])
    return body + [ridge]


# ---- panels (built centred; z outward) -------------------------------------------------------

def door_panel(sx: float, sy: float, sz: float, family: str) -> list:
    """A door slab sx (along the hinge) x sy x sz (thick), inner face at z = -sz/2."""
    out = [S.box([sx, sy, sz])]
    if family == "framed":  # a raised 6 mm frame around a flat centre panel
        f, t = min(0.02, sx / 6, sy / 6), 0.006
        z0, z1 = sz / 2 - 1e-4, sz / 2 + t
        out += [S.box_between([-sx / 2, -sy / 2, z0], [sx / 2, -sy / 2 + f, z1]),
                S.box_between([-sx / 2, sy / 2 - f, z0], [sx / 2, sy / 2, z1]),
                S.box_between([-sx / 2, -sy / 2, z0], [-sx / 2 + f, sy / 2, z1]),
                S.box_between([sx / 2 - f, -sy / 2, z0], [sx / 2, sy / 2, z1])]
    return out


def lid_slab(sx: float, sy: float, sz: float, family: str) -> list:
    """A laptop lid sx (along the hinge) x sy x sz, centred."""
    if family == "rounded":
        return [S.rounded_slab(sx, sy, -sz / 2, sz / 2, r=min(0.012, sx / 4, sy / 4))]
    return [S.box([sx, sy, sz])]


def drawer(front_w: float, front_h: float, front_t: float, tray_w: float, tray_z0: float, depth: float,
           wall_h: float) -> list:
    """A drawer in its canonical axes (x out, y across, z up), front's outer face at x = 0, centred
    on the front in y and z. front_w across (y), front_h (z); a tray ``tray_w`` wide with its floor
    at z = tray_z0, ``depth`` deep behind the front, walls ``wall_h`` high."""
    t = 0.008
    w, zb = tray_w, tray_z0
    x0, x1 = -front_t - depth, -front_t
    return [S.box_between([-front_t, -front_w / 2, -front_h / 2], [0, front_w / 2, front_h / 2]),
            S.box_between([x0, -w / 2, zb], [x1 + 1e-4, w / 2, zb + t]),
            S.box_between([x0, -w / 2, zb], [x1 + 1e-4, -w / 2 + t, zb + wall_h]),
            S.box_between([x0, w / 2 - t, zb], [x1 + 1e-4, w / 2, zb + wall_h]),
            S.box_between([x0, -w / 2, zb], [x0 + t, w / 2, zb + wall_h])]


def pot_lid(radius: float, family: str, rng) -> list:
    """A lid about z, underside at z = 0: a rim disc, then flat or domed."""
    t = rng.uniform(0.006, 0.012)
    out = [S.cylinder(radius, [0, 0, 0], [0, 0, t])]
    if family == "dome":
        out.append(S.spherical_cap(radius * 0.97, rng.uniform(0.2, 0.35) * radius, t - 1e-4))
    else:  # flat disc with a slight raised centre
        out.append(S.cylinder(radius * 0.8, [0, 0, t - 1e-4], [0, 0, t + 0.004]))
    return out


def bail(half_span: float, height: float, family: str, rng) -> list:
    """A bucket's carry handle: x along the pivot axis, pivots at (+-half_span, 0, 0), arching to
    ``height`` at +z, with a plastic grip in the middle."""
    r = rng.uniform(0.0025, 0.0035)
    if family == "arc":
        a = np.linspace(0, np.pi, 25)
        pts = np.c_[-half_span * np.cos(a), np.zeros_like(a), height * np.sin(a)]
    else:  # straight arms, a flat top
        pts = np.array([[-half_span, 0, 0], [-half_span, 0, height * 0.85], [-half_span * 0.85, 0, height],
                        [half_span * 0.85, 0, height], [half_span, 0, height * 0.85], [half_span, 0, 0]])
    gr = rng.uniform(0.009, 0.012)
    gl = rng.uniform(0.05, 0.07) if family == "arc" else rng.uniform(0.08, 0.12)  # a short grip hugs an arc
    zt = pts[:, 2].max()
    grip = S.cylinder(gr, [-gl / 2, 0, zt - gr + r], [gl / 2, 0, zt - gr + r])
    return S.tube(pts, r) + [grip]
