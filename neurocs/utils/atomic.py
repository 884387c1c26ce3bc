"""Atomic file writes: the one home of the convention (docs/DESIGN.md §2).

Every file a reader may see while a writer runs (artifacts, checkpoints, metrics, result files) is written
to a temporary sibling ``.<name>.tmp<pid>`` and renamed over ``path`` with ``os.replace``, so a reader (or
a run resumed after a kill) sees the old file or the new one, never half of one. The temporary file is
removed if writing fails, and a failed write names ``path`` (a full disk's ``write()`` names no file).
"""
from __future__ import annotations

import errno
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from neurocs.utils.errors import with_filename

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "atomic_torch_save"]


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yields the temporary path to write; on a clean exit it replaces ``path`` (parents created)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            yield tmp
            os.replace(tmp, path)
        except OSError as e:
            if getattr(e, "filename", None) and Path(e.filename) != tmp:
                raise
            raise with_filename(e, path, replace=True) from e
    finally:
        try:
            if tmp.exists():
                tmp.unlink()
        except OSError:
            pass


def atomic_write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_torch_save(obj, path) -> None:
    """torch.save, atomically; torch's own write failure (a RuntimeError from its zip writer on a full
    disk) becomes an OSError naming ``path``."""
    import torch
    path = Path(path)
    with atomic_path(path) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as e:
            try:
                full = shutil.disk_usage(path.parent).free < 64 << 20
            except OSError:
                full = False
            code = errno.ENOSPC if full else errno.EIO
            raise OSError(code, f"{os.strerror(code)} (torch.save failed)", str(path)) from e
