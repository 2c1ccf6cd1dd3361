"""`batch`: recon -> gt -> eval for every session of a manifest, on a Dask cluster (docs/batch.md).

Each session is a chain of three tasks (pipeline.run's GROUPS), each depending on the one before; a
task never raises: a failure is recorded with its one-line error, the session's later tasks are not
run, and the other sessions go on. Stages already current (their stamps) are skipped, so a re-run
does only what is left; pipeline.run holds the session lock, so no two workers write one session.
"""
from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from pathlib import Path

from core.errors import ToolkitError
from core.provenance import peak_rss_mb

from .manifest import BatchItem
from .run import GROUPS


def run_session_step(item: BatchItem, group: str, force: bool = False, upstream: dict | None = None) -> dict:
    """Run one group of one session's chain (on a worker). Returns {"session", "group", "ok",
    "error", "stages": [{"name", "ran", "time_s"}], "time_s", "worker_pid", "peak_rss_mb"}; never
    raises, so one broken session cannot stop the others."""
    from . import run as pipeline

    out = {"session": item.name, "group": group, "ok": False, "error": None, "stages": [], "time_s": 0.0,
           "worker_pid": os.getpid()}
    t0 = time.perf_counter()
    if upstream is not None and not upstream["ok"]:
        out["error"] = f"not run: {upstream['group']} failed"
        out["skipped"] = True
    else:
        try:
            stages = pipeline.run(item.session, item.reference, list(item.parts), picks=item.picks,
                                  checkpoint=item.checkpoint, configs=item.configs, force=force, groups=(group,),
                                  predictions=item.predictions)
            out["stages"] = [{"name": s["name"], "ran": s["ran"], "time_s": round(s["time_s"], 3)} for s in stages]
            out["ok"] = True
        except ToolkitError as e:
            out["error"] = str(e).splitlines()[0]
        except MemoryError:
            out["error"] = "out of memory; give workers more memory (--memory-limit) or run fewer per machine"
        except Exception as e:  # a bug, not a user's mistake: still one line, and the batch goes on
            out["error"] = f"unexpected {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}".rstrip(": ")
    out["time_s"] = round(time.perf_counter() - t0, 3)
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return out


def default_workers() -> int:
    """One single-threaded worker per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None, memory_limit: str = "auto"):
    """A Dask client: to the running scheduler at ``scheduler`` (tcp://HOST:8786), else to a new
    LocalCluster of ``n_workers`` single-threaded worker processes (default: one per core), each
    limited to ``memory_limit`` ("auto": the machine's memory shared out; or e.g. "4GB")."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise ToolkitError(f"{scheduler}: no Dask scheduler answers there ({type(e).__name__}); start one "
                               "(`dask scheduler`, docs/batch.md) or leave --scheduler out for a local cluster") from None
        with client:
            yield client
        return
    n = n_workers or default_workers()
    if n < 1:
        raise ToolkitError(f"--workers {n}: give at least 1")
    # threads_per_worker=1: one task per worker (Dask's nanny sets OMP_NUM_THREADS=1; the stages run
    # Open3D on one thread themselves, core/repeatable.py); no dashboard: nothing listens beyond the scheduler's port
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, memory_limit=memory_limit,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def submit_chains(client, items: list[BatchItem], force: bool = False) -> list:
    """Submit every session's recon -> gt -> eval chain; returns the futures, chain by chain."""
    futures = []
    for it in items:
        prev = None
        for group in GROUPS:
            prev = client.submit(run_session_step, it, group, force, prev, pure=False,
                                 key=f"{group}-{it.name}-{time.time_ns()}")
            futures.append(prev)
    return futures


def gather_steps(futures: list, items: list[BatchItem], progress=None) -> list[dict]:
    """Each task's result as it finishes (a task lost with its worker becomes a failed step)."""
    from distributed import as_completed

    where = {f.key: (items[i // len(GROUPS)].name, GROUPS[i % len(GROUPS)]) for i, f in enumerate(futures)}
    bar = progress(None, "batch (session stages)", len(futures)) if progress else None
    steps = []
    for fut in as_completed(futures):
        name, group = where[fut.key]
        try:
            r = fut.result()
        except Exception as e:  # KilledWorker (e.g. over its memory limit), a lost connection
            r = {"session": name, "group": group, "ok": False, "stages": [], "time_s": 0.0,
                 "error": f"worker lost ({type(e).__name__}); a worker over its memory limit is restarted: "
                          "raise --memory-limit or use fewer --workers"}
        steps.append(r)
        if bar is not None:
            bar.set_postfix_str(f"{name} {group} {'ok' if r['ok'] else 'FAILED'}", refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    return steps


def run_batch(items: list[BatchItem], out_dir, scheduler: str | None = None, n_workers: int | None = None,
              memory_limit: str = "auto", force: bool = False, progress=None) -> dict:
    """Run every session's chain on Dask, then write OUT/summary.json and OUT/summary.html
    (pipeline/batch_summary.py). Returns the summary; its "failed" lists the sessions that failed."""
    from core.lock import session_lock

    from .batch_summary import summarize_batch, write_summary

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with session_lock(out, command="batch"):  # one batch writes one summary folder at a time
        t0 = time.perf_counter()
        with dask_client(scheduler, n_workers, memory_limit) as client:
            workers = len(client.scheduler_info().get("workers", {}))
            steps = gather_steps(submit_chains(client, items, force), items, progress)
        summary = summarize_batch(items, steps, wall_s=time.perf_counter() - t0,
                                  cluster={"scheduler": scheduler or "local", "workers": workers,
                                           "memory_limit": memory_limit})
        write_summary(out, summary)
    return summary
