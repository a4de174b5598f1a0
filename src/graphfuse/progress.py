"""A plain progress bar on stderr for work longer than a few seconds (silent when stderr is not a terminal,
except for a final line)."""
from __future__ import annotations

import contextlib
import sys
import time


class Progress:
    def __init__(self, label: str, total: float, stream=None, min_interval: float = 0.2):
        self.label, self.total = label, max(float(total), 1e-12)
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.monotonic()
        self.last = 0.0
        self.min_interval = min_interval

    def __call__(self, done: float, total: float | None = None) -> None:
        if total is not None:
            self.total = max(float(total), 1e-12)
        now = time.monotonic()
        if not self.tty or now - self.last < self.min_interval:
            return
        self.last = now
        frac = min(done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        self.stream.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}% {now - self.t0:6.1f}s")
        self.stream.flush()

    def close(self, note: str = "") -> None:
        if self.tty:
            self.stream.write("\r" + " " * 70 + "\r")
        if time.monotonic() - self.t0 > 2.0 or note:
            self.stream.write(f"{self.label}: done in {time.monotonic() - self.t0:.1f}s{' ' + note if note else ''}\n")
        self.stream.flush()


# The bar of the command that is running, if any: an estimator's loop calls tick(done, total) now and then and
# knows nothing of terminals (no bar: a no-op).
_current: Progress | None = None


@contextlib.contextmanager
def reporting(bar: Progress):
    global _current
    previous, _current = _current, bar
    try:
        yield bar
    finally:
        _current = previous


def tick(done: float, total: float) -> None:
    if _current is not None:
        _current(done, total)
