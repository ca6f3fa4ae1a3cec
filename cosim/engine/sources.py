"""SimPy arrival sources driven by event callbacks, without a process resume per arrival.

Units: time in s. :class:`PoissonSource` puts the loop's Poisson verification
arrivals (docs/model.md section 3): ``t += exponential(T_s)`` per arrival,
while ``t <= duration``, each at SimPy time ``now + (t - now)`` with normal
priority, exactly the times and the event order of a process that waits
``t - now`` for each arrival. The gaps are drawn in batches from the same
generator (numpy draws ``exponential(scale, size)`` as ``size`` successive
scalar draws), so they are the very same floats, and so are the times
(``itertools.accumulate`` adds them one by one, as ``t += gap`` does).
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Callable, Iterator
from heapq import heappush
from itertools import accumulate

import numpy as np
import simpy
from simpy.events import NORMAL, URGENT, Event

from cosim.network.packet import Wake, schedule_at

BATCH = 4096
"""Gaps drawn at once."""


class PoissonSource:
    """Calls ``arrive(j, t)`` at the j-th Poisson arrival time ``t`` [s], j = 0, 1, ...

    ``period`` is the mean gap [s]; arrivals stop after ``duration`` [s]. Started like a
    process: its first draw happens at t = 0 in an urgent event. ``on_batch`` (None: none)
    is called with the arrival times [s] of each batch drawn (those up to ``duration``),
    before the first of them happens.
    """

    __slots__ = ("env", "rng", "period", "duration", "arrive", "on_batch", "_times", "_j", "_t",
                 "_queue", "_eid", "_wake", "_callbacks")

    def __init__(self, env: simpy.Environment, rng: np.random.Generator, period: float,
                 duration: float, arrive: Callable[[int, float], None],
                 on_batch: Callable[[list[float]], None] | None = None) -> None:
        self.env = env
        self.rng = rng
        self.period = period
        self.duration = duration
        self.arrive = arrive
        self.on_batch = on_batch
        self._times: Iterator[float] = iter(())  # the arrival times of the batch drawn
        self._j = 0
        self._t = 0.0  # the time of the next arrival (0 before the first draw)
        self._queue = env._queue
        self._eid = env._eid
        #: the one arrival event, reused (one is pending at a time)
        self._wake = Wake(env, self._fire)
        self._callbacks = self._wake.callbacks
        schedule_at(env, Wake(env, self._next), URGENT, env.now)

    def _draw(self) -> float:
        """The first arrival time of a fresh batch of gaps (``t += gap`` from the last one)."""
        times = accumulate(self.rng.exponential(self.period, BATCH).tolist(), initial=self._t)
        if self.on_batch is not None:
            ts = list(times)
            self.on_batch(ts[1:bisect_right(ts, self.duration)])
            times = iter(ts)
        self._times = times
        next(times)  # the last time itself
        return next(times)

    def _next(self, _ev: Event | None = None) -> None:
        """Schedule the first arrival (or none past the duration)."""
        self._t = t = self._draw()
        if t <= self.duration:
            now = self.env._now
            heappush(self._queue, (now + (t - now), NORMAL, next(self._eid), self._wake))

    def _fire(self, _ev: Event) -> None:
        """The arrival now, and the next one scheduled (or none past the duration)."""
        j = self._j
        self._j = j + 1
        self.arrive(j, self._t)
        t = next(self._times, None)
        if t is None:
            t = self._draw()
        self._t = t
        if t > self.duration:
            return
        now = self.env._now
        ev = self._wake
        ev.callbacks = self._callbacks
        heappush(self._queue, (now + (t - now), NORMAL, next(self._eid), ev))  # as a timeout
