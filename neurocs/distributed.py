"""Scaling out beyond one process on PyTorch's own distributed engine (docs/DESIGN.md §6).

Nothing here is home-made distribution: processes are started by ``torchrun`` (``torch.distributed.run``),
joined by ``torch.distributed.init_process_group`` from torchrun's environment (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT`` or a c10d rendezvous), backend **gloo on CPU, NCCL on
CUDA**; the training stages wrap their step in ``torch.nn.parallel.DistributedDataParallel``.

How each stage scales (the stage drivers read :class:`Shard` from ``StageContext.shard``):

* stage 1 / stage 3 (training, DDP): every rank draws the *same* global batch from the same seeded
  generators and computes its contiguous slice :func:`shard_range` of it; each rank's loss is its share of
  the global loss (global denominators), scaled by the world size so that DDP's gradient *average* is the
  gradient of the global loss. N processes with global batch G therefore see exactly the samples of one
  process with batch G. Only rank 0 writes checkpoints, metrics and the artifact; a resumed run loads rank
  0's checkpoint on every rank.
* stage 2 / stage 4 (frame-sharded): each shard handles a contiguous block of the fixed work units
  (stage 2: the fixed instance batches; stage 4: frames) and rank 0 merges the blocks into the one
  artifact, so the result does not depend on the number of shards. Stage 2 also runs as independent
  ``--shard i/n`` processes (several machines, one shared runs folder) whose parts a later run without
  ``--shard`` merges.

The artifact cache (keys, fresh/stale, publish) stays in :func:`neurocs.pipeline.run_pipeline`, on rank 0;
keys never depend on the number of processes.

Entry point under torchrun::

    torchrun --nproc_per_node N -m neurocs.distributed [--config F] [--set K=V ...] run --stages 1

(the same arguments as ``neurocs-pipeline``; :func:`torchrun_command` builds this line).
"""
from __future__ import annotations

import datetime
import os
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

__all__ = ["Shard", "parse_shard", "shard_range", "env_rank", "init_from_env", "current_shard", "apply_threads",
           "process_threads", "barrier",
           "broadcast_object", "all_gather_object", "all_reduce_sum", "torchrun_command", "main"]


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


# ----------------------------------------------------------------------------------------------------
# Launching
# ----------------------------------------------------------------------------------------------------
def torchrun_command(nproc: int, cli_args: Sequence[str], *, nnodes: int = 1, rdzv_endpoint: str = "",
                     python: str | None = None, launcher: str = "torchrun") -> list[str]:
    """The torchrun command line that runs ``neurocs.distributed`` with the given CLI arguments.

    nproc: processes per node (one per GPU); nnodes > 1 uses torchrun's c10d rendezvous at
    ``rdzv_endpoint`` (host:port of any node; run the same command on every node). nnodes == 1 uses
    ``--standalone`` (a local rendezvous on a free port). launcher "torchrun" prints the console script;
    "python" uses ``<python> -m torch.distributed.run`` (the same program, guaranteed to be this venv's)."""
    if nproc < 1:
        raise ValueError(f"--nproc {nproc}: need at least 1")
    if launcher == "python":
        head = [python or sys.executable, "-m", "torch.distributed.run"]
    else:
        head = ["torchrun"]
    if nnodes > 1:
        if not rdzv_endpoint:
            raise ValueError("several nodes need a rendezvous endpoint host:port (--rdzv-endpoint)")
        head += [f"--nnodes={nnodes}", "--rdzv_backend=c10d", f"--rdzv_endpoint={rdzv_endpoint}",
                 "--rdzv_id=neurocs"]
    else:
        head += ["--standalone", "--nnodes=1"]
    return head + [f"--nproc_per_node={nproc}", "-m", "neurocs.distributed", *cli_args]


def format_command(cmd: Sequence[str]) -> str:
    return " ".join(shlex.quote(str(c)) for c in cmd)


def cli_args_for(config_path: str | None, overrides: Sequence[str], command: Sequence[str]) -> list[str]:
    """neurocs-pipeline arguments for a torchrun worker: the config file (absolute), the overrides, the
    sub-command and its options."""
    out: list[str] = []
    if config_path:
        out += ["--config", str(Path(config_path).resolve())]
    for ov in overrides:
        out += ["--set", ov]
    return out + list(command)


def main(argv: Sequence[str] | None = None) -> int:
    """torchrun worker: join the process group (device from the config), then run the neurocs-pipeline
    command line given in argv; the ``run`` command sees the group through :func:`current_shard`."""
    import torch.distributed as dist

    from neurocs.cli import main as cli_main
    from neurocs.config import load_config
    from neurocs.pipeline import resolve_device

    argv = list(sys.argv[1:] if argv is None else argv)
    cfg_path, overrides = None, []
    for i, a in enumerate(argv[:-1]):           # the config file and every --set (group or sub-command)
        if a == "--config":
            cfg_path = argv[i + 1]
        elif a == "--set":
            overrides.append(argv[i + 1])
    if cfg_path is None and Path("pipeline.yaml").exists():
        cfg_path = "pipeline.yaml"
    device = resolve_device(load_config(cfg_path, overrides).run.device)
    init_from_env(device)
    import click
    try:
        rc = cli_main.main(args=argv, prog_name="neurocs.distributed", standalone_mode=False)
    except click.ClickException as e:
        e.show()
        rc = e.exit_code
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
