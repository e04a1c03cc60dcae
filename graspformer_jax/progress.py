"""A tiny progress line with rate and ETA, printed to stderr.

``Progress(total, desc)`` then ``.update(n)`` and ``.close()``. On a terminal it redraws one line
with a carriage return; otherwise (logs, pipes) it prints a full line at most every
``interval`` seconds, plus a closing line.
"""

from __future__ import annotations

import math
import sys
import time


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` or ``m:ss``; ``?`` when unknown (NaN or infinite)."""
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    minutes, secs = divmod(seconds, 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class Progress:
    """Progress over ``total`` items (``total=None`` when unknown).

    ``stream`` defaults to ``sys.stderr``; ``enabled=False`` silences it; ``interval`` is the
    minimum number of seconds between two printed lines when the stream is not a terminal.
    """

    def __init__(self, total: int | None, desc: str = "", *, unit: str = "it",
                 interval: float = 2.0, stream=None, enabled: bool = True):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.interval = interval
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.n = 0
        self.start = time.perf_counter()
        self._last_print = -float("inf")
        self._closed = False
        try:
            self._tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self._tty = False

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def line(self) -> str:
        """The current progress text, e.g. ``cornell: 12/70 (17%) 5.1 it/s ETA 0:11``."""
        elapsed = self.elapsed
        rate = self.n / elapsed if elapsed > 0 else float("nan")
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            pct = 100.0 * self.n / self.total
            eta = (self.total - self.n) / rate if rate and rate > 0 else float("nan")
            return (f"{head}{self.n}/{self.total} ({pct:.0f}%) {rate:.1f} {self.unit}/s "
                    f"elapsed {format_duration(elapsed)} ETA {format_duration(eta)}")
        return (f"{head}{self.n} {self.unit} {rate:.1f} {self.unit}/s "
                f"elapsed {format_duration(elapsed)}")

    def update(self, n: int = 1) -> None:
        self.n += n
        if not self.enabled or self._closed:
            return
        now = time.perf_counter()
        min_gap = 0.1 if self._tty else self.interval
        if now - self._last_print >= min_gap:
            self._last_print = now
            self._emit()

    def _emit(self, final: bool = False) -> None:
        text = self.line()
        if self._tty:
            self.stream.write("\r" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.enabled:
            self._emit(final=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
