"""One line of a terminal, redrawn in place: the progress of a long command. More: docs/modules.md."""

from __future__ import annotations

import sys
import time
from typing import Self

# Shown once a command has taken this long, refreshed this often.
AFTER_S, PERIOD_S = 1.0, 0.25
_CLEAR = "\r\x1b[2K"  # to the line's start, then erase it


class LiveLine:
    def __init__(self, stream=None, clock=time.monotonic, after_s: float = 0.0, period_s: float = 0.0):
        self.stream = stream or sys.stderr
        self.clock = clock
        self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.after_s, self.period_s = after_s, period_s
        self.start = self._last = clock()
        self._shown = False

    def due(self) -> float | None:
        """The time now if a line may be drawn now, else None."""
        if not self.live:
            return None
        now = self.clock()
        return now if now - self.start >= self.after_s and now - self._last >= self.period_s else None

    def show(self, text: str, now: float | None = None) -> None:
        """Replace the line with `text` (on a terminal)."""
        if not self.live:
            return
        self._last, self._shown = (self.clock() if now is None else now), True
        self.stream.write(_CLEAR + text)
        self.stream.flush()

    def close(self) -> None:
        if self._shown:
            self.stream.write(_CLEAR)
            self.stream.flush()
            self._shown = False

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
