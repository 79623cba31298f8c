"""Progress of long loops: a tqdm bar on a terminal, plain periodic lines elsewhere (CI logs, files).

:func:`progress_bar` is what every long loop of the toolkit uses (epochs, pairs, tours, episodes). On a
terminal it is tqdm's bar, with its rate and an estimate of the time left. When the stream is not a
terminal, tqdm's carriage returns would pile up in a log, so it prints one line at the start, one at
most every ``interval_s`` seconds and one at the end, each with the count, the share done, the time
taken and the estimated time left::

    [progress] table2 tours: 3/10 (30%), 0:42 elapsed, ~1:38 left
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any, Iterable, Iterator

from tqdm import tqdm

__all__ = ["progress_bar", "LineProgress", "format_seconds"]

LINE_INTERVAL_S = 30.0


def format_seconds(seconds: float) -> str:
    """``h:mm:ss`` or ``m:ss``."""
    s = int(round(max(seconds, 0.0)))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class LineProgress:
    """tqdm's interface (iteration, ``update``, ``set_postfix``, ``close``, a context manager) as plain
    lines: at the start, at most every ``interval_s`` seconds, and at the end."""

    def __init__(self, iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
                 initial: int = 0, stream: IO[str] | None = None, interval_s: float = LINE_INTERVAL_S,
                 clock=time.monotonic) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.iterable, self.total, self.desc = iterable, total, desc
        self.n, self.initial = initial, initial
        self.stream = sys.stderr if stream is None else stream
        self.interval_s, self.clock = interval_s, clock
        self.start = self.last = clock()
        self.postfix = ""
        self.closed = False
        self._emit()

    def _line(self) -> str:
        elapsed = self.clock() - self.start
        head = f"[progress] {self.desc}: {self.n}" if self.desc else f"[progress] {self.n}"
        if not self.total:
            return f"{head}, {format_seconds(elapsed)} elapsed{self.postfix}"
        done = self.n - self.initial
        left = elapsed / done * (self.total - self.n) if done > 0 else None
        eta = "" if left is None else f", ~{format_seconds(left)} left"
        return f"{head}/{self.total} ({100.0 * self.n / self.total:.0f}%), {format_seconds(elapsed)} elapsed{eta}{self.postfix}"

    def _emit(self) -> None:
        print(self._line(), file=self.stream, flush=True)
        self.last = self.clock()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.clock() - self.last >= self.interval_s:
            self._emit()

    def set_postfix(self, **values: Any) -> None:
        self.postfix = "; " + ", ".join(f"{k} {v}" for k, v in values.items()) if values else ""

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._emit()

    def __iter__(self) -> Iterator:
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress_bar(iterable: Iterable | None = None, *, desc: str = "", total: int | None = None, initial: int = 0,
                 enabled: bool = True, leave: bool = True, stream: IO[str] | None = None):
    """A progress display over ``iterable`` (or ``total`` steps counted with ``update``).

    Args:
        desc: what is counted (``"table2 tours"``, ``"forward epoch 3/8"``).
        total: the number of steps, if ``iterable`` has no length or there is none.
        initial: steps already done (a resumed loop; the time left is estimated from this run's rate).
        enabled: False shows nothing (the ``--quiet`` of the commands).
        leave: keep a finished terminal bar on screen.
        stream: where to write (default stderr); a terminal gets a tqdm bar, anything else lines.
    """
    out = sys.stderr if stream is None else stream
    if not enabled:
        return tqdm(iterable, total=total, disable=True)
    isatty = getattr(out, "isatty", None)
    if isatty is not None and isatty():
        return tqdm(iterable, total=total, desc=desc, initial=initial, leave=leave, file=out, dynamic_ncols=True)
    return LineProgress(iterable, total=total, desc=desc, initial=initial, stream=out)
