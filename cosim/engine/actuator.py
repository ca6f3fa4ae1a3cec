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

:class:`LazyActuator` keeps the closing steps in step order (one queue) and,
of the first usable steps, only the last round's: it is that round's pick
unless the next round starts at the same step, which the next delivery, or
the clock passing that step, settles. It evaluates the closings before the
first round lost later than their instant (the loop calls
:meth:`LazyActuator.catch_up` before it closes a lost round, and at the end), so
closings interleave with the rounds lost at link events exactly as under the
per-step clock. The step instants are the clock's own floats
(:func:`step_instants`).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections import deque
from collections.abc import Callable
from math import ceil

import numpy as np
import simpy
from simpy.events import Event

from cosim.network.packet import Wake, schedule_at
from cosim.round import Round

CLOSE_BATCH = 64
"""Rounds: :meth:`LazyActuator.delivered` evaluates the change steps due once more than
this many wait to close (when it does so changes no result, only how long rounds live)."""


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

    Rounds are delivered in increasing j at non-decreasing times (each loop's
    commands leave one FIFO downlink in round order), so ``m_1``, ``m_j`` and
    ``m_0``, and with them each round's first usable step, its last one and its
    closing step, are non-decreasing in delivery order. Hence the round picked
    at a step is the last one whose usable interval has started, if it has not
    ended (an earlier one ends no later); a round is picked, and its
    ``t_applied`` set, at its first usable step unless a later round starts at
    that very step. The change steps reduce to the closings, a queue in step order,
    and the last start (:meth:`delivered` refuses a round out of that order).
    """

    __slots__ = ("close", "steps", "dt", "lag", "horizon", "ratio", "fresh", "plant_at", "at",
                 "_at_end", "_closes", "_lo", "_close", "_start", "_start_m", "_tail")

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
        self._at_end = self.at + [math.inf]  # the same, and a_{steps+1} = inf (a sentinel)
        self._closes: deque[tuple[int, Round]] = deque()  # (closing step, round)
        self._lo = 0  # the last round's first usable step ...
        self._close = 0  # ... and its closing step
        #: the last round with a usable step, and its first one: picked there unless a later
        #: round starts at the same step (its t_applied is set once that is known)
        self._start: Round | None = None
        self._start_m = 0
        self._tail: list[Round] = []  # delivered rounds closing at the end of the run

    def delivered(self, rnd: Round, t: float) -> None:
        """Round ``rnd``'s command arrived at ``t`` [s]: note the steps where it matters.

        Its changes come at steps whose instants are at or after ``t``, so the
        change steps before ``t`` may be evaluated before or after this call.
        """
        at, last = self._at_end, self.steps
        c = ceil((t - self.lag) / self.dt)
        # the first step m with a_m >= t (last + 1: none), from c on
        m1 = (c if c <= last else last + 1) if t > 0.0 and c > 0 else 0
        while m1 > 0 and at[m1 - 1] >= t:
            m1 -= 1
        while at[m1] < t:
            m1 += 1
        if m1 > last:
            self._tail.append(rnd)  # the actuator never sees it: it closes at the end of the run
            return
        m = rnd.m
        expiry = m + self.horizon
        lo = m1 if m1 > m else m
        hi = expiry
        if self.fresh:  # m0 = c
            if c > lo:
                lo = c
            if c + self.ratio < hi:
                hi = c + self.ratio
        close = m1 if m1 > expiry else expiry  # it is usable before it closes, not after
        if lo < self._lo or close < self._close:
            raise ValueError("rounds must be delivered in order (their change steps "
                             "non-decreasing)")
        self._lo = lo
        self._close = close
        if close <= last:
            closes = self._closes
            closes.append((close, rnd))
            if len(closes) > CLOSE_BATCH:  # close what is due, to free it
                self.catch_up(t)
        else:
            self._tail.append(rnd)
        if lo < hi and lo <= last:
            prev = self._start
            if prev is not None and self._start_m < lo:  # prev is picked at its first step
                prev.t_applied = at[self._start_m]
            self._start = rnd
            self._start_m = lo

    def catch_up(self, t: float, inclusive: bool = False) -> None:
        """Evaluate the change steps whose instant is before ``t`` [s] (or at it: ``inclusive``):
        the closings of each step in delivery order, and the picks.

        A round is picked (if at all) at its first usable step, which comes before its
        closing step, and nothing else reads its ``t_applied``: so the picks due are made
        first, then the closings due, in step order.
        """
        at = self.at
        due = bisect_right(at, t) if inclusive else bisect_left(at, t)  # the steps m < due
        start = self._start
        if start is not None and self._start_m < due:  # no later round starts there now
            start.t_applied = at[self._start_m]
            self._start = None
        closes, close = self._closes, self.close
        while closes and closes[0][0] < due:
            close(closes.popleft()[1])

    def finish(self) -> list[Round]:
        """Evaluate every change step left; the delivered rounds still open, in delivery order."""
        self.catch_up(math.inf, inclusive=True)
        return [r for r in self._tail if not r.done]
