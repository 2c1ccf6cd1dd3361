"""The five synthetic articulated objects, varied in size, shape and articulation state by the seed.

Object frame o: origin at the centre of the object's footprint on the table (z = 0 is the table
contact), z up, x towards the object's front (where handles and doors face). Every part's ``T_op``
follows the class rule of CONVENTIONS.md and reflects the captured articulation state.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from core.errors import ToolkitError
from core.se3 import make_T, rot_axis_angle
from . import parts as P
from . import shapes as S
from .parts import ALL_FAMILIES, FAMILIES, SynthPart

SCENE_NAMES = ("drawer_cabinet", "storage_box", "laptop", "bucket", "button_panel")
# in-situ (SynthConfig.setting): the scenes that stand on a floor against a wall, and their default
# object_scale: a drawer cabinet 0.30-0.45 m tall becomes a 0.63-0.95 m kitchen base cabinet (0.79 m
# on average), the storage box a 0.6-0.9 m wide cupboard or oven 0.4-0.75 m tall.
IN_SITU_SCALE = {"drawer_cabinet": 2.1, "storage_box": 2.0}

EX, EY, EZ = np.eye(3)
WOODS = ((0.55, 0.38, 0.22), (0.74, 0.58, 0.40), (0.86, 0.80, 0.68))
PAINTS = ((0.90, 0.90, 0.88), (0.50, 0.52, 0.55), (0.25, 0.35, 0.55), (0.62, 0.20, 0.18), (0.30, 0.45, 0.30))
METALS = ((0.72, 0.72, 0.74), (0.10, 0.10, 0.11), (0.72, 0.56, 0.26))
PLASTICS = ((0.80, 0.15, 0.12), (0.15, 0.35, 0.75), (0.20, 0.60, 0.25), (0.92, 0.92, 0.90), (0.95, 0.55, 0.10))


@dataclass
class SynthScene:
    """An articulated object. ``object_mesh``: object frame, all parts included (each component a
    closed mesh with outward normals), per-face colours in ``visual.face_colors``; ``face_part``
    (F,) int: per object_mesh face the index into ``parts``, or -1 for the body."""
    name: str
    object_mesh: trimesh.Trimesh
    face_part: np.ndarray
    parts: list
    host: str


def frame(x_axis, z_axis, origin) -> np.ndarray:
    """(4, 4) frame with the given x and z axes (orthogonal unit vectors), y = z cross x."""
    x, z = np.asarray(x_axis, float), np.asarray(z_axis, float)
    return make_T(np.stack([x, np.cross(z, x), z], axis=1), origin)


def pick(rng, options):
    return options[int(rng.integers(len(options)))]


def jitter(rng, rgb, amount: float = 0.05):
    return tuple(np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0, 1))


def _assemble(name: str, host: str, body: list, parts: list) -> SynthScene:
    meshes = body + [p.mesh for p in parts]
    counts = [len(m.faces) for m in meshes]
    owner = [-1] * len(body) + list(range(len(parts)))
    face_part = np.repeat(np.array(owner, dtype=np.int64), counts)
    return SynthScene(name, S.concat(meshes), face_part, parts, host)


def _handle(rng, name, cls, family, T_ob, rgb, max_len_m=0.15) -> SynthPart:
    meshes = P.line_handle(rng, family, max_len_m) if cls == "line_fixed_handle" else P.round_handle(rng, family)
    return P.finish_part(name, cls, family, meshes, T_ob, rgb)


# ---- drawer cabinet ------------------------------------------------------------------------

def drawer_cabinet(rng, families=FAMILIES) -> SynthScene:
    W, D, H = rng.uniform(0.30, 0.45), rng.uniform(0.28, 0.40), rng.uniform(0.30, 0.45)
    t, plinth = rng.uniform(0.015, 0.02), rng.uniform(0.02, 0.04)
    n = int(rng.integers(2, 4))
    fam = pick(rng, families["slider_drawer"])
    h_cls = pick(rng, ("line_fixed_handle", "round_fixed_handle"))
    h_fam = pick(rng, families[h_cls])
    body_rgb = pick(rng, WOODS + PAINTS)
    front_rgb, handle_rgb = jitter(rng, body_rgb, 0.06), pick(rng, METALS)
    body = [S.box_between([-D / 2 + 0.02, -W / 2 + 0.02, 0], [D / 2 - 0.03, W / 2 - 0.02, plinth]),
            S.box_between([-D / 2, -W / 2, plinth], [D / 2, W / 2, plinth + t]),
            S.box_between([-D / 2, -W / 2, H - t], [D / 2 + 0.004, W / 2, H]),
            S.box_between([-D / 2, -W / 2, plinth], [D / 2, -W / 2 + t, H - t + 1e-4]),
            S.box_between([-D / 2, W / 2 - t, plinth], [D / 2, W / 2, H - t + 1e-4]),
            S.box_between([-D / 2, -W / 2, plinth], [-D / 2 + t, W / 2, H - t + 1e-4])]
    z_lo, z_hi = plinth + t, H - t
    pitch = (z_hi - z_lo + t) / n
    for k in range(1, n):
        body.append(S.box_between([-D / 2, -W / 2, z_lo + k * pitch - t], [D / 2, W / 2, z_lo + k * pitch]))
    parts = []
    bh, bw = pitch - t, W - 2 * t
    openings = rng.uniform(0.0, 0.6, n) * (rng.uniform(size=n) < 0.7)
    openings[rng.integers(n)] = rng.uniform(0.25, 0.6)  # at least one drawer clearly open
    for k in range(n):
        zc = z_lo + k * pitch + bh / 2
        ft = rng.uniform(0.015, 0.02)
        if P.DRAWER_MOUNT[fam] == "inset":
            fw, fh, x_face = bw - 0.004, bh - 0.004, D / 2
        else:
            fw, fh, x_face = W - 0.004, pitch - 0.004, D / 2 + ft
        depth = D - t - 0.015 - (x_face - D / 2 if P.DRAWER_MOUNT[fam] == "overlay" else ft)
        T_ob = make_T(None, [x_face, 0.0, zc])  # canonical drawer axes = object axes
        meshes = P.drawer(fw, fh, ft, bw - 0.006, -bh / 2 + 0.003, depth, 0.6 * bh, fam)
        drawer = P.finish_part(f"drawer_{k}", "slider_drawer", fam, meshes, T_ob, front_rgb)
        T_handle = frame(EY, EX, [x_face, 0.0, zc])  # bar along y, outward = +x
        handle = _handle(rng, f"handle_{k}", h_cls, h_fam, T_handle, handle_rgb, max_len_m=0.6 * fw)
        move = make_T(None, [openings[k] * depth, 0.0, 0.0])
        P.move_part(drawer, move)
        P.move_part(handle, move)
        parts += [drawer, handle]
    return _assemble("drawer_cabinet", "cabinet", S.coloured(body, body_rgb), parts)


# ---- storage box with a hinged door ---------------------------------------------------------

def storage_box(rng, families=FAMILIES) -> SynthScene:
    W, D, Hb = rng.uniform(0.30, 0.45), rng.uniform(0.25, 0.35), rng.uniform(0.20, 0.35)
    t, foot = rng.uniform(0.012, 0.018), rng.uniform(0.008, 0.015)
    body_rgb = pick(rng, PAINTS + WOODS)
    door_rgb, handle_rgb = jitter(rng, body_rgb, 0.08), pick(rng, METALS)
    z0, z1 = foot, foot + Hb
    shell = [S.box_between([-D / 2, -W / 2, z0], [D / 2, W / 2, z0 + t]),
             S.box_between([-D / 2, -W / 2, z1 - t], [D / 2, W / 2, z1]),
             S.box_between([-D / 2, -W / 2, z0], [D / 2, -W / 2 + t, z1]),
             S.box_between([-D / 2, W / 2 - t, z0], [D / 2, W / 2, z1]),
             S.box_between([-D / 2, -W / 2, z0], [-D / 2 + t, W / 2, z1])]
    if rng.uniform() < 0.6:  # a shelf, seen through the open door
        zs = z0 + Hb * rng.uniform(0.4, 0.6)
        shell.append(S.box_between([-D / 2 + t, -W / 2 + t, zs], [D / 2 - 0.02, W / 2 - t, zs + t * 0.8]))
    feet = [S.cylinder(0.012, [sx * (D / 2 - 0.03), sy * (W / 2 - 0.03), 0], [sx * (D / 2 - 0.03), sy * (W / 2 - 0.03), foot + 1e-4])
            for sx in (-1, 1) for sy in (-1, 1)]
    body = S.coloured(shell, body_rgb) + S.coloured(feet, (0.1, 0.1, 0.1))
    fam = pick(rng, families["hinge_door"])
    th = rng.uniform(0.012, 0.02)
    sx, sy = Hb - 0.004, W - 0.004
    hinge_plus_y = rng.uniform() < 0.5  # hinge edge (canonical -y) on the object's +y or -y side
    x_axis = EZ if hinge_plus_y else -EZ
    T_door_b = frame(x_axis, EX, [D / 2 + th / 2, 0.0, z0 + Hb / 2])  # slab centre, outward = +x
    door = P.finish_part("door", "hinge_door", fam, P.door_panel(sx, sy, th, fam), T_door_b, door_rgb)
    h_cls = pick(rng, ("line_fixed_handle", "round_fixed_handle"))
    h_fam = pick(rng, families[h_cls])
    # handle near the free edge (+y of the door), on the outer face, bar along the door's x
    T_handle = T_door_b @ make_T(None, [0.0, sy / 2 - rng.uniform(0.035, 0.05), th / 2])
    handle = _handle(rng, "door_handle", h_cls, h_fam, T_handle, handle_rgb, max_len_m=0.5 * sx)
    move = P.hinge_motion(door, np.radians(rng.uniform(15, 100)))
    P.move_part(door, move)
    P.move_part(handle, move)
    return _assemble("storage_box", "storage_box", body, [door, handle])


# ---- laptop ----------------------------------------------------------------------------------

def laptop(rng, families=FAMILIES) -> SynthScene:
    W, D = rng.uniform(0.30, 0.36), rng.uniform(0.20, 0.25)
    bt, lt = rng.uniform(0.014, 0.02), rng.uniform(0.005, 0.009)
    fam = pick(rng, families["hinge_lid"])
    shell_rgb = pick(rng, ((0.75, 0.76, 0.78), (0.35, 0.36, 0.38), (0.14, 0.14, 0.15), (0.80, 0.72, 0.62)))
    base = P.laptop_base(D, W, bt, fam).apply_translation([0, 0, bt / 2])
    deck = [S.box_between([-D / 2 + 0.025, -0.42 * W, bt - 5e-4], [-D / 2 + 0.025 + 0.45 * D, 0.42 * W, bt + 2e-4])]
    keys = []
    kx0, kx1, ky = -D / 2 + 0.03, -D / 2 + 0.02 + 0.45 * D, 0.40 * W
    nr, nc = 5, 13
    px, py = (kx1 - kx0) / nr, 2 * ky / nc
    for i in range(nr):
        for j in range(nc):
            c = [kx0 + (i + 0.5) * px, -ky + (j + 0.5) * py, bt + 7e-4]
            keys.append(S.box([px * 0.8, py * 0.8, 1.2e-3], c))
    pad = [S.box_between([D / 2 - 0.085, -0.05, bt - 5e-4], [D / 2 - 0.015, 0.05, bt + 2e-4])]
    body = (S.coloured([base], shell_rgb) + S.coloured(deck, (0.2, 0.2, 0.22)) + S.coloured(keys, (0.06, 0.06, 0.07))
            + S.coloured(pad, jitter(rng, shell_rgb, 0.08)))
    # lid: x along the hinge (-y_o), y from the hinge (back) to the free edge (+x_o), z outward (up when closed)
    T_lid_b = frame(-EY, EZ, [0.0, 0.0, bt + lt / 2])
    lid_meshes = S.coloured(P.lid_slab(W, D, lt, fam), shell_rgb)
    screen = S.box_between([-0.46 * W, -0.45 * D, -lt / 2 - 2e-4], [0.46 * W, 0.45 * D, -lt / 2 + 1e-3])
    lid_meshes += S.coloured(screen, (0.04, 0.04, 0.06))
    lid = P.finish_part("lid", "hinge_lid", fam, lid_meshes, T_lid_b, None)
    P.move_part(lid, P.hinge_motion(lid, np.radians(rng.uniform(95, 130))))
    b_fam = pick(rng, families["slider_button"])
    T_btn = frame(EY, EZ, [-D / 2 + 0.0125, W / 2 - 0.03, bt])
    btn = P.finish_part("power_button", "slider_button", b_fam, P.button(rng, b_fam, max_size_m=0.014), T_btn,
                        pick(rng, ((0.1, 0.1, 0.1), (0.85, 0.85, 0.85), jitter(rng, shell_rgb, 0.1))))
    return _assemble("laptop", "laptop", body, [lid, btn])


# ---- bucket with lid and carry handle ---------------------------------------------------------

def bucket(rng, families=FAMILIES) -> SynthScene:
    rb = rng.uniform(0.08, 0.12)
    rt, H = rb * rng.uniform(1.08, 1.25), rng.uniform(0.14, 0.26)
    rgb = pick(rng, PLASTICS)
    lid_rgb = jitter(rng, rgb, 0.06) if rng.uniform() < 0.6 else pick(rng, PLASTICS)
    zp = H - 0.025  # pivot height of the carry handle
    r_wall = rb + (rt - rb) * zp / H
    half_span = rt + 0.016
    body = S.coloured([S.frustum(rb, rt, 0.0, H), S.cylinder(rt + 0.006, [0, 0, H - 0.012], [0, 0, H])], rgb)
    body += S.coloured([S.cylinder(0.007, [0, s * (r_wall - 0.002), zp], [0, s * (half_span + 0.004), zp]) for s in (-1, 1)],
                       jitter(rng, rgb, 0.1))
    lid_fam = pick(rng, families["slider_lid"])
    lift = 0.0 if rng.uniform() < 0.4 else rng.uniform(0.005, 0.025)
    lid_meshes = P.pot_lid(rt + 0.008, lid_fam, rng)
    lid_top = S.concat(lid_meshes).bounds[1, 2]
    lid = P.finish_part("lid", "slider_lid", lid_fam, lid_meshes, make_T(None, [0, 0, H + lift]), lid_rgb)
    k_fam = pick(rng, families["round_fixed_handle"])
    knob = P.finish_part("lid_knob", "round_fixed_handle", k_fam, P.round_handle(rng, k_fam),
                         make_T(None, [0, 0, H + lift + lid_top - 1e-4]), jitter(rng, lid_rgb, 0.15))
    knob_top = knob.T_op[2, 3] + knob.size_m[2] / 2
    b_fam = pick(rng, families["hinge_handle"])
    height = max(half_span * rng.uniform(1.25, 1.6), knob_top - zp + 0.03)  # clears the lid and its knob
    T_bail = frame(EY, EZ, [0, 0, zp])  # bar along the pivot axis (y_o), outward = up
    bail = P.finish_part("carry_handle", "hinge_handle", b_fam, P.bail(half_span, height, b_fam, rng), T_bail,
                         pick(rng, METALS[:2]))
    fold = np.radians(rng.uniform(-60, 60))
    P.move_part(bail, T_bail @ make_T(rot_axis_angle([1, 0, 0], fold)) @ np.linalg.inv(T_bail))
    return _assemble("bucket", "bucket", body, [lid, knob, bail])


# ---- panel with buttons and knobs -------------------------------------------------------------

def button_panel(rng, families=FAMILIES) -> SynthScene:
    W, D = rng.uniform(0.20, 0.32), rng.uniform(0.12, 0.20)
    Hf = rng.uniform(0.03, 0.05)
    Hb = Hf + rng.uniform(0.02, 0.06)
    rgb = pick(rng, ((0.85, 0.84, 0.80), (0.35, 0.36, 0.38), (0.18, 0.18, 0.2), (0.55, 0.58, 0.62)))
    pts = [[x, y, 0] for x in (-D / 2, D / 2) for y in (-W / 2, W / 2)]
    pts += [[D / 2, y, Hf] for y in (-W / 2, W / 2)] + [[-D / 2, y, Hb] for y in (-W / 2, W / 2)]
    body = S.coloured([S.hull(pts)], rgb)
    n = np.array([Hb - Hf, 0.0, D])
    n /= np.linalg.norm(n)
    v = np.array([-D, 0.0, Hb - Hf])
    L = np.linalg.norm(v)
    v /= L
    edge = np.array([D / 2, 0.0, Hf])  # front edge of the sloping top

    def on_slope(a, b):
        return edge + a * EY + b * v

    body += S.coloured([S.box([0.002, 0.3 * W, 0.3 * L], on_slope(-0.2 * W, 0.75 * L) - 0.0008 * n,
                              np.stack([n, EY, np.cross(n, EY)], 1))], (0.05, 0.07, 0.06))  # a display
    parts = []
    a_split = W / 2 - rng.uniform(0.28, 0.4) * W  # knobs to the right of this, buttons to the left
    rows, cols = int(rng.integers(1, 3)), int(rng.integers(2, 4))
    cw, ch = (a_split + W / 2 - 0.02) / cols, 0.5 * L / rows
    for i in range(rows):
        for j in range(cols):
            fam = pick(rng, families["slider_button"])
            a, b = -W / 2 + 0.01 + (j + 0.5) * cw, 0.08 * L + (i + 0.5) * ch
            meshes = P.button(rng, fam, max_size_m=0.7 * min(cw, ch))
            parts.append(P.finish_part(f"button_{len(parts)}", "slider_button", fam, meshes,
                                       frame(EY, n, on_slope(a, b)), pick(rng, PLASTICS + ((0.1, 0.1, 0.1),))))
    nk = int(rng.integers(1, 3))
    for k in range(nk):
        fam = pick(rng, families["hinge_knob"])
        meshes = P.knob(rng, fam)
        a, b = (a_split + W / 2) / 2, (k + 0.5) * L / nk
        T = frame(EY, n, on_slope(a, b)) @ make_T(rot_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi)))
        parts.append(P.finish_part(f"knob_{k}", "hinge_knob", fam, meshes, T, pick(rng, METALS[:2])))
    if rng.uniform() < 0.5:  # one button on the front face
        fam = pick(rng, families["slider_button"])
        parts.append(P.finish_part(f"button_{len(parts)}", "slider_button", fam,
                                   P.button(rng, fam, max_size_m=0.6 * Hf), frame(EY, EX, [D / 2, 0.3 * W, Hf / 2]),
                                   pick(rng, PLASTICS)))
    return _assemble("button_panel", "panel", body, parts)


BUILDERS = {"drawer_cabinet": drawer_cabinet, "storage_box": storage_box, "laptop": laptop,
            "bucket": bucket, "button_panel": button_panel}


def scale_scene(scene: SynthScene, factor: float) -> SynthScene:
    """A copy of ``scene`` ``factor`` times the size (about the object frame's origin, so it still
    stands on z = 0): meshes, part origins (``T_op`` translations) and box sizes scaled; rotations,
    colours and the part-face map unchanged."""
    def scaled(m):
        m = m.copy()
        m.apply_scale(factor)
        return m

    parts = []
    for p in scene.parts:
        T = np.array(p.T_op, float)
        T[:3, 3] *= factor
        parts.append(SynthPart(p.name, p.cls, T, np.asarray(p.size_m, float) * factor, scaled(p.mesh), p.family))
    return SynthScene(scene.name, scaled(scene.object_mesh), scene.face_part.copy(), parts, scene.host)


def resolve_families(families) -> dict:
    """The shape families each class draws from: FAMILIES for None, else ``families`` (class ->
    family names, a subset of ALL_FAMILIES) over FAMILIES for the classes it leaves out."""
    if families is None:
        return FAMILIES
    out = dict(FAMILIES)
    for cls, names in families.items():
        if cls not in ALL_FAMILIES:
            raise ToolkitError(f"unknown GAPart class {cls!r} in families; valid classes: {', '.join(ALL_FAMILIES)}")
        names = (names,) if isinstance(names, str) else tuple(names)
        bad = [f for f in names if f not in ALL_FAMILIES[cls]] or ([] if names else [None])
        if bad:
            what = "no shape family" if bad[0] is None else f"unknown shape family {bad[0]!r}"
            raise ToolkitError(f"{what} for GAPart class {cls}; choose from: {', '.join(ALL_FAMILIES[cls])}")
        out[cls] = names
    return out


def build_scene(name: str, rng: np.random.Generator, families=None) -> SynthScene:
    """Build scene ``name`` (one of SCENE_NAMES) with sizes, shapes and articulation from ``rng``.
    ``families``: None draws from FAMILIES (the default scenes); a dict like ALL_FAMILIES (class ->
    tuple of family names, classes left out keep FAMILIES) draws each part's shape from it instead."""
    if name not in BUILDERS:
        raise ToolkitError(f"unknown synthetic scene {name!r}; choose one of: {', '.join(SCENE_NAMES)}")
    return BUILDERS[name](rng, resolve_families(families))
