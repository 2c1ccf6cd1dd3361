"""`gt review`: the review file's contract, how eval and the exports honour it, and the page in a
real browser (headless Chromium through Playwright) on a session with known labels."""
import json

import numpy as np
import pytest

from core import formats
from core.errors import ToolkitError
from eval.scoring import score_frames
from eval_scene import make_session
from browser import fill_until, free_port, launch, wait_for






def test_review_file_round_trip_and_how_labels_carry_it(tmp_path):
    make_session(tmp_path / "s", n_frames=6, flagged=(2,))
    s = formats.Session.load(tmp_path / "s")
    assert formats.load_review(s) == {}
    formats.write_review(s, {1: {"decision": "reject", "note": "box off"}, 2: {"decision": "accept"}})
    review = formats.load_review(s)
    assert {i: (r["decision"], r["note"]) for i, r in review.items()} == {1: ("reject", "box off"), 2: ("accept", "")}
    frames = {f["index"]: f for f in formats.load_labels(s)["drawer"]["frames"]}
    assert frames[1]["review"] == "rejected" and frames[1]["flagged"] and "rejected in review" in frames[1]["reasons"]
    assert frames[2]["review"] == "accepted" and not frames[2]["flagged"]  # the reviewer overrides the flag
    assert "review" not in frames[0]
    raw = {f["index"]: f for f in formats.load_labels(s, review=False)["drawer"]["frames"]}
    assert raw[2]["flagged"] and "review" not in raw[1]  # the labels file itself is unchanged
    # eval scores every visible frame but the rejected one
    labels = formats.load_labels(s)
    preds = {"drawer": {int(f["index"]): np.asarray(f["T_cp"]) for f in labels["drawer"]["frames"]}}
    rows, missing = score_frames(labels, preds)
    assert sorted(r["index"] for r in rows) == [0, 2, 3, 5] and not missing  # 4 is invisible, 1 rejected


@pytest.mark.parametrize("doc, message", [
    ({"frames": {}}, "not a gapart-review file"),
    ({"format": "gapart-review", "frames": {"99": {"decision": "reject"}}}, "[frames.99]: not a frame index"),
    ({"format": "gapart-review", "frames": {"1": {"decision": "maybe"}}}, "needs \"decision\""),
    ({"format": "gapart-review", "frames": {"1": {"decision": "accept", "note": 3}}}, "[note]: must be text"),
])
def test_bad_review_files_name_the_field(tmp_path, doc, message):
    make_session(tmp_path / "s", n_frames=3)
    path = tmp_path / "s" / "gt" / "review.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ToolkitError) as e:
        formats.load_labels(formats.Session.load(tmp_path / "s"))
    assert message in str(e.value) and str(path) in str(e.value)


def _label_colour_pixels(png_path) -> int:
    """Pixels of the label's yellow (eval/draw.py's LABEL_BGR) in a screenshot."""
    import cv2

    img = cv2.imread(str(png_path))
    return int((np.abs(img.astype(int) - (0, 225, 255)).sum(axis=2) < 60).sum())


def test_review_page_in_a_browser(tmp_path):
    from playwright.sync_api import sync_playwright

    from workbench.review import open_review
    from workbench.server import start_server

    make_session(tmp_path / "s", n_frames=6, flagged=(3,))
    port = free_port()
    server = start_server("127.0.0.1", port)
    try:
        page_state = open_review(server, tmp_path / "s")
        assert page_state.frames == [0, 1, 2, 3, 4, 5]
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}")
            # a click event sent to the button itself: the software-rendered canvas keeps the page busy
            # (Playwright's "stable" check stalls) and the panel's layout moves as its images arrive
            press = lambda name: page.get_by_role("button", name=name, exact=True).dispatch_event(  # noqa: E731
                "click", timeout=90_000)
            press("Next")
            # the frame's text is set last: the note's reset for the new frame is done (typing sooner
            # raced it on a loaded machine, and the reset wiped the typed note)
            wait_for(lambda: page_state.info.content.startswith("### frame 1:"), what="frame 1")
            # viser's label points at another element than its input: find the input beside the label
            note = page.locator("xpath=//label[text()='note']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input")
            fill_until(note, "box off", lambda: page_state.note.value == "box off", what="the note")
            press("Reject")
            wait_for(lambda: 1 in page_state.decisions, what="the decision")
            press("Next flagged")  # frame 3 is the flagged one
            wait_for(lambda: page_state.index == 3, what="the flagged frame")
            wait_for(lambda: note.input_value() == "", what="the note cleared for the new frame")
            press("Accept")
            review_file = tmp_path / "s" / "gt" / "review.json"  # written in viser's thread: wait for it
            wait_for(lambda: review_file.is_file() and '"3"' in review_file.read_text(), what="the second decision")
            page.wait_for_timeout(1500)  # let the page draw the last images
            shot = tmp_path / "review.png"
            page.screenshot(path=str(shot), timeout=120_000)
            browser.close()
    finally:
        server.stop()
    saved = json.loads((tmp_path / "s" / "gt" / "review.json").read_text())
    assert {k: (v["decision"], v["note"]) for k, v in saved["frames"].items()} == {"1": ("reject", "box off"),
                                                                                 "3": ("accept", "")}
    # the colour image of frame 3 with its label's box is on the page: thousands of yellow pixels
    # (a 320x240 image drawn at panel width; 2-px box edges and the axes give ~1-3k; nothing else is yellow)
    assert _label_colour_pixels(shot) > 300
