"""Data-parallel training under ``torchrun``: one process per device, ``torch.distributed``.

``torchrun --nproc_per_node N ...`` starts N copies of a command with ``WORLD_SIZE``, ``RANK``
and ``LOCAL_RANK`` (and ``MASTER_ADDR`` / ``MASTER_PORT``) in their environment; ``from_env``
reads them (a plain run is rank 0 of a world of 1). ``session`` joins the process group for the
length of a run: gloo on the CPU, NCCL on CUDA (each process on ``cuda:LOCAL_RANK``, see
``device_for``). With a world of 1 nothing is initialised and every helper here is a no-op, so
single-process code paths stay exactly as they were.

The helpers (``barrier``, ``all_reduce_sum``, ``broadcast``) take tensors on any device: NCCL
needs CUDA tensors and gloo CPU ones, so they move there and back as the backend requires.
``sync_batchnorm`` makes batch normalisation use the statistics of the global batch (CUDA:
``torch.nn.SyncBatchNorm``; CPU: ``GlooSyncBatchNorm``, since torch's runs on GPUs only) and
``global_dropout`` makes every process draw the dropout mask of the global batch and keep its
slice: with both, a network with batch norm and dropout trained by N processes follows one
process on the same global batch.
Launch commands: docs/SCALE_OUT.md.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "World",
    "from_env",
    "device_for",
    "session",
    "barrier",
    "all_reduce_sum",
    "broadcast",
    "GlooSyncBatchNorm",
    "sync_batchnorm",
    "GlobalBatchDropout",
    "global_dropout",
]


@dataclass(frozen=True)
class World:
    """This process's place among the training processes (``size`` 1: a plain run)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that writes files, logs and shows progress."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    try:
        return int(value) if value.strip() else default
    except ValueError as exc:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from exc


def from_env() -> World:
    """The world torchrun describes in the environment (``World()`` outside torchrun)."""
    size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local = _env_int("LOCAL_RANK", rank)
    if size < 1 or not 0 <= rank < size:
        raise ValueError(f"RANK={rank} WORLD_SIZE={size}: need 0 <= RANK < WORLD_SIZE")
    return World(rank=rank, size=size, local_rank=local)


def device_for(device: str, world: World) -> torch.device:
    """The torch device of this process: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun
    (one GPU per process); an explicit ``cuda:K`` is refused there, it would put every process
    on the same GPU."""
    dev = torch.device(device)
    if dev.type == "cuda" and world.distributed:
        if dev.index is not None:
            raise ValueError(
                f"--device {device}: under torchrun pass --device cuda; each process takes "
                "cuda:LOCAL_RANK"
            )
        dev = torch.device("cuda", world.local_rank)
    return dev


@contextmanager
def session(device: torch.device, world: World | None = None) -> Iterator[World]:
    """Join the process group of ``world`` (default ``from_env()``) for the ``with`` block:
    backend NCCL when ``device`` is CUDA, else gloo. Does nothing for a world of 1; reuses a
    group the caller already initialised (and leaves it to the caller to destroy)."""
    world = world or from_env()
    if not world.distributed:
        yield world
        return
    if dist.is_initialized():
        if dist.get_world_size() != world.size or dist.get_rank() != world.rank:
            raise ValueError(
                f"process group of {dist.get_world_size()} (rank {dist.get_rank()}) does not "
                f"match WORLD_SIZE={world.size} RANK={world.rank}"
            )
        yield world
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
        dist.init_process_group("nccl", rank=world.rank, world_size=world.size, device_id=device)
    else:
        dist.init_process_group("gloo", rank=world.rank, world_size=world.size)
    try:
        yield world
    except BaseException:
        dist.destroy_process_group()
        raise
    # Leave together: a rank that tears its group down while a peer still talks to it can abort
    # that peer on exit (gloo; seen once under load as SIGABRT after a finished run).
    dist.barrier()
    dist.destroy_process_group()


def _comm_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def barrier(world: World) -> None:
    """Wait until every process gets here."""
    if not world.distributed:
        return
    if dist.get_backend() == "nccl":
        dist.barrier(device_ids=[torch.cuda.current_device()])
    else:
        dist.barrier()


def all_reduce_sum(t: torch.Tensor, world: World) -> torch.Tensor:
    """The elementwise sum of ``t`` over all processes (a new tensor on ``t``'s device; ``t``
    itself when the world is 1). Not differentiable: for counts and logged values."""
    if not world.distributed:
        return t
    buf = t.detach().to(_comm_device(), copy=True)
    dist.all_reduce(buf, op=dist.ReduceOp.SUM)
    return buf.to(t.device)


def broadcast(t: torch.Tensor, world: World, src: int = 0) -> torch.Tensor:
    """Rank ``src``'s ``t`` on every process (same shape and dtype everywhere; a new tensor on
    ``t``'s device; ``t`` itself when the world is 1)."""
    if not world.distributed:
        return t
    buf = t.detach().to(_comm_device(), copy=True)
    dist.broadcast(buf, src=src)
    return buf.to(t.device)


class _AllReduceSum(torch.autograd.Function):
    """All-reduce (sum) whose backward all-reduces the gradient too: the gradient of the sum
    of every process's loss with respect to an intermediate that all of them share."""

    @staticmethod
    def forward(ctx: Any, t: torch.Tensor) -> torch.Tensor:
        out = t.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        out = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out


def _all_reduce_grad(t: torch.Tensor) -> torch.Tensor:
    out = _AllReduceSum.apply(t)
    assert isinstance(out, torch.Tensor)
    return out


class GlooSyncBatchNorm(nn.BatchNorm2d):
    """``BatchNorm2d`` whose training statistics are those of the global batch, on any device
    (for the CPU / gloo, where ``torch.nn.SyncBatchNorm`` refuses to run).

    In training inside a process group of more than one: two differentiable all-reduces per
    call (per-channel sums, then squared deviations from the global mean; their backward
    all-reduces the gradients), normalisation by the global biased variance and running
    statistics updated as ``BatchNorm2d`` does (unbiased variance over the global count).
    Otherwise exactly ``BatchNorm2d``. Same parameters and buffers, so state dicts load
    either way.
    """

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(input)
        self._check_input_dim(input)
        c = input.shape[1]
        shape = (1, c, 1, 1)
        local = torch.cat([input.sum(dim=(0, 2, 3)), input.new_full((1,), input.numel() / c)])
        total = _all_reduce_grad(local)
        n = total[c].detach()
        mean = total[:c] / n
        dev = input - mean.view(shape)
        var = _all_reduce_grad((dev * dev).sum(dim=(0, 2, 3))) / n
        out = dev * torch.rsqrt(var + self.eps).view(shape)
        if self.weight is not None and self.bias is not None:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats and self.running_mean is not None:
            assert self.running_var is not None and self.num_batches_tracked is not None
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                if self.momentum is None:  # cumulative moving average
                    factor = 1.0 / float(self.num_batches_tracked)
                else:
                    factor = self.momentum
                unbiased = var.detach() * (n / (n - 1).clamp_min(1))
                self.running_mean.mul_(1 - factor).add_(mean.detach(), alpha=factor)
                self.running_var.mul_(1 - factor).add_(unbiased, alpha=factor)
        return out


def sync_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    """``module`` with every ``BatchNorm2d`` synchronised over the process group: CUDA
    ``torch.nn.SyncBatchNorm``, else ``GlooSyncBatchNorm``. The layers keep their parameters
    and buffers (the same tensors, so an optimiser built afterwards or before sees them) and
    state-dict keys; call it before wrapping the model in DistributedDataParallel."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    out = module
    if type(module) is nn.BatchNorm2d:
        out = GlooSyncBatchNorm(
            module.num_features, module.eps, module.momentum, module.affine,
            module.track_running_stats,
        )  # fmt: skip
        with torch.no_grad():
            if module.affine:
                out.weight, out.bias = module.weight, module.bias
            out.running_mean = module.running_mean
            out.running_var = module.running_var
            out.num_batches_tracked = module.num_batches_tracked
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, sync_batchnorm(child, device))
    return out


class GlobalBatchDropout(nn.Dropout):
    """``Dropout`` whose mask is this process's slice of a mask drawn for the global batch.

    In training inside a process group of more than one, every process draws the mask of the
    whole global batch (local batch x world size, all processes' batches being equally large)
    from its torch RNG, which every process seeded alike, and keeps the rows of its rank: on
    the CPU the very mask that ``F.dropout`` draws for the global batch in one process (same
    ``bernoulli_`` on the same shape), so the RNG also advances as there. Otherwise exactly
    ``Dropout``. (With CUDA one process's fused dropout kernel draws a different, equally
    random mask.)
    """

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if not (self.training and 0 < self.p < 1 and dist.is_initialized()
                and dist.get_world_size() > 1):  # fmt: skip
            return super().forward(input)
        n, rank, b = dist.get_world_size(), dist.get_rank(), input.shape[0]
        noise = torch.empty((b * n, *input.shape[1:]), dtype=input.dtype, device=input.device)
        noise = noise.bernoulli_(1 - self.p)[rank * b : (rank + 1) * b].div_(1 - self.p)
        return input.mul_(noise) if self.inplace else input * noise


def global_dropout(module: nn.Module) -> nn.Module:
    """``module`` with every ``nn.Dropout`` replaced by a ``GlobalBatchDropout`` of the same
    ``p`` (it has no parameters or buffers)."""
    if type(module) is nn.Dropout:
        out: nn.Module = GlobalBatchDropout(module.p, module.inplace)
        out.train(module.training)
        return out
    for name, child in module.named_children():
        module.add_module(name, global_dropout(child))
    return module
