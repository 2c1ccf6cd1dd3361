"""`gt pick --web` (workbench/pick.py): the display placement and its inverse, the registration from
the picks and its residuals, and the page itself in a real browser (headless Chromium, WebGL in
SwiftShader): clicks on known points of a synthetic scan and of its reference mesh, the saved picks,
Undo, the live alignment against the synthetic truth, and the markers on a screenshot."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

import cli
from core.errors import ToolkitError
from core.io import write_json_atomic
from core.se3 import geodesic_angle_deg, inv_T, make_T, rot_axis_angle, transform_points
from workbench import pick as WP
from workbench.server import Surface
from browser import free_port, launch, wait_for

runner = CliRunner()
VIEWPORT = (1280, 800)
FOV_DEG = 50.0


# ---- pure functions -----------------------------------------------------------------------------

def test_placement_round_trip_and_first_hit():
    rng = np.random.default_rng(3)
    up = rng.normal(size=3)
    T_pw = WP.scan_to_page(up, rng.normal(size=3))
    R = T_pw[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ (up / np.linalg.norm(up)), [0, 0, 1], atol=1e-12)  # the cameras' up is the page's +z
    scan = trimesh.creation.box(extents=[0.6, 0.4, 0.3])
    ref = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    ref.apply_translation([0, 0, 0.1])  # z up, standing on z = 0
    sp = WP.to_page(scan.vertices, T_pw)
    T_po = WP.beside(sp.min(0), sp.max(0), ref.vertices.min(0), ref.vertices.max(0), margin=0.1)
    assert np.allclose(T_po[:3, :3], np.eye(3))  # the reference is only shifted
    rp = WP.to_page(ref.vertices, T_po)
    assert np.isclose(rp.min(0)[0] - sp.max(0)[0], 0.1 * np.ptp(sp[:, 0]))  # beside, with the gap
    assert np.isclose(rp.min(0)[2], sp.min(0)[2])  # standing level with the scan's bottom
    pts = rng.normal(size=(20, 3))
    for T in (T_pw, T_po):
        assert np.allclose(WP.to_mesh_frame(WP.to_page(pts, T), T), pts, atol=1e-12)
    # a page-frame ray through both meshes: the nearer one wins, its point comes back in its own frame
    targets = {"scan": (Surface(scan.vertices, scan.faces), T_pw), "reference": (Surface(ref.vertices, ref.faces), T_po)}
    top_o = np.array([0.03, -0.04, 0.2])  # on the reference's top face
    top_p = WP.to_page(top_o, T_po)[0]
    name, p_m, p_p = WP.first_hit(top_p + [0, 0, 1.0], [0, 0, -1.0], targets)
    assert name == "reference" and np.allclose(p_m, top_o, atol=1e-5) and np.allclose(p_p, top_p, atol=1e-5)
    side_w = np.array([0.3, 0.05, 0.02])  # on the scan box's +x face, a ray from 1 cm outside it
    o, d = WP.to_page(side_w + [0.01, 0, 0], T_pw)[0], R @ [-1.0, 0, 0]
    name, p_m, p_p = WP.first_hit(o, d, targets)
    assert name == "scan" and np.allclose(p_m, side_w, atol=1e-5) and np.allclose(p_p, WP.to_page(side_w, T_pw)[0], atol=1e-5)
    assert WP.first_hit(o + [50, 0, 0], d, targets) is None
    # one ray through both: the nearer surface wins, from either end
    T_po = WP.beside(scan.vertices.min(0), scan.vertices.max(0), ref.vertices.min(0), ref.vertices.max(0), margin=0.1)
    both = {"scan": (targets["scan"][0], np.eye(4)), "reference": (targets["reference"][0], T_po)}
    name, p_m, p_p = WP.first_hit([2.0, 0, 0], [-1.0, 0, 0], both)
    assert name == "reference" and np.allclose(p_p, [0.36 + 0.2, 0, 0], atol=1e-5)
    assert np.allclose(p_m, [0.1, 0.0, 0.15], atol=1e-5)  # its +x face, in its own frame (it stands 0.15 lower in the page)
    name, p_m, _ = WP.first_hit([-2.0, 0, 0], [1.0, 0, 0], both)
    assert name == "scan" and np.allclose(p_m, [-0.3, 0, 0], atol=1e-5)


def test_picks_file_round_trip(tmp_path):
    pairs = [(np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])), (np.array([0.4, 0.5, 0.6]), np.array([4.0, 5.0, 6.0]))]
    doc = WP.picks_doc(pairs)
    assert doc == {"pairs": [{"reference": [1.0, 2.0, 3.0], "scene": {"world": [0.1, 0.2, 0.3]}},
                             {"reference": [4.0, 5.0, 6.0], "scene": {"world": [0.4, 0.5, 0.6]}}]}
    write_json_atomic(tmp_path / "p.json", doc)
    back = WP.load_pairs(tmp_path / "p.json")  # 2 pairs: a page closed early resumes
    assert all(np.allclose(a[0], b[0]) and np.allclose(a[1], b[1]) for a, b in zip(back, pairs))
    assert WP.load_pairs(tmp_path / "none.json") == []
    write_json_atomic(tmp_path / "px.json", {"pairs": [{"reference": [0, 0, 0], "scene": {"frame": 0, "pixel": [1, 2]}}]})
    with pytest.raises(ToolkitError, match="world picks only"):
        WP.load_pairs(tmp_path / "px.json")


def test_solve_picks_residuals_and_degenerate_picks():
    from gt_tools import register
    from gt_tools.config import ObjectConfig

    cfg = ObjectConfig()
    mesh = trimesh.creation.box(extents=[0.3, 0.2, 0.15])
    mesh.apply_translation([0, 0, 0.075])
    ref, dist = register.sample_mesh(mesh, 20000, 0), register.SurfaceDistance(mesh)
    T_wo = make_T(rot_axis_angle([0.2, -0.1, 1.0], 0.7), [0.4, -0.2, 0.9])
    obs_w = transform_points(T_wo, register.sample_mesh(mesh, 5000, 1).pts)
    rng = np.random.default_rng(0)
    ref_o = np.array([[0.15, 0.1, 0.15], [-0.15, 0.1, 0.15], [0.15, -0.1, 0.0], [-0.15, -0.1, 0.1]])
    noise = rng.normal(0, 0.003, ref_o.shape)
    pairs = [(s, r) for s, r in zip(transform_points(T_wo, ref_o) + noise, ref_o)]
    res = WP.solve_picks(pairs, obs_w, ref, dist, cfg)
    assert res.error is None and res.method == "picks_svd+icp" and res.fitness > 0.99
    assert np.linalg.norm(res.T_wo[:3, 3] - T_wo[:3, 3]) < 5e-4 and geodesic_angle_deg(res.T_wo[:3, :3], T_wo[:3, :3]) < 0.1
    # after ICP the pose is the true one: each pair's residual is its own noise
    assert np.allclose(res.residuals_mm, 1000 * np.linalg.norm(noise, axis=1), atol=0.5)
    assert len(res.pick_residuals_mm) == 4 and max(res.pick_residuals_mm) < 10
    md = WP.result_markdown(res)
    assert "| 4 |" in md and "after ICP" in md
    # without the object's points (no table found): the scan points near the picks' pose stand in
    clutter = rng.uniform(-2, 2, (3000, 3))
    res2 = WP.solve_picks(pairs, None, ref, dist, cfg, scan_pts_w=np.concatenate([obs_w, clutter]))
    assert res2.error is None and np.linalg.norm(res2.T_wo[:3, 3] - T_wo[:3, 3]) < 1e-3
    # collinear picks, too few picks: one line, no exception
    line = [(transform_points(T_wo, p[None])[0], p) for p in np.linspace([-0.1, 0, 0.15], [0.1, 0, 0.15], 4)]
    bad = WP.solve_picks(line, obs_w, ref, dist, cfg)
    assert bad.T_wo is None and "collinear" in bad.error and "\n" not in bad.error
    assert "collinear" in WP.result_markdown(bad)
    assert "at least 3" in WP.solve_picks(pairs[:2], obs_w, ref, dist, cfg).error


def test_cli_web_supports_picks_mode_only(tmp_path):
    r = runner.invoke(cli.app, ["gt", "pick", str(tmp_path), "--web", "--mode", "extract"])
    assert r.exit_code == 1 and "--web supports --mode picks only" in r.output
    assert len(r.output.strip().splitlines()) == 1


# ---- the page's state, driven without a browser -------------------------------------------------

def test_page_state_click_undo_resume(tmp_path):
    """The cabinet session of gt_fixture with its true surface (cabinet + table) as the scan: clicks
    as page-frame rays along the surface normals, the wrong mesh, collinear picks, undo, resume."""
    from gt_fixture import make_session, recon_T_wo

    from workbench.server import start_server

    root = tmp_path / "s"
    truth = make_session(root, frames=8)
    T_wo = recon_T_wo(truth)
    T_w_true = inv_T(truth["T_wc"][0])  # the truth world -> the recon world (frame 0's camera)
    table = trimesh.creation.box(extents=[1.6, 1.6, 0.02])
    table.apply_transform(make_T(t=[0, 0, -0.01]))
    scan = trimesh.util.concatenate([truth["mesh"].copy().apply_transform(T_wo), table.apply_transform(T_w_true)])
    (root / "recon").mkdir(exist_ok=True)
    scan.export(root / "recon" / "mesh.ply")
    server = start_server("127.0.0.1", free_port())
    try:
        page = WP.open_pick(server, root, localise_async=False)
        assert page.out == root / "gt" / "picks.json" and page.pairs == []
        assert "object's" in page.observation  # the table was found: ICP fits the points above it

        def ray(side, p_o, n_o):  # from 5 cm outside the surface, straight at it
            T_pm = page.T_pw @ T_wo if side == "scan" else page.T_po
            o = WP.to_page(p_o + 0.05 * np.asarray(n_o, float), T_pm)[0]
            return o, -(T_pm[:3, :3] @ n_o)

        def pick(p_o, n_o):
            assert page.click(*ray("scan", p_o, n_o)) == ""
            assert page.click(*ray("reference", p_o, n_o)) == ""

        up = [0, 0, 1.0]
        line = [np.array([x, 0.0, 0.30]) for x in (-0.15, 0.0, 0.15)]  # along the body's top: collinear
        assert "on the reference" in page.click(*ray("reference", line[0], up)) and page.pending is None
        pick(line[0], up)
        assert page.click(*ray("scan", line[1], up)) == "" and page.pending is not None
        assert "on the scan; point 2 goes on the reference" in page.click(*ray("scan", line[1], up))
        assert page.click(*ray("reference", line[1], up)) == "" and page.pending is None
        assert "2 pair(s)" in page.result_md.content and not page.overlay.visible
        page.click(*ray("scan", line[2], up)), page.click(*ray("reference", line[2], up))
        assert page.wait_result(60)
        assert page.result.error and "collinear" in page.result.error and "collinear" in page.result_md.content
        assert not page.overlay.visible
        saved = WP.load_pairs(page.out)
        assert len(saved) == 3 and np.allclose(saved[0][1], line[0], atol=1e-5)
        assert np.allclose(saved[0][0], transform_points(T_wo, line[0][None])[0], atol=1e-5)
        page.undo()  # the third pair's reference point: its scan point waits again, the file keeps 2
        assert len(page.pairs) == 2 and page.pending is not None and len(WP.load_pairs(page.out)) == 2
        page.undo()  # the waiting scan point
        assert page.pending is None and len(page.pairs) == 2
        for p_o, n_o in ((np.array([0.12, 0.10, 0.30]), up), (np.array([0.18, 0.0, 0.12]), [1.0, 0, 0]),
                         (np.array([-0.1, 0.14, 0.2]), [0, 1.0, 0])):
            pick(p_o, n_o)
        assert page.wait_result(60)
        res = page.result
        assert res.error is None and len(res.residuals_mm) == 5 and max(res.residuals_mm) < 1.0
        assert np.linalg.norm(res.T_wo[:3, 3] - T_wo[:3, 3]) < 1e-3 and geodesic_angle_deg(res.T_wo[:3, :3], T_wo[:3, :3]) < 0.2
        assert page.overlay.visible and "| 5 |" in page.result_md.content
        page.save()
        assert "saved 5 pair(s)" in page.prompt.content
        again = WP.PickPage(server, root, localise_async=False)  # resume: the saved pairs come back
        assert len(again.pairs) == 5 and all(np.allclose(a[0], b[0]) and np.allclose(a[1], b[1])
                                             for a, b in zip(again.pairs, page.pairs))
        assert again.wait_result(60) and np.allclose(again.result.T_wo, res.T_wo, atol=1e-9)  # and their alignment
    finally:
        server.stop()


# ---- the page in a browser ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    """A 16-frame quarter-resolution storage-box orbit, reconstructed (recon/mesh.ply), with its
    true object pose in the recon world (frame 0's camera)."""
    import synth
    from core.formats import Session

    root = tmp_path_factory.mktemp("pick") / "S"
    synth.run(root, scene="storage_box", frames=16, seed=1, cfg=synth.SynthConfig(resolution_scale=0.25))
    r = runner.invoke(cli.app, ["recon", str(root)])
    assert r.exit_code == 0, r.output
    gt = Session.load(root).ground_truth
    T_wo = inv_T(np.asarray(gt["T_wc"][0], float)) @ np.asarray(gt["objects"][0]["T_wo"], float)
    return root, T_wo






class Camera:
    """The page's perspective (three.js: vertical fov, aspect = canvas width / height)."""

    def __init__(self, position, target, up, fov_deg, box):
        self.pos = np.asarray(position, float)
        f = np.asarray(target, float) - self.pos
        self.f = f / np.linalg.norm(f)
        r = np.cross(self.f, up)
        self.r = r / np.linalg.norm(r)
        self.u = np.cross(self.r, self.f)
        self.tan = np.tan(np.radians(fov_deg) / 2)
        self.box = box  # the canvas: x, y, width, height (CSS pixels)

    def pixel(self, p) -> np.ndarray:
        v = np.asarray(p, float) - self.pos
        z = v @ self.f
        ndc = np.array([v @ self.r / (z * self.tan * self.box["width"] / self.box["height"]), v @ self.u / (z * self.tan)])
        return np.array([self.box["x"] + (ndc[0] + 1) / 2 * self.box["width"], self.box["y"] + (1 - ndc[1]) / 2 * self.box["height"]])

    def ray(self, px) -> np.ndarray:
        """The unit direction through a pixel (the inverse of ``pixel``)."""
        nx = 2 * (px[0] - self.box["x"]) / self.box["width"] - 1
        ny = 1 - 2 * (px[1] - self.box["y"]) / self.box["height"]
        d = self.f + nx * self.tan * self.box["width"] / self.box["height"] * self.r + ny * self.tan * self.u
        return d / np.linalg.norm(d)

    def footprint_m(self, p) -> float:
        """The size of one pixel at point p (m), facing the camera."""
        return float((np.asarray(p) - self.pos) @ self.f * 2 * self.tan / self.box["height"])


def _clear(px, box) -> bool:
    """Inside the canvas and clear of what lies over it: the control panel (right, as tall as its
    content grows) and the "software WebGL" notice (top left)."""
    x, y = px[0] - box["x"], px[1] - box["y"]
    return 20 < x < box["width"] - 420 and 20 < y < box["height"] - 20 and not (x < 330 and y < 210)


def _grid_tol(cam, p) -> float:
    """How far a click can land from a point when clicks fall on whole pixels: half a pixel's
    diagonal (0.71 px) of footprint, doubled for surfaces tilted up to 60 degrees from the view."""
    return 2 * 0.71 * cam.footprint_m(p)


def _choose_points(page, cam, T_wo, n=4):
    """n well-spread object-frame points, each seen by the camera on the scan (at T_wo) and on the
    shifted reference: on a surface facing the camera within 60 degrees, the ray through its pixel
    first meets the intended mesh near it (within the pixel grid; on the scan, plus the scan's own
    error), and so do the rays one pixel beside it (no edge within a pixel). Returns
    [(p_o, [(scan pixel, the scan point its ray meets, w), (reference pixel, the point its ray meets, o)])]."""
    from gt_tools import register

    s = register.sample_mesh(page.ref_mesh, 4000, 7)
    keep = []
    for p_o, n_o in zip(s.pts, s.normals):
        row = []
        for side, T_pm in (("scan", page.T_pw @ T_wo), ("reference", page.T_po)):
            p_p = WP.to_page(p_o, T_pm)[0]
            n_p = T_pm[:3, :3] @ n_o
            if (cam.pos - p_p) @ n_p < np.cos(np.radians(60)) * np.linalg.norm(cam.pos - p_p):
                break
            # click the whole CSS pixel whose centre is nearest: viser casts through the pointer's
            # pixel centre, (x + 0.5, y + 0.5) (client/src/utils/pointerCoords.ts)
            px = np.round(cam.pixel(p_p) - 0.5)
            if not _clear(px, cam.box):
                break
            hits = [WP.first_hit(cam.pos, cam.ray(px + 0.5 + dpx), page.surfaces)
                    for dpx in ([0, 0], [1, 0], [-1, 0], [0, 1], [0, -1])]
            if any(h is None or h[0] != side for h in hits):
                break
            centre = hits[0][2]
            if np.linalg.norm(centre - p_p) > _grid_tol(cam, p_p) + (0.004 if side == "scan" else 0.0):
                break  # hidden, or (the scan) more than its ~3 mm recon error off the truth
            if max(np.linalg.norm(h[2] - centre) for h in hits[1:]) > 3 * cam.footprint_m(centre):
                break
            row.append((px, hits[0][1]))
        else:
            keep.append((p_o, row))
    assert len(keep) >= n, f"only {len(keep)} usable points in view"
    pts = np.array([k[0] for k in keep])
    chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    while len(chosen) < n:  # farthest point sampling
        d = np.min(np.linalg.norm(pts[:, None] - pts[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return [keep[i] for i in chosen]


def _magenta(img) -> np.ndarray:
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (r > 150) & (b > 150) & (g < 90) & (np.abs(r - b) < 60)


def test_pick_page_in_browser(scan, tmp_path):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from gt_tools import register
    from workbench.server import set_view, start_server

    root, T_wo_true = scan
    out = tmp_path / "picks.json"
    port = free_port()
    server = start_server("127.0.0.1", port)
    try:
        # drawn decimated to 60k faces (the scan has 184k): SwiftShader draws them faster; clicks use all
        page = WP.open_pick(server, root, out=out, max_display_faces=60000)
        # the test's camera, before the browser connects: from the front, above, framing the object
        # in the scan and the reference beside it
        c_o = page.ref_mesh.bounds.mean(0)
        c_scan, c_ref = WP.to_page(c_o, page.T_pw @ T_wo_true)[0], WP.to_page(c_o, page.T_po)[0]
        target = (c_scan + c_ref) / 2 + [0.3, 0, 0]  # to the right: the panel covers the right-hand side
        d = 0.75 * np.linalg.norm(c_ref - c_scan) + 0.9
        position = target + d * np.array([0.0, -0.55, 0.83])
        set_view(server, position, target, (0.0, 0.0, 1.0), FOV_DEG)
        with sync_playwright() as p:
            browser = launch(p)
            try:
                tab = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
                tab.goto(f"http://127.0.0.1:{port}", timeout=60000)
                wait_for(lambda: len(server.get_clients()) == 1, what="the browser to connect")
                client = next(iter(server.get_clients().values()))
                wait_for(lambda: np.allclose(client.camera.position, position, atol=1e-4), what="the client's camera")
                tab.wait_for_function("() => document.querySelector('canvas[data-engine]') !== null", timeout=60000)
                # the three.js canvas (data-engine="three.js ..."; the other canvas draws selection boxes)
                box = tab.locator("canvas[data-engine]").first.bounding_box()
                assert (box["width"], box["height"]) == VIEWPORT
                cam = Camera(position, target, (0, 0, 1), FOV_DEG, box)
                points = _choose_points(page, cam, T_wo_true)

                def click(px, n_pairs, pending):
                    tab.mouse.click(float(px[0]), float(px[1]))
                    wait_for(lambda: len(page.pairs) == n_pairs and (page.pending is not None) == pending,
                          what=f"the page to take the click at {px} ({page.message or 'no message'})")

                for k, (_, ((px_s, _), (px_r, _))) in enumerate(points):
                    click(px_s, k, True)
                    click(px_r, k + 1, False)
                    assert len(json.loads(out.read_text())["pairs"]) == k + 1  # saved after every pair

                # Undo: the last reference point goes (the file drops the pair), its scan point waits again
                # force: Playwright's "stable" check waits for two equal frames, seconds apart here
                tab.get_by_role("button", name="Undo").click(force=True, timeout=60000)
                wait_for(lambda: len(page.pairs) == 3 and page.pending is not None, what="undo")
                assert len(json.loads(out.read_text())["pairs"]) == 3
                click(points[3][1][1][0], 4, False)

                # the saved picks: exactly what the clicked pixels' rays meet, and the intended points to
                # within the pixel grid (clicks land on whole pixels, up to 0.71 px off the projection)
                saved = json.loads(out.read_text())["pairs"]
                ray_err, aim_err, true_err = [], [], []
                for pair, (p_o, ((_, hit_w), (_, hit_o))) in zip(saved, points):
                    scene_w, ref_o = np.array(pair["scene"]["world"]), np.array(pair["reference"])
                    ray_err += [np.linalg.norm(scene_w - hit_w), np.linalg.norm(ref_o - hit_o)]
                    aim_err.append(np.linalg.norm(ref_o - p_o))
                    true_err.append(np.linalg.norm(scene_w - transform_points(T_wo_true, p_o[None])[0]))
                foot = max(cam.footprint_m(WP.to_page(p_o, T)[0]) for p_o, _ in points
                           for T in (page.T_po, page.T_pw @ T_wo_true))
                print(f"pixel footprint <= {foot * 1000:.2f} mm; off the clicked rays' hits "
                      f"{np.round(np.array(ray_err) * 1000, 3)} mm; reference vs intended {np.round(np.array(aim_err) * 1000, 2)} mm; scan vs the true point "
                      f"{np.round(np.array(true_err) * 1000, 2)} mm")
                assert max(ray_err) < 3e-4  # the page casts the same ray (float32 in the browser and Open3D)
                # half a pixel's diagonal (0.71 px) of footprint, up to 2x on surfaces tilted up to 60 degrees
                assert max(aim_err) < 2 * 0.71 * foot
                assert max(true_err) < 2 * 0.71 * foot + 0.004  # the fused scan is ~3 mm off the truth (recon error)
                assert max(aim_err) < 0.003 and max(true_err) < 0.007  # and so: a few mm

                # the live alignment: what `gt object --picks` computes from these picks
                assert page.wait_ready(60)
                wait_for(lambda: page.result is not None and page.result.n_pairs == 4 and page.result.T_wo is not None,
                      what="the alignment")
                res = page.result
                assert page.overlay.visible and "| 4 |" in page.result_md.content
                p_o = np.array([p for p, _ in points])  # the same pairs, exactly on the truth
                exact = register.register_from_picks(p_o, transform_points(T_wo_true, p_o), page.obs_w, page.ref_pts,
                                                     page.dist, page.cfg)
                dt = [np.linalg.norm(res.T_wo[:3, 3] - T[:3, 3]) for T in (exact.T_wo, T_wo_true)]
                da = [geodesic_angle_deg(res.T_wo[:3, :3], T[:3, :3]) for T in (exact.T_wo, T_wo_true)]
                print(f"alignment: vs exact picks {dt[0] * 1000:.2f} mm {da[0]:.3f} deg; vs truth {dt[1] * 1000:.2f} mm "
                      f"{da[1]:.3f} deg; fitness {res.fitness:.3f}; residuals mm {np.round(res.residuals_mm, 2)}")
                # ICP fits the object's ~20k scan points, so a few mm of pick error do not move its minimum:
                # the clicked picks end where exact picks do (2 mm / 1 deg) ...
                assert dt[0] < 0.002 and da[0] < 1.0
                # ... which is the truth up to the fused scan's own error (measured 3.4 mm / 0.2 deg)
                assert dt[1] < 0.006 and da[1] < 1.0

                # the markers on the page: magenta where the picks are. SwiftShader on a loaded machine
                # draws a frame in seconds and the page applies scene updates frames later, so the
                # screenshot is retaken until the markers show (or 150 s pass)
                marks = [cam.pixel(WP.to_page(np.array(pr["scene"]["world"]), page.T_pw)[0]) for pr in saved] + \
                        [cam.pixel(WP.to_page(np.array(pr["reference"]), page.T_po)[0]) for pr in saved]
                t0 = time.monotonic()
                while True:
                    tab.screenshot(path=str(tmp_path / "page.png"), timeout=120000)
                    img = np.asarray(Image.open(tmp_path / "page.png").convert("RGB"))
                    yy, xx = np.nonzero(_magenta(img))
                    dist_px = np.array([np.hypot(xx - m[0], yy - m[1]) for m in marks])  # (marks, magenta pixels)
                    per_mark = (dist_px < 20).sum(1)
                    near = (dist_px.min(0) < 20) if len(xx) else np.zeros(0, bool)
                    if (per_mark >= 10).all() or time.monotonic() - t0 > 150:
                        break
                    time.sleep(2)
                overlay = (img[..., 2].astype(int) - img[..., 0] > 60) & (img[..., 1].astype(int) - img[..., 0] > 30)
                overlay[:, int(box["x"] + box["width"]) - 420:] = False  # not the panel's blue buttons
                print(f"screenshot after {time.monotonic() - t0:.0f} s: magenta pixels {len(xx)}, near the markers "
                      f"{near.sum()}, per marker {per_mark.tolist()}; overlay-blue pixels {overlay.sum()}")
                assert (per_mark >= 10).all() and near.mean() > 0.95  # every marker drawn, nothing else magenta
                assert overlay.sum() > 2000  # the aligned reference, drawn over the scan
            finally:
                browser.close()
    finally:
        server.stop()
