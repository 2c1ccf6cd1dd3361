"""Where figures were measured: the commit recorded beside a benchmark, and the stale mark of
BENCHMARKS.md sections whose measured code changed after they ran."""
import subprocess

from conftest import REPO
from core.provenance import code_commit, commit_line


def test_code_commit_is_this_checkout():
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True)
    c = code_commit(REPO)
    assert c["commit"] == head.stdout.strip() and isinstance(c["clean"], bool)
    assert commit_line(REPO).startswith(c["commit"])


def test_code_commit_outside_git(tmp_path):
    assert code_commit(tmp_path) == {"commit": None, "clean": False}
    assert "unknown" in commit_line(tmp_path)


def test_a_result_older_than_its_code_is_stale():
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_benchmarks_md", REPO / "benchmarks" / "build_benchmarks_md.py")
    b = importlib.util.module_from_spec(spec)  # a script, not a package: loaded from its file
    spec.loader.exec_module(b)
    assert b.staleness("recon", {"date": "2000-01-01 00:00 UTC"}).startswith("stale")  # before any commit
    assert b.staleness("recon", {"date": "2999-01-01 00:00 UTC"}) is None  # after every commit
    assert b.staleness("recon", {}) is None  # no date recorded: nothing to compare
