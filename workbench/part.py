"""`gt part SESSION --web`: extract a part from the reference mesh in the browser.

Click points on the part's surface (>= 3: they fix its plane), or drag a rectangle with Shift held
once the plane is known (its corners, cast onto the plane, become the region); set the margin, the
depth band and the normal tolerance; the faces kept and the part's box are shown as they change.
A hinged class (door, lid) also needs its hinge: "Pick hinge", then click two points on the hinge
line. "Save part" writes the extract file (gt/extract/NAME.json, the file `gt part --extract` reads) and
defines the part from it (gt/parts/NAME.json), as `gt part --extract` does.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core import formats
from core.errors import ToolkitError
from core.gapart import CLASS_NAMES
from core.io import write_json_atomic

KEPT_RGB = (255, 120, 0)
PICK_RGB = (230, 0, 120)
BOX_RGB = (0, 150, 255)
HINGE_RGB = (0, 200, 60)


def extract_doc(points_o: np.ndarray, margin_m: float, depth_band_m: float, normal_tol_deg: float,
                name: str, cls: str, hinge_o: list | None = None) -> dict:
    """The extract file (docs/gt.md): the region's points (N, 3) in the object frame, its
    tolerances, and the hinge line's two points as a hint where one was picked."""
    doc = {"points": np.asarray(points_o, float).tolist(), "margin_m": float(margin_m),
           "depth_band_m": float(depth_band_m), "normal_tol_deg": float(normal_tol_deg), "name": name, "class": cls}
    if hinge_o:
        doc["hints"] = {"hinge": np.asarray(hinge_o, float).tolist()}
    return doc


def plane_of(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), unit normal (3,)) of the least-squares plane through (N >= 3, 3) points."""
    c = points.mean(0)
    return c, np.linalg.svd(points - c)[2][2]


def ray_plane(origin, direction, centre, normal) -> np.ndarray | None:
    """Where a ray meets a plane (None if parallel or behind the ray's origin)."""
    den = float(np.dot(direction, normal))
    if abs(den) < 1e-9:
        return None
    t = float(np.dot(np.asarray(centre) - origin, normal)) / den
    return None if t <= 0 else np.asarray(origin) + t * np.asarray(direction)


def box_edges(T_op: np.ndarray, size_m) -> np.ndarray:
    """(12, 2, 3) segments of the part's box in the object frame."""
    from eval.draw import BOX_EDGES, box_corners_p
    from core.se3 import transform_points

    c = transform_points(T_op, box_corners_p(size_m))
    return np.array([[c[a], c[b]] for a, b in BOX_EDGES])


class PartPage:
    """The extraction page's state: the reference mesh, the region's points, the tolerances."""

    def __init__(self, server, session_dir, name: str | None = None, cls: str | None = None):
        from gt_tools.config import PartConfig

        from .server import Surface

        from core.gapart import get_class

        cls = get_class(cls).name if cls else None  # a wrong preset is one line, before the page opens
        self.server = server
        self.session = formats.Session.load(session_dir, check_files=False)
        obj = formats.load_object(self.session)  # the part is cut from the object's reference mesh
        self.mesh = formats.load_mesh(formats.resolve(obj["reference_mesh"], self.session.root), "reference mesh")
        self.surface = Surface(np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces))
        self.points: list[np.ndarray] = []
        self.hinge: list[np.ndarray] = []  # two points on the hinge line (hinged classes)
        self.picking_hinge = False
        self.cfg = PartConfig()
        self.kept = np.zeros(0, int)
        self.box = None
        self.saved: dict | None = None
        self._build(name, cls)
        self.update()

    def _build(self, name, cls) -> None:
        gui, scene = self.server.gui, self.server.scene
        gui.add_markdown("**Extract a part.** Click >= 3 points on its surface, or, once its plane is set, "
                         "drag a rectangle with **Shift** held. Orange: the faces kept; blue: the part's box.")
        self.name = gui.add_text("name", initial_value=name or "part_0")
        self.cls = gui.add_dropdown("class", options=list(CLASS_NAMES), initial_value=cls or CLASS_NAMES[0])
        self.margin = gui.add_slider("margin mm", min=0.0, max=50.0, step=0.5,
                                     initial_value=1000 * self.cfg.extract_margin_m)
        self.band = gui.add_slider("depth band mm", min=0.5, max=50.0, step=0.5,
                                   initial_value=1000 * self.cfg.extract_depth_band_m)
        self.tol = gui.add_slider("normal tol deg", min=1.0, max=90.0, step=1.0,
                                  initial_value=self.cfg.extract_normal_tol_deg)
        for h in (self.margin, self.band, self.tol, self.cls):
            h.on_update(lambda _: self.update())
        gui.add_button("Pick hinge").on_click(lambda _: self.start_hinge())
        gui.add_button("Undo").on_click(lambda _: self.undo())
        gui.add_button("Clear").on_click(lambda _: self.clear())
        gui.add_button("Save part").on_click(lambda _: self.save())
        self.status = gui.add_markdown("")
        scene.add_mesh_simple("/reference", np.asarray(self.mesh.vertices, np.float32),
                              np.asarray(self.mesh.faces, np.uint32), color=(200, 200, 200))
        scene.on_click()(lambda ev: self.click(ev.ray_origin, ev.ray_direction))
        scene.on_rect_select(modifier="shift")(lambda ev: self.rectangle(ev))

    # ---- edits -------------------------------------------------------------------------------
    def click(self, origin, direction) -> None:
        hit = self.surface.hit(origin, direction)
        if hit is None:
            return
        if self.picking_hinge:
            self.hinge.append(hit[0])
            self.picking_hinge = len(self.hinge) < 2
        else:
            self.points.append(hit[0])
        self.update()

    def start_hinge(self) -> None:
        """The next two clicks are the hinge line's ends."""
        self.hinge, self.picking_hinge = [], True
        self.update()

    def rectangle(self, ev) -> None:
        """A Shift-dragged rectangle: its four corners cast onto the region's plane replace the points."""
        from .server import screen_ray

        if len(self.points) < 3:
            self.status.content = "click 3 points on the part's surface first: the rectangle is cast onto their plane"
            return
        cam = ev.client.camera
        centre, normal = plane_of(np.array(self.points))
        (u0, v0), (u1, v1) = ev.screen_min, ev.screen_max
        corners = []
        for uv in ((u0, v0), (u1, v0), (u1, v1), (u0, v1)):
            o, d = screen_ray(cam.position, cam.wxyz, cam.fov, cam.aspect, uv)
            p = ray_plane(o, d, centre, normal)
            if p is None:
                self.status.content = "the rectangle's corners miss the part's plane: view the part from the front"
                return
            corners.append(p)
        self.points = corners
        self.update()

    def undo(self) -> None:
        if self.points:
            self.points.pop()
            self.update()

    def clear(self) -> None:
        self.points = []
        self.update()

    # ---- preview and save ----------------------------------------------------------------------
    def settings(self) -> tuple[float, float, float]:
        return float(self.margin.value) / 1000, float(self.band.value) / 1000, float(self.tol.value)

    def update(self) -> None:
        """Redraw the points, the faces kept and the box; the status says what is missing."""
        from gt_tools import parts

        scene = self.server.scene
        for k, p in enumerate(self.points):
            scene.add_icosphere(f"/points/{k}", radius=0.004, color=PICK_RGB, position=tuple(p))
        for k in range(len(self.points), getattr(self, "_drawn", 0)):
            scene.remove_by_name(f"/points/{k}")
        self._drawn = len(self.points)
        self.kept, self.box = np.zeros(0, int), None
        for node in ("/kept", "/box", "/hinge"):
            scene.remove_by_name(node)
        if len(self.hinge) == 2:
            scene.add_line_segments("/hinge", np.array([self.hinge], np.float32), colors=HINGE_RGB, line_width=4.0)
        if self.picking_hinge:
            self.status.content = f"hinge: click point {len(self.hinge) + 1} of 2 on the hinge line"
            return
        if len(self.points) < 3:
            self.status.content = f"{len(self.points)} point(s): click {3 - len(self.points)} more on the part's surface"
            return
        margin, band, tol = self.settings()
        try:
            kept, n = parts.extract_faces(self.mesh, np.array(self.points), margin, band, tol)
        except ToolkitError as e:
            self.status.content = f"**{e}**"
            return
        self.kept = kept
        if not len(kept):
            self.status.content = "no face is kept: widen the margin, the depth band or the normal tolerance"
            return
        lift = 0.0005 * n  # drawn just in front of the surface, so it is not hidden by it
        sub = parts.submesh(self.mesh, kept)
        scene.add_mesh_simple("/kept", np.asarray(sub.vertices + lift, np.float32), np.asarray(sub.faces, np.uint32),
                              color=KEPT_RGB)
        from core.gapart import get_class

        try:
            T_op, size = parts.canonical_box(np.asarray(sub.vertices), get_class(self.cls.value), self.hints(n),
                                             self.mesh, np.asarray(sub.faces))
        except ToolkitError as e:  # e.g. a hinged class without its hinge yet
            self.status.content = f"{len(kept)} faces kept; **{e}** (\"Pick hinge\")"
            return
        self.box = (T_op, size)
        scene.add_line_segments("/box", box_edges(T_op, size).astype(np.float32), colors=BOX_RGB, line_width=2.0)
        self.status.content = (f"{len(self.points)} points; {len(kept)} faces kept; box "
                               f"{' x '.join(f'{1000 * s:.0f}' for s in size)} mm")

    def hints(self, normal) -> dict:
        h = {"outward": np.asarray(normal, float).tolist()}
        if len(self.hinge) == 2:
            h["hinge"] = np.asarray(self.hinge, float).tolist()
        return h

    def save(self) -> Path | None:
        """Write gt/extract/NAME.json and define the part from it (gt/parts/NAME.json)."""
        from gt_tools import run_part

        name, cls = self.name.value.strip(), self.cls.value
        try:
            formats.check_name(name)
            if len(self.points) < 3 or not len(self.kept):
                raise ToolkitError("nothing to save yet: the region keeps no face")
            if self.box is None:
                raise ToolkitError("the part's box is not set yet (see above)")
            margin, band, tol = self.settings()
            path = self.session.gt_dir / "extract" / f"{name}.json"
            hinge = self.hinge if len(self.hinge) == 2 else None
            write_json_atomic(path, extract_doc(np.array(self.points), margin, band, tol, name, cls, hinge))
            self.saved = run_part(self.session.root, name, cls, extract=path)
        except ToolkitError as e:
            self.status.content = f"**not saved: {e}**"
            return None
        self.status.content = (f"saved {path.relative_to(self.session.root)} and gt/parts/{name}.json "
                               f"({self.saved['faces']} faces); next: `gt labels {self.session.root}`")
        return path


def open_part(server, session_dir, name=None, cls=None) -> PartPage:
    """Build the extraction page on a started server; the view frames the reference mesh."""
    from .server import default_view, set_view

    page = PartPage(server, session_dir, name, cls)
    pos, target = default_view(np.asarray(page.mesh.vertices))
    set_view(server, pos, target)
    return page
