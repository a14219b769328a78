"""One self-updating terminal line showing a run's progress (sim time, tile, mode, blind or not).

Shown only on a TTY (and not with ``--no-progress``); redrawn at most ``max_rate_hz`` times a second
with a carriage return and an erase-to-end-of-line, and ended with a newline by :meth:`close`.
"""

from __future__ import annotations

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
