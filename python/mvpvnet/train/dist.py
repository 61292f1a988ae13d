"""torch.distributed helpers of training (:mod:`mvpvnet.train.trainer`): this process's rank, joining the
process group under ``torchrun``, and the minimum of a value over the ranks."""
from __future__ import annotations

import os

import torch
import torch.distributed as dist

__all__ = ["dist_info", "init_distributed", "all_reduce_min"]


def dist_info() -> tuple[int, int, int]:
    """(rank, world size, local rank) of this process; (0, 1, 0) outside a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
    return 0, 1, 0


def init_distributed() -> bool:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1). Returns whether we did."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or (dist.is_available() and dist.is_initialized()):
        return False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group(backend=backend)
    return True


def all_reduce_min(value, device) -> int | None:
    """The minimum of ``value`` (None = none seen) over the ranks; ``value`` itself outside a process group."""
    if not (dist.is_available() and dist.is_initialized()):
        return value
    v = torch.tensor([value if value is not None else 2 ** 62], dtype=torch.int64,
                     device=device if device.type == "cuda" else "cpu")
    dist.all_reduce(v, op=dist.ReduceOp.MIN)
    return int(v.item())
