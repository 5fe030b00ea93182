"""torchrun / DistributedDataParallel plumbing, a no-op in a single process.

`torchrun --nproc_per_node=N -m dad_ros.cli train ...` sets RANK / WORLD_SIZE / LOCAL_RANK;
everything else (the CLI, the config, the outputs) is the same as a single-process run.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from dad_ros.util import resolve_device


@dataclass(frozen=True)
class Dist:
    """Where a process sits in the job (rank, world size, local rank)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        """Whether more than one process takes part."""
        return self.world > 1

    @property
    def main(self) -> bool:
        """Whether this process writes files and logs."""
        return self.rank == 0


def init(device: str) -> tuple[Dist, torch.device]:
    """Join the process group torchrun describes (if any) and pick this process's device.

    Args:
        device: 'auto', 'cpu', 'cuda' or 'cuda:N'.

    Returns:
        (the process's place, its device).

    Raises:
        ConfigError: an unknown device name, or CUDA asked for where torch sees none.

    """
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    local = int(os.environ.get('LOCAL_RANK', '0'))
    dev = resolve_device(device)
    if dev.type == 'cuda' and (world > 1 or dev.index is None):
        # Under torchrun each process takes the GPU of its local rank, whatever cuda:N says.
        dev = torch.device('cuda', local if world > 1 else 0)
        torch.cuda.set_device(dev)
    info = Dist(rank, world, local)
    if info.enabled and not torch.distributed.is_initialized():
        backend = 'nccl' if dev.type == 'cuda' else 'gloo'
        torch.distributed.init_process_group(backend=backend)
    return info, dev


def shutdown(info: Dist) -> None:
    """Leave the process group."""
    if info.enabled and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def shard(n: int, info: Dist) -> NDArray[np.int64]:
    """Return the contiguous part of range(n) this process handles."""
    return np.array_split(np.arange(n), info.world)[info.rank]


def gather_rows(part: torch.Tensor, n: int, info: Dist) -> torch.Tensor:
    """Concatenate every process's `shard` rows back into [n, ...] (identity alone)."""
    if not info.enabled:
        return part
    sizes = [len(s) for s in np.array_split(np.arange(n), info.world)]
    pad = max(sizes)
    buf = torch.zeros((pad, *part.shape[1:]), dtype=part.dtype, device=part.device)
    buf[: len(part)] = part
    out = [torch.empty_like(buf) for _ in range(info.world)]
    torch.distributed.all_gather(out, buf)
    return torch.cat([o[:s] for o, s in zip(out, sizes, strict=True)])


def all_agree(flag: bool, info: Dist) -> bool:
    """True only when `flag` is true in every process: before a collective only some would run.

    A file another run writes between two ranks' checks (a shared cache) would otherwise send
    one rank into `gather_rows` and leave the other waiting forever.
    """
    if not info.enabled:
        return flag
    value = torch.tensor([int(flag)])
    if torch.distributed.get_backend() == 'nccl':
        value = value.cuda()
    torch.distributed.all_reduce(value, op=torch.distributed.ReduceOp.MIN)
    return bool(value.item())


def barrier(info: Dist) -> None:
    """Wait for every process (no-op alone)."""
    if info.enabled:
        torch.distributed.barrier()
