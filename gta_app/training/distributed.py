"""Data-parallel training under torchrun: one process per device, each a disjoint shard of every global batch.

`torchrun --nproc-per-node N -m gta_app train ...` starts N copies of the command with
RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT set (`from_environment`). Every
rank draws the same global batch of `--batch-size` samples (the same seed, the same random
streams) and computes its contiguous share (`Ranks.shard`); its loss is its share of the
global batch's (`objective.BatchShard`: flow matching over the global batch size, the CoT
cross-entropy over the global batch's labelled tokens, each sample's noise and dropout from
its own seed). DDP averages the gradients, so each rank backpropagates world x its share and
every rank's AdamW takes the step one device takes on the whole batch: the global batch,
the seed and `--resume` mean what they mean on one device, and the model starts the same on
every rank (the seed, and DDP's broadcast of rank 0's weights).

Rank 0 alone writes the run directory, its checkpoints and the progress line; every rank
reads the run directory, so it must be on storage all ranks see (one machine, or a shared
mount). CUDA ranks use NCCL (rank r on `cuda:LOCAL_RANK`), CPU ranks gloo.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from gta_app.policy.checkpoint import LoadedCheckpoint
from gta_app.training.objective import BatchShard, Encoded, Objective, labelled_tokens

ENVIRONMENT = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
LAUNCH = "torchrun --nproc-per-node N -m gta_app train ..."
T = TypeVar("T")
LossFunction = Callable[[Sequence[Encoded], torch.Generator], dict[str, torch.Tensor]]


class LaunchError(ValueError):
    """Data-parallel training started wrongly; the message says how to start it."""


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes (one process: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def writer(self) -> bool:
        """Rank 0: the one process that writes the run directory and reports."""
        return self.rank == 0

    def device(self, device: str) -> str:
        """The device this rank trains on: each CUDA rank its LOCAL_RANK's GPU."""
        if self.world == 1 or device != "cuda":
            return device
        count = torch.cuda.device_count()
        if self.local_rank >= count:
            raise LaunchError(f"LOCAL_RANK {self.local_rank} needs CUDA device {self.local_rank} and this machine has "
                              f"{count}: start at most {count} processes per machine")
        return f"cuda:{self.local_rank}"

    def check_batch(self, batch_size: int, samples: int) -> None:
        """The global batch must split evenly (the loop draws min(batch size, samples))."""
        drawn = min(batch_size, samples)
        if drawn % self.world:
            what = f"--batch-size {batch_size}" if drawn == batch_size else f"the {samples} samples (fewer than --batch-size)"
            raise LaunchError(f"{what} is the global batch and must split evenly over the {self.world} processes: "
                              f"pass a --batch-size that is a multiple of {self.world}")

    def shard(self, items: Sequence[T]) -> list[T]:
        """This rank's contiguous share of a global batch."""
        share = len(items) // self.world
        return list(items[self.rank * share : (self.rank + 1) * share])

    def start(self, device: str) -> None:
        if self.world > 1:
            if device.startswith("cuda"):
                torch.cuda.set_device(self.local_rank)
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo", rank=self.rank,
                                    world_size=self.world)

    def stop(self) -> None:
        if self.world > 1 and dist.is_initialized():
            dist.destroy_process_group()

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def objective(self, objective: Objective, loaded: LoadedCheckpoint) -> LossFunction:
        """The loss of this rank's share of a global batch, its gradients averaged over the ranks by DDP."""
        return objective if self.world == 1 else _DataParallel(objective, loaded, self)

    def backward(self, loss: torch.Tensor) -> None:
        """DDP averages the ranks' gradients of world x their shares: the global batch's gradient."""
        (loss * self.world).backward()

    def total(self, losses: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """The global batch's losses, the sum of the ranks' shares."""
        values = torch.stack([v.detach() for v in losses.values()])
        if self.world > 1:
            dist.all_reduce(values)
        return dict(zip(losses, values.tolist()))


class _Trained(torch.nn.Module):
    """The trained modules as one for DDP, whose forward is the objective."""

    def __init__(self, objective: Objective, loaded: LoadedCheckpoint) -> None:
        super().__init__()
        self.vlm, self.head, self.truth = loaded.vlm, loaded.head, objective.truth
        self._objective = objective

    def forward(self, batch: Sequence[Encoded], generator: torch.Generator, shard: BatchShard) -> dict[str, torch.Tensor]:
        return self._objective(batch, generator, shard)


class _DataParallel:
    def __init__(self, objective: Objective, loaded: LoadedCheckpoint, ranks: Ranks) -> None:
        self.ranks, self.device = ranks, objective.device
        cuda = self.device.type == "cuda"
        self.module = DistributedDataParallel(_Trained(objective, loaded), device_ids=[self.device] if cuda else None)

    def __call__(self, batch: Sequence[Encoded], generator: torch.Generator) -> dict[str, torch.Tensor]:
        counts = torch.tensor([len(batch), sum(map(labelled_tokens, batch))], device=self.device)
        dist.all_reduce(counts)
        shard = BatchShard(self.ranks.rank * len(batch), int(counts[0]), int(counts[1]))
        return self.module(batch, generator, shard)


def from_environment(environ: Mapping[str, str] = os.environ) -> Ranks:
    """The ranks torchrun describes, one process when it set nothing; LaunchError when half set."""
    found = [name for name in ENVIRONMENT if environ.get(name)]
    if not found:
        return Ranks()
    missing = [name for name in ENVIRONMENT if name not in found]
    if missing:
        raise LaunchError(f"data-parallel training needs {', '.join(ENVIRONMENT)} (torchrun sets them all); "
                          f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} not set: start it with {LAUNCH}")
    try:
        rank, world, local_rank = (int(environ[name]) for name in ENVIRONMENT[:3])
    except ValueError:
        raise LaunchError(f"RANK, WORLD_SIZE and LOCAL_RANK must be whole numbers (got {environ['RANK']!r}, "
                          f"{environ['WORLD_SIZE']!r}, {environ['LOCAL_RANK']!r}): start it with {LAUNCH}") from None
    if world < 1 or not 0 <= rank < world or local_rank < 0:
        raise LaunchError(f"RANK {rank} of WORLD_SIZE {world} (LOCAL_RANK {local_rank}) is no place among the "
                          f"processes: start it with {LAUNCH}")
    return Ranks(rank, world, local_rank)
