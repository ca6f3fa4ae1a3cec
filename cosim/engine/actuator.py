"""The open-loop actuator without a per-step event: its steps replayed only where they matter.

Units: time in s, steps are plant-step indices m.

In an open-loop run without a log the actuator changes nothing the rest of the
simulation sees: the plant does not move and every command is zero (clipped to
the command limits). All the actuator decides is *when rounds close* (a
delivered round closes at the first actuator step at which its commands have
expired) and *when a round's command is first applied* (``t_applied``). Its
rule (docs/model.md section 3, Actuator; :meth:`cosim.engine.loop.Loop._select`)
picks, at step m, the newest usable delivered round; the set of usable rounds
changes only at a few steps per round: the first actuator step at or after its
delivery, the step its commands expire, the step it was sensed at and, for
``"fresh-only"``, the first and last steps of its freshness window. Between two
such *change steps* the pick is the same, so evaluating the rule at the change
steps alone gives the very same closings and ``t_applied`` as evaluating it at
every step.

:class:`LazyActuator` keeps the change steps in a heap and evaluates them in
step order, each one before the first event later than its instant (the loop
calls :meth:`LazyActuator.catch_up` before it closes or delivers a round), so
closings interleave with the rounds lost at link events exactly as under the
per-step clock. The step instants are the clock's own floats
(:func:`step_instants`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from heapq import heappop, heappush

import numpy as np
import simpy
from simpy.events import Event

from cosim.network.packet import Wake, schedule_at
from cosim.round import Round


def event_at(env: simpy.Environment, t: float, priority: int) -> Event:
    """An event that fires at exactly ``t`` [s] (>= now), with SimPy ``priority``."""
    ev = Wake(env, _nothing)
    schedule_at(env, ev, priority, t)
    return ev


def _nothing(_ev: Event) -> None:
    """The callback of a bare event (a process waiting on it adds its own)."""


def step_instants(steps: int, dt: float, lag: float) -> tuple[np.ndarray, np.ndarray]:
    """Plant instants ``p_m`` and actuator instants ``a_m`` [s], m = 0..steps, as SimPy has them.

    The clock waits ``m T_d - a_{m-1}`` from ``a_{m-1}`` (so ``p_m = a_{m-1} + (m T_d -
    a_{m-1})``, with ``a_{-1} = 0``) and then ``lag`` (so ``a_m = p_m + lag``). From m = 2 on
    the subtraction is exact (Sterbenz) and ``p_m = m T_d``; the first steps are computed one
    by one and the rest is checked.
    """
    t = np.arange(steps + 1) * dt
    p = t.copy()
    a = t + lag
    for m in range(1, min(3, steps + 1)):
        p[m] = a[m - 1] + (t[m] - a[m - 1])
        a[m] = p[m] + lag
    prev = a[:-1]
    if not np.array_equal(prev + (t[1:] - prev), p[1:]):  # pragma: no cover - never seen
        for m in range(1, steps + 1):
            p[m] = a[m - 1] + (t[m] - a[m - 1])
            a[m] = p[m] + lag
    return p, a


class LazyActuator:
    """The actuator steps of an open-loop run, evaluated at the change steps only.

    ``close(rnd)`` closes a round (the loop's bookkeeping); ``steps`` is the last
    step; ``dt`` = T_d [s]; ``lag`` the actuator's delay after the step instant
    [s]; ``horizon`` N; ``ratio`` r; ``fresh`` whether the rule is ``"fresh-only"``.

    A delivered round is *usable* at the steps of one interval, ``[max(m_1, m_j),
    m_j + N)`` (``"buffer"``), intersected with its freshness window ``[m_0, m_0 +
    r)`` (``"fresh-only"``), where ``m_1`` is the first actuator step at or after its
    delivery, ``m_j`` its sensing step and ``m_0 = ceil((t_delivered - lag) / T_d)``;
    it closes at step ``max(m_1, m_j + N)``. At a step the rule picks the usable
    round with the largest j (:meth:`cosim.engine.loop.Loop._select`); the rounds
    that close at one step close in delivery order.
    """

    _CLOSE, _END, _START = 0, 1, 2  # the order of a step's changes: all before the pick

    def __init__(self, close: Callable[[Round], object], *, steps: int, dt: float,
                 lag: float, horizon: int, ratio: int, fresh: bool) -> None:
        self.close = close
        self.steps = steps
        self.dt = dt
        self.lag = lag
        self.horizon = horizon
        self.ratio = ratio
        self.fresh = fresh
        self.plant_at, at = step_instants(steps, dt, lag)
        self.at = at.tolist()  # a_m [s], Python floats for cheap comparisons
        self._changes: list[tuple[int, int, int, Round]] = []  # (step, kind, seq, round)
        self._usable: set[int] = set()  # seqs of the usable rounds
        self._pick: list[tuple[int, int, Round]] = []  # (-j, seq, round): usable ones and stale
        self._pending: list[Round] = []  # delivered rounds in delivery order (closed ones pruned)
        self._seq = 0

    def first_step_at_or_after(self, t: float) -> int:
        """The first step m whose actuator instant ``a_m >= t`` (``steps + 1`` if none)."""
        at, last = self.at, self.steps
        m = math.ceil((t - self.lag) / self.dt) if t > 0.0 else 0
        m = min(max(m, 0), last + 1)
        while m > 0 and at[m - 1] >= t:
            m -= 1
        while m <= last and at[m] < t:
            m += 1
        return m

    def delivered(self, rnd: Round, t: float) -> None:
        """Round ``rnd``'s command arrived at ``t`` [s]: note the steps where it matters."""
        self._pending.append(rnd)
        self._seq = seq = self._seq + 1
        if seq % 4096 == 0:  # prune the closed rounds now and then
            self._pending = [r for r in self._pending if not r.done]
        m1 = self.first_step_at_or_after(t)
        last, changes = self.steps, self._changes
        if m1 > last:
            return  # the actuator never sees it: it closes at the end of the run
        expiry = rnd.m + self.horizon
        lo, hi = (m1 if m1 > rnd.m else rnd.m), expiry
        if self.fresh:
            m0 = math.ceil((t - self.lag) / self.dt)
            lo, hi = max(lo, m0), min(hi, m0 + self.ratio)
        close = m1 if m1 > expiry else expiry  # it is usable before it closes, not after
        if close <= last:
            heappush(changes, (close, self._CLOSE, seq, rnd))
        if lo < hi and lo <= last:
            heappush(changes, (lo, self._START, seq, rnd))
            if hi < close and hi <= last:  # else its close ends it
                heappush(changes, (hi, self._END, seq, rnd))

    def catch_up(self, t: float, inclusive: bool = False) -> None:
        """Evaluate the change steps whose instant is before ``t`` [s] (or at it: ``inclusive``)."""
        changes, at, usable, pick = self._changes, self.at, self._usable, self._pick
        while changes:
            m = changes[0][0]
            a = at[m]
            if a > t or (a == t and not inclusive):
                return
            while changes and changes[0][0] == m:
                _, kind, seq, rnd = heappop(changes)
                if kind == self._CLOSE:
                    usable.discard(seq)
                    self.close(rnd)
                elif kind == self._END:
                    usable.discard(seq)
                else:
                    usable.add(seq)
                    heappush(pick, (-rnd.j, seq, rnd))
            while pick and pick[0][1] not in usable:
                heappop(pick)
            if pick:
                chosen = pick[0][2]
                if chosen.t_applied is None:
                    chosen.t_applied = a

    def finish(self) -> list[Round]:
        """Evaluate every change step left; the delivered rounds still open, in delivery order."""
        self.catch_up(math.inf)
        return [r for r in self._pending if not r.done]
