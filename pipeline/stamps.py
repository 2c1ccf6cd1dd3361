"""Stage stamps: redo a stage only when its inputs or settings changed since it last ran.

A stamp is a small JSON next to the stage's outputs holding the fingerprints of the inputs (size
and SHA-256 of each file, plus any JSON-able values such as the resolved settings) as they were
when the stage started. Paths inside the session are recorded relative to it, and contents are
compared, not modification times, so a moved or copied session is still current. The hash is
reused while a file's size and mtime are those the stamp saw, so a current stage costs one stat
per input. A stage is current when its stamp matches and all its outputs
exist; the settings include a digest of the stage's own code (``code_digest``). A stage that runs rewrites its outputs, so every stage that reads them sees changed inputs
and runs too: the chain redoes itself from the first change on.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from core.io import read_json, write_json_atomic


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


CODE_ROOT = Path(__file__).resolve().parents[1]


def code_digest(*packages: str) -> str:
    """SHA-256 of the Python source of ``packages`` (folders under the repository root): a stage
    whose code changed is not current, even where its inputs and settings are."""
    h = hashlib.sha256()
    for pkg in packages:
        for f in sorted((CODE_ROOT / pkg).rglob("*.py")):
            h.update(str(f.relative_to(CODE_ROOT)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def size_mtime(path: Path):
    """[size, mtime_ns] of a file, or None where it does not exist (an output's record)."""
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def file_fingerprint(path: Path, seen=None):
    """[size, mtime_ns, sha256] of a file, or None where it does not exist. ``seen`` is the same
    file's fingerprint from a stamp: its hash is reused while size and mtime are unchanged."""
    sm = size_mtime(path)
    if sm is None:
        return None
    if isinstance(seen, list) and len(seen) == 3 and seen[:2] == sm:
        return seen
    return [*sm, _sha256(path)]


def portable(path, root) -> str:
    """``path`` relative to the session ``root`` where it lies inside it, else absolute."""
    path, root = Path(path).resolve(), Path(root).resolve()
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path)


def _same_content(a, b) -> bool:
    """Two fingerprints of one file agree on size and hash (mtime is ignored)."""
    if a is None or b is None:
        return a is b
    return list(a)[:1] + list(a)[2:] == list(b)[:1] + list(b)[2:]


def json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class Stage:
    name: str
    stamp: Path  # the stamp file, next to the outputs
    fn: Callable[[], object]  # does the work; its return value is kept in the result
    inputs: list = field(default_factory=list)  # files whose change redoes the stage
    outputs: list = field(default_factory=list)  # files the stage writes
    params: dict = field(default_factory=dict)  # settings and arguments; JSON-able, session paths relative
    root: Path | None = None  # the session: input names are recorded relative to it

    def _old(self) -> dict | None:
        if not self.stamp.is_file():
            return None
        try:
            old = read_json(self.stamp, "stamp")
        except Exception:  # a damaged stamp just means: redo
            return None
        return old if isinstance(old, dict) and isinstance(old.get("fingerprint"), dict) else None

    def fingerprint(self, old: dict | None = None) -> dict:
        seen = ((old or {}).get("fingerprint") or {}).get("inputs") or {}
        root = self.root or self.stamp.parent
        names = [portable(p, root) for p in self.inputs]
        return {"inputs": {n: file_fingerprint(p, seen.get(n)) for n, p in zip(names, self.inputs)},
                "params": json_digest(self.params)}

    def status(self) -> tuple[bool, dict]:
        """(whether the stage is current, its inputs' fingerprint now): one pass over the inputs
        serves both the check and the stamp written after a run."""
        old = self._old()
        new = self.fingerprint(old)
        if old is None or not all(Path(p).is_file() for p in self.outputs):
            return False, new
        was = old["fingerprint"]
        current = (new["params"] == was.get("params") and set(new["inputs"]) == set(was.get("inputs") or {})
                   and all(_same_content(v, was["inputs"][k]) for k, v in new["inputs"].items()))
        return current, new


def run_stages(stages: list[Stage], force: bool = False, on_start=None) -> list[dict]:
    """Run every stage that is not current (all of them with ``force``), in order.

    Stages are built lazily: each item may be a Stage or a callable returning one (or a list), so a
    stage's inputs can be listed after the stages before it ran. Returns, per stage, {"name",
    "ran": bool, "time_s", "result"}."""
    done = []
    queue = list(stages)
    while queue:
        item = queue.pop(0)
        if callable(item) and not isinstance(item, Stage):
            made = item()
            queue[:0] = made if isinstance(made, list) else [made]
            continue
        st: Stage = item
        current, fp = st.status()  # before running: an input changed meanwhile redoes it next time
        if current and not force:
            done.append({"name": st.name, "ran": False, "time_s": 0.0, "result": None})
            continue
        if on_start:
            on_start(st.name)
        t0 = time.perf_counter()
        result = st.fn()
        dt = time.perf_counter() - t0
        write_json_atomic(st.stamp, {"stage": st.name, "fingerprint": fp, "params": st.params,
                                     "outputs": {portable(p, st.root or st.stamp.parent): size_mtime(p) for p in st.outputs},
                                     "time_s": dt})
        done.append({"name": st.name, "ran": True, "time_s": dt, "result": result})
    return done
