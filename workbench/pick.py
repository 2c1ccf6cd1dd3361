"""`gt pick SESSION --web`: point picks in the browser, reference mesh <-> fused scan (the object case).

One 3-D view holds both meshes: the scan (recon/mesh.ply, the world frame w) turned so the cameras'
up is the page's +z, and the reference mesh (its own frame o, z up) standing beside it, shifted along
the page's +x. A click is ray-cast against both; the nearer hit decides which mesh it is on, and is
mapped back to that mesh's own frame. The page asks for a scan point, then the same point on the
reference; every completed pair is saved at once to the picks JSON (docs/gt.md, "point picks"), which
is read back at the start (resume). From 3 pairs on, the registration `gt object --picks` runs
(gt_tools.register.register_from_picks: Kabsch on the pairs, then point-to-plane ICP of the object's
scan points) is shown live: the reference overlaid on the scan at the estimated T_wo and each pair's
residual. The page writes only the picks file; `gt object --picks` writes gt/object.json.

Frames: the page frame p; ``T_pw`` places the scan, ``T_po`` the reference (both rigid).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import ToolkitError
from core.se3 import inv_T, kabsch, make_T, quat_wxyz_from_R, transform_points

MARK_RGB = (255, 0, 255)  # the pick markers: magenta, a colour neither mesh shows
PENDING_RGB = (255, 230, 0)  # a scan point still waiting for its reference point
OVERLAY_RGB = (0, 170, 255)  # the reference at the estimated T_wo
GREY_RGB = (185, 185, 185)
MAX_DISPLAY_FACES = 200_000  # the page draws a decimated copy above this (picking uses the full mesh)
MARGIN = 0.15  # gap between scan and reference, as a fraction of the scan's extent along x


# ---- pure geometry ------------------------------------------------------------------------------

def scan_to_page(up_w, forward_w=None) -> np.ndarray:
    """``T_pw``: the rotation that makes ``up_w`` the page's +z and (the horizontal part of)
    ``forward_w`` its +y, so a view from -y looks the way ``forward_w`` does."""
    up = np.asarray(up_w, np.float64)
    up = up / np.linalg.norm(up)
    f = np.array([0.0, 1.0, 0.0]) if forward_w is None else np.asarray(forward_w, np.float64)
    f = f - (f @ up) * up
    if np.linalg.norm(f) < 1e-6:  # looking along up: any horizontal direction will do
        f = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    f = f / np.linalg.norm(f)
    right = np.cross(f, up)
    return make_T(np.stack([right, f, up]))  # rows: the page's axes in the world


def beside(scan_lo_p, scan_hi_p, ref_lo_o, ref_hi_o, margin: float = MARGIN) -> np.ndarray:
    """``T_po``: the reference (z up, unrotated) shifted to stand right (+x) of the scan's page-frame
    box [lo, hi], a gap of ``margin`` times the scan's x extent between them, centred in y, its
    lowest point level with the scan's lowest."""
    slo, shi, rlo, rhi = (np.asarray(v, np.float64) for v in (scan_lo_p, scan_hi_p, ref_lo_o, ref_hi_o))
    gap = margin * max(shi[0] - slo[0], 1e-3)
    t = np.array([shi[0] + gap - rlo[0], (slo[1] + shi[1]) / 2 - (rlo[1] + rhi[1]) / 2, slo[2] - rlo[2]])
    return make_T(t=t)


def to_mesh_frame(pts_p, T_pm) -> np.ndarray:
    """Page-frame points (N, 3) -> the mesh's own frame (undoing its placement ``T_pm``)."""
    return transform_points(inv_T(T_pm), np.asarray(pts_p, np.float64).reshape(-1, 3))


def to_page(pts_m, T_pm) -> np.ndarray:
    """Mesh-frame points (N, 3) -> the page frame."""
    return transform_points(T_pm, np.asarray(pts_m, np.float64).reshape(-1, 3))


def ray_to_mesh_frame(origin_p, direction_p, T_pm) -> tuple[np.ndarray, np.ndarray]:
    """A page-frame ray in the mesh's own frame (origin, unit direction)."""
    T_mp = inv_T(T_pm)
    d = T_mp[:3, :3] @ np.asarray(direction_p, np.float64)
    return T_mp[:3, :3] @ np.asarray(origin_p, np.float64) + T_mp[:3, 3], d / np.linalg.norm(d)


def first_hit(origin_p, direction_p, targets: dict):
    """The nearest surface a page-frame ray meets: ``targets`` {name: (Surface in the mesh's own
    frame, T_pm)} -> (name, point in the mesh's frame, point in the page frame), or None."""
    best = None
    for name, (surface, T_pm) in targets.items():
        o, d = ray_to_mesh_frame(origin_p, direction_p, T_pm)
        hit = surface.hit(o, d)
        if hit is None:
            continue
        t = float(np.linalg.norm(hit[0] - o))  # rigid maps keep distances along the ray
        if best is None or t < best[0]:
            best = (t, name, hit[0])
    if best is None:
        return None
    _, name, p_m = best
    return name, p_m, to_page(p_m, targets[name][1])[0]


def picks_doc(pairs) -> dict:
    """The picks document (docs/gt.md) of complete pairs [(scene point in w, reference point in o)]."""
    return {"pairs": [{"reference": [float(v) for v in r], "scene": {"world": [float(v) for v in s]}}
                      for s, r in pairs]}


def load_pairs(path) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (scene w, reference o) pairs of an existing picks file; [] if there is none. Unlike
    gt_tools.picks.load_picks it takes files of fewer than 3 pairs (a page closed early)."""
    from core.io import read_json
    from gt_tools.picks import _vec3

    path = Path(path)
    if not path.is_file():
        return []
    d = read_json(path, "picks file")
    if not isinstance(d, dict) or not isinstance(d.get("pairs"), list):
        raise ToolkitError(f'{path}: a picks file holds {{"pairs": [...]}} (see docs/gt.md); give another --out')
    out = []
    for i, p in enumerate(d["pairs"]):
        s = p.get("scene") if isinstance(p, dict) else None
        if not isinstance(s, dict) or "world" not in s or "reference" not in p:
            raise ToolkitError(f'{path}: pairs[{i}] is not a "reference" / "scene": {{"world": ...}} pair; the '
                               'page edits world picks only: give another --out')
        out.append((_vec3(path, f"pairs[{i}].scene.world", s["world"]), _vec3(path, f"pairs[{i}].reference", p["reference"])))
    return out


def scan_points(mesh, voxel_m: float, n_samples: int = 100_000, seed: int = 0) -> np.ndarray:
    """The scan as points (N, 3) at ``voxel_m`` spacing, as `gt object` accumulates the depth: its
    vertices (a fused scan is dense) and area-uniform samples (so large triangles count too)."""
    import trimesh

    from gt_tools import localize

    samples, _ = trimesh.sample.sample_surface(mesh, n_samples, seed=seed)
    return localize.voxel_down(np.concatenate([np.asarray(mesh.vertices, np.float64), samples]), voxel_m)


@dataclass
class PickResult:
    """The registration from the picks, or why there is none (``error``: one line)."""
    n_pairs: int
    T_wo: np.ndarray | None = None
    method: str = ""
    pick_residuals_mm: list = field(default_factory=list)  # each pair after the Kabsch fit of the picks
    residuals_mm: list = field(default_factory=list)  # each pair at the final (ICP) T_wo
    fitness: float = float("nan")
    inlier_rmse_mm: float = float("nan")
    reasons: list = field(default_factory=list)
    observation: str = ""
    error: str | None = None


def solve_picks(pairs, obs_w, ref, dist, cfg, scan_pts_w=None, observation: str = "") -> PickResult:
    """What `gt object --picks` computes from these (scene w, reference o) pairs, with ``obs_w`` (the
    object's scan points) as the observation; without them (None), the scan points ``scan_pts_w``
    within the second ICP stage's distance of the picks' pose stand in. A degenerate set of picks
    (too few, collinear) gives a result with ``error`` set instead of raising."""
    from gt_tools import register

    res = PickResult(len(pairs), observation=observation)
    if len(pairs) < 3:
        res.error = f"{len(pairs)} pair(s): pick at least 3 (4-6 well spread) for an alignment"
        return res
    scene_w = np.array([s for s, _ in pairs], np.float64)
    ref_o = np.array([r for _, r in pairs], np.float64)
    try:
        if obs_w is None and scan_pts_w is not None:
            T0 = register.picks_pose(ref_o, scene_w, cfg.pick_min_spread_m)
            near = dist(transform_points(inv_T(T0), scan_pts_w)) <= cfg.icp_max_dist_m[min(1, len(cfg.icp_max_dist_m) - 1)]
            obs_w = scan_pts_w[near]
        r = register.register_from_picks(ref_o, scene_w, obs_w, ref, dist, cfg, False)
    except ToolkitError as e:
        res.error = str(e)
        return res
    res.T_wo, res.method, res.reasons = r.T_wo, r.method, list(r.reasons)
    res.pick_residuals_mm = [1000 * v for v in r.details["pick_residuals_m"]]
    res.residuals_mm = (1000 * np.linalg.norm(transform_points(r.T_wo, ref_o) - scene_w, axis=1)).tolist()
    res.fitness, res.inlier_rmse_mm = r.quality.fitness, 1000 * r.quality.inlier_rmse_m
    return res


def result_markdown(res: PickResult | None) -> str:
    if res is None or res.n_pairs == 0:
        return ""
    if res.error:
        return f"**No alignment yet:** {res.error}"
    lines = [f"### Alignment ({res.method}, {res.n_pairs} pairs)", "",
             f"fitness {res.fitness:.3f}, inlier RMSE {res.inlier_rmse_mm:.2f} mm" if np.isfinite(res.fitness)
             else "no scan points to refine on: the picks alone", ""]
    if res.observation:
        lines += [res.observation, ""]
    lines += ["| pair | picks fit mm | after ICP mm |", "|---|---|---|"]
    lines += [f"| {k + 1} | {a:.1f} | {b:.1f} |" for k, (a, b) in enumerate(zip(res.pick_residuals_mm, res.residuals_mm))]
    for r in res.reasons:
        lines += ["", f"**warning:** {r}"]
    return "\n".join(lines)


# ---- the page -----------------------------------------------------------------------------------

def _display_mesh(mesh, max_faces: int = MAX_DISPLAY_FACES):
    """The mesh the page draws: a decimated copy above ``max_faces`` faces, vertex colours kept."""
    import trimesh

    if len(mesh.faces) <= max_faces:
        return mesh
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    colours = _vertex_colours(mesh)
    if colours is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(colours[:, :3] / 255.0)
    m = m.simplify_quadric_decimation(int(max_faces))
    vc = (np.asarray(m.vertex_colors) * 255).astype(np.uint8) if m.has_vertex_colors() else None
    return trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), vertex_colors=vc, process=False)


def _vertex_colours(mesh):
    vis = getattr(mesh, "visual", None)
    if vis is not None and getattr(vis, "kind", None) == "vertex":
        return np.asarray(vis.vertex_colors)
    return None


def _pose_kwargs(T) -> dict:
    return {"wxyz": tuple(float(v) for v in quat_wxyz_from_R(T[:3, :3])), "position": tuple(float(v) for v in T[:3, 3])}


class PickPage:
    """The picking page's state: the two meshes and their placements, the pairs picked so far
    (scene point in w, reference point in o), a scan point waiting for its partner, the result."""

    def __init__(self, server, session_dir, reference=None, out=None, cfg=None, localise_async: bool = True,
                 max_display_faces: int = MAX_DISPLAY_FACES):
        from core import formats
        from gt_tools import register
        from gt_tools.config import ObjectConfig

        from .server import Surface

        self.server = server
        self.session = formats.Session.load(session_dir, check_files=False)
        self.reference_path = Path(reference) if reference is not None else self.session.root / "reference" / "object.ply"
        if reference is None and not self.reference_path.is_file():
            raise ToolkitError(f"{self.reference_path}: no reference mesh there; give --reference MESH")
        self.out = Path(out) if out is not None else self.session.gt_dir / "picks.json"
        self.cfg = cfg or ObjectConfig()
        scan_path = self.session.recon_dir / "mesh.ply"
        if not scan_path.is_file():
            raise ToolkitError(f"{scan_path}: no fused scan yet; run `python cli.py recon {self.session.root}` first")
        self.scan = formats.load_mesh(scan_path, "reconstructed mesh")
        self.ref_mesh = formats.load_mesh(self.reference_path, "reference mesh")
        self.pairs = load_pairs(self.out)  # resume
        self.pending: np.ndarray | None = None  # a scan point (w) waiting for its reference point
        self.message = ""
        self.result: PickResult | None = None
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)  # notified when a result is in
        self._version = self._solved = 0  # of the pairs, and of the pairs the result is of
        self._working = False

        try:
            traj = formats.load_trajectory(self.session)
            T_all = np.stack([T for T in traj.values() if T is not None])
        except (ToolkitError, ValueError):  # no trajectory: the world's z is up
            T_all = None
        if T_all is not None:
            up, fwd = -T_all[:, :3, 1].mean(0), T_all[0, :3, 2]  # a camera's -y is its image's up
        else:
            up, fwd = np.array([0.0, 0.0, 1.0]), None
        self.T_pw = scan_to_page(up, fwd)
        scan_p = to_page(self.scan.vertices, self.T_pw)
        rv = np.asarray(self.ref_mesh.vertices, np.float64)
        self.T_po = beside(scan_p.min(0), scan_p.max(0), rv.min(0), rv.max(0))
        self.surfaces = {"scan": (Surface(np.asarray(self.scan.vertices), np.asarray(self.scan.faces)), self.T_pw),
                         "reference": (Surface(rv, np.asarray(self.ref_mesh.faces)), self.T_po)}
        ref_pts_p = to_page(rv, self.T_po)
        self.bounds_p = (np.minimum(scan_p.min(0), ref_pts_p.min(0)), np.maximum(scan_p.max(0), ref_pts_p.max(0)))
        self.marker_radius = max(0.002, 0.012 * float(np.linalg.norm(np.ptp(rv, 0))))

        # the registration's inputs; the object's scan points are found as gt object does, meanwhile
        self.ref_pts = register.sample_mesh(self.ref_mesh, self.cfg.reference_points, self.cfg.seed)
        self.dist = register.SurfaceDistance(self.ref_mesh)
        self.scan_pts_w = scan_points(self.scan, self.cfg.accum_voxel_m)
        self.obs_w, self.observation = None, "finding the object in the scan ..."
        self._obs_ready = threading.Event()
        self._T_all = T_all
        self.max_display_faces = max_display_faces
        self._build()
        with self._lock:
            if self.pairs:  # resumed: the alignment of the saved pairs follows
                self._solve()
            self._redraw()
        if localise_async:
            threading.Thread(target=self._localise, daemon=True, name="pick-localise").start()
        else:
            self._localise()

    # -- the object's scan points (the observation ICP fits) --
    def _localise(self) -> None:
        from gt_tools import localize

        try:
            if self._T_all is None:
                raise ToolkitError("no trajectory: no camera up direction to find the table with")
            loc = localize.localise(self.scan_pts_w, -self._T_all[:, :3, 1].mean(0), self._T_all[:, :3, 3], self.cfg)
            self.obs_w = loc.object_pts_w
            self.observation = f"ICP on the object's {len(self.obs_w)} scan points (above the table, as `gt object`)"
        except Exception as e:  # noqa: BLE001 -- whatever it was, the page goes on without it
            self.obs_w = None
            why = str(e) if isinstance(e, ToolkitError) else f"{type(e).__name__}: {e}"
            self.observation = (f"the object was not found in the scan ({why}); ICP on the scan points near "
                                "the picks' pose instead")
        finally:
            self._obs_ready.set()

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Whether the object's scan points are found (within ``timeout`` s)."""
        return self._obs_ready.wait(timeout)

    def wait_result(self, timeout: float | None = None) -> bool:
        """Whether the result is that of the current pairs (within ``timeout`` s)."""
        with self._changed:
            return self._changed.wait_for(lambda: self._solved == self._version, timeout)

    # -- scene and controls --
    def _build(self) -> None:
        gui, scene = self.server.gui, self.server.scene
        scene.configure_default_lights(True, cast_shadow=False)  # nothing casts one: spare the shadow pass
        gui.add_markdown(f"**Picks** `{self.session.root.name}`: the scan (left) and the reference mesh "
                         f"`{self.reference_path.name}` (right). Click a point on the scan, then the same point "
                         "on the reference; 4-6 well-spread pairs. Every pair is saved at once.")
        self.prompt = gui.add_markdown("")
        self.undo_button = gui.add_button("Undo")
        self.undo_button.on_click(lambda _: self.undo())
        self.save_button = gui.add_button("Save")
        self.save_button.on_click(lambda _: self.save())
        self.status = gui.add_markdown("")
        self.result_md = gui.add_markdown("")
        for name, mesh, T in (("/scan", self.scan, self.T_pw), ("/reference", self.ref_mesh, self.T_po)):
            shown = _display_mesh(mesh, self.max_display_faces)
            if _vertex_colours(shown) is not None:
                scene.add_mesh_trimesh(name, shown, cast_shadow=False, receive_shadow=False, **_pose_kwargs(T))
            else:
                scene.add_mesh_simple(name, np.asarray(shown.vertices, np.float32), np.asarray(shown.faces, np.uint32),
                                      color=GREY_RGB, cast_shadow=False, receive_shadow=False, **_pose_kwargs(T))
        self.overlay = scene.add_mesh_simple("/result", np.asarray(self.ref_mesh.vertices, np.float32),
                                             np.asarray(self.ref_mesh.faces, np.uint32), color=OVERLAY_RGB,
                                             opacity=0.5, visible=False)
        self._markers: dict = {}  # name -> (sphere, label, (position, colour))

        @scene.on_click()
        def _(event) -> None:
            self.click(event.ray_origin, event.ray_direction)

    def _redraw(self) -> None:
        """Markers, prompt, status and result as the state says."""
        with self._lock:
            want = {}
            for k, (sw, ro) in enumerate(self.pairs):
                want[f"/picks/scan_{k + 1}"] = (str(k + 1), to_page(sw, self.T_pw)[0], MARK_RGB)
                want[f"/picks/ref_{k + 1}"] = (str(k + 1), to_page(ro, self.T_po)[0], MARK_RGB)
            if self.pending is not None:
                k = len(self.pairs) + 1
                want[f"/picks/scan_{k}"] = (str(k), to_page(self.pending, self.T_pw)[0], PENDING_RGB)
            self._update_markers(want)
            k = len(self.pairs) + 1
            side = "**reference** (right): the same point as on the scan" if self.pending is not None else "**scan** (left)"
            self.prompt.content = f"**Next:** point {k} on the {side}." + (f"\n\n{self.message}" if self.message else "")
            self.status.content = (f"{len(self.pairs)} pair(s) in `{self.out}`" +
                                   (f"; then `python cli.py gt object {self.session.root} --reference "
                                    f"{self.reference_path} --picks {self.out}`" if len(self.pairs) >= 3 else ""))
            busy = self._solved != self._version
            self.result_md.content = ((("_finding the object in the scan, then aligning ..._" if not self._obs_ready.is_set()
                                        else "_aligning ..._") + "\n\n") if busy else "") + result_markdown(self.result)
            res = self.result
            if res is not None and res.T_wo is not None:
                T = self.T_pw @ res.T_wo
                self.overlay.wxyz, self.overlay.position = quat_wxyz_from_R(T[:3, :3]), T[:3, 3]
                self.overlay.visible = True
            else:
                self.overlay.visible = False

    def _update_markers(self, want: dict) -> None:
        """Make the markers {name: (text, page point, colour)}: new ones added, moved or recoloured
        ones changed in place, gone ones removed (removing and re-adding a name at once can leave
        the browser without it)."""
        scene = self.server.scene
        for name in [n for n in self._markers if n not in want]:
            for h in self._markers.pop(name)[:2]:
                h.remove()
        for name, (text, p, colour) in want.items():
            p = np.asarray(p, np.float64)
            lift = np.array([0.0, 0.0, 1.6 * self.marker_radius])
            if name not in self._markers:
                sphere = scene.add_icosphere(name, radius=self.marker_radius, color=colour, position=tuple(p))
                label = scene.add_label(name + "_label", text, position=tuple(p + lift), anchor="bottom-center")
                self._markers[name] = (sphere, label, (tuple(p), colour))
                continue
            sphere, label, key = self._markers[name]
            if key != (tuple(p), colour):
                sphere.position, sphere.color, label.position = tuple(p), colour, tuple(p + lift)
                self._markers[name] = (sphere, label, (tuple(p), colour))

    # -- actions (the browser's callbacks call these; tests may too) --
    def click(self, origin_p, direction_p) -> str:
        """A click's page-frame ray: the next point of the pair, if it lands on the right mesh."""
        hit = first_hit(origin_p, direction_p, self.surfaces)
        with self._lock:
            want = "reference" if self.pending is not None else "scan"
            if hit is None:
                self.message = f"that click hit neither mesh: click on the {want}"
            elif hit[0] != want:
                self.message = f"that point is on the {hit[0]}; point {len(self.pairs) + 1} goes on the {want} now"
            elif want == "scan":
                self.pending, self.message = hit[1], ""
            else:
                pairs = self.pairs + [(self.pending, hit[1])]
                self.message = self._save(pairs)  # saved first, then shown
                self.pairs, self.pending = pairs, None
                self._solve()
            self._redraw()
            return self.message

    def undo(self) -> None:
        """Remove the last point: the waiting scan point, or the last pair's reference point (its scan
        point waits again)."""
        with self._lock:
            self.message = ""
            if self.pending is not None:
                self.pending = None
            elif self.pairs:
                pairs = self.pairs[:-1]
                self.message = self._save(pairs)
                self.pairs, self.pending = pairs, self.pairs[-1][0]
                self._solve()
            self._redraw()

    def save(self) -> None:
        with self._lock:
            self.message = self._save(self.pairs) or f"saved {len(self.pairs)} pair(s) to `{self.out}`"
            self._redraw()

    def _save(self, pairs) -> str:
        """Write ``pairs`` to the picks file: "" or, if that failed, one line saying why (the pairs
        stay on the page; Save tries again)."""
        from core.io import write_json_atomic

        try:
            write_json_atomic(self.out, picks_doc(pairs))
        except OSError as e:
            return f"**not saved:** {self.out}: {e.strerror or e}"
        return ""

    def _solve(self) -> None:
        """The pairs changed (call with the lock held): the result follows in the worker thread, the
        page meanwhile says so; a change while it works makes it start again on the latest pairs."""
        self._version += 1
        if len(self.pairs) < 3:
            self.result = PickResult(len(self.pairs), error=f"{len(self.pairs)} pair(s): the alignment shows from "
                                                            "3 pairs on") if self.pairs else None
            self._solved = self._version
            self._changed.notify_all()
            return
        if not self._working:
            self._working = True
            threading.Thread(target=self._work, daemon=True, name="pick-align").start()

    def _work(self) -> None:
        while True:
            with self._lock:
                if self._solved == self._version:
                    self._working = False
                    return
                version, pairs = self._version, list(self.pairs)
            self._obs_ready.wait()
            try:
                res = solve_picks(pairs, self.obs_w, self.ref_pts, self.dist, self.cfg, self.scan_pts_w, self.observation)
            except Exception as e:  # noqa: BLE001 -- a failure is shown, the worker stays alive
                res = PickResult(len(pairs), error=f"the alignment failed: {type(e).__name__}: {e}")
            with self._changed:
                if version == self._version:  # else the pairs changed meanwhile: again
                    self.result, self._solved = res, version
                    self._redraw()
                    self._changed.notify_all()


def open_pick(server, session_dir, reference=None, out=None, cfg=None, localise_async: bool = True,
              max_display_faces: int = MAX_DISPLAY_FACES) -> PickPage:
    """Build the picking page on a started server; the view frames both meshes from the front,
    slightly above (the page's +z is the cameras' up). ``localise_async``: find the object's scan
    points (for ICP) in a thread while the page is in use; ``max_display_faces``: meshes above this
    are drawn decimated (clicks are still cast on the full mesh)."""
    from .server import default_view, set_view

    page = PickPage(server, session_dir, reference, out, cfg, localise_async, max_display_faces)
    position, target = default_view(np.stack(page.bounds_p))
    set_view(server, position, target, (0.0, 0.0, 1.0))
    return page
