"""Repeatable Open3D: the stages run Open3D's CPU code on one thread.

Open3D 0.20 parallelises with oneTBB, not OpenMP, so ``OMP_NUM_THREADS`` does not reach it. Its
multi-threaded results depend on how TBB schedules the work, even with ``o3d.utility.random.seed``:
measured on identical inputs in one process (docs/recon.md, Repeatability), ``registration_icp`` and
``evaluate_registration`` (parallel sums: ~1e-16), ``global_optimization`` (~5e-16),
``segment_plane`` (parallel RANSAC with a shared early stop: another plane, 1231 / 1237 / 1242
inliers of the same cloud with the same seed) and the TSDF ``VoxelBlockGrid`` (its concurrent hash
map: extracted surface points and mesh vertices in another order). ICP convergence tests, inlier
distances, voxel grids and the pose graph's edge pruning turn such differences into different
decisions: repeated reconstructions of one session put cameras 0.2-2 mm apart with the default
settings (1.2 m once, on a scan that needed re-localisation), its labels ~1.5 mm / 0.3 deg. On one
thread every one of these calls repeats bit for bit, in one process and across processes, whatever
the machine's core count (measured with 1 and 2 cores).

Calls whose results do not depend on thread timing once their output is put in a canonical order
may run on every thread inside ``open3d_parallel()`` (the TSDF's integration and extraction:
recon/fusion.py sorts what it extracts).

``GAPART_OPEN3D_THREADS`` (environment) overrides the thread count: N > 1 (0: Open3D's default, every
core) is faster on many cores but no longer repeatable.
"""
from __future__ import annotations

import functools
import os
import threading
from contextlib import contextmanager

from .errors import ToolkitError

ENV_THREADS = "GAPART_OPEN3D_THREADS"
_lock = threading.Lock()
_depth = 0  # nested holds in this process
_restore: int | None = None  # the limit to put back when the outermost hold ends (0: Open3D's default)
_limit: int | None = None  # the limit of the holds in force


def stage_threads() -> int:
    """Threads Open3D may use inside a stage: 1 unless ``GAPART_OPEN3D_THREADS`` says otherwise
    (0: Open3D's default)."""
    raw = os.environ.get(ENV_THREADS, "").strip()
    if not raw:
        return 1
    try:
        n = int(raw)
    except ValueError:
        n = -1
    if n < 0:
        raise ToolkitError(f"{ENV_THREADS}={raw!r}: give a whole number of threads (1: repeatable results, "
                           "0: Open3D's default)")
    return n


@contextmanager
def repeatable_open3d():
    """Limit Open3D to ``stage_threads()`` threads (1 by default) for the duration; re-entrant.
    The limit is process-wide (Open3D has no other), so Open3D work in other threads of this process
    is limited too meanwhile; the previous limit is restored when the outermost hold ends."""
    global _depth, _restore, _limit
    import open3d as o3d

    n = stage_threads()  # a bad GAPART_OPEN3D_THREADS fails here, before any change
    with _lock:
        if _depth == 0:
            prev = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(0)
            _restore = prev if prev != o3d.utility.get_max_threads() else 0  # a limit the caller had set, or none
            o3d.utility.set_max_threads(n)
            _limit = n
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                o3d.utility.set_max_threads(_restore or 0)


@contextmanager
def open3d_parallel():
    """Inside a ``repeatable_open3d()`` hold: Open3D may use the threads it had before the hold, for
    calls whose results are the same on any number of threads (per-element work; a caller sorts any
    output whose order varies). Outside a hold it changes nothing."""
    import open3d as o3d

    with _lock:
        active = _depth > 0
        if active:
            o3d.utility.set_max_threads(_restore or 0)
    try:
        yield
    finally:
        with _lock:
            if active and _depth > 0:
                o3d.utility.set_max_threads(_limit)


def repeatable(fn):
    """Decorator: ``fn`` runs inside ``repeatable_open3d()``."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with repeatable_open3d():
            return fn(*args, **kwargs)
    return wrapped
