"""torchrun set-up shared by the training loops: one process per rank, gloo on CPU, NCCL on CUDA."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class DistContext:
    """This process's place in a (possibly single-process) run."""

    rank: int
    world: int
    local_rank: int
    device: str

    @property
    def distributed(self) -> bool:
        return self.world > 1


def start(device: str) -> DistContext:
    """Read torchrun's RANK / WORLD_SIZE / LOCAL_RANK and, with several ranks, join the process
    group (a CUDA device becomes this rank's local GPU)."""
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        if device.startswith("cuda"):
            device = f"cuda:{local_rank}"
            torch.cuda.set_device(device)
    return DistContext(rank, world, local_rank, device)


def finish(ctx: DistContext) -> None:
    """Wait for every rank, then leave the process group."""
    if ctx.distributed:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
