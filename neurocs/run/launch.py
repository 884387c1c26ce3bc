"""torchrun command lines for ``neurocs-pipeline run --nproc N`` (docs/DESIGN.md §6): pure functions, no
process group. The worker these lines start is :mod:`neurocs.run.distributed`; the primitives the stages use
are in :mod:`neurocs.train.collective`.
"""
from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Sequence

__all__ = ["torchrun_command", "format_command", "cli_args_for"]


def torchrun_command(nproc: int, cli_args: Sequence[str], *, nnodes: int = 1, rdzv_endpoint: str = "",
                     python: str | None = None, launcher: str = "torchrun") -> list[str]:
    """The torchrun command line that runs ``neurocs.run.distributed`` with the given CLI arguments.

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
    return head + [f"--nproc_per_node={nproc}", "-m", "neurocs.run.distributed", *cli_args]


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
