"""Progress of long work that also reads well off a terminal (logs, ``nohup``, CI).

On a terminal, callers use rich bars. Elsewhere :class:`LineProgress` prints one plain line at a
steady interval (and at the end): ``[teacher] step 120/600 (20%) loss=0.412 ... elapsed 1m05s eta 4m20s``.
The interval is ``LABELFACTORY_PROGRESS_S`` seconds (default 30).
"""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

INTERVAL_ENV = "LABELFACTORY_PROGRESS_S"


def interval_s() -> float:
    try:
        return max(0.0, float(os.environ.get(INTERVAL_ENV, "30")))
    except ValueError:
        return 30.0


def duration(seconds: float) -> str:
    """``3h02m``, ``4m20s`` or ``12s``."""
    seconds = max(0, int(round(seconds)))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


class LineProgress:
    """Steady progress lines for ``total`` units of work of which ``done`` are done already."""

    def __init__(self, name: str, total: int, done: int = 0, unit: str = "step", stream: TextIO | None = None,
                 every_s: float | None = None):
        self.name, self.total, self.done, self.unit = name, total, done, unit
        self.stream = stream or sys.stderr
        self.every_s = interval_s() if every_s is None else every_s
        self._start_done = done
        self._t0 = self._last = time.monotonic()
        self.fields = ""

    def update(self, advance: int = 1, fields: str | None = None) -> None:
        self.done += advance
        if fields is not None:
            self.fields = fields
        now = time.monotonic()
        if now - self._last >= self.every_s or self.done >= self.total:
            self._last = now
            self.stream.write(self.line(now) + "\n")
            self.stream.flush()

    def line(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        elapsed = now - self._t0
        rate = (self.done - self._start_done) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        text = f"[{self.name}] {self.unit} {self.done}/{self.total} ({pct:.0f}%)"
        if self.fields:
            text += f" {self.fields}"
        text += f" elapsed {duration(elapsed)}"
        if eta == eta and self.done < self.total:
            text += f" eta {duration(eta)}"
        return text
