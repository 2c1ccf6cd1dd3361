"""What the browser tests of the workbench share: a free port, polling the page's Python-side
state, and headless Chromium (the system one, set-up's apt list) with software WebGL."""
from __future__ import annotations

import socket
import time

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # WebGL without a GPU


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float = 60.0, what: str = "condition") -> None:
    """Poll ``cond`` until true: a loaded machine renders the page slowly, so no fixed sleeps."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(0.1)


def launch(playwright):
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


def fill_until(locator, text: str, cond, timeout_s: float = 120.0, what: str = "the typed text") -> None:
    """Type ``text`` into an input until ``cond`` (the server has it) holds. A value the server
    pushes for the page's previous step (e.g. a field reset on a new frame) may reach the browser
    after the typing and undo it on a slow machine: then type again, not wait forever."""
    t0 = time.monotonic()
    while True:
        locator.fill(text, force=True, timeout=60_000)
        try:
            wait_for(cond, min(15.0, timeout_s), what)
            return
        except AssertionError:
            if time.monotonic() - t0 > timeout_s:
                raise
