"""One progress display for every long command: a tqdm bar on a terminal, plain lines in logs.

tqdm redraws its bar with carriage returns many times a second; written to a file or a CI log
that is thousands of fragments. When the stream is not a terminal, `progress` returns a
`LineProgress` instead, which prints one complete line (count, percent, elapsed, ETA, postfix)
at most every `LINE_INTERVAL_S` seconds and a last one when it closes. Both offer the subset of
the tqdm interface the commands use: `update`, `set_postfix_str`, `write`, `close`, iteration
and `with`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO

LINE_INTERVAL_S: float = 5.0
"""Seconds between two progress lines when the output is not a terminal."""


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


class LineProgress:
    """Progress as occasional full lines (for logs); the same calls as a tqdm bar."""

    def __init__(self, iterable: Iterable[Any] | None = None, total: int | None = None, desc: str = "",
                 unit: str = "it", file: TextIO | None = None, interval_s: float = LINE_INTERVAL_S,
                 disable: bool = False, clock: Callable[[], float] = time.monotonic, **_: Any) -> None:
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        self.total, self.desc, self.unit = total, desc, unit
        self.file = file if file is not None else sys.stderr
        self.interval_s, self.disable, self.clock = interval_s, disable, clock
        self.n = 0
        self.postfix = ""
        self.start = self.last = clock()
        self.closed = False

    def line(self) -> str:
        """The current progress line, e.g. `labelling: 12/144 files (8%), 1.2 min, ETA 13.1 min`."""
        elapsed = self.clock() - self.start
        count = f"{self.n:,}" if self.total is None else f"{self.n:,}/{self.total:,}"
        parts = [f"{self.desc + ': ' if self.desc else ''}{count} {self.unit}"]
        if self.total:
            parts[0] += f" ({100 * self.n / self.total:.0f}%)"
        parts.append(_duration(elapsed))
        if self.total and 0 < self.n < self.total:
            parts.append(f"ETA {_duration(elapsed * (self.total - self.n) / self.n)}")
        if self.postfix:
            parts.append(self.postfix)
        return ", ".join(parts)

    def _emit(self) -> None:
        if not self.disable:
            print(self.line(), file=self.file, flush=True)
        self.last = self.clock()

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.clock() - self.last >= self.interval_s:
            self._emit()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text

    def write(self, message: str) -> None:
        if not self.disable:
            print(message, file=self.file, flush=True)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._emit()

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("LineProgress was not given an iterable")
        try:
            for item in self.iterable:
                yield item
                self.update()
        finally:
            self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress(iterable: Iterable[Any] | None = None, *, total: int | None = None, desc: str = "",
             unit: str = "it", disable: bool = False, file: TextIO | None = None, **tqdm_kwargs: Any):
    """A tqdm bar when `file` (default stderr) is a terminal, else a `LineProgress`."""
    stream = file if file is not None else sys.stderr
    if disable or not getattr(stream, "isatty", lambda: False)():
        return LineProgress(iterable, total=total, desc=desc, unit=unit, file=stream, disable=disable)
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True, **tqdm_kwargs)
