"""Training on several processes (``torchrun``, docs/model.md "Training on several processes, GPUs or
nodes"): the process group, each rank's share of a global batch, and the few collectives
safag/train.py needs.

In one process (no torchrun, or a world of 1) no process group exists and every helper here is the
identity, so a single-process run computes exactly what it did before any of this existed.
"""
from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn

from core.errors import ToolkitError

TORCHRUN_ENV = ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")  # what torchrun sets beside WORLD_SIZE


@dataclass(frozen=True)
class World:
    """This process's place among the training processes; ``device`` is the torch device it trains on."""
    rank: int = 0
    size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def main(self) -> bool:
        """Rank 0: the one process that reads and writes the run folder, logs and prints."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ToolkitError(f"environment {name}={value!r}: expected an integer (torchrun sets it)") from None


def torchrun_world(device: str = "cpu") -> World:
    """The World the environment describes (torchrun's WORLD_SIZE, RANK, LOCAL_RANK; absent: one process).
    Under torchrun with ``device`` "cuda" each process takes the GPU cuda:LOCAL_RANK."""
    size = _env_int("WORLD_SIZE", 1)
    if size <= 1:
        return World(device=device)
    missing = [k for k in TORCHRUN_ENV if k not in os.environ]
    if missing:
        raise ToolkitError(f"WORLD_SIZE={size} but {', '.join(missing)} not set: start several processes with "
                           "torchrun (docs/model.md)")
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if device == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ToolkitError(f"LOCAL_RANK {local_rank} has no GPU (this node has {torch.cuda.device_count()}); "
                               "start at most one process per GPU (torchrun --nproc_per_node)")
        device = f"cuda:{local_rank}"
    return World(rank, size, local_rank, device)


def is_main_process() -> bool:
    """Whether this process is rank 0 (or the only one); readable before the process group exists,
    so the CLI can decide who shows the progress bar."""
    return _env_int("RANK", 0) == 0 or _env_int("WORLD_SIZE", 1) <= 1


def loopback_interface() -> str | None:
    """The loopback network interface's name ("lo" on Linux), or None where there is none."""
    import socket

    names = [name for _, name in socket.if_nameindex()]
    return next((n for n in names if n == "lo" or n.startswith("lo")), None)


def gloo_interface_for_one_node() -> str | None:
    """The interface gloo should bind to when every rank runs on this machine (torchrun's
    LOCAL_WORLD_SIZE == WORLD_SIZE) and the user chose none (GLOO_SOCKET_IFNAME): the loopback one.
    Gloo otherwise binds to the address the host name resolves to, which on some machines is an
    interface local connections cannot reach: the ranks then wait for each other until they time
    out. None: leave gloo's choice alone (several nodes, or the user's setting)."""
    if "GLOO_SOCKET_IFNAME" in os.environ:
        return None
    if _env_int("LOCAL_WORLD_SIZE", -1) != _env_int("WORLD_SIZE", 1):
        return None
    return loopback_interface()


@contextmanager
def process_group(device: str = "cpu"):
    """Yield this process's World. Under torchrun (WORLD_SIZE > 1) the default process group is set up
    first (gloo on CPU, nccl on CUDA) and destroyed afterwards, on error too; a group someone else set up
    is used as it is and left to them."""
    world = torchrun_world(device)
    if not world.distributed or dist.is_initialized():
        yield world
        return
    if world.device.startswith("cuda"):
        torch.cuda.set_device(world.device)  # nccl and broadcast_object_list use the current device
    else:
        iface = gloo_interface_for_one_node()
        if iface is not None:
            os.environ["GLOO_SOCKET_IFNAME"] = iface
    dist.init_process_group("nccl" if world.device.startswith("cuda") else "gloo",
                            rank=world.rank, world_size=world.size)
    try:
        yield world
    finally:
        dist.destroy_process_group()


def rank_slice(batch_size: int, world: World) -> slice:
    """This rank's share of a global batch of ``batch_size`` indices: every size-th from its rank, so the
    shares are disjoint, equal and together the whole batch (equal shares: DDP's mean over ranks of the
    per-sample-mean losses is then the global batch's mean)."""
    if batch_size % world.size:
        raise ToolkitError(f"train.batch_size {batch_size} is not divisible by the {world.size} training processes; "
                           f"use a multiple of {world.size} (the global batch is split evenly over them)")
    return slice(world.rank, None, world.size)


def mean_over_ranks(parts: dict, world: World) -> dict:
    """The mean over ranks of each float in ``parts`` (each rank's loss parts of its share): the global
    batch's figures, the same on every rank."""
    if not world.distributed:
        return parts
    v = torch.tensor(list(parts.values()), dtype=torch.float64, device=world.device)
    dist.all_reduce(v)
    return dict(zip(parts, (v / world.size).tolist()))


def rank0_decides(flag: bool, world: World) -> bool:
    """Rank 0's ``flag`` on every rank (an early stop that every rank takes at the same step)."""
    if not world.distributed:
        return flag
    v = torch.tensor([int(flag)], device=world.device)
    dist.broadcast(v, src=0)
    return bool(v.item())


def from_rank0(fn, world: World):
    """``fn()`` run on rank 0 alone, its result given to every rank; an error it raises is raised on every
    rank (so none waits for the others). Only rank 0 reads the run folder: other nodes need no copy of it."""
    if not world.distributed:
        return fn()
    box = [None]
    error = None
    if world.main:
        try:
            box = [("ok", fn())]
        except Exception as e:
            error, box = e, [("error", e if isinstance(e, ToolkitError) else f"{type(e).__name__}: {e}")]
    dist.broadcast_object_list(box, src=0)
    if error is not None:
        raise error
    kind, value = box[0]
    if kind == "error":
        raise value if isinstance(value, ToolkitError) else RuntimeError(f"rank 0 failed: {value}")
    return value


@contextmanager
def deaf_to_interrupts(world: World):
    """Ignore SIGINT inside (under torchrun only): after a Ctrl-C torchrun sends its workers a second
    SIGINT, which would cut rank 0's save short. One process is left as it was (a second Ctrl-C stops it)."""
    if not world.distributed:
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def termination_as_interrupt(world: World):
    """One process: SIGTERM (a scheduler's stop, `kill`) raises KeyboardInterrupt inside, so the run
    saves as it does on Ctrl-C (a job started in the background ignores SIGINT). Under torchrun the
    launcher owns the workers' signals: left as they are."""
    if world.distributed or threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks, differentiable: each rank's input gets the sum over ranks of the output's gradient."""

    @staticmethod
    def forward(ctx, x):
        x = x.clone()
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad):
        grad = grad.clone()
        dist.all_reduce(grad)
        return grad


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d that normalises by the statistics of the whole global batch (every rank's share of it
    pooled, differentiably), so a DDP step is the one-process step on the global batch, running
    statistics included. torch.nn.SyncBatchNorm does the same on GPUs only (it refuses CPU tensors, so
    gloo). Input (B, C) or (B, C, L); every rank's B must be the same (rank_slice's shares are)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized()):
            return super().forward(x)
        dims = [0] + list(range(2, x.dim()))
        shape = [1, -1] + [1] * (x.dim() - 2)
        n = x.numel() // x.shape[1] * dist.get_world_size()
        mean = _AllReduceSum.apply(x.sum(dims)) / n
        xc = x - mean.view(shape)
        var = _AllReduceSum.apply((xc * xc).sum(dims)) / n  # two passes: no cancellation for a large mean
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.lerp_(mean, m)
                self.running_var.lerp_(var * (n / max(n - 1, 1)), m)  # unbiased, as nn.BatchNorm1d keeps it
        y = xc * torch.rsqrt(var + self.eps).view(shape)
        return y * self.weight.view(shape) + self.bias.view(shape) if self.affine else y


def global_batchnorm(module: nn.Module) -> nn.Module:
    """Replace every nn.BatchNorm1d in ``module`` (in place) by a GlobalBatchNorm1d holding the very same
    parameter and buffer tensors (an optimiser built on them still works, state-dict keys are unchanged,
    so a checkpoint loads into the plain model). Returns ``module``."""
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm1d:
            new = GlobalBatchNorm1d(child.num_features, child.eps, child.momentum, child.affine,
                                    child.track_running_stats)
            new._parameters, new._buffers = child._parameters, child._buffers
            new.train(child.training)
            setattr(module, name, new)
        else:
            global_batchnorm(child)
    return module


def data_parallel(model: nn.Module, world: World, find_unused_parameters: bool = False) -> nn.Module:
    """``model`` itself in one process; else its global-batch-norm form wrapped in DistributedDataParallel
    (gradients averaged over ranks in backward). The plain module stays ``model``: save that one."""
    if not world.distributed:
        return model
    global_batchnorm(model)
    cuda = world.device.startswith("cuda")
    return nn.parallel.DistributedDataParallel(model, device_ids=[world.local_rank] if cuda else None,
                                               find_unused_parameters=find_unused_parameters)
