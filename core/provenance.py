"""Where a figure was measured: the machine and the code's commit (benchmarks, model cards)."""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB; Linux reports ru_maxrss in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine_info() -> str:
    """One line: cores, CPU model, memory, Python, OS."""
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores ({cpu}), {mem_gb:.0f} GB RAM, Python {platform.python_version()}, {platform.system()}"


def code_commit(repo: Path = REPO, ignore: tuple = ("benchmarks/results/", "BENCHMARKS.md")) -> dict:
    """{"commit": short hash or None, "clean": whether tracked files match it} of ``repo``; changes
    under ``ignore`` (the measurements themselves) do not count."""
    def git(*args):
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30)
    try:
        head = git("rev-parse", "--short=12", "HEAD")
        if head.returncode != 0:
            return {"commit": None, "clean": False}
        dirty = [ln[3:] for ln in git("status", "--porcelain", "--untracked-files=no").stdout.splitlines()
                 if not ln[3:].startswith(ignore)]
        return {"commit": head.stdout.strip(), "clean": not dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "clean": False}


def commit_line(repo: Path = REPO) -> str:
    c = code_commit(repo)
    if c["commit"] is None:
        return "unknown (not a git checkout)"
    return f"{c['commit']} ({'clean tree' if c['clean'] else 'with uncommitted changes'})"
