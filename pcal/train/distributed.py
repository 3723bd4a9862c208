"""Several processes (torchrun): who this process is, and the few collective steps pcal needs."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Ranks:
    """This process's rank among ``world`` processes (rank 0 writes files)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """Whether this is rank 0."""
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every process (nothing to do alone)."""
        if self.world > 1:
            dist.barrier()

    def shard(self, items: list) -> list:
        """This rank's share of ``items`` (every world-th, from its rank)."""
        return items[self.rank::self.world]

    def total(self, values: list[float]) -> list[float]:
        """The sum over processes of each of ``values``."""
        if self.world == 1:
            return list(values)
        tensor = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(tensor)
        return tensor.tolist()


#: The ranks of a run in one process.
ALONE = Ranks()


def start(device_name: str) -> tuple[Ranks, str]:
    """Join the process group torchrun set up (gloo on CPU, nccl on CUDA), if any.

    Returns the ranks and the device name for this process (``cuda:LOCAL_RANK`` on CUDA).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return ALONE, device_name
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_name == "cuda" else "gloo")
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_name == "cuda":
        torch.cuda.set_device(local)
        device_name = f"cuda:{local}"
    return Ranks(dist.get_rank(), dist.get_world_size()), device_name


def stop(ranks: Ranks) -> None:
    """Leave the process group."""
    if ranks.world > 1 and dist.is_initialized():
        dist.destroy_process_group()
