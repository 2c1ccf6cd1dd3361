import resource
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
TOTE_SUBSET = REPO / "tests" / "data" / "realsense_tote_subset"  # 16 real frames, in the repo (its README)


@pytest.fixture(scope="session")
def tote() -> Path:
    """A real RealSense recording in the tsdf-fusion layout: the first 16 frames of the tote."""
    assert TOTE_SUBSET.is_dir(), f"test data missing at {TOTE_SUBSET}"
    return TOTE_SUBSET


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's shared data beside the repo: only slow tests and benchmarks use it."""
    path = SHARED_DATA
    assert path.is_dir(), f"shared data not found at {path}"
    return path


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread_for_safag(request):
    """SAFAG modules run torch on one thread (2 threads ran 7-10x slower on the shared 2-core
    machine); the previous setting is restored after each module."""
    if not request.module.__name__.startswith("test_safag"):
        yield
        return
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def run_cli(*args, fsize_limit: int | None = None, timeout: float = 300, **popen) -> subprocess.CompletedProcess:
    """Run `python cli.py ARGS` in its own process (so a traceback would show in its output);
    ``fsize_limit`` caps the size of any file it writes (RLIMIT_FSIZE: writes past it fail with
    EFBIG, as on a full disk; Python ignores SIGXFSZ)."""
    def limit():
        if fsize_limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize_limit, fsize_limit))
    return subprocess.run([sys.executable, "cli.py", *map(str, args)], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=limit, **popen)
