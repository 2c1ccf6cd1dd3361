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

from core.errors import ToolkitError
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
# FAMILIES is what the default scenes draw from (unchanged, so their meshes and random draws are);
# ALL_FAMILIES adds four more per class for training variety (build_scene(..., families=ALL_FAMILIES)).
ALL_FAMILIES = {
    "line_fixed_handle": (
        "u_bar",          # round bar on two round posts
        "box_bar",        # flat rectangular bar on two blocks
        "d_bar",          # round bar arched end to end (a D seen from the side), its ends on round roses
        "strip",          # thin flat strip whose ends bend down as two angled feet
        "tapered_bar",    # round bar, thickest in the middle and tapering to its ends, on tapered posts
        "plate_bar",      # round bar on two square posts standing on a long rounded back plate
    ),
    "round_fixed_handle": (
        "mushroom",       # thin stem under a wide rounded cap
        "cylinder",       # slightly tapered cylinder on a base disc
        "ball",           # sphere on a short stem over a round rose
        "trumpet",        # narrow neck flaring out (concave flanks) to a wide flat face
        "disc_stem",      # thin flat disc with chamfered edges on a stem with a flared foot
        "bell",           # wide foot curving in to a narrow neck under a rounded dome
    ),
    "slider_button": (
        "cylinder",       # slightly tapered short cylinder
        "box",            # rectangular block
        "domed",          # short cylinder with a rounded dome on top
        "stepped",        # wide collar with a narrower cylinder on it
        "ring_cap",       # raised bezel ring around a taller cap, a groove between them
        "dished",         # cylinder whose top is dished in (a finger dimple)
    ),
    "hinge_door": (
        "flat",           # plain slab
        "framed",         # slab with a raised 6 mm frame around its edge
        "grooved",        # slab with a groove 1 cm in from the edge running all round
        "glass",          # wide stiles and rails framing a thin pane set back to mid-thickness
        "bevelled",       # slab with a 45-degree chamfer round its outer face
        "two_panel",      # wide stiles, end rails and a middle rail proud of two recessed panels
    ),
    "slider_drawer": (
        "inset_front",    # plain front set into the carcass opening
        "overlay_front",  # plain front covering the carcass edges
        "finger_groove",  # overlay front with a finger-pull groove under a lip along its top edge
        "raised_panel",   # inset front with a raised centre panel on a recessed border
        "metal_front",    # inset thin sheet front with folded-back edges (hollow behind)
        "bevelled",       # overlay front with a chamfer round its outer face
    ),
    "slider_lid": (
        "flat_disc",      # flat disc with a slightly raised centre
        "dome",           # disc under a shallow spherical dome
        "stepped",        # disc with two smaller discs stacked on it
        "conical",        # disc under a low cone with a small flat top
        "skirted",        # flat disc with a rim ring hanging down round the bucket's edge
        "ribbed",         # flat disc with two raised concentric ribs and a raised centre
    ),
    "hinge_lid": (
        "flat",           # plain slab
        "rounded",        # slab with rounded corners
        "bevelled",       # slab with a chamfer round its outer face
        "logo_plate",     # slab with a thin round plate raised at the centre of its outer face
        "tapered",        # slab thinning to 40 % at its edges over the last 12 mm of the outer face
        "rimmed",         # slab with a thin raised rim along its outer edge
    ),
    "hinge_knob": (
        "cylinder",       # cylinder on a base disc, pointer ridge on top
        "cone",           # truncated cone, pointer ridge on top
        "fluted",         # cylinder with 16 grip ribs all round, chamfered top, pointer ridge
        "skirted",        # narrow grip on a wide conical skirt, pointer ridge on the grip
        "domed",          # cylinder with a rounded shoulder up to a small flat top, pointer ridge
        "two_tier",       # wide low tier under a narrower tall one, pointer ridge on top
    ),
    "hinge_handle": (
        "arc",            # half-ellipse wire with a short grip
        "u_bar",          # straight arms, chamfered corners, flat top with a grip
        "square",         # straight arms, tight rounded corners, a long flat top with a grip
        "wire",           # thin wire: straight arms, then a parabolic arch; no grip
        "moulded",        # thick rod in a squarish arch with a fat grip tapering at its ends
        "long_grip",      # straight arms, then leaning in to a flat top carrying a long grip
    ),
}
# where a drawer front sits: "inset" in the carcass opening, flush with it; "overlay" over the carcass edges
DRAWER_MOUNT = {"inset_front": "inset", "overlay_front": "overlay", "finger_groove": "overlay",
                "raised_panel": "inset", "metal_front": "inset", "bevelled": "overlay"}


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


def _variant(table: dict, cls: str, family: str):
    """The builder of one of the new families of ``cls``; an unknown name is a ToolkitError."""
    if family not in table:
        raise ToolkitError(f"unknown shape family {family!r} for GAPart class {cls}; "
                           f"choose one of: {', '.join(ALL_FAMILIES[cls])}")
    return table[family]


def _frustum_x(r0: float, r1: float, x0: float, x1: float, z: float) -> trimesh.Trimesh:
    """Truncated cone along x at height z: radius r0 at x0, r1 at x1."""
    m = S.frustum(r0, r1, x0, x1)
    return m.apply_transform(make_T(rot_axis_angle([0, 1, 0], np.pi / 2), [0.0, 0.0, z]))


def _frame(sx: float, sy: float, fx: float, fy: float, z0: float, z1: float) -> list:
    """Four strips round a sx x sy rectangle (centred) from z0 to z1: fy wide along the x edges,
    fx wide along the y edges."""
    return [S.box_between([-sx / 2, -sy / 2, z0], [sx / 2, -sy / 2 + fy, z1]),
            S.box_between([-sx / 2, sy / 2 - fy, z0], [sx / 2, sy / 2, z1]),
            S.box_between([-sx / 2, -sy / 2, z0], [-sx / 2 + fx, sy / 2, z1]),
            S.box_between([sx / 2 - fx, -sy / 2, z0], [sx / 2, sy / 2, z1])]


def _chamfered_slab(sx: float, sy: float, z0: float, z1: float, b: float, zb: float) -> trimesh.Trimesh:
    """Slab sx x sy (centred) from z0 to z1 whose top face is inset by ``b``, sloping from z = zb."""
    pts = [[x, y, z] for z in (z0, zb) for x in (-sx / 2, sx / 2) for y in (-sy / 2, sy / 2)]
    pts += [[x, y, z1] for x in (-sx / 2 + b, sx / 2 - b) for y in (-sy / 2 + b, sy / 2 - b)]
    return S.hull(pts)


# ---- handles, buttons, knobs (mounting surface at z = 0, outward +z) -----------------------------

def _d_bar(rng, L, h, inset) -> list:
    """A round bar arched over its whole length, its ends standing on two round roses."""
    r = rng.uniform(0.004, 0.006)
    rr, zr = 1.6 * r, 0.003  # rose radius and thickness
    X = L / 2 - rr
    a = np.linspace(0, np.pi, 21)
    z0 = zr - 1e-4  # the bar's ends sink into the roses
    pts = np.c_[-X * np.cos(a), np.zeros_like(a), z0 + (h - r - z0) * np.sin(a)]
    return S.tube(pts, r, sections=16) + [S.cylinder(rr, [sx, 0, 0], [sx, 0, zr]) for sx in (-X, X)]


def _strip(rng, L, h, inset) -> list:
    """A thin flat strip bent down at each end into a foot leaning outwards."""
    w, t = rng.uniform(0.012, 0.02), rng.uniform(0.003, 0.005)
    xe = L / 2 - rng.uniform(0.01, 0.018)  # the strip's end, where the foot bends down
    fw = 1.6 * t  # a foot's horizontal thickness
    out = [S.box_between([-xe, -w / 2, h - t], [xe, w / 2, h])]
    for sg in (-1, 1):
        xz = ((L / 2 - fw, 0.0), (L / 2, 0.0), (xe - fw, h), (xe, h))  # on the surface, under the strip's end
        out.append(S.hull([[sg * x, y, z] for y in (-w / 2, w / 2) for x, z in xz]))
    return out


def _tapered_bar(rng, L, h, inset) -> list:
    """A round bar thickest in the middle, tapering to its ends, on two tapered posts."""
    rc, re = rng.uniform(0.0065, 0.008), rng.uniform(0.0035, 0.0045)
    zc, xp = h - rc, L / 2 - inset
    rp = 0.85 * (re + (rc - re) * (1 - xp / (L / 2)))  # the post stays inside the bar where it meets it
    out = [_frustum_x(re, rc, -L / 2, 0.0, zc), _frustum_x(rc, re, 0.0, L / 2, zc)]
    return out + [S.frustum(1.5 * rp, rp, 0.0, zc).apply_translation([sx, 0, 0]) for sx in (-xp, xp)]


def _plate_bar(rng, L, h, inset) -> list:
    """A round bar on two square posts standing on a long back plate with rounded ends."""
    pw, pt = rng.uniform(0.016, 0.024), rng.uniform(0.002, 0.003)
    rb, ps = rng.uniform(0.004, 0.006), rng.uniform(0.007, 0.009)
    xb, xp = L / 2 - 0.004, max(L / 2 - inset - ps / 2, ps)
    out = [S.rounded_slab(L, pw, 0.0, pt, r=0.45 * pw), S.cylinder(rb, [-xb, 0, h - rb], [xb, 0, h - rb])]
    return out + [S.box_between([sx - ps / 2, -ps / 2, pt - 1e-4], [sx + ps / 2, ps / 2, h - rb]) for sx in (-xp, xp)]


LINE_HANDLES = {"d_bar": _d_bar, "strip": _strip, "tapered_bar": _tapered_bar, "plate_bar": _plate_bar}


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
    if family != "box_bar":
        return _variant(LINE_HANDLES, "line_fixed_handle", family)(rng, L, h, inset)
    w, t = rng.uniform(0.01, 0.016), rng.uniform(0.005, 0.008)  # flat bar on two blocks
    out = [S.box_between([-L / 2, -w / 2, h - t], [L / 2, w / 2, h])]
    out += [S.box_between([sx - 0.005, -w / 2 * 0.8, 0], [sx + 0.005, w / 2 * 0.8, h - t + 1e-4])
            for sx in (-L / 2 + inset + 0.005, L / 2 - inset - 0.005)]
    return out


def _ball(rng, h) -> list:
    """A sphere on a short stem over a round rose."""
    rs, rr = rng.uniform(0.004, 0.0055), rng.uniform(0.009, 0.012)
    rb = min(rng.uniform(0.009, 0.014), (h - 0.006) / 2)
    zc = h - rb
    th = np.linspace(np.arcsin(rs / rb), np.pi, 13)  # from where the stem meets the ball to its top
    r = np.r_[rr, rr, rs, rb * np.sin(th)]
    z = np.r_[0.0, 0.003, 0.003, zc - rb * np.cos(th)]
    return [S.lathe(r, z)]


def _trumpet(rng, h) -> list:
    """A narrow neck flaring out along concave flanks to a wide flat face, on a base disc."""
    r0, rt = rng.uniform(0.005, 0.007), rng.uniform(0.013, 0.019)
    zt = h - rng.uniform(0.002, 0.004)
    u = np.linspace(0, 1, 9)
    flare = r0 + (rt - r0) * u ** 2.5
    r = np.r_[1.6 * r0, 1.6 * r0, flare, 0.96 * rt]
    z = np.r_[0.0, 0.0025, 0.0025 + (zt - 0.0025) * u, h]
    return [S.lathe(r, z)]


def _disc_stem(rng, h) -> list:
    """A thin flat disc with chamfered edges on a stem with a flared foot."""
    rs, rd, td = rng.uniform(0.004, 0.0055), rng.uniform(0.014, 0.02), rng.uniform(0.004, 0.007)
    c = 0.3 * td  # edge chamfer
    r = np.r_[1.8 * rs, rs, rs, rd - c, rd, rd, rd - c]
    z = np.r_[0.0, 0.005, h - td, h - td, h - td + c, h - c, h]
    return [S.lathe(r, z)]


def _bell(rng, h) -> list:
    """A wide foot curving in to a narrow neck, under a rounded dome."""
    rb, rn = rng.uniform(0.012, 0.017), rng.uniform(0.006, 0.008)
    zn, rd = h * rng.uniform(0.45, 0.55), rng.uniform(1.25, 1.45)  # neck height, dome/neck radius ratio
    u = np.linspace(0, 1, 8)
    foot = rn + (rb - rn) * (1 - u) ** 2
    phi0 = -np.arccos(1 / rd)  # the dome (an ellipse rd * rn wide) from where it is as wide as the neck
    phi = np.linspace(phi0, np.pi / 2, 11)[1:]
    zd = (h - zn) / (1 - np.sin(phi0))  # its vertical semi-axis, so its top is at h
    r = np.r_[foot, rd * rn * np.cos(phi)]
    z = np.r_[zn * u, zn - zd * np.sin(phi0) + zd * np.sin(phi)]
    return [S.lathe(r, z)]


ROUND_HANDLES = {"ball": _ball, "trumpet": _trumpet, "disc_stem": _disc_stem, "bell": _bell}


def round_handle(rng, family: str) -> list:
    """A knob-like pull, axis z."""
    h = rng.uniform(0.02, 0.035)
    if family == "mushroom":
        rs, rc = rng.uniform(0.005, 0.007), rng.uniform(0.012, 0.02)
        tc = rng.uniform(0.006, 0.01)
        return [S.cylinder(rs, [0, 0, 0], [0, 0, h - tc]), S.frustum(rs, rc, h - tc - 0.006, h - tc * 0.6),
                S.frustum(rc, rc * 0.8, h - tc * 0.6, h)]
    if family != "cylinder":
        return _variant(ROUND_HANDLES, "round_fixed_handle", family)(rng, h)
    r = rng.uniform(0.008, 0.014)
    return [S.cylinder(r * 1.35, [0, 0, 0], [0, 0, 0.003]), S.frustum(r, r * 0.92, 0.0, h)]


def _domed_button(r, h) -> list:
    phi = np.linspace(0, np.pi / 2, 9)
    return [S.lathe(np.r_[r, r * np.cos(phi)], np.r_[0.0, 0.45 * h + 0.55 * h * np.sin(phi)])]


def _stepped_button(r, h) -> list:
    return [S.lathe([r, r, 0.7 * r, 0.7 * r, 0.62 * r], [0.0, 0.4 * h, 0.4 * h, 0.88 * h, h])]


def _ring_cap_button(r, h) -> list:
    """A bezel ring 0.55 h high around a cap of 0.72 r, a groove down to 0.3 h between them."""
    return [S.lathe([r, r, 0.86 * r, 0.86 * r, 0.72 * r, 0.72 * r], [0.0, 0.55 * h, 0.55 * h, 0.3 * h, 0.3 * h, h])]


def _dished_button(r, h) -> list:
    rho = np.linspace(0.85 * r, 0.0, 8)
    d = 0.3 * h  # dimple depth at the centre
    return [S.lathe(np.r_[r, r, rho], np.r_[0.0, h, h - d * (1 - (rho / (0.85 * r)) ** 2)])]


BUTTONS = {"domed": _domed_button, "stepped": _stepped_button, "ring_cap": _ring_cap_button, "dished": _dished_button}


def button(rng, family: str, max_size_m: float = 0.03) -> list:
    """A push button protruding 4-9 mm, 1-3 cm across (at most ``max_size_m``)."""
    h = rng.uniform(0.004, 0.009)
    top = max(min(0.03, max_size_m), 0.01)
    if family == "cylinder":
        r = rng.uniform(0.005, top / 2)
        return [S.frustum(r, r * 0.9, 0.0, h)]
    if family != "box":
        return _variant(BUTTONS, "slider_button", family)(rng.uniform(0.005, top / 2), h)
    sx, sy = rng.uniform(0.01, top, size=2)
    return [S.box_between([-sx / 2, -sy / 2, 0], [sx / 2, sy / 2, h])]


def _fluted_knob(r, h) -> tuple:
    """A cylinder with 16 grip ribs (1.2 mm proud) all round and a chamfered top edge."""
    c, fd = 0.0015, 0.0012
    body = [S.lathe([r, r, r - c], [0.0, h - c, h])]
    for a in np.arange(16) * np.pi / 8:  # a multiple of 4 ribs: one on each of +-x, +-y
        R = rot_axis_angle([0, 0, 1], a)
        body.append(S.box([2 * fd, 0.0016, h - 0.004], R @ [r, 0.0, 0.002 + (h - 0.004) / 2], R))
    return body, r - c


def _skirted_knob(r, h) -> tuple:
    """A narrow grip (0.6 r) on a wide conical skirt."""
    rg = 0.6 * r
    return [S.lathe([r, r, rg, rg, rg - 0.001], [0.0, 0.002, 0.35 * h, h - 0.001, h])], rg - 0.001


def _domed_knob(r, h) -> tuple:
    """A cylinder rounding over (a quarter ellipse) to a small flat top of 0.55 r."""
    phi = np.linspace(0, np.pi / 2, 9)
    rt = 0.55 * r
    return [S.lathe(np.r_[r, rt + (r - rt) * np.cos(phi)], np.r_[0.0, 0.5 * h + 0.5 * h * np.sin(phi)])], rt


def _two_tier_knob(r, h) -> tuple:
    """A wide low tier (0.45 h) under a narrower tall one (0.62 r)."""
    r2 = 0.62 * r
    return [S.lathe([r, r, r2, r2, r2 - 0.001], [0.0, 0.45 * h, 0.45 * h, h - 0.001, h])], r2 - 0.001


KNOBS = {"fluted": _fluted_knob, "skirted": _skirted_knob, "domed": _domed_knob, "two_tier": _two_tier_knob}


def knob(rng, family: str) -> list:
    """A rotary knob (axis z) with a pointer ridge along +x on its top, so its angle is visible."""
    h = rng.uniform(0.015, 0.028)
    r = rng.uniform(0.012, 0.024)
    if family == "cylinder":
        body = [S.cylinder(r * 1.15, [0, 0, 0], [0, 0, 0.003]), S.cylinder(r, [0, 0, 0], [0, 0, h])]
        r_top = r
    elif family == "cone":
        r_top = r * 0.65
        body = [S.frustum(r, r_top, 0.0, h)]
    else:
        body, r_top = _variant(KNOBS, "hinge_knob", family)(r, h)  # r_top: radius of the flat top
    ridge = S.box_between([0.0, -0.0015, h - 0.001], [r_top * 0.9, 0.0015, h + 0.0025])
    return body + [ridge]


# ---- panels (built centred; z outward) -------------------------------------------------------

# The new doors keep the outer face at z = sz/2 where the handle goes (3.5-5 cm in from the free
# edge, storage_box), and like "framed" are symmetric in x and y; their inner face is flat.

def _grooved_door(sx, sy, sz) -> list:
    """A 3 mm wide groove, 1 cm in from the edge, all round the outer face."""
    g, w, d = min(0.01, sx / 10, sy / 10), 0.003, min(0.003, sz / 3)
    z0, a = sz / 2 - d, g + w
    out = [S.box_between([-sx / 2, -sy / 2, -sz / 2], [sx / 2, sy / 2, z0 + 1e-4])]
    out += _frame(sx, sy, g, g, z0, sz / 2)
    return out + [S.box_between([-sx / 2 + a, -sy / 2 + a, z0], [sx / 2 - a, sy / 2 - a, sz / 2])]


def _glass_door(sx, sy, sz) -> list:
    """Stiles (along the hinge) and rails framing a thin pane at mid-thickness."""
    fy, fx, pt = min(0.075, sy / 5), min(0.05, sx / 5), min(0.004, sz / 3)
    e = 0.002  # the pane's edge runs into the frame
    pane = S.box_between([-sx / 2 + fx - e, -sy / 2 + fy - e, -pt / 2], [sx / 2 - fx + e, sy / 2 - fy + e, pt / 2])
    return _frame(sx, sy, fx, fy, -sz / 2, sz / 2) + [pane]


def _bevelled_door(sx, sy, sz) -> list:
    b = 0.4 * sz
    return [_chamfered_slab(sx, sy, -sz / 2, sz / 2, b, sz / 2 - b)]


def _two_panel_door(sx, sy, sz) -> list:
    """Wide stiles, end rails and a middle rail standing 4 mm proud of two recessed panels."""
    fy, fx, d = min(0.075, sy / 5), min(0.04, sx / 7), min(0.004, sz / 3)
    z0 = sz / 2 - d
    out = [S.box_between([-sx / 2, -sy / 2, -sz / 2], [sx / 2, sy / 2, z0 + 1e-4])]
    out += _frame(sx, sy, fx, fy, z0, sz / 2)
    return out + [S.box_between([-fx / 2, -sy / 2, z0], [fx / 2, sy / 2, sz / 2])]


DOORS = {"grooved": _grooved_door, "glass": _glass_door, "bevelled": _bevelled_door, "two_panel": _two_panel_door}


def door_panel(sx: float, sy: float, sz: float, family: str) -> list:
    """A door slab sx (along the hinge) x sy x sz (thick), inner face at z = -sz/2."""
    if family not in ("flat", "framed"):
        return _variant(DOORS, "hinge_door", family)(sx, sy, sz)
    out = [S.box([sx, sy, sz])]
    if family == "framed":  # a raised 6 mm frame around a flat centre panel
        f, t = min(0.02, sx / 6, sy / 6), 0.006
        z0, z1 = sz / 2 - 1e-4, sz / 2 + t
        out += [S.box_between([-sx / 2, -sy / 2, z0], [sx / 2, -sy / 2 + f, z1]),
                S.box_between([-sx / 2, sy / 2 - f, z0], [sx / 2, sy / 2, z1]),
                S.box_between([-sx / 2, -sy / 2, z0], [-sx / 2 + f, sy / 2, z1]),
                S.box_between([sx / 2 - f, -sy / 2, z0], [sx / 2, sy / 2, z1])]
    return out


# The new lids: the first mesh is the slab (the laptop's base reuses it), any extras sit on the
# outer face (+z); the inner face stays flat for the screen, and all are symmetric in x and y.

def _bevelled_lid(sx, sy, sz) -> list:
    b = 0.35 * sz
    return [_chamfered_slab(sx, sy, -sz / 2, sz / 2, b, sz / 2 - b)]


def _logo_lid(sx, sy, sz) -> list:
    """A thin round plate raised 0.6 mm at the centre of the outer face."""
    r = min(0.022, sx / 8, sy / 8)
    return [S.box([sx, sy, sz]), S.cylinder(r, [0, 0, sz / 2 - 1e-4], [0, 0, sz / 2 + 0.0006], sections=48)]


def _tapered_lid(sx, sy, sz) -> list:
    """The outer face slopes down over the last 12 mm to an edge 40 % of the thickness."""
    m = min(0.012, sx / 8, sy / 8)
    return [_chamfered_slab(sx, sy, -sz / 2, sz / 2, m, -sz / 2 + 0.4 * sz)]


def _rimmed_lid(sx, sy, sz) -> list:
    """A 4 mm wide rim 0.8 mm proud along the outer face's edge."""
    w = min(0.004, sx / 10, sy / 10)
    return [S.box([sx, sy, sz])] + _frame(sx, sy, w, w, sz / 2 - 1e-4, sz / 2 + 0.0008)


LIDS = {"bevelled": _bevelled_lid, "logo_plate": _logo_lid, "tapered": _tapered_lid, "rimmed": _rimmed_lid}


def lid_slab(sx: float, sy: float, sz: float, family: str) -> list:
    """A laptop lid sx (along the hinge) x sy x sz, centred."""
    if family == "rounded":
        return [S.rounded_slab(sx, sy, -sz / 2, sz / 2, r=min(0.012, sx / 4, sy / 4))]
    if family != "flat":
        return _variant(LIDS, "hinge_lid", family)(sx, sy, sz)
    return [S.box([sx, sy, sz])]


def laptop_base(sx: float, sy: float, sz: float, family: str) -> trimesh.Trimesh:
    """A laptop's base slab in its lid's style, centred. The new families' slab is turned over, so
    a chamfer or taper runs round the underside and the top (keyboard, hinge edge) stays flat."""
    m = lid_slab(sx, sy, sz, family)[0]
    if family in ("flat", "rounded"):
        return m
    return m.apply_transform(make_T(np.diag([1.0, -1.0, -1.0])))


# The new drawer fronts keep their outermost face at x = 0 round the centre, where the handle goes.

def _finger_groove_front(w, h, t) -> list:
    """A groove (to 40 % of the thickness) under a lip along the top edge: a finger pull."""
    lip, g = min(0.008, h / 10), min(0.012, h / 8)
    zg = h / 2 - lip - g  # the groove's bottom
    return [S.box_between([-t, -w / 2, -h / 2], [0, w / 2, zg]),
            S.box_between([-t, -w / 2, zg - 1e-4], [-0.6 * t, w / 2, h / 2 - lip + 1e-4]),
            S.box_between([-t, -w / 2, h / 2 - lip], [0, w / 2, h / 2])]


def _raised_panel_front(w, h, t) -> list:
    """A centre panel 4 mm proud of a border 1.5 cm wide."""
    d, m = min(0.004, t / 3), min(0.015, w / 8, h / 5)
    return [S.box_between([-t, -w / 2, -h / 2], [-d, w / 2, h / 2]),
            S.box_between([-d - 1e-4, -w / 2 + m, -h / 2 + m], [0, w / 2 - m, h / 2 - m])]


def _metal_front(w, h, t) -> list:
    """A 1.5 mm sheet with its edges folded back to the front's full depth (hollow behind)."""
    s = 0.0015
    return [S.box_between([-s, -w / 2, -h / 2], [0, w / 2, h / 2]),
            S.box_between([-t, -w / 2, h / 2 - s], [-s + 1e-4, w / 2, h / 2]),
            S.box_between([-t, -w / 2, -h / 2], [-s + 1e-4, w / 2, -h / 2 + s]),
            S.box_between([-t, -w / 2, -h / 2], [-s + 1e-4, -w / 2 + s, h / 2]),
            S.box_between([-t, w / 2 - s, -h / 2], [-s + 1e-4, w / 2, h / 2])]


def _bevelled_front(w, h, t) -> list:
    """A front whose outer face is chamfered (to 40 % of the thickness) all round."""
    b = 0.4 * t
    m = _chamfered_slab(h, w, -t, 0.0, b, -b)  # built with z out, x up, y across ...
    return [m.apply_transform(make_T(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)))]  # ... now x out, z up


DRAWER_FRONTS = {"finger_groove": _finger_groove_front, "raised_panel": _raised_panel_front,
                 "metal_front": _metal_front, "bevelled": _bevelled_front}


def drawer_front(w: float, h: float, t: float, family: str) -> list:
    """A drawer front ``w`` across (y), ``h`` high (z), ``t`` thick: x from -t to its outer face at 0."""
    if family in ("inset_front", "overlay_front"):
        return [S.box_between([-t, -w / 2, -h / 2], [0, w / 2, h / 2])]
    return _variant(DRAWER_FRONTS, "slider_drawer", family)(w, h, t)


def drawer(front_w: float, front_h: float, front_t: float, tray_w: float, tray_z0: float, depth: float,
           wall_h: float, family: str = "inset_front") -> list:
    """A drawer in its canonical axes (x out, y across, z up), front's outer face at x = 0, centred
    on the front in y and z. front_w across (y), front_h (z); a tray ``tray_w`` wide with its floor
    at z = tray_z0, ``depth`` deep behind the front, walls ``wall_h`` high; the front's shape by ``family``."""
    t = 0.008
    w, zb = tray_w, tray_z0
    x0, x1 = -front_t - depth, -front_t
    return drawer_front(front_w, front_h, front_t, family) + [
            S.box_between([x0, -w / 2, zb], [x1 + 1e-4, w / 2, zb + t]),
            S.box_between([x0, -w / 2, zb], [x1 + 1e-4, -w / 2 + t, zb + wall_h]),
            S.box_between([x0, w / 2 - t, zb], [x1 + 1e-4, w / 2, zb + wall_h]),
            S.box_between([x0, -w / 2, zb], [x0 + t, w / 2, zb + wall_h])]


# The new pot lids are one solid of revolution each, highest at the centre (the lid's knob sits there).

def _stepped_lid(radius, t, rng) -> list:
    """Two smaller discs stacked on the rim disc."""
    s1, s2 = rng.uniform(0.005, 0.01), rng.uniform(0.004, 0.008)
    r1, r2 = radius * rng.uniform(0.7, 0.8), radius * rng.uniform(0.35, 0.45)
    return [S.lathe([radius, radius, r1, r1, r2, r2], [0.0, t, t, t + s1, t + s1, t + s1 + s2])]


def _conical_lid(radius, t, rng) -> list:
    """A low cone rising from the rim disc to a small flat top."""
    hc = radius * rng.uniform(0.15, 0.25)
    return [S.lathe([radius, radius, 0.96 * radius, 0.18 * radius], [0.0, t * 0.6, t, t + hc])]


def _skirted_lid(radius, t, rng) -> list:
    """A flat disc with a 2 mm rim ring hanging 8-14 mm down, just outside the bucket's rim."""
    s, w = rng.uniform(0.008, 0.014), 0.002
    return [S.lathe([radius, radius, radius + w, radius + w, radius + w - 0.001],
                    [0.0, -s, -s, t - 0.001, t])]


def _ribbed_lid(radius, t, rng) -> list:
    """Two 3 mm high concentric ribs on the disc and a centre raised 4 mm."""
    e = 0.003
    r = [radius, radius]
    z = [0.0, t]
    for a, b in ((0.82, 0.77), (0.6, 0.55)):  # each rib: up at a * radius, down at b * radius
        r += [a * radius, a * radius, b * radius, b * radius]
        z += [t, t + e, t + e, t]
    r += [0.38 * radius, 0.38 * radius]
    z += [t, t + e + 0.001]
    return [S.lathe(r, z)]


POT_LIDS = {"stepped": _stepped_lid, "conical": _conical_lid, "skirted": _skirted_lid, "ribbed": _ribbed_lid}


def pot_lid(radius: float, family: str, rng) -> list:
    """A lid about z, underside at z = 0: a rim disc, then flat or domed."""
    t = rng.uniform(0.006, 0.012)
    if family not in ("flat_disc", "dome"):
        return _variant(POT_LIDS, "slider_lid", family)(radius, t, rng)
    out = [S.cylinder(radius, [0, 0, 0], [0, 0, t])]
    if family == "dome":
        out.append(S.spherical_cap(radius * 0.97, rng.uniform(0.2, 0.35) * radius, t - 1e-4))
    else:  # flat disc with a slight raised centre
        out.append(S.cylinder(radius * 0.8, [0, 0, t - 1e-4], [0, 0, t + 0.004]))
    return out


# The new bails: polylines symmetric in x (in the plane y = 0) reaching ``height`` at the top, so the
# whole handle is symmetric under the class's pi rotation about z. Their arms rise straight from the
# pivots to at least ARM_M (the lid's rim, lifted 2.5 cm, is 2.5-6.5 cm above the pivots) before
# leaning in, so that they clear the lid whatever its height or the fold.
ARM_M = 0.08

def _grip(hs_len: float, gr: float, r: float, zt: float, taper: float = 0.0) -> list:
    """A grip ``2 hs_len`` long, radius gr, hugging the wire's top (at zt) like the old families';
    ``taper``: length of a cone at each end."""
    zc = zt - gr + r
    if taper <= 0:
        return [S.cylinder(gr, [-hs_len, 0, zc], [hs_len, 0, zc])]
    x1 = hs_len - taper
    return [_frustum_x(0.6 * gr, gr, -hs_len, -x1, zc), S.cylinder(gr, [-x1, 0, zc], [x1, 0, zc]),
            _frustum_x(gr, 0.6 * gr, x1, hs_len, zc)]


def _square_bail(hs, height, r, rng) -> list:
    """Straight arms, tight rounded corners, a flat top with a grip."""
    rc = rng.uniform(0.008, 0.014)
    a = np.linspace(0, np.pi / 2, 5)
    left = np.c_[-hs + rc - rc * np.cos(a), np.zeros(5), height - rc + rc * np.sin(a)]
    right = left[::-1] * [-1, 1, 1]
    pts = np.vstack([[[-hs, 0, 0]], left, right, [[hs, 0, 0]]])
    return S.tube(pts, r) + _grip(rng.uniform(0.045, 0.06), rng.uniform(0.009, 0.012), r, height)


def _wire_bail(hs, height, r, rng) -> list:
    """A thinner wire: straight arms, then a parabolic arch; no grip."""
    zs = max(0.4 * height, ARM_M)
    x = np.linspace(-hs, hs, 25)
    pts = np.c_[x, np.zeros_like(x), zs + (height - zs) * (1 - (x / hs) ** 2)]
    return S.tube(np.vstack([[[-hs, 0, 0]], pts, [[hs, 0, 0]]]), 0.8 * r)


def _moulded_bail(hs, height, r, rng) -> list:
    """A thick (4.5-5.5 mm) rod in a squarish (superellipse) arch with a fat grip tapering at its ends."""
    rr = rng.uniform(0.0045, 0.0055)
    a = np.linspace(0, np.pi, 25)
    c, s = np.cos(a), np.sin(a)
    pts = np.c_[-hs * np.sign(c) * np.abs(c) ** 0.6, np.zeros_like(a), height * s ** 0.6]
    return S.tube(pts, rr) + _grip(rng.uniform(0.04, 0.055), rr + rng.uniform(0.004, 0.006), rr, height, taper=0.015)


def _long_grip_bail(hs, height, r, rng) -> list:
    """Straight arms, then leaning in to a flat top 1.1-1.4 half spans long, a grip along most of it."""
    top = hs * rng.uniform(0.55, 0.7)  # half the flat top's length
    zs = max(0.4 * height, ARM_M)
    pts = np.array([[-hs, 0, 0], [-hs, 0, zs], [-1.08 * top, 0, 0.94 * height], [-top, 0, height],
                    [top, 0, height], [1.08 * top, 0, 0.94 * height], [hs, 0, zs], [hs, 0, 0]])
    return S.tube(pts, r) + _grip(top * rng.uniform(0.8, 0.9), rng.uniform(0.01, 0.013), r, height)


BAILS = {"square": _square_bail, "wire": _wire_bail, "moulded": _moulded_bail, "long_grip": _long_grip_bail}


def bail(half_span: float, height: float, family: str, rng) -> list:
    """A bucket's carry handle: x along the pivot axis, pivots at (+-half_span, 0, 0), arching to
    ``height`` at +z, with a plastic grip in the middle."""
    r = rng.uniform(0.0025, 0.0035)
    if family not in ("arc", "u_bar"):
        return _variant(BAILS, "hinge_handle", family)(half_span, height, r, rng)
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
