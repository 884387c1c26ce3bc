"""Scaling out beyond one process on PyTorch's own distributed engine (docs/DESIGN.md §6).

Nothing here is home-made distribution: processes are started by ``torchrun`` (``torch.distributed.run``),
joined by ``torch.distributed.init_process_group`` from torchrun's environment (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR``/``MASTER_PORT`` or a c10d rendezvous), backend **gloo on CPU, NCCL on
CUDA**; the training stages wrap their step in ``torch.nn.parallel.DistributedDataParallel``.

How each stage scales (the stage drivers read :class:`neurocs.train.collective.Shard` from ``StageContext.shard``
and use the primitives of :mod:`neurocs.train.collective`):

* stage 1 / stage 3 (training, DDP): every rank draws the *same* global batch from the same seeded
  generators and computes its contiguous slice ``shard_range`` of it; each rank's loss is its share of
  the global loss (global denominators), scaled by the world size so that DDP's gradient *average* is the
  gradient of the global loss. N processes with global batch G therefore see exactly the samples of one
  process with batch G. Only rank 0 writes checkpoints, metrics and the artifact; a resumed run loads rank
  0's checkpoint on every rank.
* stage 2 / stage 4 (frame-sharded): each shard handles a contiguous block of the fixed work units
  (stage 2: the fixed instance batches; stage 4: frames) and rank 0 merges the blocks into the one
  artifact, so the result does not depend on the number of shards. Stage 2 also runs as independent
  ``--shard i/n`` processes (several machines, one shared runs folder) whose parts a later run without
  ``--shard`` merges.

The artifact cache (keys, fresh/stale, publish) stays in :func:`neurocs.run.pipeline.run_pipeline`, on rank 0;
keys never depend on the number of processes.

Entry point under torchrun::

    torchrun --nproc_per_node N -m neurocs.run.distributed [--config F] [--set K=V ...] run --stages 1

(the same arguments as ``neurocs-pipeline``; :func:`neurocs.run.launch.torchrun_command` builds this line).

Layering (docs/DESIGN.md §3): this module is the torchrun *worker*, at the top beside the CLI it
re-enters. The collective primitives the stages call are in :mod:`neurocs.train.collective` (the bottom
layer); the command-line builders in :mod:`neurocs.run.launch`.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

import click

from neurocs.run.cli import main as cli_main
from neurocs.train.collective import init_from_env
from neurocs.run.config import load_config
from neurocs.run.pipeline import resolve_device

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """torchrun worker: join the process group (device from the config), then run the neurocs-pipeline
    command line given in argv; the ``run`` command sees the group through :func:`neurocs.train.collective.current_shard`."""
    import torch.distributed as dist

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
    try:
        rc = cli_main.main(args=argv, prog_name="neurocs.run.distributed", standalone_mode=False)
    except click.ClickException as e:
        e.show()
        rc = e.exit_code
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
