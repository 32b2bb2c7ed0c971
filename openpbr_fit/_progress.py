"""A progress bar on stderr: texels done, their rate and the time left.

On a terminal the bar is redrawn in place (at most ten times a second); otherwise a line is written at most
every ``every`` seconds, so that a log stays short.
"""

from __future__ import annotations

import sys
import time
from typing import Optional, TextIO

__all__ = ["Bar"]


class Bar:
    """``update(stage, done, total)`` draws ``stage  done/total (pct)  rate/s  ~left``; ``close()`` ends it."""

    def __init__(self, stream: Optional[TextIO] = None, every: float = 5.0, width: int = 24):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = every if not self.tty else 0.1
        self.width = width
        self._stage, self._t0, self._last, self._drawn = None, 0.0, -1e9, False

    def update(self, stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if stage != self._stage:
            self.close()
            self._stage, self._t0 = stage, now
        if now - self._last < self.every and done < total:
            return
        self._last = now
        elapsed = now - self._t0
        rate = done / elapsed if elapsed >= 0.5 else None  # (no rate from the first call's instant)
        share = done / total if total else 1.0
        filled = int(round(self.width * share))
        text = f"{stage} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} ({100 * share:3.0f} %)"
        if rate:
            text += f" {rate:,.0f}/s" + (f", ~{(total - done) / rate:.0f} s left" if done < total else "")
        if self.tty:
            self.stream.write("\r" + text + "\033[K")
            self._drawn = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
        self._drawn = False
        self._stage = None
