"""The scaffold shared by the training loops of stages 1 and 3 (docs/DESIGN.md §5).

A loop owns its math (what one step computes); this owns what every loop needs around it, once:

* **resume**: rank 0 decides whether ``checkpoint.pt`` exists; every rank loads rank 0's file;
* **checkpoints**: written atomically by rank 0 (:mod:`neurocs.utils.atomic`), deleted when the artifact is done;
* **logging**: :meth:`TrainingRun.log` is the one place metrics are emitted — rank 0 appends a line to
  ``metrics.jsonl`` and passes ``(step, scalars)`` to every plugged-in writer (e.g. TensorBoard). A resumed
  run first drops the lines after its checkpoint, so the file equals an uninterrupted run's;
* **DDP**: :meth:`TrainingRun.wrap` wraps the loss module in ``DistributedDataParallel`` under torchrun and
  returns it unchanged for a world of one (the same loop runs either way);
* **one test hook**: ``on_progress(unit)`` is called after each unit of work (stage 1: step, stage 3: epoch)
  once its checkpoint is written; tests simulate a kill by raising from it. Production code never
  simulates a kill.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from neurocs.train import collective as C
from neurocs.utils.atomic import atomic_torch_save, atomic_write_text
from neurocs.utils.errors import DamagedFileError, with_filename

__all__ = ["ProgressHook", "MetricsWriter", "TrainingRun", "global_terms"]

ProgressHook = Callable[[int], None]          # on_progress(unit): after each saved unit of work (tests)
MetricsWriter = Callable[[int, dict], None]   # writer(step, scalars): receives every log() call on rank 0


@dataclass
class TrainingRun:
    """One training run in ``work_dir`` on this process's ``shard``."""
    work_dir: Path
    shard: C.Shard = C.Shard()
    step_key: str = "step"                      # the unit's name in metrics.jsonl ("step", "epoch")
    on_progress: ProgressHook | None = None
    writers: Sequence[MetricsWriter] = ()
    checkpoint_name: str = "checkpoint.pt"
    metrics_name: str = "metrics.jsonl"
    _resumed: bool = field(default=False, init=False)

    def __post_init__(self):
        self.work_dir = Path(self.work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)

    @property
    def checkpoint_path(self) -> Path:
        return self.work_dir / self.checkpoint_name

    @property
    def metrics_path(self) -> Path:
        return self.work_dir / self.metrics_name

    @property
    def main(self) -> bool:
        return self.shard.is_main

    # -- resume / checkpoints --------------------------------------------------------------------------
    def resume(self, load: Callable[[dict], int], map_location="cpu") -> int | None:
        """If rank 0 has a checkpoint, every rank loads it and calls ``load(state)``, which restores the
        loop's objects and returns the units already done; the metrics log is cut to them. Without a
        checkpoint an old metrics log is removed. Returns the units done, or None (fresh start)."""
        import torch
        done = None
        if C.broadcast_object(self.checkpoint_path.exists(), self.shard):
            try:
                state = torch.load(self.checkpoint_path, map_location=map_location, weights_only=True)
            except Exception as e:  # noqa: BLE001
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise DamagedFileError(f"{self.checkpoint_path}: unreadable resumable checkpoint (half-written or "
                                       f"damaged: {first}); delete it (the stage then starts over) or run the stage "
                                       f"with --force") from None
            done = int(load(state))
            if self.main:
                self._truncate_log(done)
        elif self.main and self.metrics_path.exists():
            self.metrics_path.unlink()
        C.barrier(self.shard)
        return done

    def save(self, state: dict) -> None:
        """Rank 0 writes the resumable state atomically."""
        if self.main:
            atomic_torch_save(state, self.checkpoint_path)

    def finish(self) -> None:
        """The artifact is written: the resumable state is no longer needed."""
        if self.main:
            self.checkpoint_path.unlink(missing_ok=True)

    def progress(self, unit: int) -> None:
        """Call after unit ``unit`` is done and saved (every rank waits for rank 0's files first)."""
        C.barrier(self.shard)
        if self.on_progress is not None:
            self.on_progress(unit)

    # -- logging --------------------------------------------------------------------------------------
    def log(self, step: int, scalars: dict[str, Any]) -> None:
        """The one place metrics are emitted: rank 0 appends ``{step_key: step, **scalars}`` to the metrics
        log and hands (step, scalars) to each writer (values may also be nested dicts: writers skip what
        they cannot plot)."""
        if not self.main:
            return
        try:
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps({self.step_key: step, **scalars}) + "\n")
        except OSError as e:        # a full disk's write() names no file
            raise with_filename(e, self.metrics_path) from e
        for w in self.writers:
            w(step, scalars)

    def records(self) -> list[dict]:
        """The metrics log's lines (rank 0's file)."""
        if not self.metrics_path.exists():
            return []
        return [json.loads(s) for s in self.metrics_path.read_text().splitlines() if s.strip()]

    def _truncate_log(self, done: int) -> None:
        keep = [r for r in self.records() if r.get(self.step_key, 0) <= done]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in keep))

    # -- DDP ----------------------------------------------------------------------------------------------
    def wrap(self, module, device):
        """``DistributedDataParallel(module)`` under torchrun with more than one rank, else ``module``.
        find_unused_parameters: a rank's share may leave some parameters without any gradient (stage 1's
        basis grids on a share without a high-quality instance), exactly like a single-process batch."""
        if not (self.shard.group and self.shard.distributed):
            return module
        import torch
        from torch.nn.parallel import DistributedDataParallel as DDP
        cuda = torch.device(device).type == "cuda"
        return DDP(module, device_ids=[torch.cuda.current_device()] if cuda else None, find_unused_parameters=True)


def global_terms(share, shard: C.Shard) -> np.ndarray:
    """Sum over ranks of each rank's share [T] of the loss terms (float64); the share itself for one rank."""
    return C.all_reduce_sum(share.detach().double().cpu(), shard).numpy()
