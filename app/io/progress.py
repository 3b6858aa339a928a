"""A small progress bar on stderr for long jobs (redrawn in place on a terminal)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`with Progress("detect", total) as bar: ... bar.advance()`; total 0 means unknown."""

    def __init__(self, label: str, total: int = 0, stream: TextIO | None = None,
                 unit: str = "frames") -> None:
        self.label, self.total, self.done, self.unit = label, total, 0, unit
        self.stream = stream or sys.stderr
        self._tty = getattr(self.stream, "isatty", lambda: False)()
        self._start = self._last = time.perf_counter()

    def advance(self, n: int = 1) -> None:
        self.done += n
        now = time.perf_counter()
        if now - self._last >= (0.1 if self._tty else 5.0) or self.done == self.total:
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        rate = self.done / max(now - self._start, 1e-9)
        if self.total:
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            text = f"{self.label} [{bar}] {self.done}/{self.total} {rate:.1f} {self.unit}/s"
        else:
            text = f"{self.label} {self.done} {self.unit} {rate:.1f} {self.unit}/s"
        self.stream.write(("\r" if self._tty else "") + text + ("" if self._tty else "\n"))
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._tty:
            self._draw(time.perf_counter())
            self.stream.write("\n")
            self.stream.flush()
