"""The verification server of the SimPy engine: a single server with deadlines, FIFO or EDF.

Units: time in s, data in bit, ``mu`` in packets/s, ``rate`` in bit/s,
bandwidth in Hz (recorded only), deadlines in s.

:class:`ServerLink` is the link of ``service = "exponential"`` and
``service = "deterministic"``, used for verification (its service law is a
textbook one, not the radio's); its vectorised counterpart is
:class:`cosim.network.server_queue.ServerQueue`. Event priorities and the
``on_depart`` contract are those of every link (:mod:`cosim.network.packet`).
:class:`EdfServerLink` serves its waiting packets earliest deadline first
(``scheduler = "edf"``). See docs/model.md section 3.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import simpy
from simpy.events import URGENT

from cosim.network.counter import DEFAULT_BLOCK
from cosim.network.edf import DeadlineQueue, EdfOrder
from cosim.network.packet import INF, Link, OnDepart, Packet, check_bandwidth
from cosim.network.service import server_stream

__all__ = ["ServerLink", "EdfServerLink"]


class ServerLink(Link):
    """Single FIFO server for verification (``service = "exponential"`` or ``"deterministic"``).

    ``"exponential"``: service times i.i.d. Exp(``mu``) [mu in packets/s], the
    draw of packet ``seq`` being index ``seq`` of a :class:`~cosim.network.counter.CounterStream` on
    ``seed``. ``"deterministic"``: fluid service at ``rate`` bit/s, service
    time ``bits / rate`` (departures in a busy period are computed as its start
    plus cumulative bits / rate). Deadline rule: when a packet reaches the head
    of the line, it is dropped then if its deadline is earlier than its
    completion time. ``bandwidth`` is recorded only (it does not change the
    service).
    """

    def __init__(
        self,
        env: simpy.Environment,
        name: str,
        *,
        kind: str,
        mu: float | None = None,
        rate: float | None = None,
        seed: np.random.SeedSequence | int | None = None,
        bandwidth: float | None = None,
        deadline: float = INF,
        on_depart: OnDepart | None = None,
        priority: int = URGENT,
        block_size: int = DEFAULT_BLOCK,
    ) -> None:
        super().__init__(env, name, bandwidth=bandwidth, deadline=deadline,
                         on_depart=on_depart, priority=priority)
        self._stream = server_stream(kind, mu, rate, seed, block_size)
        self.kind = kind
        self.mu = mu
        self.rate = rate
        self._exp = kind == "exponential"
        self._t_evt = INF  # time of the head's departure or drop
        self._evt_drop = False
        self._busy_t0 = 0.0  # deterministic: start of the busy period ...
        self._busy_bits = 0.0  # ... and bits served in it so far

    def set_bandwidth(self, bandwidth: float) -> None:
        """Record a bandwidth [Hz]; verification servers ignore it."""
        self.bandwidth = check_bandwidth(bandwidth)

    def _enqueue(self, p: Packet, now: float) -> None:
        self._q.append(p)
        if len(self._q) == 1:
            self._busy_t0 = now
            self._busy_bits = 0.0
            self._start_head(now)
            self._wake_at(self._t_evt)

    def _start_head(self, now: float) -> None:
        q = self._q
        if not q:
            self._t_evt = INF
            return
        self._plan(q[0], now)

    def _plan(self, p: Packet, now: float) -> None:
        """``p`` reaches the server at ``now`` [s]: its departure, or its drop at once."""
        if self._exp:
            c = now + self._stream.value(p.seq) / self.mu
        else:
            c = self._busy_t0 + (self._busy_bits + p.bits) / self.rate
        if p.deadline < c:
            self._t_evt, self._evt_drop = now, True
        else:
            self._t_evt, self._evt_drop = c, False

    def _advance(self, now: float) -> None:
        q = self._q
        while q and self._t_evt <= now:
            t = self._t_evt
            dropped = self._evt_drop
            p = q.popleft()
            if not dropped:
                self._busy_bits += p.bits
            self._start_head(t)
            self._finish(p, t, dropped)
        if q:
            self._wake_at(self._t_evt)


class EdfServerLink(EdfOrder, ServerLink):
    """:class:`ServerLink` whose waiting packets are served earliest absolute deadline first.

    Non-preemptive: the packet in service stays until it departs (or is
    dropped at once on reaching the server, by the same deadline rule); when
    the server frees at ``t``, the next is the waiting packet of earliest
    absolute deadline (ties: arrival order), chosen among the packets put
    before that event (one put later at the same instant waits). Service
    times are those of :class:`ServerLink` (exponential: the draw of the
    packet's ``seq``; deterministic: the busy period's cumulative bits / rate),
    so with one relative deadline for every packet the results are
    :class:`ServerLink`'s. See docs/model.md section 3.4.
    """

    scheduler = "edf"

    def __init__(self, env: simpy.Environment, name: str, **kwargs: Any) -> None:
        super().__init__(env, name, **kwargs)
        self._head: Packet | None = None
        self._wait = DeadlineQueue()

    def _enqueue(self, p: Packet, now: float) -> None:
        if self._head is None:
            self._busy_t0 = now
            self._busy_bits = 0.0
            self._head = p
            self._plan(p, now)
            self._wake_at(self._t_evt)
        else:
            self._wait.push(p)

    def _advance(self, now: float) -> None:
        while self._head is not None and self._t_evt <= now:
            t = self._t_evt
            dropped = self._evt_drop
            p = self._head
            if not dropped:
                self._busy_bits += p.bits
            nxt = self._wait.pop()
            self._head = nxt
            if nxt is None:
                self._t_evt = INF
            else:
                self._plan(nxt, t)
            self._finish(p, t, dropped)
        if self._head is not None:
            self._wake_at(self._t_evt)
