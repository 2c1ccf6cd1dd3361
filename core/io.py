"""The one writer path: every output is written to a unique temp name, checked, fsynced, verified and
only then renamed over the old file, so a reader never sees a half-written file and a failed or
interrupted write leaves the old one exactly as it was.

``StagedOutputs`` extends this to a stage's whole set of outputs: they are written into a staging
folder beside them and swapped in together only when the stage succeeds.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give; mkstemp alone makes files 0600


def _fsync_dir(path: Path) -> None:
    """Make a rename durable (POSIX: the directory entry lives in the directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _unlink_quiet(path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path``: unique temp file, full write, fsync, size check, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
            os.fchmod(f.fileno(), _FILE_MODE)
        if os.path.getsize(tmp) != len(data):  # a short write that raised nothing (some network file systems)
            raise OSError(28, f"wrote {os.path.getsize(tmp)} of {len(data)} bytes", str(path))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        _unlink_quiet(tmp)
        if e.filename is None:  # a failed write() names no file: name the one being written
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
        raise
    except BaseException:
        _unlink_quiet(tmp)
        raise


def write_json_atomic(path, obj, indent: int | None = 1) -> None:
    write_bytes_atomic(path, json.dumps(obj, indent=indent, default=_json_default).encode())


def write_text_atomic(path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_png_atomic(path, image: np.ndarray) -> None:
    """Lossless PNG (8-bit 1/3-channel or 16-bit 1-channel), written atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    write_bytes_atomic(path, buf.tobytes())


@contextmanager
def native_output_captured(keep_bytes: int = 400):
    """Route what C libraries print to fds 1 and 2 (Open3D's RPly prints a line per failed write:
    thousands on a full disk) into a pipe; yields a list that receives the first ``keep_bytes``."""
    import threading

    sys.stdout.flush()
    sys.stderr.flush()
    read_fd, write_fd = os.pipe()
    saved = [os.dup(1), os.dup(2)]
    kept = []

    def drain():
        n = 0
        while chunk := os.read(read_fd, 65536):
            if n < keep_bytes:
                kept.append(chunk[:keep_bytes - n].decode(errors="replace"))
            n += len(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    os.dup2(write_fd, 1)
    os.dup2(write_fd, 2)
    os.close(write_fd)
    try:
        yield kept
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)
        reader.join(timeout=5)
        os.close(read_fd)


def write_with_temp(path, writer, verify=None) -> None:
    """Atomic write for libraries that want a file name (Open3D, trimesh).

    ``writer(tmp_path)`` writes the file; a ``False`` return (Open3D's way to fail) is an error.
    ``verify(tmp_path)`` may check the written file (read back a header or a count) and returns a
    problem string or None. Only a file that passed is fsynced and renamed over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        with native_output_captured() as printed:
            ok = writer(tmp)
            problem = verify(tmp) if verify is not None and ok is not False else None
        said = "".join(printed).strip().splitlines()
        said = f"; it said: {said[0][:120]!r}" if said else ""
        if ok is False:
            raise OSError(5, f"the writer reported a failure (disk full or not writable?){said}", str(path))
        if os.path.getsize(tmp) == 0:
            raise OSError(5, f"the writer wrote an empty file (disk full?){said}", str(path))
        if problem:
            raise OSError(5, f"the written file does not read back: {problem} (disk full?){said}", str(path))
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        _unlink_quiet(tmp)


def _no_constant(name):
    raise ValueError(f"{name} is not valid JSON (write a number or null)")


def loads_strict(text: str):
    """``json.loads`` that refuses NaN and Infinity (ValueError): no file of the contract holds them."""
    return json.loads(text, parse_constant=_no_constant)


def read_json(path, what: str = "file"):
    """Read JSON, turning a missing or corrupt file into a ``ToolkitError`` naming it. NaN and
    Infinity (Python's json extension) are refused: no file of the contract holds them."""
    from .errors import ToolkitError

    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: {what} not found")

    try:
        return loads_strict(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
        raise ToolkitError(f"{path}: not valid JSON ({e}); fix or delete the file and re-run") from None


def is_finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


STAGING_PREFIX = ".staging-"


class StagedOutputs:
    """A stage's outputs, written aside and swapped in together.

    ``outputs`` are paths relative to ``root`` (files or folders) that the stage owns. Write each
    one at ``staged(rel)``; ``commit()`` moves every staged output into place, and an output this
    run did not produce is removed (unless ``keep_missing``), so the folder holds exactly one run's
    outputs. Leaving the ``with`` block without ``commit()`` (an error, Ctrl-C) deletes the staging
    folder and leaves the previous outputs as they were; a process killed mid-commit is rolled back
    by ``recover_staging`` the next time a stage opens the session."""

    def __init__(self, root, name: str, outputs: list[str], keep_missing: bool = False):
        self.root = Path(root)
        self.outputs = list(outputs)
        self.keep_missing = keep_missing
        self.dir = self.root / f"{STAGING_PREFIX}{name}"

    def __enter__(self) -> "StagedOutputs":
        recover_staging(self.root)
        (self.dir / "new").mkdir(parents=True)
        return self

    def staged(self, rel: str) -> Path:
        """Where the stage writes output ``rel`` (its parent folder exists)."""
        p = self.dir / "new" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self) -> None:
        """Old outputs to backup/, new ones into place, then backup/ is dropped."""
        plan = {rel: self.staged(rel).exists() for rel in self.outputs
                if self.staged(rel).exists() or not self.keep_missing}
        write_json_atomic(self.dir / "plan.json", plan)
        backup = self.dir / "backup"
        try:
            for rel, has_new in plan.items():
                final = self.root / rel
                if final.exists() or final.is_symlink():
                    (backup / rel).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(final, backup / rel)
                if has_new:
                    final.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(self.staged(rel), final)
        except BaseException:
            _roll_back(self.root, self.dir)
            raise
        write_bytes_atomic(self.dir / "committed", b"")

    def __exit__(self, exc_type, exc, tb) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        new = str(self.dir / "new") + os.sep
        if isinstance(exc, OSError) and isinstance(exc.filename, str) and exc.filename.startswith(new):
            exc.filename = str(self.root / exc.filename[len(new):])  # name the output, not its staging copy


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _roll_back(root: Path, staging: Path) -> None:
    """Undo a partial commit: put every backed-up output back, remove new outputs that had none."""
    try:
        plan = json.loads((staging / "plan.json").read_text())
    except (OSError, ValueError):
        return  # no plan written: nothing was moved
    for rel, has_new in plan.items():
        final, old, new = root / rel, staging / "backup" / rel, staging / "new" / rel
        if old.exists() or old.is_symlink():
            _remove(final)
            os.replace(old, final)
        elif has_new and not new.exists():  # moved in, and there was no old one
            _remove(final)


def recover_staging(root) -> list[str]:
    """After a stage killed outright (SIGKILL, power cut) inside ``root``: an unfinished commit is
    rolled back, then every staging folder is removed. Call with the session lock held. Returns
    the names of the stages whose half-done commit was undone."""
    root = Path(root)
    undone = []
    for d in sorted(root.glob(f"{STAGING_PREFIX}*")):
        if (d / "plan.json").exists() and not (d / "committed").exists():
            _roll_back(root, d)
            undone.append(d.name[len(STAGING_PREFIX):])
        shutil.rmtree(d, ignore_errors=True)
    return undone
