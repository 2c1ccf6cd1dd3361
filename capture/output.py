"""A capture's output session: refuse to clobber one; on --overwrite start it afresh."""
from __future__ import annotations

import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path

from core.errors import SessionError, ToolkitError
from core.session import SessionWriter

_FRAME_PNG = re.compile(r"^\d{6}\.png$")


def open_writer(out, data: dict, overwrite: bool) -> SessionWriter:
    """A SessionWriter on ``out``. With ``overwrite`` the previous run's frame images are removed
    first (only color/NNNNNN.png and depth/NNNNNN.png), so a shorter re-run leaves no stale frames.
    Call it only once the source is open: a source that fails to open must leave the old session."""
    out = Path(out)
    writer_probe = out / "session.json"
    if overwrite and writer_probe.exists():
        for sub in ("color", "depth"):
            folder = out / sub
            if folder.is_dir():
                for p in folder.iterdir():
                    if _FRAME_PNG.match(p.name):
                        p.unlink()
    return SessionWriter(out, data, overwrite=overwrite)


def finish(writer: SessionWriter, capture_info: dict) -> None:
    """Record how the capture went (source, resolved settings, why it stopped) in session.json."""
    writer.session.data["capture"] = capture_info
    writer.session.save()


@contextmanager
def staged_output(out, overwrite: bool):
    """Write a whole session into a hidden sibling folder and move it to ``out`` only once it is
    complete: an import that fails half-way (a corrupt PNG) leaves ``out`` as it was.
    Yields the staging folder. ``overwrite`` replaces an existing session in ``out`` (entirely)."""
    out = Path(out)
    if out.exists():
        if (out / "session.json").exists():
            if not overwrite:
                raise SessionError(out / "session.json", None, "a session already exists here",
                                   "choose a new output folder or pass --overwrite")
        elif not out.is_dir() or any(out.iterdir()):
            raise ToolkitError(f"{out}: exists and is not a session folder; choose a new output folder")
    tmp = out.parent / f".{out.name}.importing"
    if tmp.exists():
        shutil.rmtree(tmp)  # left by an earlier import that was killed
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
