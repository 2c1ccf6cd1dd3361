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


def test_a_comment_or_docstring_change_is_not_a_code_change():
    """Only code makes a figure stale: the same program with other comments and docstrings is equal,
    a changed value is not."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_benchmarks_md", REPO / "benchmarks" / "build_benchmarks_md.py")
    b = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(b)
    old = 'def f(x):\n    """Old words."""\n    return x + 1  # one\n\nVOXEL = 0.035  # 12 mm: too small\n'
    new = 'def f(x):\n    """New words, longer."""\n    return x + 1\n\nVOXEL = 0.035  # 12 mm: too large\n'
    assert b.program_of(old) == b.program_of(new)
    assert b.program_of(old) != b.program_of(old.replace("0.035", "0.030"))
    assert b.program_of("def (") is None
