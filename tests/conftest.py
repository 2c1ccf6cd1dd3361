from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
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
