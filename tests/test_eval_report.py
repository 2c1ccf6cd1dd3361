"""The report renders in a real headless browser (Chromium) from disk, with every image loaded."""
import re
import shutil
import subprocess

import cv2
import numpy as np

import eval as evaluation
from eval.draw import LABEL_BGR, PRED_BGR, box_corners_p, overlay
from eval_scene import CAM_K, SIZE_M, T_KC, make_session, perturb, write_predictions_file

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium(tmp_path, *args) -> str:
    r = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", *args],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_report_renders_in_chromium_with_images(tmp_path):
    root = tmp_path / "s"
    truth = make_session(root, n_frames=6, flagged=(2,), invisible=(4,))
    write_predictions_file(tmp_path / "p.json", {"drawer": {i: perturb(T, 2.0 * i, 0.01 * i)
                                                             for i, T in enumerate(truth["T_cp"])}})
    cfg = evaluation.EvalConfig(n_gallery=4)
    evaluation.run(root, cfg, predictions=tmp_path / "p.json")
    report = root / "eval" / "report.html"
    text = report.read_text()
    assert "http://" not in text and "https://" not in text  # self-contained: nothing fetched
    dom = chromium(tmp_path, "--dump-dom", report.resolve().as_uri())
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', dom)
    assert loaded, "the page's load script did not run"
    assert loaded.group(1) == loaded.group(2) == str(2 + 4)  # two plots and four frames, all decoded
    assert "slider_drawer" in dom and "mean over 1 classes" in dom
    assert dom.count('<figure class="flagged"') == 1 and "label flagged" in dom  # frame 2 is flagged
    chromium(tmp_path, "--window-size=1300,2200", f"--screenshot={tmp_path / 'shot.png'}", report.resolve().as_uri())
    shot = cv2.imread(str(tmp_path / "shot.png"))
    assert shot is not None and shot.shape[:2] == (2200, 1300) and shot.std() > 20  # a page, not blank


def test_overlay_draws_label_and_prediction_where_they_project():
    img = np.zeros((CAM_K.height_px, CAM_K.width_px, 3), np.uint8)
    from eval_scene import part_pose

    T = part_pose(0, 2)
    out = overlay(img, CAM_K, T_KC, [{"name": "d", "T_cp_label": T, "T_cp_pred": perturb(T, 0, 0.05), "size_m": SIZE_M}])
    for T_cp, colour in ((T, LABEL_BGR), (perturb(T, 0, 0.05), PRED_BGR)):
        T_kp = T_KC @ T_cp
        uv, _ = CAM_K.project(box_corners_p(SIZE_M) @ T_kp[:3, :3].T + T_kp[:3, 3])
        # every corner gets the box's colour near it (edges end there; anti-aliased, so near the colour)
        for u, v in uv.round().astype(int):
            patch = out[v - 2:v + 3, u - 2:u + 3].reshape(-1, 3).astype(int)
            assert np.any(np.abs(patch - colour).sum(1) < 90), (u, v, colour)
    behind = T.copy()
    behind[2, 3] = -1.0  # behind the camera: nothing drawn, no crash
    out2 = overlay(img, CAM_K, T_KC, [{"name": "d", "T_cp_label": behind, "T_cp_pred": None, "size_m": SIZE_M}])
    assert not out2.any()
