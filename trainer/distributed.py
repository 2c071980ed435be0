"""Data parallelism across processes started by torchrun (gloo on CPU, NCCL on GPU).

Gradients are all-reduced by hand after backward (coalesced into one flat buffer per
call) instead of wrapping the model in DistributedDataParallel: every method, including
EWC's penalty and PackNet's gradient masks, then sees the same averaged gradient a
single process would compute on the whole global batch.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world > 1


def init_from_env() -> DistInfo:
    """Join the process group torchrun describes in the environment; single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(device=torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
    rank = int(os.environ["RANK"])
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device, backend = torch.device("cuda", local), "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return DistInfo(rank, world, device)


def shutdown(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def all_reduce_sum(info: DistInfo, value: torch.Tensor) -> torch.Tensor:
    if info.enabled:
        value = value.clone()
        dist.all_reduce(value, op=dist.ReduceOp.SUM)
    return value


def all_reduce_grads(info: DistInfo, params: list[torch.nn.Parameter]) -> None:
    """Sum gradients over ranks (losses are pre-scaled so the sum is the global mean)."""
    if not info.enabled:
        return
    for p in params:  # the flat buffer must have the same layout on every rank
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    grads = [p.grad for p in params]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset: offset + n].view_as(g))
        offset += n


@torch.no_grad()
def broadcast_params(info: DistInfo, params: list[torch.Tensor]) -> None:
    """Make every rank start from rank 0's weights."""
    if info.enabled:
        for p in params:
            dist.broadcast(p.data, src=0)
