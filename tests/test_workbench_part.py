"""`gt part --web`: extract a part from the reference mesh in a real browser (headless Chromium via
Playwright) on the gt fixture's cabinet, whose door is known, and check the saved files."""
import json

import numpy as np
import pytest

from core.io import write_json_atomic
from gt_fixture import make_session, recon_T_wo
from browser import free_port, launch, wait_for

VIEWPORT = {"width": 1280, "height": 800}






def test_pure_helpers():
    from workbench.part import plane_of, ray_plane
    from workbench.server import project_to_screen, screen_ray
    from scipy.spatial.transform import Rotation

    c, n = plane_of(np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1], [1, 1, 1]]))
    assert np.allclose(c, [0.5, 0.5, 1]) and abs(abs(n[2]) - 1) < 1e-12
    assert np.allclose(ray_plane(np.zeros(3), np.array([0, 0, 1.0]), c, n), [0, 0, 1])
    assert ray_plane(np.zeros(3), np.array([0, 0, -1.0]), c, n) is None  # behind the ray
    # a screen point's ray passes through the world point that projects there (the camera of set_view)
    pos, target, up, fov, aspect = np.array([0.3, -1.0, 0.5]), np.array([0.0, 0.0, 0.1]), (0, 0, 1), 0.8, 1.6
    pts = np.array([[0.05, 0.02, 0.12], [-0.1, 0.05, 0.0]])
    uv = project_to_screen(pts, pos, target, up, fov, aspect)
    f = (target - pos) / np.linalg.norm(target - pos)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    R_wc = np.stack([r, np.cross(f, r), f], axis=1)  # OpenCV axes: x right, y down, z forward
    wxyz = np.roll(Rotation.from_matrix(R_wc).as_quat(), 1)
    for p, q in zip(pts, uv):
        o, d = screen_ray(pos, wxyz, fov, aspect, q)
        assert np.linalg.norm(np.cross(p - o, d)) < 1e-9


@pytest.fixture()
def cabinet(tmp_path):
    root = tmp_path / "s"
    truth = make_session(root, frames=3, seed=0)
    write_json_atomic(root / "gt/object.json", {"reference_mesh": "reference/object.ply", "T_wo": recon_T_wo(truth)})
    return root


def test_part_page_in_a_browser(cabinet):
    from playwright.sync_api import sync_playwright

    from workbench.part import open_part
    from workbench.server import project_to_screen, start_server

    port = free_port()
    server = start_server("127.0.0.1", port)
    try:
        st = open_part(server, cabinet, name="door", cls="slider_drawer")
        cam = server.initial_camera
        view = (cam.position, cam.look_at, cam.up, cam.fov)
        # the door's front face (gt_fixture): y = -0.155 in the object frame, x in +-0.15, z in 0.03..0.27
        inside = np.array([[-0.12, -0.155, 0.06], [0.12, -0.155, 0.08], [0.10, -0.155, 0.25]])  # clear of the handle
        outside = np.array([[-0.16, -0.155, 0.285], [0.16, -0.155, 0.015]])  # the dragged rectangle's corners
        hinge = np.array([[0.14, -0.155, 0.05], [0.14, -0.155, 0.25]])  # along the hinge edge (object +x side)
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(f"http://127.0.0.1:{port}")
            page.get_by_role("button", name="Save part").wait_for(timeout=90_000)
            box = page.locator("canvas").first.bounding_box()
            to_px = lambda pts: project_to_screen(pts, *view[:3], view[3], box["width"] / box["height"]) \
                * [box["width"], box["height"]] + [box["x"], box["y"]]  # noqa: E731
            px = to_px(np.vstack([inside, outside, hinge]))
            assert np.all(px[:, 0] < box["x"] + 0.65 * box["width"])  # left of the control panel
            page.wait_for_timeout(3000)  # the mesh drawn: a click before it is a click on nothing
            for k, (u, v) in enumerate(px[:3]):
                page.mouse.click(float(u), float(v))
                wait_for(lambda: len(st.points) == k + 1, what=f"point {k + 1}")
            # one pixel is ~1 mm on the door from this camera: the clicks land within a few mm
            assert np.abs(np.array(st.points) - inside).max() < 0.006
            (u0, v0), (u1, v1) = px[3], px[4]
            page.keyboard.down("Shift")
            page.mouse.move(float(u0), float(v0))
            page.mouse.down()
            page.mouse.move(float((u0 + u1) / 2), float((v0 + v1) / 2), steps=5)
            page.mouse.move(float(u1), float(v1), steps=5)
            page.mouse.up()
            page.keyboard.up("Shift")
            # the page updates in viser's thread: wait for the preview, not only for the points
            wait_for(lambda: len(st.points) == 4 and st.box is not None, what="the rectangle's preview")
            assert np.abs(np.array(st.points)[:, 1] + 0.155).max() < 0.002  # cast onto the door's plane
            assert len(st.kept) == 2  # the door's front: two triangles
            page.get_by_role("combobox", name="class").click(force=True)
            page.get_by_role("option", name="hinge_door", exact=True).dispatch_event("click", timeout=60_000)
            # a door's frame needs its hinge: no box, and the page says so
            wait_for(lambda: st.cls.value == "hinge_door" and st.box is None and "hinge" in st.status.content,
                     what="the class")
            page.get_by_role("button", name="Pick hinge", exact=True).dispatch_event("click")
            wait_for(lambda: st.picking_hinge, what="hinge mode")
            for k, (u, v) in enumerate(px[5:7]):
                page.mouse.click(float(u), float(v))
                wait_for(lambda: len(st.hinge) == k + 1, what=f"hinge point {k + 1}")
            wait_for(lambda: st.box is not None, what="the door's box")
            page.get_by_role("button", name="Save part", exact=True).dispatch_event("click")
            wait_for(lambda: st.saved is not None, what="the saved part")
            page.wait_for_timeout(1000)
            shot = cabinet / "part.png"
            page.screenshot(path=str(shot), timeout=120_000)
            browser.close()
    finally:
        server.stop()
    ex = json.loads((cabinet / "gt/extract/door.json").read_text())
    assert ex["class"] == "hinge_door" and len(ex["points"]) == 4 and ex["margin_m"] == pytest.approx(0.005)
    part = json.loads((cabinet / "gt/parts/door.json").read_text())
    assert part["class"] == "hinge_door" and part["method"] == "extract"
    # the front face of the door (0.30 x 0.24 m) is all that is kept: its two triangles
    assert part["faces"] == 2
    assert np.allclose(part["plane_normal_o"], [0, -1, 0], atol=1e-6)
    assert sorted(part["size_m"])[1:] == pytest.approx([0.24, 0.30], abs=1e-6)
    T_op = np.asarray(part["T_op"])
    assert T_op[:3, 3] == pytest.approx([0.0, -0.155, 0.15], abs=1e-6)  # the front face's centre
    # the door's frame (gt_fixture): x along the hinge (object z), z out of the front (-y), the hinge at -y/2
    assert np.allclose(T_op[:3, :3], np.stack([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], axis=1), atol=1e-6)
    assert len(ex["hints"]["hinge"]) == 2
    import cv2

    b, g, r = cv2.imread(str(shot)).astype(int).transpose(2, 0, 1)
    # the kept faces are drawn orange (KEPT_RGB, shaded by the light): the door covers ~70k pixels
    # of this view; nothing else on the page is orange
    assert int(((r > 150) & (g > 40) & (g < 140) & (b < 80)).sum()) > 20_000
