"""Collective primitives of the stages: which part of the work a process does, and the few
torch.distributed calls the stages make (docs/DESIGN.md §3, §6). The bottom layer: imports nothing of
neurocs. Every function is a no-op (or the identity) for a world of one, so a single process runs the same
code as a torchrun rank.

How each stage uses them (the stage drivers read :class:`Shard` from ``StageContext.shard``):

* stage 1 / stage 3 (training, DDP): every rank draws the *same* global batch from the same seeded
  generators and computes its contiguous slice :func:`shard_range` of it with the global denominators
  (docs/DESIGN.md §5); rank 0 alone writes checkpoints, metrics and the artifact.
* stage 2 / stage 4 (frame-sharded): each shard handles a contiguous block of the fixed work units and
  rank 0 merges the blocks into the one artifact.

The process group itself is joined by :func:`init_from_env` from torchrun's environment (gloo on CPU,
NCCL on CUDA); the worker that calls it is :mod:`neurocs.run.distributed`.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

__all__ = ["Shard", "parse_shard", "shard_range", "env_rank", "init_from_env", "current_shard", "apply_threads",
           "process_threads", "barrier", "broadcast_object", "all_gather_object", "all_reduce_sum"]


@dataclass(frozen=True)
class Shard:
    """Which part of the work this process does."""
    index: int = 0          # this process's shard (the rank under torchrun)
    count: int = 1          # number of shards (the world size under torchrun)
    group: bool = False     # True: a torch.distributed process group joins the shards (torchrun)

    def __post_init__(self):
        if self.count < 1 or not 0 <= self.index < self.count:
            raise ValueError(f"shard {self.index}/{self.count}: need 0 <= index < count")

    @property
    def is_main(self) -> bool:
        """Rank 0 / shard 0: the process that writes shared files."""
        return self.index == 0

    @property
    def distributed(self) -> bool:
        """More than one process shares the work."""
        return self.count > 1

    def range(self, n: int) -> tuple[int, int]:
        """This shard's contiguous block [a, b) of n items (:func:`shard_range`)."""
        return shard_range(n, self.index, self.count)

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def parse_shard(text: str) -> Shard:
    """'i/n' (0-based i) -> Shard(i, n, group=False)."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: need 0 <= i < n")
    return Shard(i, n, False)


def shard_range(n: int, index: int, count: int) -> tuple[int, int]:
    """Contiguous block of shard ``index`` of ``count`` over n items: [n*i//c, n*(i+1)//c).
    The blocks of all shards tile [0, n) in order; sizes differ by at most one."""
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"shard {index}/{count}: need 0 <= index < count")
    return (n * index) // count, (n * (index + 1)) // count


# ----------------------------------------------------------------------------------------------------
# Process group
# ----------------------------------------------------------------------------------------------------
def env_rank() -> tuple[int, int, int] | None:
    """(rank, world size, local rank) from torchrun's environment, or None outside torchrun."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return None
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return rank, world, int(os.environ.get("LOCAL_RANK", rank))


def init_from_env(device: str) -> Shard:
    """Join the process group described by torchrun's environment variables.

    device: "cpu" -> backend gloo; "cuda" -> backend NCCL with ``torch.cuda.set_device(LOCAL_RANK)`` (so
    ``"cuda"`` means this rank's GPU everywhere after). Returns the Shard of this process (group=True).
    Outside torchrun (no RANK / WORLD_SIZE) returns Shard() without creating a group."""
    import torch
    import torch.distributed as dist

    env = env_rank()
    if env is None:
        return Shard()
    rank, world, local = env
    if not dist.is_available():
        raise RuntimeError("torch.distributed is not available in this torch build")
    if device.startswith("cuda"):
        torch.cuda.set_device(local)
        backend = "nccl"
    else:
        backend = "gloo"
    if not dist.is_initialized():
        # generous timeout: rank 0 alone writes previews / evaluates while the others wait at a barrier
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(hours=2))
    return Shard(dist.get_rank(), dist.get_world_size(), True)


def current_shard() -> Shard:
    """The Shard of this process from torch.distributed's state (Shard() when no group exists)."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return Shard(dist.get_rank(), dist.get_world_size(), True)
    return Shard()


def apply_threads(n: int) -> None:
    """This process's CPU thread count, n >= 1, for every pool that runs our work: torch's intra-op
    threads, numba's parallel loops (the CPU PnP, also inside stage 3's training step) and OpenCV."""
    import cv2
    import torch
    n = max(1, int(n))
    try:
        import numba
    except ImportError:          # numba is optional: the PnP then runs on torch
        numba = None
    if numba is not None:
        # first: starting numba's OpenMP pool resets the process's OpenMP thread count to
        # NUMBA_NUM_THREADS (all cores), which is torch's intra-op count too when torch uses the same
        # libgomp — set after it, torch keeps n (tests/test_distributed.py checks both)
        numba.set_num_threads(min(n, int(numba.config.NUMBA_NUM_THREADS)))
    torch.set_num_threads(n)
    cv2.setNumThreads(n)


def process_threads(num_threads: int, shard: Shard) -> int:
    """Threads for this process: ``run.num_threads`` (0 = every core) shared among the processes that
    torchrun started on this node (``LOCAL_WORLD_SIZE``), at least one each. Sharing matters: two
    stage-3 DDP processes on 2 cores, each with torch and numba pools of one thread per core, trained at
    4.9 crops/s instead of 44 (bench/bench_distributed.py)."""
    total = num_threads if num_threads > 0 else (os.cpu_count() or 1)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", "1")) if shard.group else 1
    return max(1, total // max(1, local))


def _grouped(shard: Shard) -> bool:
    return shard.group and shard.count > 1


def barrier(shard: Shard) -> None:
    """Wait for every rank (no-op without a process group)."""
    if _grouped(shard):
        import torch.distributed as dist
        dist.barrier()


def broadcast_object(obj: Any, shard: Shard, src: int = 0) -> Any:
    """Rank ``src``'s (picklable) object on every rank (identity without a process group)."""
    if not _grouped(shard):
        return obj
    import torch.distributed as dist
    box = [obj if shard.index == src else None]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_gather_object(obj: Any, shard: Shard) -> list:
    """[object of rank 0, object of rank 1, ...] on every rank ([obj] without a process group)."""
    if not _grouped(shard):
        return [obj]
    import torch.distributed as dist
    out: list = [None] * shard.count
    dist.all_gather_object(out, obj)
    return out


def all_reduce_sum(t, shard: Shard):
    """Sum of a tensor over ranks (a new tensor; t itself without a process group). On NCCL the tensor
    travels through this rank's GPU."""
    if not _grouped(shard):
        return t
    import torch
    import torch.distributed as dist
    dev = torch.device("cuda") if dist.get_backend() == "nccl" else torch.device("cpu")
    x = t.detach().to(dev, copy=True)
    dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x.to(t.device)
