"""TensorBoard event files beside a stage's ``metrics.jsonl`` (torch's ``SummaryWriter``).

``tensorboard --logdir runs/`` then shows every run's stage-1 and stage-3 curves (losses, learning rate,
throughput, validation metrics) and a few image panels. The event files live in the stage's artifact
folder (``runs/<run>/<stage>/<key>/events.out.tfevents.*``; while a stage trains that folder is
``.<key>.partial/``, so TensorBoard shows the run under that name until it is published).

Writing needs the ``tensorboard`` package (``pip install -e .[tensorboard]``; it is in the ``test`` extra
that ``make`` installs: about 80 MB and 25 s of install, against a 2 GB environment). Without it, or
with ``NEUROCS_TENSORBOARD=0``, :func:`open_board` returns a board that writes nothing, and says so
once. The writer is opened at the first logged step with ``purge_step`` = that step: after a kill and
resume TensorBoard drops the killed run's events at or after it, so the curves show each step once.

A board is a :data:`neurocs.train.training.MetricsWriter` (``board(step, scalars)``): pass it in a training
run's ``writers``; it is passed explicitly to whoever logs (no global writer).
"""
from __future__ import annotations

import math
import os
import sys
import warnings
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["Board", "open_board", "available", "flat_scalars"]

_said_missing = False


def available() -> bool:
    """True when torch's SummaryWriter can write (the tensorboard package is importable)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        return True
    except ImportError:
        return False


def flat_scalars(d: Mapping, prefix: str = "", sep: str = "/") -> dict[str, float]:
    """Finite numbers of a nested dict as ``{"a/b": float}`` (bools, strings, None and NaN/inf skipped)."""
    out: dict[str, float] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flat_scalars(v, key + sep, sep))
        elif isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)):
            if math.isfinite(float(v)):
                out[key] = float(v)
    return out


class Board:
    """Scalars and images of one training run into ``folder``; writes nothing when ``folder`` is None.

    ``make_writer(folder, purge_step)`` creates the SummaryWriter lazily, at the first write."""

    def __init__(self, folder: Path | None = None, make_writer=None):
        self.folder = folder
        self._make = make_writer
        self.writer = None
        self.closed = False

    @property
    def enabled(self) -> bool:
        return self.folder is not None and self._make is not None and not self.closed

    def _get(self, step: int):
        if self.writer is None and self.enabled:
            self.writer = self._make(self.folder, int(step))
        return self.writer

    def __call__(self, step: int, scalars: Mapping) -> None:
        """The :data:`neurocs.train.training.MetricsWriter` interface."""
        self.scalars(step, scalars)

    def scalars(self, step: int, values: Mapping, prefix: str = "", skip=("step", "epoch")) -> int:
        """Every finite number of ``values`` (nested dicts flattened to ``a/b``) at ``step``, tagged
        ``prefix + key``; keys in ``skip`` are left out. Returns how many were written."""
        vals = flat_scalars({k: v for k, v in values.items() if k not in skip}, prefix)
        w = self._get(step) if vals else None
        if w is None:
            return 0
        for tag, v in vals.items():
            w.add_scalar(tag, v, int(step))
        return len(vals)

    def image(self, tag: str, image: np.ndarray, step: int = 0) -> None:
        """One RGB uint8 image ``[H, W, 3]`` (or grey ``[H, W]``)."""
        if not self.enabled:
            return
        a = np.asarray(image)
        if a.dtype != np.uint8:
            raise ValueError(f"tb image {tag!r}: expected uint8, got {a.dtype}")
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, -1)
        if a.ndim != 3 or a.shape[2] not in (3, 4):
            raise ValueError(f"tb image {tag!r}: expected [H, W, 3], got {a.shape}")
        self._get(step).add_image(tag, a[..., :3], int(step), dataformats="HWC")

    def image_files(self, prefix: str, paths, step: int = 0, limit: int = 4) -> int:
        """PNG files (at most ``limit``) as images tagged ``prefix/<file stem>``. Returns how many."""
        if not self.enabled:
            return 0
        from neurocs.data.kitti import read_image
        n = 0
        for p in list(paths)[:limit]:
            self.image(f"{prefix}/{Path(p).stem}", read_image(Path(p)), step)
            n += 1
        return n

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _after_existing_files(where: Path) -> None:
    """Wait (at most ~1 s) until a new event file's name sorts after every existing one. Readers replay a
    folder's files in name order, ``events.out.tfevents.<seconds>.<host>.<pid>.<counter>``: a file opened in
    the same second as an earlier one of this process sorts before it once the counter gains a digit
    (``...9`` > ``...10``), and a resumed run's purge would then drop the wrong events."""
    import time
    newest = 0
    for p in where.glob("events.out.tfevents.*"):
        try:
            newest = max(newest, int(p.name.split(".")[3]))
        except (IndexError, ValueError):
            continue
    while int(time.time()) <= newest:
        time.sleep(0.05)


def open_board(folder: str | Path, enabled: bool = True) -> Board:
    """A :class:`Board` writing event files into ``folder`` (the stage's work folder, beside
    ``metrics.jsonl``). ``enabled=False`` (e.g. a rank other than 0), ``NEUROCS_TENSORBOARD=0`` or no
    tensorboard package: a board that writes nothing."""
    global _said_missing
    if not enabled or os.environ.get("NEUROCS_TENSORBOARD", "1").strip().lower() in ("0", "false", "no", "off"):
        return Board()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        if not _said_missing:
            print("[tensorboard] not installed: no event files (pip install -e .[tensorboard])", file=sys.stderr)
            _said_missing = True
        return Board()
    def make(where: Path, first_step: int):
        where.mkdir(parents=True, exist_ok=True)
        _after_existing_files(where)
        return SummaryWriter(log_dir=str(where), purge_step=first_step, flush_secs=30)
    return Board(Path(folder), make)
