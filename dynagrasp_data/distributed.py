"""The ranks of a job launched several times over (``torchrun --nproc-per-node N [--nnodes M ...]``,
``accelerate launch``): which one this process is, how many there are, and a barrier between them.

``cache-chunks``, ``train`` and ``eval`` read the launcher's ``RANK`` / ``WORLD_SIZE``; without them a job is one
rank of one. The process group (gloo, so CPU machines join too) is made on first use.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def single_rank() -> Iterator[None]:
    """Inside, this process is a world of one (a job that one rank runs alone, such as ``train``'s closed-loop
    validation, must not wait on ranks that never join it)."""
    saved = {k: os.environ.get(k) for k in ("WORLD_SIZE", "RANK")}
    os.environ["WORLD_SIZE"], os.environ["RANK"] = "1", "0"
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def world_size() -> int:
    """How many ranks the launcher started (1 without one), read before any process group is made."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def ranks() -> tuple[int, int, Callable[[], None]]:
    """(rank, world size, barrier) of this process; the barrier does nothing in a world of one."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world == 1:
        return 0, 1, lambda: None
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return rank, world, dist.barrier
