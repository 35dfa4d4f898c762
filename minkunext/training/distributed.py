"""Multi-process training with torch.distributed (launched by ``torchrun``): every process embeds
its share of the global batch, the embeddings are all-gathered so the loss ranks each query
against the whole batch, and parameter gradients are summed once per step."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistContext:
    """This process's place in a process group (world_size 1: no group)."""

    rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def gather(self, local: torch.Tensor) -> torch.Tensor:
        """Rows of every process, in rank order (sizes may differ by process)."""
        if not self.enabled:
            return local
        n = torch.tensor([local.shape[0]], device=local.device)
        sizes = [torch.zeros_like(n) for _ in range(self.world_size)]
        dist.all_gather(sizes, n)
        sizes = [int(s) for s in sizes]
        padded = local.new_zeros((max(sizes),) + tuple(local.shape[1:]))
        padded[: local.shape[0]] = local
        parts = [torch.zeros_like(padded) for _ in range(self.world_size)]
        dist.all_gather(parts, padded.contiguous())
        return torch.cat([p[:s] for p, s in zip(parts, sizes)])

    def sum_gradients(self, model: nn.Module) -> None:
        """All-reduce (sum) every parameter gradient: the global batch's gradient everywhere."""
        if not self.enabled:
            return
        for p in model.parameters():
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)

    def broadcast_buffers(self, model: nn.Module) -> None:
        """Rank 0's BatchNorm statistics on every process (as DDP does)."""
        if not self.enabled:
            return
        for b in model.buffers():
            dist.broadcast(b, src=0)

    def broadcast_parameters(self, model: nn.Module) -> None:
        if not self.enabled:
            return
        for p in model.parameters():
            dist.broadcast(p.data, src=0)

    def any_flags(self, *flags: bool):
        """Each flag true on any process (so every process stops at the same batch)."""
        if not self.enabled:
            return flags
        t = torch.tensor([int(f) for f in flags])
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return tuple(bool(v) for v in t)

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def init_from_env(device: Optional[torch.device] = None) -> DistContext:
    """The context ``torchrun`` describes in RANK / WORLD_SIZE (nccl on CUDA, else gloo); a
    single-process context when they are absent."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if not dist.is_initialized():
        backend = "nccl" if device is not None and device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    return DistContext(dist.get_rank(), dist.get_world_size())


def local_device(requested: Optional[str]) -> torch.device:
    """``requested`` (checked as :func:`minkunext.embedding.default_device` checks it), or this
    process's GPU (LOCAL_RANK) when CUDA is available, else the CPU."""
    if requested:
        from ..embedding import default_device
        return default_device(requested)
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return torch.device("cuda", local)
    return torch.device("cpu")
