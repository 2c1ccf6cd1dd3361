"""SAFAG training under torchrun (DistributedDataParallel, gloo on CPU): two processes train the same
global batches as one process (the same loss curve, to float rounding), only rank 0 writes or prints,
the checkpoint loads as a plain model, resume works under two processes and with another world size;
and the pieces that make this so (batch shares, the class-averaged loss terms) on their own."""
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import safag
from core.errors import ToolkitError
from safag import train
from safag.config import SafagConfig, TrainConfig
from safag.data import save_npz
from safag.distributed import World, rank_slice
from safag.losses import total_loss
from safag.net import SAFAG

REPO = Path(__file__).resolve().parents[1]
TINY_RECIPE = {"model": {"n_points": 64, "widths": [8, 8, 16, 16, 32], "head_dim": 32, "n_candidates": 8,
                         "noise_dim": 4, "support_num": 2},
               # the axis warm-up ends at step 3: both loss regimes are compared. w_score 0: the score term is
               # a cross-entropy towards the best candidate, an argmin; with the mean over K pulling the candidates
               # together two of them tie to rounding and the pick flips (measured: the logged term 4e-3 apart at
               # step 10 of two runs whose other parts agree to 2e-5, the poses 1.7e-4), a property of the loss
               # that would hide what DDP does; it stays logged, and out of the comparison (DISCRETE_PARTS)
               "train": {"batch_size": 8, "lr": 3e-3, "log_every": 1, "ckpt_every": 3, "warmup_axis_steps": 3,
                         "w_score": 0.0}}
FIRST, TOTAL = 6, 10  # two processes train FIRST steps, then resume (two processes again) to TOTAL

# Loss parts of the two-process run against the one-process run, absolute. Measured: 1.3e-6 over these
# 10 steps (7.6e-6 for the run resumed by one process; with the first checkpoints' losses, winner-takes-all
# and chordal: 8e-7, and 1e-5 over 12 steps) (float32 summation order: each rank sums its share,
# then the shares are summed over ranks, for the batch-norm statistics, the gradients and the logged
# means; the differences grow with the steps). 10x the larger. In a 10-step run of this model and data,
# per-rank batch-norm statistics (plain BatchNorm1d under DDP) gave 2e-2 to 6e-2 and per-share class
# counts in the loss up to 0.6: this tolerance tells them apart.
LOSS_TOL = 1e-4
# The trained models' poses (rotation entries, metres) on the training set, absolute: measured 1.2e-6
# (first losses: 8e-7, 1.8e-6 after 12 steps). Weights are not compared one by one: a bias that shifts all K scores alike has
# a zero gradient up to rounding, and Adam (dividing by the gradient's own RMS) moves it by ~lr per step.
POSE_TOL = 2e-5
BN_TOL = 1e-5  # running batch-norm statistics (the global batch's, GlobalBatchNorm1d): measured 1.2e-7 (first losses 2e-7, 6e-7)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tiny_set(path: Path, n: int = 24, n_stored: int = 96) -> None:
    """Random flat blobs in random poses, in load_npz's layout; classes of all three symmetry types."""
    rng = np.random.default_rng(0)
    cls = np.array([0, 1, 4, 7, 3, 2] * (n // 6))  # mirror, axis, none, axis, mirror, axis
    Q = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = Q, rng.normal(size=(n, 3)) * 0.05 + [0, 0, 0.6]
    pts = (rng.normal(size=(n, n_stored, 3)) * [0.05, 0.02, 0.01]) @ Q.transpose(0, 2, 1) + T[:, None, :3, 3]
    save_npz(path, {"points": pts.astype(np.float32), "T_cp": T, "cls": cls})


def _torchrun(tmp: Path, name: str, *train_args) -> Path:
    """`torchrun --nproc_per_node 2 cli.py model train ...` as a user runs it; each rank's output goes to
    its own file under the returned folder (LOCAL_RANK/stdout.log, stderr.log)."""
    logs = tmp / f"logs_{name}"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "--log-dir", str(logs), "--redirects", "3",
           "cli.py", "model", "train", "--data", str(tmp / "d.npz"), "--config", str(tmp / "recipe.json"), *train_args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env=env)
    rank_out = {p.relative_to(logs).as_posix(): p.read_text() for p in logs.rglob("*.log")}
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-2000:], rank_out)
    (attempt,) = {p.parent.parent for p in logs.rglob("stdout.log")}
    return attempt


def _log(run: Path) -> list:
    return [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Folders: "two" (2 processes to FIRST, resumed by 2 processes to TOTAL), "two_then_one" (the same
    first FIRST steps, resumed by one process), "one" (one process to FIRST, resumed by one process to
    TOTAL); and the torchrun attempt folders with the ranks' outputs."""
    tmp = tmp_path_factory.mktemp("ddp")
    _tiny_set(tmp / "d.npz")
    (tmp / "recipe.json").write_text(json.dumps(TINY_RECIPE))
    out_first = _torchrun(tmp, "first", "--out", str(tmp / "two"), "--steps", str(FIRST))
    shutil.copytree(tmp / "two", tmp / "two_then_one")
    # a time limit that is never reached: rank 0's decision is broadcast every step (no rank may hang)
    out_resume = _torchrun(tmp, "resume", "--out", str(tmp / "two"), "--steps", str(TOTAL), "--resume",
                           "--time-limit-min", "1000")
    # the same protocol in one process (resuming with more steps stretches the learning-rate schedule)
    cfg, tcfg = train.load_recipe(tmp / "recipe.json", steps=FIRST)
    train.run(tmp / "one", tmp / "d.npz", cfg, tcfg)
    for run in ("one", "two_then_one"):
        train.run(tmp / run, tmp / "d.npz", cfg, TrainConfig(steps=TOTAL), resume=True)
    return tmp, {"first": out_first, "resume": out_resume}


DISCRETE_PARTS = ("score",)  # an argmin's cross-entropy (TINY_RECIPE)


def _loss_diff(a: list, b: list) -> float:
    assert [r["step"] for r in a] == [r["step"] for r in b]
    return max(abs(x[k] - y[k]) for x, y in zip(a, b) for k in x if k not in ("step", "time_s", *DISCRETE_PARTS))


def test_two_processes_follow_the_one_process_loss_curve(runs):
    tmp, _ = runs
    one, two = _log(tmp / "one"), _log(tmp / "two")
    # one line per step, written once (by rank 0 only), continued by the resumed run
    assert [r["step"] for r in two] == list(range(1, TOTAL + 1))
    assert [r["step"] for r in one] == list(range(1, TOTAL + 1))
    assert _loss_diff(one, two) < LOSS_TOL
    # the world size may change on resume: the batches are shares of the same global batch
    assert _loss_diff(one, _log(tmp / "two_then_one")) < LOSS_TOL
    assert (tmp / "two" / "done.txt").read_text().startswith(f"{TOTAL} steps")


def test_only_rank_0_prints_and_the_checkpoint_loads_as_a_plain_model(runs):
    tmp, outs = runs
    for attempt in outs.values():
        assert "steps in" in (attempt / "0" / "stdout.log").read_text()
        assert "train:" in (attempt / "0" / "stderr.log").read_text()  # the progress bar
        assert "steps in" not in (attempt / "1" / "stdout.log").read_text()
        assert "train:" not in (attempt / "1" / "stderr.log").read_text()
    model = safag.load_model(tmp / "two" / "safag.pt")
    ref = safag.load_model(tmp / "one" / "safag.pt")
    a, b = model.state_dict(), ref.state_dict()
    assert a.keys() == b.keys()  # the plain module's names (no DDP "module." prefix)
    assert max(float((a[k] - b[k]).abs().max()) for k in a if "running_" in k) < BN_TOL
    data = train.load_npz(tmp / "d.npz")
    pts, cls = torch.as_tensor(data["points"][:, :64]), torch.as_tensor(data["cls"])
    with torch.no_grad():
        mine, theirs = model(pts, cls), ref(pts, cls)
    assert max(float((mine[k] - theirs[k]).abs().max()) for k in ("R_cp", "t_cp", "R_cand")) < POSE_TOL
    ck = torch.load(tmp / "two" / "safag.pt", weights_only=True)
    assert ck["meta"]["steps"] == TOTAL and ck["meta"]["processes"] == 2
    assert safag.predict(model, data["points"][0], "hinge_knob").shape == (4, 4)


def test_a_batch_not_divisible_by_the_world_size_is_refused():
    with pytest.raises(ToolkitError, match="batch_size 6 is not divisible by the 4 training processes"):
        rank_slice(6, World(rank=1, size=4))
    shares = [np.arange(12)[rank_slice(12, World(rank=r, size=3))] for r in range(3)]
    assert sorted(np.concatenate(shares).tolist()) == list(range(12)) and {len(s) for s in shares} == {4}


def test_shares_of_a_batch_are_its_samples_and_leave_the_stream_as_one_process(tmp_path):
    """Each rank draws the points of the whole global batch (so its rng stays the one process's) and
    keeps its share: the shares together are the one process's batch."""
    _tiny_set(tmp_path / "d.npz")
    data = train.load_npz(tmp_path / "d.npz")
    idx = np.arange(8)[::-1]
    rng = np.random.default_rng(3)
    full = train.batch_tensors(data, idx, 32, rng)
    after_full = rng.bit_generator.state
    for r in range(2):
        rng_r = np.random.default_rng(3)
        part = train.batch_tensors(data, idx, 32, rng_r, share=rank_slice(8, World(rank=r, size=2)))
        assert rng_r.bit_generator.state == after_full
        for p, f in zip(part, full):
            assert torch.equal(p, f[r::2])


def test_class_averaged_loss_terms_average_over_shares_to_the_global_batch():
    """The axis warm-up and mirror Chamfer terms average over a class subset: with the global batch's
    classes each share's loss is scaled so that the mean over shares is the whole batch's loss."""
    cfg = SafagConfig(**{**TINY_RECIPE["model"], "widths": (8, 8, 16, 16, 32)})
    tcfg = TrainConfig(warmup_axis_steps=10)
    torch.manual_seed(0)
    model = SAFAG(cfg).eval()  # eval: every sample's output is its own (batch-norm running statistics)
    rng = np.random.default_rng(0)
    cls = torch.tensor([0, 1, 1, 7, 3, 4, 2, 1])  # unequal axis/mirror counts in the two shares
    pts = torch.as_tensor(rng.normal(size=(8, 64, 3)) * [0.05, 0.02, 0.01] + [0, 0, 0.6], dtype=torch.float32)
    Q = torch.as_tensor(np.linalg.qr(rng.normal(size=(8, 3, 3)))[0], dtype=torch.float32)
    R, t = Q * torch.sign(torch.linalg.det(Q))[:, None, None], pts.mean(1)
    with torch.no_grad():
        out = model(pts, cls)
    for step in (0, 20):  # warm-up (the axis term) and after
        whole, parts = total_loss(out, pts, R, t, cls, cfg, tcfg, step)
        shares = [total_loss({k: v[s] for k, v in out.items()}, pts[s], R[s], t[s], cls[s], cfg, tcfg, step, cls)
                  for s in (slice(0, None, 2), slice(1, None, 2))]
        assert float((shares[0][0] + shares[1][0]) / 2) == pytest.approx(float(whole), rel=1e-5)
        for k in parts:
            assert (shares[0][1][k] + shares[1][1][k]) / 2 == pytest.approx(parts[k], rel=1e-5, abs=1e-7)


def test_gloo_binds_to_loopback_on_one_node(monkeypatch):
    """All ranks on this machine and no GLOO_SOCKET_IFNAME: gloo is told the loopback interface (it
    would otherwise bind where the host name resolves, which local connections may not reach);
    several nodes or the user's own choice: left alone."""
    from safag.distributed import gloo_interface_for_one_node, loopback_interface

    assert loopback_interface() == "lo"  # Linux names it so; the CI machines are Linux
    monkeypatch.delenv("GLOO_SOCKET_IFNAME", raising=False)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert gloo_interface_for_one_node() == "lo"
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")  # two nodes of one rank each
    assert gloo_interface_for_one_node() is None
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    monkeypatch.setenv("GLOO_SOCKET_IFNAME", "eth0")
    assert gloo_interface_for_one_node() is None
