"""pipeline.stamps: a stage reruns when (and only when) its inputs or settings changed, and so does
everything downstream of it."""
import os

from pipeline.stamps import Stage, run_stages


def chain(tmp_path, calls, param=1):
    """a: src.txt -> a.txt; b: a.txt -> b.txt; c: other.txt -> c.txt."""
    def copy(src, dst, name):
        def fn():
            calls.append(name)
            dst.write_text(src.read_text() + name)
        return fn
    d = tmp_path
    return [Stage("a", d / ".stamp-a.json", copy(d / "src.txt", d / "a.txt", "a"), [d / "src.txt"], [d / "a.txt"], {"p": param}),
            lambda: Stage("b", d / ".stamp-b.json", copy(d / "a.txt", d / "b.txt", "b"), [d / "a.txt"], [d / "b.txt"]),
            Stage("c", d / ".stamp-c.json", copy(d / "other.txt", d / "c.txt", "c"), [d / "other.txt"], [d / "c.txt"])]


def ran(result):
    return [r["name"] for r in result if r["ran"]]


def touch_later(path, text):
    st = path.stat()
    path.write_text(text)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # coarse clocks: make the change visible


def test_stamps_skip_current_and_redo_downstream(tmp_path):
    (tmp_path / "src.txt").write_text("x")
    (tmp_path / "other.txt").write_text("y")
    calls = []
    assert ran(run_stages(chain(tmp_path, calls))) == ["a", "b", "c"]
    assert ran(run_stages(chain(tmp_path, calls))) == []  # everything current
    touch_later(tmp_path / "src.txt", "x2")
    assert ran(run_stages(chain(tmp_path, calls))) == ["a", "b"]  # a's input changed; c does not depend on it
    assert (tmp_path / "b.txt").read_text() == "x2ab"
    # a setting changed: a reruns; it wrote the same a.txt, so b stays current (contents are compared)
    assert ran(run_stages(chain(tmp_path, calls, param=2))) == ["a"]
    (tmp_path / "c.txt").unlink()
    assert ran(run_stages(chain(tmp_path, calls, param=2))) == ["c"]  # an output went missing
    touch_later(tmp_path / "a.txt", "hand-edited")
    assert ran(run_stages(chain(tmp_path, calls, param=2))) == ["b"]  # a hand edit is kept, b follows it
    assert (tmp_path / "a.txt").read_text() == "hand-edited"
    (tmp_path / ".stamp-c.json").write_text("{broken")
    assert ran(run_stages(chain(tmp_path, calls, param=2))) == ["c"]  # a damaged stamp: redo
    assert ran(run_stages(chain(tmp_path, calls, param=2), force=True)) == ["a", "b", "c"]


def test_a_failing_stage_keeps_earlier_outputs_and_reruns_next_time(tmp_path):
    (tmp_path / "src.txt").write_text("x")
    (tmp_path / "other.txt").write_text("y")
    calls = []
    run_stages(chain(tmp_path, calls))
    touch_later(tmp_path / "src.txt", "x3")
    stages = chain(tmp_path, calls)

    def boom():
        raise RuntimeError("interrupted")
    stages[0].fn = boom
    try:
        run_stages(stages)
    except RuntimeError:
        pass
    assert (tmp_path / "a.txt").read_text() == "xa"  # the earlier output is still there
    assert ran(run_stages(chain(tmp_path, calls))) == ["a", "b"]  # and the stage is not taken as current


def test_a_copied_or_moved_folder_stays_current(tmp_path):
    """Stamps name inputs relative to the session and compare contents, not mtimes or absolute
    paths: a copy (new mtimes, new path) and a move both find every stage current."""
    import shutil

    src = tmp_path / "one"
    src.mkdir()
    (src / "src.txt").write_text("x")
    (src / "other.txt").write_text("y")
    calls = []

    def stages(d):
        return [Stage(s.name, s.stamp, s.fn, s.inputs, s.outputs, s.params, root=d) if isinstance(s, Stage) else s
                for s in chain(d, calls)]
    assert ran(run_stages(stages(src))) == ["a", "b", "c"]
    copy = tmp_path / "copy"
    shutil.copytree(src, copy)  # copytree keeps mtimes; make them all new as a plain cp would
    for f in copy.iterdir():
        os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 5 * 10**9))
    assert ran(run_stages(stages(copy))) == []
    moved = tmp_path / "moved"
    src.rename(moved)
    assert ran(run_stages(stages(moved))) == []
    (moved / "src.txt").write_text("changed")
    assert ran(run_stages(stages(moved))) == ["a", "b"]


def test_code_digest_follows_the_source(tmp_path, monkeypatch):
    """The digest changes with a source file's content or name and ignores non-Python files."""
    import pipeline.stamps as stamps

    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(stamps, "CODE_ROOT", tmp_path)
    d0 = stamps.code_digest("pkg")
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    assert stamps.code_digest("pkg") == d0
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    d1 = stamps.code_digest("pkg")
    (tmp_path / "pkg" / "a.py").rename(tmp_path / "pkg" / "b.py")
    assert len({d0, d1, stamps.code_digest("pkg")}) == 3
