"""Progress that reads well on a terminal and in a log file: one helper, :func:`progress_bar`.

On a terminal it is tqdm's bar. When the stream it writes to (stderr by default) is not a terminal -- a
log file, a pipe, a batch scheduler -- tqdm's carriage-return frames would pile up as garbage (each
refresh is a "line" to a log viewer), so :class:`LineProgress` writes instead one plain line every
``every_s`` seconds and one final line::

    stage3 train: 480/960 step (50%), 3.41 step/s, elapsed 2m21s, left 2m21s, loss=0.1234
    stage3 train: 960/960 step (100%) in 4m42s, 3.40 step/s, loss=0.1021

``every_s`` defaults to ``NEUROCS_PROGRESS_SECONDS`` (30 s when unset); ``NEUROCS_PROGRESS=lines`` or
``=bar`` forces either mode. The returned object supports what the stages use of tqdm: iteration,
``update``, ``set_postfix``, ``set_description``, ``write``, ``close`` and ``with``.
"""
from __future__ import annotations

import os
import sys
import time
from typing import IO, Iterable

__all__ = ["progress_bar", "progress", "LineProgress", "use_lines"]

DEFAULT_EVERY_S = 30.0


def _fmt_time(s: float) -> str:
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.1f}s" if s < 10 else f"{s:.0f}s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m}m{sec:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


def use_lines(file: IO | None = None) -> bool:
    """True when progress should be written as lines: ``file`` (default stderr) is not a terminal, or
    ``NEUROCS_PROGRESS=lines``. ``NEUROCS_PROGRESS=bar`` forces tqdm's bar."""
    mode = os.environ.get("NEUROCS_PROGRESS", "").strip().lower()
    if mode == "lines":
        return True
    if mode == "bar":
        return False
    f = sys.stderr if file is None else file
    try:
        return not f.isatty()
    except (AttributeError, ValueError):
        return True


class LineProgress:
    """tqdm's interface, written as one line every ``every_s`` seconds (and a final line on close)."""

    def __init__(self, iterable: Iterable | None = None, desc: str = "", total: float | None = None,
                 initial: float = 0, unit: str = "it", leave: bool | None = True, every_s: float | None = None,
                 file: IO | None = None, clock=time.monotonic):
        self.iterable = iterable
        if total is None and iterable is not None:
            try:
                total = len(iterable)            # type: ignore[arg-type]
            except TypeError:
                total = None
        self.total, self.n, self.initial = total, initial, initial
        self.desc, self.unit = desc or "", unit
        self.leave = True if leave is None else leave
        self.every_s = float(os.environ.get("NEUROCS_PROGRESS_SECONDS", DEFAULT_EVERY_S)) if every_s is None \
            else float(every_s)
        self.file = file
        self._clock = clock
        self.start_t = clock()
        self._last_t = self.start_t
        self._postfix = ""
        self.lines_written = 0
        self.closed = False

    # ----------------------------------------------------------------- tqdm's interface
    def __iter__(self):
        if self.iterable is None:
            raise TypeError("LineProgress: nothing to iterate (created with total= only)")
        try:
            for x in self.iterable:
                yield x
                self.update(1)
        finally:
            self.close()

    def __len__(self):
        return int(self.total) if self.total is not None else 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def update(self, n: float = 1) -> None:
        self.n += n
        now = self._clock()
        if now - self._last_t >= self.every_s:
            self._last_t = now
            self._emit(self.line(now))

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
        items = dict(ordered_dict or {}, **kwargs)
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        pass

    def write(self, s: str) -> None:
        self._emit(str(s))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.leave or self.lines_written:
            self._emit(self.line(self._clock(), final=True))

    # ----------------------------------------------------------------- lines
    def line(self, now: float, final: bool = False) -> str:
        el = now - self.start_t
        done = self.n - self.initial
        rate = done / el if el > 0 else None
        count = f"{self.n:g}/{self.total:g} {self.unit}" if self.total else f"{self.n:g} {self.unit}"
        if self.total:
            count += f" ({100.0 * self.n / self.total:.0f}%)"
        parts = [f"{self.desc}: {count}" if self.desc else count]
        if final:
            parts[0] += f" in {_fmt_time(el)}"
        if rate:
            parts.append(f"{rate:.3g} {self.unit}/s")
        if not final:
            parts.append(f"elapsed {_fmt_time(el)}")
            if rate and self.total:
                parts.append(f"left {_fmt_time(max(self.total - self.n, 0) / rate)}")
        if self._postfix:
            parts.append(self._postfix)
        return ", ".join(parts)

    def _emit(self, text: str) -> None:
        f = sys.stderr if self.file is None else self.file
        f.write(text + "\n")
        f.flush()
        self.lines_written += 1


def progress_bar(iterable: Iterable | None = None, desc: str = "", total: float | None = None, *,
             disable: bool | None = False, unit: str = "it", initial: float = 0, leave: bool | None = True,
             every_s: float | None = None, file: IO | None = None, **tqdm_kwargs):
    """A progress bar: tqdm on a terminal, :class:`LineProgress` elsewhere (see the module docstring).

    disable: True shows nothing (the iterable itself is wrapped so the interface stays the same);
    None means what it means to tqdm, "only on a terminal" -- here: lines when not on one."""
    if disable:
        from tqdm import tqdm
        return tqdm(iterable, desc=desc, total=total, disable=True, unit=unit, initial=initial, leave=leave,
                    file=file, **tqdm_kwargs)
    if use_lines(file):
        return LineProgress(iterable, desc=desc, total=total, initial=initial, unit=unit, leave=leave,
                            every_s=every_s, file=file)
    from tqdm import tqdm
    return tqdm(iterable, desc=desc, total=total, unit=unit, initial=initial, leave=leave, file=file,
                **tqdm_kwargs)


progress = progress_bar   # the same helper under a shorter name (for modules without a ``progress`` argument)
