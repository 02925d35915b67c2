"""torch DistributedDataParallel helpers: the training stages run unchanged under torchrun.

Under ``torchrun --nproc_per_node N`` (RANK/WORLD_SIZE set), ``setup`` starts a
process group (NCCL on CUDA, gloo on CPU); each rank draws its own share of
every step's batch, gradients are averaged by DDP, and only rank 0 writes
checkpoints and logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1


def is_main_process() -> bool:
    """True outside torchrun and on rank 0 (usable before the process group exists)."""
    return int(os.environ.get("RANK", "0")) == 0


def setup(device: torch.device) -> World:
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) < 2:
        return World()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    world = World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    if device.type == "cuda":
        torch.cuda.set_device(world.local_rank)
    return world


def wrap(model: nn.Module, world: World, device: torch.device) -> nn.Module:
    if not world.distributed:
        return model
    ids = [world.local_rank] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=ids)


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def shard(rows, world: World):
    """This rank's share of a step's sample rows (every rank draws the same rows, then slices)."""
    return rows[world.rank :: world.size] if world.distributed else rows


def barrier(world: World) -> None:
    if world.distributed:
        dist.barrier()


def teardown(world: World) -> None:
    if world.distributed and dist.is_initialized():
        dist.destroy_process_group()
