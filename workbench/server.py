"""The workbench's web server (viser: a Python server, a three.js page in the browser) and what
every page shares: starting and stopping, the view, picking a surface point from a click's ray.

Pages (pick.py, part.py, review.py) build their scene and controls on a started server and keep
their state in a small class; the CLI calls ``serve`` to run one until Ctrl-C.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from core.errors import ToolkitError

DEFAULT_HOST = "127.0.0.1"  # this machine only: reach it from elsewhere through an SSH tunnel (docs/workbench.md)
DEFAULT_PORT = 8080


def start_server(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
    """A running viser server on ``host:port`` (a busy port is one line naming it)."""
    import socket

    import viser

    with socket.socket() as s:  # viser would pick the next free port silently; say so instead
        try:
            s.bind((host, port))
        except OSError as e:
            raise ToolkitError(f"{host}:{port}: cannot listen there ({e.strerror}); give another --port") from None
    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.gui.configure_theme(control_width="large", show_logo=False, dark_mode=False)
    return server


def url(host: str, port: int) -> str:
    return f"http://{host}:{port}"


def serve(server, host: str, port: int, echo=print, stop: threading.Event | None = None) -> None:
    """Print the URL and keep the page served until Ctrl-C (or ``stop`` is set); then stop the server."""
    stop = stop or threading.Event()
    echo(f"workbench: open {url(host, port)} in a browser (Ctrl-C stops; every change is saved as it is made)")
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        echo("workbench: stopped")
    finally:
        server.stop()


@dataclass
class Surface:
    """A triangle mesh to pick on: a ray hits it at its first surface point."""
    vertices: np.ndarray  # (V, 3) float64, in the page's frame
    faces: np.ndarray  # (F, 3) int

    def __post_init__(self):
        import open3d as o3d

        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(self.vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(self.faces, np.uint32)))

    def hit(self, origin, direction) -> tuple[np.ndarray, int] | None:
        """(the first point (3,) where the ray meets the surface, its face index), or None."""
        import open3d as o3d

        d = np.asarray(direction, np.float64)
        d = d / np.linalg.norm(d)
        o = np.asarray(origin, np.float64)
        ray = o3d.core.Tensor(np.concatenate([o, d])[None].astype(np.float32))
        ans = self._scene.cast_rays(ray)
        t = float(ans["t_hit"].numpy()[0])
        if not np.isfinite(t):
            return None
        return o + t * d, int(ans["primitive_ids"].numpy()[0])


def set_view(server, position, target, up=(0.0, 0.0, 1.0), fov_deg: float = 50.0) -> None:
    """The camera every browser starts with: from ``position`` at ``target`` (the page's frame)."""
    server.scene.set_up_direction(tuple(float(v) for v in up))
    cam = server.initial_camera
    cam.up = tuple(float(v) for v in up)
    cam.fov = float(np.radians(fov_deg))
    cam.position = tuple(float(v) for v in position)
    cam.look_at = tuple(float(v) for v in target)


def default_view(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, target) that frame points (N, 3): from the front (-y) and above, 3.2
    radii away, so the object stays clear of the control panel on the right."""
    lo, hi = vertices.min(0), vertices.max(0)
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    return centre + radius * np.array([0.0, -2.77, 1.6]), centre


def screen_ray(position, wxyz, fov_rad: float, aspect: float, uv) -> tuple[np.ndarray, np.ndarray]:
    """The world ray (origin (3,), unit direction (3,)) through screen point ``uv`` (0..1, (0, 0) the
    top-left corner) of a browser camera at ``position`` with orientation ``wxyz`` (viser: OpenCV
    axes, +z forward, +y down), vertical field of view ``fov_rad`` and width / height ``aspect``."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = (float(v) for v in wxyz)
    R_wc = Rotation.from_quat([x, y, z, w]).as_matrix()
    t = np.tan(fov_rad / 2)
    d_c = np.array([(2 * uv[0] - 1) * t * aspect, (2 * uv[1] - 1) * t, 1.0])
    d_w = R_wc @ d_c
    return np.asarray(position, np.float64), d_w / np.linalg.norm(d_w)


def project_to_screen(points_w, position, target, up, fov_rad: float, aspect: float) -> np.ndarray:
    """(N, 2) screen points (0..1, top-left origin) of world points seen by a camera at ``position``
    looking at ``target`` with ``up`` up (what ``set_view`` sets): for clicking known points in tests."""
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, float))
    r /= np.linalg.norm(r)
    down = np.cross(f, r)
    p = np.asarray(points_w, float) - np.asarray(position, float)
    xc, yc, zc = p @ r, p @ down, p @ f
    t = np.tan(fov_rad / 2)
    return np.stack([(xc / zc / (t * aspect) + 1) / 2, (yc / zc / t + 1) / 2], axis=1)
