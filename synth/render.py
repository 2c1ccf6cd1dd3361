"""Synthetic L515: Open3D ray casting (CPU) of an object on a textured table, L515-like depth noise,
a shaded colour image from the colour camera, and a 360-degree hand-held scan trajectory; or, with
``setting="in-situ"``, a cabinet standing on a textured floor against a textured wall, scanned along
arcs in front of it.

World frame w: the support is the plane z = 0 (table top, or the floor in-situ), z up. Depth
camera c and colour camera k use OpenCV axes (x right, y down, z forward); ``T_kc`` maps
depth-camera points into the colour camera.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh

from core.camera import L515_DEPTH, L515_DEPTH_SCALE_M, PinholeCamera, camera_rays, pixel_dirs_c
from core.se3 import inv_T, look_at_T_wc, make_T, rot_axis_angle
from . import shapes as S

# L515 colour stream at 1280x720 (typical factory calibration) and its depth -> colour extrinsics:
# a 1.4 cm baseline along y, a few mm along z, a fraction of a degree of rotation.
L515_COLOR_1280 = PinholeCamera(1280, 720, 907.5, 907.9, 651.6, 365.2)
_R_KC = rot_axis_angle([0.3, -1.0, 0.2], np.radians(0.25))
L515_T_KC = tuple(map(tuple, make_T(_R_KC, [0.0003, 0.0141, -0.0046]).round(9)))

# geometry roles in the ray-cast world. Tabletop: role = Open3D geometry id (table 0, floor 1,
# object 2); in-situ: geometry 0 is the wall (role WALL), 1 the floor, 2 the object (World.roles).
TABLE, FLOOR, OBJECT, WALL = 0, 1, 2, 3
TABLETOP, IN_SITU = "tabletop", "in-situ"
SETTINGS = (TABLETOP, IN_SITU)
# part-id image values (truth/part_ids/*.png)
ID_NONE, ID_TABLE, ID_BODY, ID_PART0 = 0, 1, 2, 10


def _camera(v) -> PinholeCamera:
    return PinholeCamera.from_dict(v) if isinstance(v, dict) else v


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the synthetic camera (defaults: an Intel L515 at 1024x768 hand-held around the
    object, as in the paper's capture)."""
    frames: int = 120  # frames in the scan (one full 360-degree orbit, or ``orbits`` of them)
    orbits: float = 1.0  # 360-degree orbits over the scan's frames (long sessions: several loops of one path); in-situ: arc sweeps
    setting: str = "tabletop"  # "tabletop": object on a table, orbits; "in-situ": cabinet on the floor against a wall, arcs in front
    fps: float = 4.0  # frames per second for the time stamps (the paper keeps 4 per second)
    depth_camera: PinholeCamera = L515_DEPTH  # full-resolution depth intrinsics
    depth_scale_m: float = L515_DEPTH_SCALE_M  # metres per raw depth unit (L515: 0.25 mm)
    color_camera: PinholeCamera = L515_COLOR_1280  # full-resolution colour intrinsics
    T_kc: tuple = L515_T_KC  # 4x4 depth -> colour camera
    resolution_scale: float = 1.0  # render both cameras at this fraction of their size (tests: 0.25)
    radius_range_m: tuple = (0.45, 0.70)  # camera distance to the object centre, varies along the orbit
    fit_radius_factor: float = 1.8  # ... but at least this times the object's bounding radius
    radius_cycles: float = 1.0  # radius oscillations per orbit (in-situ: per sweep)
    elevation_range_deg: tuple = (20.0, 50.0)  # camera elevation above the table, sinusoidal
    elevation_cycles: float = 2.0  # elevation oscillations per orbit
    jitter_pos_m: float = 0.004  # hand-held wobble of the camera position (std, smooth over frames)
    jitter_rot_deg: float = 0.6  # hand-held wobble of the camera orientation (std)
    jitter_target_m: float = 0.01  # wander of the aim point (std)
    min_range_m: float = 0.25  # L515 minimum range: nearer readings are missing
    max_range_m: float = 9.0  # L515 maximum range
    noise_sigma0_m: float = 0.0005  # depth noise std at zero range, growing linearly with range ...
    noise_sigma_per_m: float = 0.0015  # ... by this per metre (1 m: 2 mm, 9 m: 14 mm, like the L515 spec)
    noise_incidence_gain: float = 0.5  # std x (1 + gain (1/cos(incidence) - 1)), capped at x4
    grazing_start_deg: float = 70.0  # incidence where readings start to go missing ...
    grazing_full_deg: float = 82.0  # ... and beyond which they are all missing
    edge_jump_m: float = 0.015  # a depth step larger than this between neighbours is an edge
    edge_width_px: int = 2  # pixels either side of an edge that are affected (full resolution)
    edge_drop_prob: float = 0.5  # chance an edge pixel has no reading
    edge_mixed_prob: float = 0.15  # chance an edge pixel reads between fore- and background
    speckle_drop_prob: float = 0.002  # random missing readings anywhere
    dark_noise_gain: float = 0.5  # std x (1 + gain (1 - albedo)): dark surfaces return less light
    dark_albedo: float = 0.08  # surfaces darker than this (screens, black keys) lose readings ...
    dark_drop_prob: float = 0.6  # ... with a chance rising to this at albedo 0
    light_dir_w: tuple = (0.35, 0.25, 1.0)  # direction towards the (ceiling) light, world frame
    ambient: float = 0.35  # ambient light level
    diffuse: float = 0.7  # diffuse light level
    shadows: bool = True  # cast shadows from the light (one more ray cast per colour frame)
    color_noise_sigma: float = 2.0  # colour sensor noise, 8-bit levels
    color_blur_px: float = 0.6  # optical blur (Gaussian sigma, full-resolution pixels)
    exposure_jitter: float = 0.03  # frame-to-frame auto-exposure gain variation (std)
    table_size_m: tuple = (1.2, 0.8)  # table top extents (x, y), world frame
    table_thickness_m: float = 0.03
    floor_z_m: float = -0.74  # floor height (seen past the table edges)
    object_offset_m: float = 0.08  # max object offset from the table centre (in-situ: from the world origin) in x and y
    object_scale: float | None = None  # object size factor; None: 1 on the table, in-situ the scene's own (drawer cabinet ~0.8 m tall)
    sweep_deg: float = 70.0  # in-situ: the arc's half-width, camera azimuth either side of the wall's normal
    sweep_radius_range_m: tuple = (1.3, 2.3)  # in-situ: camera distance to the object centre (~0.9-1.9 m to its front; >= fit_radius_factor x radius)
    sweep_elevation_range_deg: tuple = (10.0, 40.0)  # in-situ: camera elevation above the object centre, sinusoidal
    sweep_elevation_cycles: float = 1.0  # in-situ: elevation oscillations per sweep (the radius: radius_cycles per sweep)
    room_size_m: tuple = (4.0, 3.0, 2.5)  # in-situ: wall width, floor depth in front of the wall, wall height (nothing beyond)
    room_yaw_deg: float = 15.0  # in-situ: max yaw of the object (and the wall at its back) about z, per seed

    def __post_init__(self):  # JSON config files give dicts and lists
        object.__setattr__(self, "depth_camera", _camera(self.depth_camera))
        object.__setattr__(self, "color_camera", _camera(self.color_camera))
        object.__setattr__(self, "T_kc", tuple(tuple(float(x) for x in r) for r in self.T_kc))

    def problem(self) -> str | None:
        """Why these settings cannot be rendered, or None."""
        if not 0.05 <= self.resolution_scale <= 2:
            return f"resolution_scale = {self.resolution_scale} must be in [0.05, 2]"
        if self.frames < 1:
            return f"frames = {self.frames} must be at least 1"
        if not self.orbits > 0:
            return f"orbits = {self.orbits} must be positive"
        if not self.fps > 0:
            return f"fps = {self.fps} must be positive"
        for name in ("depth_camera", "color_camera"):
            bad = getattr(self, name).problem()
            if bad:
                return f"{name}: {bad}"
        if not 0 < self.depth_scale_m < 1:
            return f"depth_scale_m = {self.depth_scale_m} must be metres per unit in (0, 1)"
        r0, r1 = self.radius_range_m
        if not 0.1 <= r0 <= r1 <= 3:
            return f"radius_range_m = {self.radius_range_m} must be increasing, within 0.1-3 m"
        e0, e1 = self.elevation_range_deg
        if not 0 < e0 <= e1 < 90:
            return f"elevation_range_deg = {self.elevation_range_deg} must be increasing, within 0-90 deg"
        if not self.grazing_start_deg < self.grazing_full_deg <= 90:
            return "grazing_start_deg must be below grazing_full_deg (<= 90)"
        if self.setting not in SETTINGS:
            return f"setting = {self.setting!r} must be one of: {', '.join(SETTINGS)}"
        if self.object_scale is not None and not 0.1 <= self.object_scale <= 5:
            return f"object_scale = {self.object_scale} must be in [0.1, 5] (or null: the setting's own)"
        if not 0 < self.sweep_deg <= 85:
            return f"sweep_deg = {self.sweep_deg} must be in (0, 85] (the camera stays in front of the wall)"
        r0, r1 = self.sweep_radius_range_m
        if not 0.3 <= r0 <= r1 <= 5:
            return f"sweep_radius_range_m = {self.sweep_radius_range_m} must be increasing, within 0.3-5 m"
        e0, e1 = self.sweep_elevation_range_deg
        if not 0 <= e0 <= e1 < 80:
            return f"sweep_elevation_range_deg = {self.sweep_elevation_range_deg} must be increasing, within 0-80 deg"
        if len(self.room_size_m) != 3 or not all(1 <= v <= 50 for v in self.room_size_m):
            return f"room_size_m = {self.room_size_m} must be (wall width, floor depth, wall height), each 1-50 m"
        if not 0 <= self.room_yaw_deg <= 45:
            return f"room_yaw_deg = {self.room_yaw_deg} must be in [0, 45] (the light stays in front of the wall)"
        return None

    @property
    def depth_cam(self) -> PinholeCamera:
        """Depth camera at ``resolution_scale``."""
        return self.depth_camera if self.resolution_scale == 1 else self.depth_camera.scaled(self.resolution_scale)

    @property
    def color_cam(self) -> PinholeCamera:
        return self.color_camera if self.resolution_scale == 1 else self.color_camera.scaled(self.resolution_scale)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---- world ----------------------------------------------------------------------------------

@dataclass
class Texture:
    """An albedo image on a plane: column u and row v (metres from its centre ``origin_w`` along the
    unit world directions ``u_w``, ``v_w``) cover ``size_m`` = (extent along u, along v)."""
    mips: list  # (H, W, 3) float32, then halved (mip levels)
    size_m: tuple
    origin_w: np.ndarray
    u_w: np.ndarray
    v_w: np.ndarray


@dataclass
class World:
    """The ray-cast world: table (id 0), floor (id 1), object (id 2), plus what shading needs
    (in-situ: wall (id 0), floor (id 1), object (id 2); ``roles`` says which is which)."""
    raycaster: object  # o3d.t.geometry.RaycastingScene
    face_rgb: list  # per geometry (F_g, 3) float32 albedo in [0, 1]
    face_part: np.ndarray  # (F_object,) part index or -1 (body)
    table_mips: list  # the table top's albedo: (Ht, Wt, 3) float32, then halved (mip levels); in-situ: []
    table_size_m: tuple
    T_wo: np.ndarray
    wave: np.ndarray = field(default_factory=lambda: np.zeros((3, 4)))  # surface mottling (dir, phase)
    roles: tuple = (TABLE, FLOOR, OBJECT)  # per geometry id its role (TABLE, FLOOR, OBJECT, WALL)
    textures: dict = field(default_factory=dict)  # geometry id -> Texture (in-situ: wall and floor)
    wall_plane_w: tuple | None = None  # in-situ: (unit normal n (3,), offset d): the wall's face is n . p = d

    def role_of(self, geometry_id: np.ndarray) -> np.ndarray:
        """Roles of geometry ids (any shape; -1 = no hit stays -1)."""
        gid = np.asarray(geometry_id)
        if tuple(self.roles) == tuple(range(len(self.roles))):
            return gid
        lut = np.asarray(self.roles, np.int64)
        return np.where(gid >= 0, lut[np.clip(gid, 0, len(lut) - 1)], -1)


def make_raycaster(meshes) -> tuple:
    """An Open3D ``RaycastingScene`` of trimesh meshes (world frame). Returns (scene, geometry ids)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                               o3d.core.Tensor(np.asarray(m.faces, np.uint32))) for m in meshes]
    return scene, ids


def table_meshes(cfg: SynthConfig) -> tuple:
    """(table with legs, floor) meshes in the world frame, table top at z = 0."""
    sx, sy = cfg.table_size_m
    top = S.box([sx, sy, cfg.table_thickness_m], [0, 0, -cfg.table_thickness_m / 2])
    legs = [S.box_between([x - 0.025, y - 0.025, cfg.floor_z_m], [x + 0.025, y + 0.025, -cfg.table_thickness_m + 1e-4])
            for x in (-sx / 2 + 0.06, sx / 2 - 0.06) for y in (-sy / 2 + 0.06, sy / 2 - 0.06)]
    floor = S.box([6.0, 6.0, 0.05], [0, 0, cfg.floor_z_m - 0.025])
    return S.concat([top] + legs), floor


def table_texture(rng, size_m: tuple, texel_m: float = 0.001) -> np.ndarray:
    """A wood-like table top albedo (Ht, Wt, 3) float32: grain plus multi-scale mottling, so colour
    odometry finds features everywhere. Row = world y, column = world x."""
    import cv2

    w, h = int(round(size_m[0] / texel_m)), int(round(size_m[1] / texel_m))
    noise = np.zeros((h, w), np.float32)
    for cells, amp in ((6, 0.5), (24, 0.3), (96, 0.25), (384, 0.15)):
        g = rng.normal(size=(max(2, int(cells * h / w)), cells)).astype(np.float32)
        noise += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    yy = np.arange(h, dtype=np.float32)[:, None] * texel_m
    grain = np.sin(2 * np.pi * (yy * rng.uniform(25, 45) + 0.6 * noise))  # wavy streaks along x
    shade = 1.0 + 0.06 * grain + 0.14 * noise
    base = np.array(rng.choice([(0.62, 0.45, 0.30), (0.75, 0.62, 0.45), (0.50, 0.36, 0.24)]), np.float32)
    return np.clip(shade[..., None] * base, 0, 1).astype(np.float32)


def make_world(scene, T_wo: np.ndarray, rng, cfg: SynthConfig) -> World:
    """Place ``scene.object_mesh`` on the table at ``T_wo`` and build the ray caster (in-situ:
    ``room_world``)."""
    if cfg.setting == IN_SITU:
        return room_world(scene, T_wo, rng, cfg)
    table, floor = table_meshes(cfg)
    obj = scene.object_mesh.copy()
    obj.apply_transform(T_wo)
    raycaster, ids = make_raycaster([table, floor, obj])
    assert ids == [TABLE, FLOOR, OBJECT]
    rgb = [np.tile(np.float32([0.42, 0.30, 0.20]), (len(table.faces), 1)),
           np.tile(np.float32([0.55, 0.55, 0.52]), (len(floor.faces), 1)),
           scene.object_mesh.visual.face_colors[:, :3].astype(np.float32) / 255]
    d = rng.normal(size=(3, 3))
    wave = np.c_[d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(20, 60, (3, 1)), rng.uniform(0, 6.3, 3)]
    return World(raycaster, rgb, scene.face_part, mip_levels(table_texture(rng, cfg.table_size_m)), cfg.table_size_m,
                 T_wo, wave)


def mip_levels(tex: np.ndarray, n: int = 6) -> list:
    """Texture pyramid (each level blurred and halved) so distant views average, not alias."""
    import cv2

    out = [tex]
    for _ in range(n - 1):
        out.append(cv2.pyrDown(out[-1]))
    return out


def place_object(rng, cfg: SynthConfig) -> np.ndarray:
    """T_wo: a seed-dependent yaw and offset on the table top (in-situ: on the floor, front = world
    +x within ``room_yaw_deg``, so the ceiling light ``light_dir_w`` is in front of the wall)."""
    if cfg.setting == IN_SITU:
        yaw = np.radians(rng.uniform(-cfg.room_yaw_deg, cfg.room_yaw_deg))
        off = rng.uniform(-cfg.object_offset_m, cfg.object_offset_m, 2)
        return make_T(rot_axis_angle([0, 0, 1], yaw), [off[0], off[1], 0.0])
    off = rng.uniform(-cfg.object_offset_m, cfg.object_offset_m, 2)
    return make_T(rot_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi)), [off[0], off[1], 0.0])


# ---- in-situ: floor and wall --------------------------------------------------------------------

ROOM_TEXEL_M = 0.004  # floor and wall texture resolution (1.4-4.4 mm pixels at 1-2 m, full resolution)
WALL_GAP_M = 0.001  # the wall's face this far behind the object's back (no coincident faces)


def wall_plane(scene, T_wo: np.ndarray) -> tuple:
    """(n (3,), d): the in-situ wall's face n . p = d (world), n the object's front (+x_o)
    direction, the plane ``WALL_GAP_M`` behind the object's back (its lowest x_o)."""
    n = np.asarray(T_wo[:3, 0], float)
    n = n / np.linalg.norm(n)
    back = float(np.min(scene.object_mesh.vertices[:, 0])) - WALL_GAP_M
    return n, float(n @ (T_wo[:3, 3] + back * n))


def room_meshes(cfg: SynthConfig, n_w: np.ndarray, d_m: float, centre_w) -> tuple:
    """(wall, floor) slab meshes in the world frame for the wall plane n . p = d (n horizontal):
    the wall ``room_size_m[0]`` wide and ``[2]`` high, its face on the plane; the floor's top at
    z = 0, from the wall to ``[1]`` in front of it; both centred along the wall on ``centre_w``."""
    width, depth, height = cfg.room_size_m
    n = np.array([n_w[0], n_w[1], 0.0])
    n /= np.linalg.norm(n)
    t = np.cross([0.0, 0.0, 1.0], n)
    R = np.stack([n, t, [0.0, 0.0, 1.0]], axis=1)
    c = np.asarray(centre_w, float)
    base = c - (n @ c - d_m) * n  # on the wall plane, level with the centre
    base[2] = 0.0
    slab = 0.05
    wall = S.box([slab, width, height + slab], base - slab / 2 * n + [0, 0, (height - slab) / 2], R)
    floor = S.box([depth + slab, width, slab], base + (depth - slab) / 2 * n - [0, 0, slab / 2], R)
    return wall, floor, R, base


def _noise(rng, w: int, h: int, texel_m: float, octaves) -> np.ndarray:
    """(h, w) float32 multi-scale smooth noise: per (wavelength_m, amplitude) a bicubic-upsampled
    Gaussian grid with one cell per wavelength."""
    import cv2

    out = np.zeros((h, w), np.float32)
    for wl, amp in octaves:
        gw, gh = max(2, int(round(w * texel_m / wl))), max(2, int(round(h * texel_m / wl)))
        g = rng.normal(size=(gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return out


def floor_texture(rng, size_m: tuple, texel_m: float = ROOM_TEXEL_M) -> np.ndarray:
    """A tiled floor's albedo (H, W, 3) float32 (column = along ``size_m[0]``): 30-45 cm tiles, each
    a little lighter or darker, 4 mm grout, stone-like mottling at several scales."""
    w, h = int(round(size_m[0] / texel_m)), int(round(size_m[1] / texel_m))
    tile = rng.uniform(0.30, 0.45)
    uu = np.arange(w, dtype=np.float32)[None, :] * texel_m
    vv = np.arange(h, dtype=np.float32)[:, None] * texel_m
    iu, iv = np.floor(uu / tile).astype(np.int64), np.floor(vv / tile).astype(np.int64)
    per_tile = rng.normal(scale=0.05, size=(int(iv.max()) + 1, int(iu.max()) + 1)).astype(np.float32)
    shade = 1.0 + per_tile[iv, iu] + 0.12 * _noise(rng, w, h, texel_m, ((0.6, 0.4), (0.12, 0.4), (0.03, 0.35), (0.012, 0.25)))
    grout = (np.minimum(np.mod(uu, tile), tile - np.mod(uu, tile)) < 0.002) | (np.minimum(np.mod(vv, tile), tile - np.mod(vv, tile)) < 0.002)
    shade = np.where(grout, 0.55, shade)
    base = np.array(rng.choice([(0.62, 0.60, 0.56), (0.70, 0.64, 0.55), (0.48, 0.47, 0.46), (0.58, 0.50, 0.42)]), np.float32)
    return np.clip(shade[..., None] * base, 0, 1).astype(np.float32)


def wall_texture(rng, size_m: tuple, texel_m: float = ROOM_TEXEL_M) -> np.ndarray:
    """A painted plaster wall's albedo (H, W, 3) float32 (column = along the wall, row = down): a
    pale paint with blotchy, fine-grained mottling, so colour odometry has features."""
    w, h = int(round(size_m[0] / texel_m)), int(round(size_m[1] / texel_m))
    shade = 1.0 + 0.08 * _noise(rng, w, h, texel_m, ((0.8, 0.25), (0.2, 0.35), (0.05, 0.45), (0.015, 0.45)))
    base = np.array(rng.choice([(0.86, 0.84, 0.78), (0.78, 0.82, 0.84), (0.80, 0.84, 0.76), (0.88, 0.80, 0.70)]), np.float32)
    return np.clip(shade[..., None] * base, 0, 1).astype(np.float32)


def room_world(scene, T_wo: np.ndarray, rng, cfg: SynthConfig) -> World:
    """In-situ: ``scene.object_mesh`` at ``T_wo`` standing on a tiled floor (z = 0) with its back
    to a painted wall; geometry 0 the wall, 1 the floor, 2 the object."""
    n, d = wall_plane(scene, T_wo)
    wall, floor, R, base = room_meshes(cfg, n, d, T_wo[:3, 3])
    obj = scene.object_mesh.copy()
    obj.apply_transform(T_wo)
    raycaster, ids = make_raycaster([wall, floor, obj])
    assert ids == [0, 1, 2]
    width, depth, height = cfg.room_size_m
    tex_wall = wall_texture(rng, (width, height))
    tex_floor = floor_texture(rng, (depth, width))
    up = np.array([0.0, 0.0, 1.0])
    textures = {0: Texture(mip_levels(tex_wall), (width, height), base + height / 2 * up, R[:, 1], -up),
                1: Texture(mip_levels(tex_floor), (depth, width), base + depth / 2 * R[:, 0], R[:, 0], R[:, 1])}
    rgb = [np.tile(tex_wall.reshape(-1, 3).mean(0), (len(wall.faces), 1)).astype(np.float32),
           np.tile(tex_floor.reshape(-1, 3).mean(0), (len(floor.faces), 1)).astype(np.float32),
           scene.object_mesh.visual.face_colors[:, :3].astype(np.float32) / 255]
    dd = rng.normal(size=(3, 3))
    wave = np.c_[dd / np.linalg.norm(dd, axis=1, keepdims=True) * rng.uniform(20, 60, (3, 1)), rng.uniform(0, 6.3, 3)]
    return World(raycaster, rgb, scene.face_part, [], (0.0, 0.0), T_wo, wave, roles=(WALL, FLOOR, OBJECT),
                 textures=textures, wall_plane_w=(n, d))


# ---- ray casting ----------------------------------------------------------------------------

def cast(raycaster, rays: np.ndarray) -> dict:
    """Cast (..., 6) rays. Returns t (...) float32 (inf = no hit), geometry_id, triangle_id
    (H, W) int64 (-1 = no hit), normal_w (H, W, 3) float32."""
    import open3d as o3d

    ans = raycaster.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)))
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    miss = gid == o3d.t.geometry.RaycastingScene.INVALID_ID
    gid[miss] = -1
    tid = ans["primitive_ids"].numpy().astype(np.int64)
    tid[miss] = -1
    return {"t": ans["t_hit"].numpy(), "geometry_id": gid, "triangle_id": tid,
            "normal_w": ans["primitive_normals"].numpy()}


def render_depth(raycaster, camera: PinholeCamera, T_wc: np.ndarray) -> tuple:
    """Noise-free depth of one view. Returns depth_m (H, W) float32 (0 = no hit), geometry_id (H, W)
    int64 (-1 = none), triangle_id (H, W) int64 (-1 = none), normal_w (H, W, 3) float32 (world)."""
    hit = cast(raycaster, camera_rays(camera, T_wc))
    depth = np.where(np.isfinite(hit["t"]), hit["t"], 0.0).astype(np.float32)
    return depth, hit["geometry_id"], hit["triangle_id"], hit["normal_w"]


def incidence_cos(camera: PinholeCamera, T_wc: np.ndarray, normal_w: np.ndarray) -> np.ndarray:
    """(H, W) |cos| of the angle between each pixel's ray and the surface normal (world)."""
    d_c = pixel_dirs_c(camera)
    R = np.asarray(T_wc[:3, :3], np.float32)
    n = normal_w.reshape(-1, 3)
    n_c = [n[:, 0] * R[0, j] + n[:, 1] * R[1, j] + n[:, 2] * R[2, j] for j in range(3)]  # R^T n
    dot = d_c[:, 0] * n_c[0] + d_c[:, 1] * n_c[1] + n_c[2]
    norm = np.sqrt(d_c[:, 0] ** 2 + d_c[:, 1] ** 2 + 1)
    return (np.abs(dot) / norm).reshape(normal_w.shape[:-1])


def depth_edges(depth_m: np.ndarray, jump_m: float, width_px: int) -> np.ndarray:
    """(H, W) bool: pixels within ``width_px`` of a depth step larger than ``jump_m`` (a missing
    reading counts as far away)."""
    import cv2

    d = np.where(depth_m > 0, depth_m, 100.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    step = (cv2.dilate(d, k) - cv2.erode(d, k)) > jump_m
    if width_px > 1:
        step = cv2.dilate(step.astype(np.uint8), np.ones((2 * width_px - 1,) * 2, np.uint8)) > 0
    return step


def noise_sigma_m(z_m: np.ndarray, incidence_cos: np.ndarray, cfg: SynthConfig) -> np.ndarray:
    """Depth noise std (metres) at range ``z_m`` and incidence cosine: (sigma0 + k z) times
    (1 + gain (1/cos - 1)), the incidence factor capped at 4."""
    c = np.clip(incidence_cos, 1e-3, 1.0)
    gain = np.minimum(1 + cfg.noise_incidence_gain * (1 / c - 1), 4.0)
    return (cfg.noise_sigma0_m + cfg.noise_sigma_per_m * z_m) * gain


def l515_noise(depth_m: np.ndarray, incidence_cos: np.ndarray, edge_mask: np.ndarray, rng,
               cfg: SynthConfig, albedo: np.ndarray | None = None) -> np.ndarray:
    """L515-like measured depth from clean depth (H, W) float32 metres, 0 = no hit.

    Gaussian range noise with std (sigma0 + k z), larger at oblique incidence; readings missing
    at grazing incidence (ramping from grazing_start_deg to grazing_full_deg), at depth edges
    (some of the rest read between fore- and background: flying pixels), at random, and outside the
    sensor's range. With ``albedo`` (H, W) in [0, 1], dark surfaces are noisier and very dark ones
    lose readings. Quantisation to depth units happens on writing (``to_raw``)."""
    import cv2

    z = depth_m.astype(np.float64)
    valid = (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    c = np.clip(incidence_cos, 1e-3, 1.0)
    sigma = noise_sigma_m(z, c, cfg)
    if albedo is not None:
        sigma = sigma * (1 + cfg.dark_noise_gain * (1 - np.clip(albedo, 0, 1)))
    out = z + sigma * rng.standard_normal(z.shape)
    angle = np.degrees(np.arccos(c))
    p_graze = np.clip((angle - cfg.grazing_start_deg) / max(cfg.grazing_full_deg - cfg.grazing_start_deg, 1e-6), 0, 1)
    u = rng.random((3,) + z.shape, dtype=np.float32)
    drop = (u[0] < p_graze) | (u[2] < cfg.speckle_drop_prob)
    if albedo is not None and cfg.dark_albedo > 0:
        p_dark = cfg.dark_drop_prob * np.clip((cfg.dark_albedo - albedo) / cfg.dark_albedo, 0, 1)
        drop |= u[2] > 1 - p_dark
    edge_drop = edge_mask & (u[1] < cfg.edge_drop_prob)
    mixed = edge_mask & ~edge_drop & (u[1] < cfg.edge_drop_prob + cfg.edge_mixed_prob)
    if mixed.any():  # flying pixels: somewhere between this depth and the farthest neighbour's
        far = cv2.dilate(depth_m.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.float64)
        t = rng.random(z.shape, dtype=np.float32)
        out = np.where(mixed & (far > 0), z + t * (far - z), out)
    out[~valid | drop | edge_drop] = 0.0
    return out.astype(np.float32)


def to_raw(depth_m: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Quantise metres to uint16 depth units (0 = no reading; beyond the 16-bit range: none)."""
    raw = np.round(depth_m.astype(np.float64) / depth_scale_m)
    raw[(raw > 65535) | ~np.isfinite(raw)] = 0
    return raw.astype(np.uint16)


def hit_albedo(world: World, geometry_id: np.ndarray, triangle_id: np.ndarray) -> np.ndarray:
    """(H, W) float32 luminance of the hit faces' colours (1 where nothing was hit)."""
    offsets = np.cumsum([0] + [len(c) for c in world.face_rgb])
    lum = np.concatenate(world.face_rgb) @ np.float32([0.2126, 0.7152, 0.0722])
    out = np.ones(geometry_id.shape, np.float32)
    hit = geometry_id >= 0
    out[hit] = lum[offsets[geometry_id[hit]] + triangle_id[hit]]
    return out


def part_id_image(world: World, geometry_id: np.ndarray, triangle_id: np.ndarray) -> np.ndarray:
    """(H, W) uint16: 0 nothing, floor or wall, 1 table, 2 object body, 10 + k part k."""
    out = np.zeros(geometry_id.shape, np.uint16)
    role = world.role_of(geometry_id)
    out[role == TABLE] = ID_TABLE
    on = role == OBJECT
    k = world.face_part[triangle_id[on]]
    out[on] = np.where(k < 0, ID_BODY, ID_PART0 + k).astype(np.uint16)
    return out


# ---- colour -----------------------------------------------------------------------------------

def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) float32 ``img`` at N float pixel positions (x = column, y = row), edges
    clamped. (cv2.remap on the points laid out as rows of 1024: maps must be < 32767 long.)"""
    import cv2

    n = len(x)
    rows = max(1, -(-n // 1024))
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(img, mx.reshape(rows, 1024), my.reshape(rows, 1024), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * 1024, -1)[:n]


def _sample_table(world: World, q: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """(N, 3) table-top albedo at world points q (N, 3) seen with pixel footprints (N,) metres."""
    return _sample_mips(world.table_mips, world.table_size_m, q[:, 0], q[:, 1], footprint_m)


def _sample_mips(mips: list, size_m: tuple, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """(N, 3) albedo of a texture (mip levels) covering ``size_m`` at N points (u_m, v_m: metres
    from its centre along columns, rows) seen with pixel footprints (N,) metres: trilinear between
    the two mip levels around the footprint (a pixel averages the texture)."""
    sx, sy = size_m
    texel = sx / mips[0].shape[1]
    level = np.clip(np.log2(np.maximum(footprint_m / texel, 1.0)), 0, len(mips) - 1.001)
    l0 = level.astype(np.int64)
    w = (level - l0)[:, None].astype(np.float32)
    out = np.zeros((len(u_m), 3), np.float32)
    for L in np.unique(l0):
        m = l0 == L
        a = []
        for tex in (mips[L], mips[L + 1]):
            a.append(_bilinear(tex, (u_m[m] + sx / 2) / sx * tex.shape[1] - 0.5, (v_m[m] + sy / 2) / sy * tex.shape[0] - 0.5))
        out[m] = a[0] * (1 - w[m]) + a[1] * w[m]
    return out


def _albedo(world: World, gid: np.ndarray, tid: np.ndarray, p_w: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """(N, 3) float32 albedo of N hits (geometry ids, triangle ids, world points (N, 3), pixel
    footprints (N,) m): per-face colours, the table-top texture, a tiled floor, faint mottling
    (in-situ: the floor's and the wall's textures)."""
    offsets = np.cumsum([0] + [len(c) for c in world.face_rgb])
    alb = np.concatenate(world.face_rgb)[offsets[gid] + tid]
    if world.textures:
        return _albedo_textured(world, gid, p_w, footprint_m, alb)
    top = (gid == TABLE) & (np.abs(p_w[:, 2]) < 1e-3)
    if top.any():
        alb[top] = _sample_table(world, p_w[top], footprint_m[top])
    fl = gid == FLOOR
    if fl.any():  # 30 cm tiles with dark grout
        q = np.mod(p_w[fl, :2], 0.3)
        alb[fl] *= np.where(q.min(1) < 0.004, 0.5, 1.0).astype(np.float32)[:, None]
    rest = ~top  # faint surface mottling on everything but the textured table top
    q = p_w[rest]
    mottle = np.ones(len(q), np.float32)
    for w in world.wave.astype(np.float32):
        mottle += 0.03 * np.sin(q[:, 0] * w[0] + q[:, 1] * w[1] + q[:, 2] * w[2] + w[3])
    alb[rest] *= mottle[:, None]
    return alb


def _albedo_textured(world: World, gid: np.ndarray, p_w: np.ndarray, footprint_m: np.ndarray, alb: np.ndarray) -> np.ndarray:
    """``_albedo`` of a world with ``textures`` (in-situ): the textured geometries sampled, faint
    mottling on the rest."""
    plain = np.ones(len(gid), bool)
    for g, tex in world.textures.items():
        m = gid == g
        if m.any():
            q = p_w[m] - tex.origin_w.astype(np.float32)
            alb[m] = _sample_mips(tex.mips, tex.size_m, q @ tex.u_w.astype(np.float32), q @ tex.v_w.astype(np.float32),
                                  footprint_m[m])
            plain &= ~m
    q = p_w[plain]
    mottle = np.ones(len(q), np.float32)
    for w in world.wave.astype(np.float32):
        mottle += 0.03 * np.sin(q[:, 0] * w[0] + q[:, 1] * w[1] + q[:, 2] * w[2] + w[3])
    alb[plain] *= mottle[:, None]
    return alb


def shade_color(world: World, camera: PinholeCamera, T_wk: np.ndarray, rng, cfg: SynthConfig) -> np.ndarray:
    """(H, W, 3) uint8 BGR image seen by the colour camera at ``T_wk``: Lambertian + ambient under a
    fixed ceiling light (with cast shadows), per-part/body colours, a textured table, sensor noise."""
    rays = camera_rays(camera, T_wk).reshape(-1, 6)
    hit = cast(world.raycaster, rays)
    ok = np.isfinite(hit["t"])
    r = rays[ok]
    p_w = r[:, :3] + hit["t"][ok][:, None] * r[:, 3:]
    n = hit["normal_w"][ok]
    back = n[:, 0] * r[:, 3] + n[:, 1] * r[:, 4] + n[:, 2] * r[:, 5] > 0
    n[back] *= -1  # face the camera
    light = np.asarray(cfg.light_dir_w, np.float64)
    light = (light / np.linalg.norm(light)).astype(np.float32)
    lam = np.clip(n[:, 0] * light[0] + n[:, 1] * light[1] + n[:, 2] * light[2], 0, None)
    if cfg.shadows:  # only surfaces facing the light can be in shadow
        f = lam > 0
        sr = np.concatenate([p_w[f] + 0.002 * n[f], np.broadcast_to(light, (int(f.sum()), 3))], 1)
        lam[f] *= ~np.isfinite(cast(world.raycaster, sr)["t"])
    d_len = np.sqrt(r[:, 3] ** 2 + r[:, 4] ** 2 + r[:, 5] ** 2)
    cos = np.abs(n[:, 0] * r[:, 3] + n[:, 1] * r[:, 4] + n[:, 2] * r[:, 5]) / d_len
    footprint = hit["t"][ok] / camera.fx_px / np.sqrt(np.maximum(cos, 0.05))  # pixel size on the surface
    lit = _albedo(world, hit["geometry_id"][ok], hit["triangle_id"][ok], p_w, footprint) * (cfg.ambient + cfg.diffuse * lam)[:, None]
    H, W = camera.height_px, camera.width_px
    img = np.empty((H * W, 3), np.float32)
    img[:] = np.float32([0.75, 0.78, 0.82]) * np.repeat(np.linspace(0.9, 0.6, H, dtype=np.float32), W)[:, None]  # a far, dim wall
    img[ok] = lit
    gain = np.float32(255 * max(0.5, 1 + cfg.exposure_jitter * rng.standard_normal()))
    img = np.ascontiguousarray(img.reshape(H, W, 3)[..., ::-1]) * gain  # RGB -> BGR
    blur = cfg.color_blur_px * cfg.resolution_scale
    if blur > 0.2:
        import cv2

        img = cv2.GaussianBlur(img, (0, 0), blur)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.color_noise_sigma)
    return np.clip(img, 0, 255).astype(np.uint8)


# ---- one view and the trajectory --------------------------------------------------------------

def render_view(world: World, T_wc: np.ndarray, rng, cfg: SynthConfig) -> dict:
    """Render one frame at depth-camera pose ``T_wc``. Returns depth_raw (H, W) uint16,
    depth_m (H, W) float32 (noisy, before quantisation), depth_clean_m (H, W) float32,
    color_bgr (Hk, Wk, 3) uint8, part_ids (H, W) uint16 (noise-free truth)."""
    cam = cfg.depth_cam
    depth, gid, tid, normal = render_depth(world.raycaster, cam, T_wc)
    cos = incidence_cos(cam, T_wc, normal)
    width = max(1, int(round(cfg.edge_width_px * cfg.resolution_scale)))
    noisy = l515_noise(depth, cos, depth_edges(depth, cfg.edge_jump_m, width), rng, cfg,
                       albedo=hit_albedo(world, gid, tid))
    T_wk = T_wc @ inv_T(np.asarray(cfg.T_kc))
    color = shade_color(world, cfg.color_cam, T_wk, rng, cfg)
    return {"depth_raw": to_raw(noisy, cfg.depth_scale_m), "depth_m": noisy, "depth_clean_m": depth,
            "color_bgr": color, "part_ids": part_id_image(world, gid, tid)}


def _smooth_noise(rng, n: int, dims: int, sigma_frames: float = 4.0) -> np.ndarray:
    """(n, dims) zero-mean unit-std noise, smooth over frames (circular Gaussian filter)."""
    x = rng.standard_normal((n, dims))
    if n < 3:
        return x
    k = np.arange(n)
    k = np.minimum(k, n - k)
    w = np.exp(-0.5 * (k / sigma_frames) ** 2)
    y = np.real(np.fft.ifft(np.fft.fft(x, axis=0) * np.fft.fft(w)[:, None], axis=0))
    return (y - y.mean(0)) / (y.std(0) + 1e-12)


def _hand_held(eye: np.ndarray, target: np.ndarray, rng, cfg: SynthConfig) -> np.ndarray:
    """(n, 4, 4) T_wc from (n, 3) eye positions aimed at ``target``, with smooth hand-held jitter
    of the position, the aim point and the orientation."""
    n_frames = len(eye)
    eye = eye + cfg.jitter_pos_m * _smooth_noise(rng, n_frames, 3)
    aim = target + cfg.jitter_target_m * _smooth_noise(rng, n_frames, 3)
    wob = np.radians(cfg.jitter_rot_deg) * _smooth_noise(rng, n_frames, 3)
    out = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        T = look_at_T_wc(eye[i], aim[i])
        ang = np.linalg.norm(wob[i])
        out[i] = T @ make_T(rot_axis_angle(wob[i], ang)) if ang > 0 else T
    return out


def scan_trajectory(n_frames: int, rng, cfg: SynthConfig, target_w=(0.0, 0.0, 0.15),
                    object_radius_m: float = 0.2, front_w=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 4, 4) T_wc: ``cfg.orbits`` (normally one) 360-degree orbits around ``target_w`` (world),
    elevation and radius varying sinusoidally (their cycles counted per orbit), smooth hand-held
    jitter, always aimed at the target. The radius is at least ``fit_radius_factor`` times
    ``object_radius_m`` so the object fits the view. In-situ: ``sweep_trajectory`` (``front_w``:
    the wall's normal, the object's front)."""
    if cfg.setting == IN_SITU:
        return sweep_trajectory(n_frames, rng, cfg, target_w, object_radius_m, front_w)
    s = np.arange(n_frames) / max(n_frames, 1) * cfg.orbits  # in orbits; x 1.0 leaves one orbit's bits alone
    az = rng.uniform(0, 2 * np.pi) + (1 if rng.uniform() < 0.5 else -1) * 2 * np.pi * s
    e0, e1 = np.radians(cfg.elevation_range_deg)
    elev = (e0 + e1) / 2 + (e1 - e0) / 2 * np.sin(2 * np.pi * cfg.elevation_cycles * s + rng.uniform(0, 2 * np.pi))
    r_lo = max(cfg.radius_range_m[0], cfg.fit_radius_factor * object_radius_m)
    r_hi = max(cfg.radius_range_m[1], r_lo + 0.05)
    r = (r_lo + r_hi) / 2 + (r_hi - r_lo) / 2 * np.sin(2 * np.pi * cfg.radius_cycles * s + rng.uniform(0, 2 * np.pi))
    target = np.asarray(target_w, float)
    eye = target + np.c_[r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev)]
    return _hand_held(eye, target, rng, cfg)


def sweep_trajectory(n_frames: int, rng, cfg: SynthConfig, target_w, object_radius_m: float,
                     front_w=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 4, 4) T_wc in-situ: ``cfg.orbits`` sweeps (normally one) along an arc in front of the
    wall, the azimuth going from one end to the other (+-``sweep_deg`` about the horizontal
    ``front_w``, slowing at the ends; a second sweep comes back), the radius
    (``sweep_radius_range_m``, at least ``fit_radius_factor`` x ``object_radius_m``; radius_cycles
    per sweep) and the elevation above the target (``sweep_elevation_range_deg``,
    sweep_elevation_cycles per sweep) varying sinusoidally, hand-held jitter as ``scan_trajectory``,
    always aimed at ``target_w``."""
    s = np.arange(n_frames) / max(n_frames - 1, 1) * cfg.orbits  # in sweeps: the first and last frames at the ends
    side = 1 if rng.uniform() < 0.5 else -1
    az = -side * np.radians(cfg.sweep_deg) * np.cos(np.pi * s)
    e0, e1 = np.radians(cfg.sweep_elevation_range_deg)
    elev = (e0 + e1) / 2 + (e1 - e0) / 2 * np.sin(2 * np.pi * cfg.sweep_elevation_cycles * s + rng.uniform(0, 2 * np.pi))
    r_lo = max(cfg.sweep_radius_range_m[0], cfg.fit_radius_factor * object_radius_m)
    r_hi = max(cfg.sweep_radius_range_m[1], r_lo + 0.05)
    r = (r_lo + r_hi) / 2 + (r_hi - r_lo) / 2 * np.sin(2 * np.pi * cfg.radius_cycles * s + rng.uniform(0, 2 * np.pi))
    n = np.array([front_w[0], front_w[1], 0.0], float)
    n /= np.linalg.norm(n)
    t = np.cross([0.0, 0.0, 1.0], n)
    horiz = np.cos(az)[:, None] * n + np.sin(az)[:, None] * t
    target = np.asarray(target_w, float)
    eye = target + (r * np.cos(elev))[:, None] * horiz + (r * np.sin(elev))[:, None] * np.array([0.0, 0.0, 1.0])
    return _hand_held(eye, target, rng, cfg)
