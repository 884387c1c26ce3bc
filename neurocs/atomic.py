"""Atomic file writes: the one home of the convention (docs/DESIGN.md §2).

Every file a reader may see while a writer runs (artifacts, checkpoints, metrics, result files) is written
to a temporary sibling ``.<name>.tmp<pid>`` and renamed over ``path`` with ``os.replace``, so a reader (or
a run resumed after a kill) sees the old file or the new one, never half of one. The temporary file is
removed if writing fails.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes", "atomic_torch_save"]


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yields the temporary path to write; on a clean exit it replaces ``path`` (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_torch_save(obj, path) -> None:
    import torch
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
