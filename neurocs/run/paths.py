"""Paths given on the command line: ``~`` expanded in every one (:class:`UserPath`), and outputs that never
replace a file the command did not write (:func:`claim_output`).

The rule for outputs (docs/DESIGN.md §4): a command writes a file only where none exists, or where the file
is one it wrote itself and recognises (``recognise(path)``, e.g. ablate's own tables); anything else is
refused with the file's name, and ``--force`` replaces it.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable

import click

from neurocs.utils.errors import OutputExistsError

__all__ = ["UserPath", "claim_output", "claim_outputs"]


class UserPath(click.Path):
    """``click.Path`` that expands ``~`` (and ``~user``) before its checks, as the config's paths do."""

    def convert(self, value, param, ctx):
        if isinstance(value, (str, os.PathLike)):
            value = os.path.expanduser(os.fspath(value))
        return super().convert(value, param, ctx)


def claim_output(path, force: bool = False, recognise: Callable[[Path], bool] | None = None,
                 what: str = "output") -> Path:
    """``path`` (``~`` expanded) if writing it replaces nothing of someone else's: it does not exist, it is
    one this command wrote (``recognise``), or ``force``. Raises :class:`OutputExistsError` naming it."""
    p = Path(os.path.expanduser(os.fspath(path)))
    if p.is_dir() and not p.is_symlink():
        raise OutputExistsError(f"{p}: the {what} names a folder, expected a file")
    if (p.exists() or p.is_symlink()) and not force and not (recognise is not None and _safe(recognise, p)):
        raise OutputExistsError(f"{p}: exists and was not written by this command: not replaced (choose "
                                f"another {what}, remove it, or pass --force to replace it)")
    return p


def claim_outputs(paths: Iterable, force: bool = False, recognise: Callable[[Path], bool] | None = None,
                  what: str = "output") -> list[Path]:
    """:func:`claim_output` for several files, all checked before any is written."""
    return [claim_output(p, force, recognise, what) for p in paths]


def _safe(recognise: Callable[[Path], bool], p: Path) -> bool:
    try:
        return bool(recognise(p))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
