"""Data-parallel training on the CPU: N processes of one thread each, gradients averaged.

Two single-threaded processes on half the batch each, started with jemalloc
(``training.allocator``), are the fastest way found to run a step on 2 cores: 5–7 % ahead of
one process on both (whose allocator is chosen before it starts), which they match on glibc
(docs/design.md, *Training*). Every process holds the same weights: they start from rank 0's, and each step
averages the gradients (one all-reduce of one flat buffer, gloo), so the identical optimizer
steps keep them identical.
"""
from __future__ import annotations

import ctypes
import datetime
import os
import signal
from pathlib import Path

import torch
import torch.distributed as dist

GROUP_TIMEOUT = datetime.timedelta(hours=2)
"""How long a process waits at a collective: rank 0 validates and saves checkpoints while the
others wait at the next step's all-reduce."""


PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal a process gets when the thread that started it exits."""


def die_with_parent() -> None:
    """Have this process sent SIGTERM when its parent dies (Linux; elsewhere nothing): a run
    whose parent is killed stops, rather than leaving its ranks training on the cores."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl here
        return
    if os.getppid() == 1:  # the parent died before the call: nothing will send the signal
        os.kill(os.getpid(), signal.SIGTERM)


def start(rank: int, processes: int, rendezvous: Path) -> None:
    """Join the group of ``processes`` through the file ``rendezvous`` (removed beforehand by
    the parent; every process of one run must name the same file)."""
    dist.init_process_group("gloo", init_method=f"file://{rendezvous.resolve()}", rank=rank,
                            world_size=processes, timeout=GROUP_TIMEOUT)


def stop() -> None:
    """Leave the group together: the barrier lets every rank finish its last collective before
    any rank tears its connections down (a rank destroying the group while a peer is still
    receiving its final broadcast can abort that process: "terminate called without an active
    exception", seen once in CI)."""
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def broadcast_parameters(model: torch.nn.Module) -> None:
    """Every process takes rank 0's parameters and buffers."""
    for tensor in list(model.parameters()) + list(model.buffers()):
        dist.broadcast(tensor.data, src=0)


def average_gradients(model: torch.nn.Module) -> None:
    """Replace each parameter's gradient by its mean over the processes."""
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()


def rank_zero_says(*values: float) -> list[float]:
    """``values`` as rank 0 has them, on every process (decisions every rank must share: the
    schedule's clock, when to validate, when to stop)."""
    tensor = torch.tensor(values, dtype=torch.float64)
    dist.broadcast(tensor, src=0)
    return tensor.tolist()
