"""The per-session write lock: one process at a time writes a session; readers are never blocked.

An advisory ``flock`` on ``SESSION/.lock``: the kernel drops it when the holder exits, however it
exits, so a killed run never leaves a stale lock. While held, the file names the holder (pid,
command, start time) so a second writer can say who it is waiting for. Re-entrant within a process
(``run`` holds it while calling each stage, and each stage takes it too).
"""
from __future__ import annotations

import fcntl
import functools
import json
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from .errors import ToolkitError

LOCK_NAME = ".lock"
_held: dict[str, int] = {}  # resolved session path -> how many nested holds this process has
WAIT_DEFAULT = False  # the CLI's --wait: wait for the holder instead of stopping


class SessionBusy(ToolkitError):
    """Another process holds the session's write lock."""


def _holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        d = json.loads(os.read(fd, 4096).decode() or "{}")
        return f"pid {d['pid']} ({d['command']}, since {d['since']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


def command_line() -> str:
    return " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300] if sys.argv else "python"


@contextmanager
def session_lock(root, command: str | None = None, wait: bool | None = None):
    """Hold the write lock of session folder ``root`` for the ``with`` block.

    Raises SessionBusy at once (naming the holder) if another process holds it, unless ``wait``
    (default: ``WAIT_DEFAULT``)."""
    root = Path(root)
    wait = WAIT_DEFAULT if wait is None else wait
    key = str(root.resolve())
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    if not root.is_dir():
        raise ToolkitError(f"{root}: session folder not found (run `capture` first or check the path)")
    path = root / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # OSError (read-only folder) reaches the CLI
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                raise SessionBusy(f"{root}: the session is being written by {_holder(fd)}; wait for it to "
                                  "finish, or re-run with --wait") from None
            fcntl.flock(fd, fcntl.LOCK_EX)
        info = {"pid": os.getpid(), "command": command or command_line(),
                "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        _held[key] = 1
        try:
            yield
        finally:
            del _held[key]
            try:
                os.ftruncate(fd, 0)  # the file is left empty: nothing stale to read
            except OSError:
                pass
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def writes_session(fn):
    """Decorator for a stage's ``run(session_dir, ...)``: the whole call holds ``session_dir``'s lock."""
    @functools.wraps(fn)
    def locked(session_dir, *args, **kwargs):
        with session_lock(session_dir):
            return fn(session_dir, *args, **kwargs)
    return locked
