"""Faults and bad input, end to end (docs/reliability.md lists every case and its message).

Each case runs the real CLI in its own process on a fresh copy of one valid session (captured,
reconstructed, labelled and scored by the real pipeline), hashes every file before, and asserts the
exit code, exactly one `error:` line naming the file, no traceback, and that every file present
before is byte-for-byte unchanged (and no staging folder is left behind).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli as cli

REPO = Path(__file__).resolve().parents[1]
FRAMES = 30


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    """A session through every stage: 30 synthetic frames at a quarter of the L515's size."""
    from pipeline.demo import run_demo

    root = tmp_path_factory.mktemp("valid") / "s"
    run_demo(root, frames=FRAMES, scale=0.25)
    assert (root / "eval" / "scores.json").is_file()
    return root


@pytest.fixture()
def session(valid, tmp_path) -> Path:
    """A fresh copy of the valid session for one case."""
    dst = tmp_path / "s"
    shutil.copytree(valid, dst, symlinks=True)
    return dst


def hashes(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "cli.py", *map(str, args)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def error_lines(stderr: str) -> list[str]:
    lines = stderr.replace("\r", "\n").splitlines()
    return [ln[ln.index("error:"):] for ln in lines if "error:" in ln]


def assert_refused(r, *needles, code: int = 1) -> str:
    out = r.stderr + r.stdout
    assert r.returncode == code, out[-2000:]
    assert "Traceback" not in out, out[-3000:]
    errs = error_lines(r.stderr)
    assert len(errs) == 1, errs or out[-2000:]
    for n in needles:
        assert n in errs[0], (n, errs[0])
    return errs[0]


def assert_unchanged(before: dict, root: Path) -> None:
    """Every file present before is byte-for-byte the same (but .lock, whose text is the lock's own
    state: the holder's name while one holds it)."""
    after = hashes(root)
    changed = sorted(k for k, v in before.items() if after.get(k) != v and k != ".lock")
    assert not changed, f"changed or lost: {changed[:10]}"
    assert not list(root.rglob(".staging-*")), "a staging folder was left behind"


def edit_json(path: Path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d))


def wait_for(predicate, timeout_s: float = 120, what: str = "") -> None:
    t0 = time.monotonic()
    while not predicate():
        assert time.monotonic() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.05)


def lock_held(root: Path) -> bool:
    p = root / ".lock"
    return p.is_file() and p.stat().st_size > 0


# ---- session.json entries of the wrong type -------------------------------------------------
def _set_frame(i, key, value):
    return lambda d: d["frames"][i].__setitem__(key, value)


SESSION_CASES = {
    "frame not an object": (lambda d: d["frames"].__setitem__(3, 7), "frames[3]"),
    "null depth path": (_set_frame(2, "depth", None), "frames[2].depth"),
    "string index": (_set_frame(1, "index", "1"), "frames[1].index"),
    "duplicate index": (_set_frame(5, "index", 6), "frame index 6"),
    "ground_truth as a list": (lambda d: d.__setitem__("ground_truth", []), "ground_truth"),
    "NaN focal length": (lambda d: d["depth_camera"].__setitem__("fx_px", float("nan")), "NaN"),
    "string depth scale": (lambda d: d["depth_camera"].__setitem__("depth_scale_m", "0.001"), "depth_scale_m"),
}


@pytest.mark.parametrize("case", sorted(SESSION_CASES))
def test_bad_session_json_is_one_line(session, case):
    change, needle = SESSION_CASES[case]
    edit_json(session / "session.json", change)
    before = hashes(session)
    assert_refused(cli("recon", session), "session.json", needle)
    assert_refused(cli("gt", "labels", session), "session.json", needle)
    assert_unchanged(before, session)


# ---- settings -------------------------------------------------------------------------------
CONFIG_CASES = [
    ({"depth_max_m": "far"}, "[depth_max_m]: expected a number"),
    ({"depth_max_m": -0.5}, "[depth_max_m]: expected a number > 0"),
    ({"min_points": -3}, "[min_points]: expected a number > 0"),
    ({"loop_min_gap": -3}, "[loop_min_gap]: expected a number >= 0"),
    ({"icp_iterations": [30]}, "one value per stage"),  # zip would silently drop the fine stage
    ({"crop_x_m": [0.6, -0.6]}, "low <= high"),
    ({"voxel_size_m": 0}, "> 0"),
    ({"depth_min_m": 1.0, "depth_max_m": 0.5}, "must be below depth_max_m"),
    ({"no_such_setting": 1}, "unknown setting"),
]


def test_bad_settings_are_refused_before_any_work(session, tmp_path):
    before = hashes(session)
    for values, needle in CONFIG_CASES:
        cfg = tmp_path / "recon.json"
        cfg.write_text(json.dumps(values))
        assert_refused(cli("recon", session, "--config", cfg), str(cfg), needle)
    train = tmp_path / "train.json"
    train.write_text(json.dumps({"model": {"n_points": -5}}))
    assert_refused(cli("model", "train", "--out", tmp_path / "run", "--config", train), "[model.n_points]", "> 0")
    assert not (tmp_path / "run").exists()
    assert_unchanged(before, session)


# ---- a failed recon keeps the previous outputs ----------------------------------------------
def test_failed_recon_keeps_the_previous_outputs(session, tmp_path):
    cfg = tmp_path / "crop.json"
    cfg.write_text(json.dumps({"crop_x_m": [5.0, 6.0]}))  # a crop that removes everything
    before = hashes(session)
    assert_refused(cli("recon", session, "--config", cfg), "frames could be tracked", "earlier recon outputs kept")
    assert_unchanged(before, session)
    failed = json.loads((session / "recon" / "last_failure" / "trajectory.json").read_text())
    assert all(f["T_wc"] is None for f in failed["frames"])  # the failed run's reasons, beside the good outputs
    # a wrong depth scale (every reading 500x too far) fails the same way
    edit_json(session / "session.json", lambda d: d["depth_camera"].__setitem__("depth_scale_m", 0.125))
    before = {k: v for k, v in hashes(session).items() if "last_failure" not in k}  # that report is this run's
    assert_refused(cli("recon", session), "frames could be tracked")
    assert_unchanged(before, session)


# ---- a full disk and a failed writer --------------------------------------------------------
def test_full_disk_during_recon_keeps_the_mesh(session):
    before = hashes(session)
    r = cli("recon", session, fsize_limit=200_000)  # the mesh is ~1 MB here: its write fails midway
    assert_refused(r, "recon/mesh.ply", "earlier outputs were left as they were")
    assert r.stderr.count("RPly") <= 1  # Open3D's line per failed write is captured, quoted once
    assert_unchanged(before, session)


def test_full_disk_during_gt_labels_and_eval(session):
    before = hashes(session)
    assert_refused(cli("gt", "labels", session, fsize_limit=2000), "gt/")
    assert_unchanged(before, session)
    assert_refused(cli("eval", session, "--predictions", session / "eval" / "predictions.json", fsize_limit=2000),
                   "eval/")
    assert_unchanged(before, session)


def test_a_writer_that_fails_leaves_the_old_file(tmp_path):
    from core.io import write_with_temp

    target = tmp_path / "mesh.ply"
    target.write_bytes(b"good mesh")

    def truncated(p):  # writes part of the file, then reports failure (Open3D's way)
        Path(p).write_bytes(b"ply\n")
        return False
    for writer, verify in ((truncated, None), (lambda p: Path(p).write_bytes(b"ply\n"), lambda p: "0 of 9 triangles")):
        with pytest.raises(OSError) as e:
            write_with_temp(target, writer, verify)
        assert e.value.filename == str(target)
        assert target.read_bytes() == b"good mesh" and sorted(tmp_path.iterdir()) == [target]


def test_a_commit_killed_midway_is_rolled_back(tmp_path):
    """recover_staging undoes a half-finished swap (the process died between two renames)."""
    from core.io import StagedOutputs, recover_staging, write_json_atomic

    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "a.json").write_text("old a")
    (tmp_path / "out" / "b.json").write_text("old b")
    st = StagedOutputs(tmp_path, "x", ["out/a.json", "out/b.json", "out/c.json"])
    st.__enter__()
    for n in ("a", "b", "c"):
        st.staged(f"out/{n}.json").write_text(f"new {n}")
    write_json_atomic(st.dir / "plan.json", {"out/a.json": True, "out/b.json": True, "out/c.json": True})
    (st.dir / "backup" / "out").mkdir(parents=True)
    os.replace(tmp_path / "out" / "a.json", st.dir / "backup" / "out" / "a.json")
    os.replace(st.staged("out/a.json"), tmp_path / "out" / "a.json")  # ... and here the process died
    assert recover_staging(tmp_path) == ["x"]
    assert {p.name: p.read_text() for p in (tmp_path / "out").iterdir()} == {"a.json": "old a", "b.json": "old b"}
    assert not list(tmp_path.glob(".staging-*"))


# ---- read-only folders ----------------------------------------------------------------------
@contextmanager
def read_only(root: Path):
    """Make ``root`` read-only for this user: a read-only bind mount as root (permissions do not stop
    root), else chattr +i, else the write bits removed."""
    if os.geteuid() == 0:
        if subprocess.run(["mount", "--bind", root, root], capture_output=True).returncode == 0:
            try:
                subprocess.run(["mount", "-o", "remount,bind,ro", root], check=True, capture_output=True)
                yield
            finally:
                subprocess.run(["umount", root], check=True)
            return
        subprocess.run(["chattr", "-R", "+i", root], check=True, capture_output=True)
        try:
            yield
        finally:
            subprocess.run(["chattr", "-R", "-i", root], check=True)
        return
    modes = {p: p.stat().st_mode for p in [root, *root.rglob("*")]}
    for p in modes:
        p.chmod(modes[p] & ~0o222)
    try:
        yield
    finally:
        for p, m in modes.items():
            p.chmod(m)


def test_read_only_session_is_one_line(session):
    before = hashes(session)
    with read_only(session):
        for args in (["recon", session], ["gt", "labels", session],
                     ["eval", session, "--predictions", session / "eval" / "predictions.json"]):
            assert_refused(cli(*args), str(session), "writable")
    assert_unchanged(before, session)


# ---- two writers at once --------------------------------------------------------------------
HOLDER = """
import sys
from core.lock import session_lock
with session_lock(sys.argv[1], command="gapart eval " + sys.argv[1]):
    print("held", flush=True)
    sys.stdin.readline()
"""


def test_a_second_writer_is_refused_naming_the_holder(session):
    """A process holds the session's lock (the real lock, in its own process, for as long as the
    test says: no race with how fast a real stage runs); every writer command is refused at once,
    naming it, and with --wait one waits and then runs."""
    before = hashes(session)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(session)], cwd=REPO, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for args in (["recon", session], ["gt", "labels", session],
                     ["eval", session, "--predictions", session / "eval" / "predictions.json"],
                     ["gt", "part", session, "--name", "x", "--class", "slider_drawer", "--gapartnet-annotation",
                      session / "reference" / "link_annotation_gapartnet.json", "--link", "x"]):
            assert_refused(cli(*args), str(session), f"pid {holder.pid}", "gapart eval", "--wait")
        assert_unchanged(before, session)
        waiter = start("gt", "labels", session, "--wait")
        time.sleep(3)
        assert waiter.poll() is None  # still waiting for the holder
    finally:
        holder.communicate("\n", timeout=60)
    _, err = waiter.communicate(timeout=600)
    assert waiter.returncode == 0, err[-2000:]


def test_two_gt_labels_at_once_lose_no_mask(session, valid):
    """With --wait the second waits for the first; whichever order they run in, both succeed and
    every part keeps every mask (before, both deleted each other's staging folders)."""
    first = start("gt", "labels", session, "--wait")
    second = start("gt", "labels", session, "--wait")
    for p in (first, second):
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    masks = {k: v for k, v in hashes(session).items() if k.startswith("gt/masks/")}
    assert masks == {k: v for k, v in hashes(valid).items() if k.startswith("gt/masks/")}
    assert len(masks) > FRAMES  # several parts, most frames each


# ---- Ctrl-C and kill at several points ------------------------------------------------------
def _default_sigint():
    """A job started in the background by a non-interactive shell (as CI may start this suite)
    inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler: give the child
    the default disposition, as a terminal would."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Watched:
    """A CLI process whose stderr (its progress bars) is read as it runs, so a test can act at a
    point of the work rather than after a time: the verdict does not depend on the CPU's speed."""

    def __init__(self, *args):
        import threading

        self.p = subprocess.Popen([sys.executable, "cli.py", *map(str, args)], cwd=REPO, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, bufsize=0, preexec_fn=_default_sigint)
        self.err = ""
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        while chunk := self.p.stderr.read(256):
            self.err += chunk

    def wait_until(self, pattern: str, at_least: int = 0, timeout_s: float = 300) -> None:
        """Until ``pattern`` shows in stderr, with its group (a progress count) >= ``at_least``: tqdm
        skips counts between refreshes, so no exact count is waited for."""
        import re

        def seen():
            return any(int(m.group(1) or 0) >= at_least for m in re.finditer(pattern, self.err))
        wait_for(lambda: seen() or self.p.poll() is not None, timeout_s, pattern)
        assert self.p.poll() is None, f"finished before {pattern!r}: {self.err[-1500:]}"

    def finish(self, timeout_s: float = 300) -> int:
        self.p.wait(timeout=timeout_s)
        self.reader.join(timeout=10)
        return self.p.returncode


INTERRUPTS = {  # where: (command, the progress bar to watch, the count it must reach)
    "recon tracking": (["recon"], r"tracking:[^|]*\|[^|]*\| *(\d+)/30", 5),
    "recon fusion": (["recon"], r"fusion:[^|]*\|[^|]*\| *(\d+)/30", 5),
    "gt labels": (["gt", "labels"], r"labels:[^|]*\|[^|]*\| *(\d+)/30", 5),
    "eval segmenting": (["eval"], r"segment:[^|]*\|[^|]*\| *(\d+)/30", 10),
    "eval model": (["eval"], r"model:()", 0),
}


@pytest.mark.parametrize("where", list(INTERRUPTS))
def test_ctrl_c_leaves_everything_as_it_was(session, where):
    args, pattern, at_least = INTERRUPTS[where]
    before = hashes(session)
    w = Watched(*args, session)
    w.wait_until(pattern, at_least)
    w.p.send_signal(signal.SIGINT)
    assert w.finish() == 130, f"{where}: {w.err[-1500:]}"
    assert "Traceback" not in w.err and "interrupted" in w.err
    assert_unchanged(before, session)


def test_a_killed_recon_is_cleaned_up_by_the_next_run(session):
    before = hashes(session)
    w = Watched("recon", session)
    w.wait_until(*INTERRUPTS["recon fusion"][1:])
    w.p.kill()
    w.finish()
    left = {k: v for k, v in hashes(session).items() if not k.startswith(".staging-")}
    # killed before its commit: nothing replaced (.lock keeps the dead holder's name: harmless, the
    # kernel released the flock with the process)
    assert all(left.get(k) == v for k, v in before.items() if k != ".lock")
    assert (session / ".staging-recon").is_dir()  # what the killed run had staged is still there ...
    r = cli("gt", "labels", session)  # ... and any stage's next run clears it
    assert r.returncode == 0, r.stderr[-2000:]
    assert not list(session.glob(".staging-*"))


# ---- tracking failures are loud, recorded and flagged downstream ----------------------------
def swap_neighbours(d, at=(4, 12, 20)):
    """Frames out of capture order: three pairs of neighbours swapped in session.json."""
    f = d["frames"]
    for i in at:
        f[i], f[i + 1] = f[i + 1], f[i]


def test_frames_out_of_order_are_loud(session):
    """Three pairs of neighbours swapped: 24-degree jumps on this 30-frame orbit. Whether ICP then
    keeps half the frames varies with the CPU, so both outcomes are checked; each must be loud and
    name the cause, and a failure keeps the previous outputs."""
    edit_json(session / "session.json", swap_neighbours)
    before = hashes(session)
    r = cli("recon", session)
    if r.returncode == 0:
        assert "warning: tracking is poor" in r.stderr and "out of capture order" in r.stderr
    else:
        assert_refused(r, "could be tracked", "capture order")
        assert_unchanged(before, session)


def test_poor_tracking_is_recorded_and_every_label_flagged(session):
    """Time stamps that go backwards (frames 10 and 11 listed in the wrong order of time) make the
    verdict poor whatever ICP does: recon warns and records it, gt labels flags every frame."""
    def swap_stamps(d):
        f = d["frames"]
        f[10]["stamp_s"], f[11]["stamp_s"] = f[11]["stamp_s"], f[10]["stamp_s"]
    edit_json(session / "session.json", swap_stamps)
    r = cli("recon", session)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warning: tracking is poor" in r.stderr and "out of capture order" in r.stderr
    tracking = json.loads((session / "recon" / "trajectory.json").read_text())["summary"]["tracking"]
    assert tracking["verdict"] == "poor" and tracking["stamps_backwards"] == 1
    r = cli("gt", "labels", session)
    assert r.returncode == 0 and "every label is flagged" in r.stderr, r.stderr[-2000:]
    for f in (session / "gt" / "labels").glob("*.json"):
        frames = json.loads(f.read_text())["frames"]
        assert all(fr["flagged"] and any("tracking was poor" in x for x in fr["reasons"]) for fr in frames if fr["tracked"])


def test_relocalised_share_decides_the_verdict():
    """tracking_quality: more than max_lost_fraction of frames re-localised or dropped is poor."""
    from types import SimpleNamespace

    from recon import tracking_quality
    from recon.config import ReconConfig

    frames = [{"index": i, "stamp_s": 0.25 * i} for i in range(10)]
    s = type("S", (), {"frames": frames, "__len__": lambda self: len(frames)})()
    tracks = [SimpleNamespace(relocalised="against keyframe 0" if i in (3, 4) else None) for i in range(10)]
    poses = [None if i == 7 else np.eye(4) for i in range(10)]
    q = tracking_quality(s, tracks, poses, ReconConfig(max_lost_fraction=0.2))
    assert q["verdict"] == "poor" and q["relocalised_frames"] == [3, 4] and q["dropped_frames"] == [7]
    assert abs(q["lost_fraction"] - 0.3) < 1e-12
    assert tracking_quality(s, tracks, poses, ReconConfig(max_lost_fraction=0.3))["verdict"] == "ok"


# ---- stale and wrongly scaled inputs of eval ------------------------------------------------
def test_a_deleted_part_loses_its_labels(session):
    (session / "gt" / "parts" / "handle_0.json").unlink()
    before = hashes(session)
    r = cli("eval", session, "--predictions", session / "eval" / "predictions.json")
    assert_refused(r, "handle_0", "stale", "gt labels")
    assert_unchanged(before, session)
    assert cli("gt", "labels", session).returncode == 0
    assert not (session / "gt" / "labels" / "handle_0.json").exists()
    assert not (session / "gt" / "masks" / "handle_0").exists()
    assert (session / "gt" / "labels" / "handle_1.json").exists()


def test_predictions_in_millimetres_are_refused(session, tmp_path):
    pred = json.loads((session / "eval" / "predictions.json").read_text())
    for frames in pred["parts"].values():
        for f in frames:
            T = np.asarray(f["T_cp"])
            T[:3, 3] *= 1000
            f["T_cp"] = T.tolist()
    mm = tmp_path / "mm.json"
    mm.write_text(json.dumps(pred))
    before = hashes(session)
    assert_refused(cli("eval", session, "--predictions", mm), str(mm), "millimetres")
    assert_unchanged(before, session)


def test_eval_out_on_an_existing_file(session, tmp_path):
    f = tmp_path / "scores.txt"
    f.write_text("keep me")
    before = hashes(session)
    assert_refused(cli("eval", session, "--predictions", session / "eval" / "predictions.json", "--out", f), str(f))
    assert f.read_text() == "keep me"
    assert_unchanged(before, session)


# ---- every required option of every command is enforced ------------------------------------
def _commands(group, path=()):
    import click

    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, path + (name,))
        else:
            yield path + (name,), cmd


def test_every_required_option_is_enforced():
    """Each command run with all its required arguments and options but one required option exits
    2 with click's "Missing option" (typer 0.16 with click >= 8.2 ran the command with None)."""
    import click
    import typer.main
    from typer.testing import CliRunner

    from cli import app

    checked = 0
    for path, cmd in _commands(typer.main.get_command(app)):
        required = [p for p in cmd.params if p.required]
        args = [p for p in required if isinstance(p, click.Argument)]
        opts = [p for p in required if isinstance(p, click.Option)]
        for missing in opts:
            argv = [*path, *("x" for _ in args)]
            for o in opts:
                if o is not missing:
                    argv += [o.opts[0], "x"]
            r = CliRunner().invoke(app, argv)
            assert r.exit_code == 2 and "Missing option" in r.output and missing.opts[0] in r.output, (argv, r.output)
            checked += 1
    # gt object, model train/calibrate/release, run, batch...: 6 today (gt part's --name/--class and gt
    # pick's --reference/--out are optional with --web; test_gt_cli checks their one-line errors)
    assert checked >= 6
