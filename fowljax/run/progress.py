"""Progress of a long stage: a bar with counts and the current specimen on a terminal, one
line per stage (when it ends) in a log or CI run, nothing when quiet."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """``with Progress("sai", 24) as p: ... p.update(name)`` after each finished item.

    ``mode``: ``"auto"`` (a bar if ``stream`` is a terminal, else lines), ``"bar"``,
    ``"lines"`` (one line at the end of the stage) or ``"quiet"``.
    """

    def __init__(self, stage: str, total: int, *, stream: TextIO | None = None,
                 mode: str = "auto", width: int = 24):
        if mode not in ("auto", "bar", "lines", "quiet"):
            raise ValueError(f"unknown progress mode {mode!r}")
        self.stream = sys.stderr if stream is None else stream
        if mode == "auto":
            mode = "bar" if getattr(self.stream, "isatty", lambda: False)() else "lines"
        self.stage, self.total, self.mode, self.width = stage, total, mode, width
        self.count = 0
        self.reused = 0
        self.failed = 0
        self.t0 = time.perf_counter()

    def __enter__(self) -> "Progress":
        self._draw("")
        return self

    def update(self, name: str = "", *, reused: bool = False, failed: bool = False,
               n: int = 1) -> None:
        """``n`` more items finished (the last one ``name``); ``reused``: taken from an
        earlier run; ``failed``: recorded as a failure."""
        self.count += n
        self.reused += n if reused else 0
        self.failed += n if failed else 0
        self._draw(name)

    def _draw(self, name: str) -> None:
        if self.mode != "bar":
            return
        done = int(self.width * self.count / max(self.total, 1))
        bar = "#" * done + "." * (self.width - done)
        self.stream.write(f"\r{self.stage:<8} [{bar}] {self.count}/{self.total} {name:<24.24}")
        self.stream.flush()

    def summary(self) -> str:
        seconds = time.perf_counter() - self.t0
        parts = [f"{self.count}/{self.total} done"]
        if self.reused:
            parts.append(f"{self.reused} reused")
        if self.failed:
            parts.append(f"{self.failed} failed")
        return f"{self.stage}: {', '.join(parts)} in {seconds:.1f} s"

    def __exit__(self, *exc) -> None:
        if self.mode == "bar":
            self.stream.write("\r" + " " * (self.width + 46) + "\r")
        if self.mode in ("bar", "lines") and exc[0] is None:
            self.stream.write(self.summary() + "\n")
            self.stream.flush()
