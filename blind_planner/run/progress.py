"""One self-updating terminal line showing a run's progress (sim time, tile, mode, blind or not).

Shown only on a TTY (and not with ``--no-progress``); redrawn at most ``max_rate_hz`` times a second
with a carriage return and an erase-to-end-of-line, and ended with a newline by :meth:`close`.
:class:`RunsProgress` is the progress of a batch of runs (runs done, ETA) for ``compare`` and ``sweep``.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


def format_progress(sim_time_s: float | None, tile: Any, mode: Any, blind: bool, extra: str = "") -> str:
    """``sim 12.35 s | tile 7 | mode reach | observed``."""
    sim = "sim    -    " if sim_time_s is None else f"sim {sim_time_s:8.2f} s"
    parts = [sim, f"tile {'-' if tile is None else tile}", f"mode {'-' if mode is None else mode}",
             "BLIND" if blind else "observed"]
    if extra:
        parts.append(extra)
    return " | ".join(parts)


class ProgressLine:
    """A single status line redrawn in place; a no-op when disabled or not on a terminal."""

    def __init__(self, stream: TextIO, enabled: bool = True, max_rate_hz: float = 10.0):
        isatty = getattr(stream, "isatty", None)
        self.stream = stream
        self.enabled = bool(enabled and isatty is not None and isatty())
        self.min_interval = 1.0 / max_rate_hz
        self._last = 0.0
        self._shown = False

    def update(self, text: str, force: bool = False) -> bool:
        """Redraw with ``text`` unless the last redraw was too recent; return whether it drew."""
        if not self.enabled:
            return False
        now = time.monotonic()
        if not force and now - self._last < self.min_interval:
            return False
        self._last = now
        self.stream.write("\r" + text + "\x1b[K")
        self.stream.flush()
        self._shown = True
        return True

    def close(self) -> None:
        """End the line so later output starts on a fresh one."""
        if self.enabled and self._shown:
            self.stream.write("\n")
            self.stream.flush()
            self._shown = False


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 \
        else f"{seconds // 60}:{seconds % 60:02d}"


def format_runs_progress(done: int, total: int, elapsed_s: float, width: int = 24) -> str:
    """``runs 1/4 [######------------------]  25% | elapsed 0:31 | ETA 1:33`` (ETA from the mean run)."""
    total = max(total, 1)
    filled = int(width * min(done, total) / total)
    eta = "-:--" if done <= 0 else _clock(elapsed_s / done * max(total - done, 0))
    return (f"runs {done}/{total} [{'#' * filled}{'-' * (width - filled)}] {100 * done // total:3d}% "
            f"| elapsed {_clock(elapsed_s)} | ETA {eta}")


class RunsProgress:
    """Progress of a batch of runs (``compare``, ``sweep``): after each run, one line with the runs
    done, a bar, the elapsed time and the ETA. Only on a terminal (and when ``enabled``); it prints
    whole lines, so the runs' own output and progress line stay intact between them.

    ``RunsProgress(total)``, then ``.done(n)`` with the number of runs finished so far.
    """

    def __init__(self, total: int, stream: TextIO | None = None, enabled: bool = True):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stdout
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = bool(enabled and isatty is not None and isatty())
        self.t0 = time.monotonic()
        self.count = 0

    def text(self, done: int | None = None) -> str:
        """The line for ``done`` runs finished (default: the last count given)."""
        return format_runs_progress(self.count if done is None else done, self.total, time.monotonic() - self.t0)

    def done(self, n: int) -> None:
        """``n`` runs are finished: print the line (on a terminal)."""
        self.count = int(n)
        if self.enabled:
            self.stream.write(self.text() + "\n")
            self.stream.flush()
