"""Multi-process training through torchrun (DDP): NCCL on CUDA, gloo on CPU.

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; without them the run is
a single process and every helper here is a no-op, so the trainer has one code path.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

# Validation runs on rank 0 while the others wait: a long validation must not trip the timeout.
PROCESS_GROUP_TIMEOUT = timedelta(hours=2)


@dataclass(frozen=True)
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_type: str) -> DistributedContext:
    """Join the process group torchrun describes (if any) and pick this process's GPU."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistributedContext()
    context = DistributedContext(int(os.environ["RANK"]), world_size, int(os.environ.get("LOCAL_RANK", "0")))
    if device_type == "cuda":
        torch.cuda.set_device(context.local_rank)
    dist.init_process_group("nccl" if device_type == "cuda" else "gloo", timeout=PROCESS_GROUP_TIMEOUT)
    return context


def cleanup_distributed(context: DistributedContext) -> None:
    if context.enabled and dist.is_initialized():
        dist.destroy_process_group()


def barrier(context: DistributedContext) -> None:
    if context.enabled:
        dist.barrier()


def all_reduce_sum(tensor: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """Sum over processes, in place (identity in a single process)."""
    if context.enabled:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def average_gradients(parameters: Iterable[nn.Parameter], context: DistributedContext) -> None:
    """Average the gradients DDP does not own (the loss weighting's parameters) over processes,
    so every process takes the same step and the learned weights stay identical."""
    if not context.enabled:
        return
    for parameter in parameters:
        if parameter.grad is not None:
            dist.all_reduce(parameter.grad, op=dist.ReduceOp.SUM)
            parameter.grad.div_(context.world_size)


def check_replicas_agree(parameters: Iterable[torch.Tensor], context: DistributedContext, what: str) -> None:
    """Raise if the processes' copies of ``parameters`` differ: each step must have been the same
    everywhere (DDP's averaged gradients, ``average_gradients`` for the rest). One scalar all-reduce."""
    if not context.enabled:
        return
    checksum = torch.stack([p.detach().double().sum() for p in parameters]).sum().reshape(1)
    low, high = checksum.clone(), checksum.clone()
    dist.all_reduce(low, op=dist.ReduceOp.MIN)
    dist.all_reduce(high, op=dist.ReduceOp.MAX)
    if low.item() != high.item():
        raise RuntimeError(
            f"rank {context.rank}: the processes' {what} differ (checksums {low.item()!r} .. {high.item()!r}); "
            "a parameter is updated outside DDP's gradient averaging"
        )


def wrap_model(model: nn.Module, context: DistributedContext, device: torch.device) -> nn.Module:
    if not context.enabled:
        return model
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)


def unwrap_model(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model
