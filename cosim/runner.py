"""Run one scenario: build the loop, log it to MCAP, return the summary.

Used by ``cosim run`` and by the Monte Carlo executors. A run interrupted by
SIGINT or SIGTERM still finishes its log (summary and footer written);
:class:`Interrupted` carries the exit status (130 or 143).
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cosim import __version__
from cosim.scenario import Scenario


class Interrupted(Exception):
    """The run was stopped by a signal; ``status`` is 128 + the signal number."""

    def __init__(self, status: int, summary: dict[str, Any] | None = None) -> None:
        super().__init__(f"interrupted (exit status {status})")
        self.status = status
        self.summary = summary


def default_log_path(sc: Scenario, seed: int) -> Path:
    """``runs/<scenario name>-seed<N>.mcap`` under the current directory."""
    stem = Path(sc.source).stem if sc.source else "scenario"
    return Path("runs") / f"{stem}-seed{seed}.mcap"


class Progress:
    """A one-line progress bar on stderr for runs longer than a few seconds (terminal only)."""

    def __init__(self, total: float, label: str = "simulating", min_wall: float = 2.0) -> None:
        self.total = total
        self.label = label
        self.enabled = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.min_wall = min_wall
        self._last = 0.0
        self.shown = False

    def __call__(self, t: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.t0 < self.min_wall or now - self._last < 0.2:
            return
        self._last = now
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        rate = t / (now - self.t0)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {t:7.2f}/{self.total:g} s simulated "
                         f"({rate:.2f} sim-s per wall-s)")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()


def run_scenario(
    sc: Scenario,
    *,
    seed: int | None = None,
    out: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
    handle_signals: bool = False,
) -> dict[str, Any]:
    """Simulate ``sc`` and return its summary; with ``out``, write the MCAP log there."""
    from cosim.loop import Loop

    seed = int(sc["run"]["seed"] if seed is None else seed)
    writer = None
    if out is not None:
        from cosim.log import LogWriter

        Path(out).parent.mkdir(parents=True, exist_ok=True)
        resolved = dict(sc.data)
        resolved["run"] = {**resolved["run"], "seed": seed}
        writer = LogWriter(str(out), scenario=resolved, seed=seed, cosim_version=__version__)
    old: dict[int, Any] = {}
    if handle_signals:
        def _raise(signum, frame):  # noqa: ARG001
            raise Interrupted(128 + signum)

        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, _raise)
    loop = None
    try:
        loop = Loop(sc, seed=seed, log=writer, progress=progress)
        summary = loop.run()
    except (Interrupted, KeyboardInterrupt) as exc:
        status = exc.status if isinstance(exc, Interrupted) else 130
        if writer is not None:
            writer.close()
        partial = loop.summary() if loop is not None else None
        raise Interrupted(status, partial) from None
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if writer is not None:
        writer.close()
        summary["log"] = str(out)
    return summary

