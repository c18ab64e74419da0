"""torchrun / DistributedDataParallel helpers: one process per device, rank 0 writes logs and checkpoints."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from camless_wild.device import resolve_device


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup(device: str | None = None) -> DistInfo:
    """Reads torchrun's RANK / WORLD_SIZE / LOCAL_RANK; NCCL on CUDA, gloo on CPU. Under torchrun each process takes
    the GPU of its LOCAL_RANK; a --device the machine lacks is a ConfigError (device.resolve_device)."""

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device)
    use_cuda = dev.type == "cuda"
    if use_cuda:
        if world > 1:
            dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return DistInfo(rank, world, local, dev)


def all_true(flag: bool, info: DistInfo) -> bool:
    """True when the flag holds on every rank (so that all ranks skip a step together)."""
    if info.world == 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item() > 0.5)


def average_gradient(t: torch.Tensor, info: DistInfo) -> None:
    """Average t.grad over the ranks in place (for a parameter outside the DDP module)."""
    if info.world > 1 and t.grad is not None:
        dist.all_reduce(t.grad, op=dist.ReduceOp.SUM)
        t.grad /= info.world


def barrier(info: DistInfo) -> None:
    if info.world > 1:
        dist.barrier()


def cleanup() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
