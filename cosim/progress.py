"""A one-line progress bar on stderr, shared by runs and sweeps.

Drawn only when stderr is a terminal, at most five times a second, and only
once the work has lasted ``min_wall`` seconds (short jobs stay quiet).
"""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """``draw(fraction, text)`` redraws the line; ``close()`` ends it."""

    def __init__(self, label: str, *, enabled: bool | None = None,
                 min_wall: float = 0.0) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.min_wall = min_wall
        self.t0 = time.perf_counter()
        self._last = -1.0
        self.shown = False

    @property
    def elapsed(self) -> float:
        """Wall seconds since the bar was created."""
        return time.perf_counter() - self.t0

    def draw(self, fraction: float, text: str, force: bool = False) -> None:
        """Redraw with ``fraction`` in [0, 1] done and ``text`` after the bar."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and (now - self.t0 < self.min_wall or now - self._last < 0.2):
            return
        self._last = now
        bar = "#" * int(30 * min(1.0, max(0.0, fraction)))
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {text}")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        """End the line (if anything was drawn)."""
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self.shown = False
