"""Errors that are a user's to fix, and the one wording of a failed read or write (docs/DESIGN.md §4).

The CLI turns each of these (and every ``OSError``) into one line ``Error: <file>[:<line>]: <what>`` with
what to do; ``--debug`` shows the traceback.
"""
from __future__ import annotations

import errno
import os

__all__ = ["DamagedFileError", "OutputExistsError", "os_error_message", "os_error_reason", "with_filename"]


class DamagedFileError(RuntimeError):
    """A file the pipeline wrote (a checkpoint, a model, an artifact file) is truncated, half-written or
    altered. The message names the file and how to make it again."""


class OutputExistsError(RuntimeError):
    """An output file exists and was not written by this command: it is not replaced (``--force`` does)."""


_ADVICE = {
    errno.ENOSPC: "free space there (or write elsewhere) and run again",
    errno.EDQUOT: "free space there (or write elsewhere) and run again",
    errno.EROFS: "choose a writable folder",
    errno.EACCES: "choose a folder you can write, or change its permissions",
    errno.EPERM: "choose a folder you can write, or change its permissions",
    errno.EIO: "check the disk and its free space",
}


def os_error_reason(e: OSError) -> str:
    """``<what>: <what to do>`` of an OSError, without its file name."""
    what = e.strerror or str(e)
    advice = _ADVICE.get(e.errno if isinstance(e.errno, int) else -1)
    return f"{what}: {advice}" if advice else what


def os_error_message(e: OSError) -> str:
    """``<file>: <what>: <what to do>`` for an OSError (without a file name when it has none)."""
    where = e.filename if getattr(e, "filename", None) else None
    if where is not None and getattr(e, "filename2", None):
        where = f"{where} -> {e.filename2}"
    text = os_error_reason(e)
    return f"{where}: {text}" if where else text


def with_filename(e: OSError, path, replace: bool = False) -> OSError:
    """``e`` with ``path`` as its filename when it has none (a failed ``write()`` names no file), or always
    with ``replace`` (a temporary file's name means nothing to a user)."""
    if getattr(e, "filename", None) and not replace:
        return e
    new = OSError(e.errno, e.strerror or str(e), os.fspath(path))
    new.__cause__ = e
    return new
