"""Stage stamps: redo a stage only when its inputs or settings changed since it last ran.

A stamp is a small JSON next to the stage's outputs holding the fingerprints of the inputs (size
and modification time of each file, plus any JSON-able values such as the resolved settings) as
they were when the stage started. A stage is current when its stamp matches and all its outputs
exist. A stage that runs rewrites its outputs, so every stage that reads them sees changed inputs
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


def file_fingerprint(path: Path):
    """[size, mtime_ns] of a file, or None where it does not exist."""
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return None
    return [st.st_size, st.st_mtime_ns]


def json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class Stage:
    name: str
    stamp: Path  # the stamp file, next to the outputs
    fn: Callable[[], object]  # does the work; its return value is kept in the result
    inputs: list = field(default_factory=list)  # files whose change redoes the stage
    outputs: list = field(default_factory=list)  # files the stage writes
    params: dict = field(default_factory=dict)  # settings and arguments; JSON-able

    def fingerprint(self) -> dict:
        return {"inputs": {str(p): file_fingerprint(p) for p in self.inputs}, "params": json_digest(self.params)}

    def is_current(self) -> bool:
        if not self.stamp.is_file() or not all(Path(p).is_file() for p in self.outputs):
            return False
        try:
            old = read_json(self.stamp, "stamp")
        except Exception:  # a damaged stamp just means: redo
            return False
        return isinstance(old, dict) and old.get("fingerprint") == self.fingerprint()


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
        if not force and st.is_current():
            done.append({"name": st.name, "ran": False, "time_s": 0.0, "result": None})
            continue
        if on_start:
            on_start(st.name)
        fp = st.fingerprint()  # before running: an input changed meanwhile redoes it next time
        t0 = time.perf_counter()
        result = st.fn()
        dt = time.perf_counter() - t0
        write_json_atomic(st.stamp, {"stage": st.name, "fingerprint": fp, "params": st.params,
                                     "outputs": {str(p): file_fingerprint(p) for p in st.outputs}, "time_s": dt})
        done.append({"name": st.name, "ran": True, "time_s": dt, "result": result})
    return done
