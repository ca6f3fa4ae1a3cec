"""Real-time pacing of a SimPy run (``cosim run --realtime FACTOR``).

:class:`Pacer` adds one process to the environment that wakes every
``TICK_WALL * factor`` simulated seconds, before the other events of that
instant (URGENT priority), and sleeps until the wall clock has reached
``t / factor`` since the start: simulated time t is reached no earlier than
wall time t / factor (factor 1: real time; 0.5: half speed). It only sleeps,
so it changes no result; without pacing no process is added at all.
"""

from __future__ import annotations

import math
import time
from collections.abc import Generator

import simpy
from simpy.events import URGENT, Event

from cosim import events

__all__ = ["TICK_WALL", "Pacer"]

#: wall time between two pacing points [s]
TICK_WALL = 0.01


class Pacer:
    """Paces ``env`` at ``factor`` simulated seconds per wall second from now.

    :raises ValueError: ``factor`` not finite and > 0.
    """

    def __init__(self, env: simpy.Environment, factor: float) -> None:
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"the real-time factor must be finite and > 0, got {factor!r}")
        self.env = env
        self.factor = float(factor)
        self.tick = TICK_WALL * self.factor  # [simulated s]
        self.t0 = env.now  # [simulated s]
        self.w0 = time.perf_counter()  # [wall s]
        env.process(self._run())

    def wait_until(self, t: float) -> None:
        """Sleep until wall time (t - t0) / factor after the start (t simulated [s])."""
        lag = self.w0 + (t - self.t0) / self.factor - time.perf_counter()
        if lag > 0:
            time.sleep(lag)

    def _run(self) -> Generator[Event, None, None]:
        env = self.env
        k = 1
        while True:
            t = self.t0 + k * self.tick
            yield events.at_phase(env, t - env.now, URGENT)
            self.wait_until(t)
            k += 1
