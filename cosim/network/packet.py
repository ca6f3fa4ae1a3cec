"""A packet and the part every SimPy link shares: queue bookkeeping, deadlines, wake-ups.

Units: time in s, data in bit, bandwidth in Hz, deadlines in s.

:class:`Packet` is what a link carries; :class:`Link` is the common base of
the SimPy links (:class:`cosim.network.link.FrameLink`,
:class:`cosim.network.server.ServerLink`): the FIFO queue, the arrived /
delivered / dropped counters, the relative deadline given to packets put
(``>= 0`` or inf, :func:`~cosim.network.service.check_deadline`), the
``on_depart`` callback and one pending wake-up event. Subclasses decide when
the packets leave. See docs/model.md section 3.

All link events are scheduled with priority ``URGENT`` by default, so at one
instant deliveries and drops come before ordinary timeouts (docs/model.md
section 3, "Events at one instant"); at an instant, deliveries come before
drops. ``on_depart(packet, t_depart, dropped)`` is called with ``env.now ==
t_depart`` after the link's state is updated, so it may call :meth:`Link.put`,
:meth:`Link.set_bandwidth` or :meth:`Link.set_deadline` on any link.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from heapq import heappush
from typing import Any

import simpy
from simpy.events import URGENT, Event

from cosim.network.service import check_deadline

INF = math.inf

__all__ = ["Packet", "OnDepart", "Link", "Wake", "check_bandwidth", "schedule_at"]


class Packet:
    """One packet. The caller sets ``bits`` (> 0) and ``meta``; :meth:`Link.put` sets the rest.

    ``seq``: per-link counter from 0; ``t_enqueue``, ``t_depart``: s;
    ``deadline``: absolute time (s) by which it must be delivered (inf = none);
    ``dropped``: set when it leaves. ``meta`` is opaque (round, sensor, ...).
    """

    __slots__ = ("bits", "meta", "seq", "t_enqueue", "deadline", "t_depart", "dropped",
                 "_ka", "_td", "_gone")

    def __init__(self, bits: float, meta: Any = None) -> None:
        if not bits > 0:
            raise ValueError(f"packet bits must be > 0, got {bits!r}")
        self.bits = bits
        self.meta = meta
        self.seq = -1
        self.t_enqueue = math.nan
        self.deadline = INF
        self.t_depart = math.nan
        self.dropped = False
        self._ka = 0  # FrameLink: first frame at whose start the packet is queued
        self._td = INF  # FrameLink: drop time under the current frame grid
        self._gone = False

    @property
    def delay(self) -> float:
        """``t_depart - t_enqueue`` [s] (nan while queued)."""
        return self.t_depart - self.t_enqueue

    def __repr__(self) -> str:
        return (f"Packet(seq={self.seq}, bits={self.bits}, t_enqueue={self.t_enqueue}, "
                f"deadline={self.deadline}, t_depart={self.t_depart}, dropped={self.dropped}, "
                f"meta={self.meta!r})")


OnDepart = Callable[[Packet, float, bool], Any]


class Link:
    """Common part of a link: counters, deadlines, the callback and one pending wake-up.

    Subclasses implement ``_enqueue(packet, now)``, ``_advance(now)`` and
    :meth:`set_bandwidth`. Relative deadlines (s) are ``>= 0`` or inf (none),
    the domain of every link of both engines
    (:func:`~cosim.network.service.check_deadline`); ``0`` makes every packet
    miss. Negative or NaN: ValueError.

    ``scheduler`` names the order of the waiting packets: ``"fifo"`` (arrival
    order, the queue ``_q``) here; the EDF subclasses
    (:class:`cosim.network.link.EdfFrameLink`,
    :class:`cosim.network.server.EdfServerLink`) say ``"edf"``.
    """

    #: order of the waiting packets: "fifo" (arrival) or "edf" (absolute deadline)
    scheduler: str = "fifo"

    def __init__(
        self,
        env: simpy.Environment,
        name: str,
        *,
        bandwidth: float | None,
        deadline: float = INF,
        on_depart: OnDepart | None = None,
        priority: int = URGENT,
    ) -> None:
        self.env = env
        self.name = name
        self.on_depart = on_depart
        self.bandwidth = bandwidth
        self._rel_deadline = check_deadline(deadline)
        self._priority = priority
        self._seq = 0
        self.arrived = 0
        self.delivered = 0
        self.dropped = 0
        self.arrived_bits = 0.0
        self.delivered_bits = 0.0
        self.dropped_bits = 0.0
        self._q: deque[Packet] = deque()
        self._timer: Event | None = None
        self._timer_at = INF

    # -- public API ------------------------------------------------------------------------

    @property
    def deadline(self) -> float:
        """Relative deadline [s] given to packets put from now on (inf = none)."""
        return self._rel_deadline

    def set_deadline(self, deadline: float) -> None:
        """Relative deadline [s] for packets put from now on: ``deadline = t_enqueue + D``."""
        self._rel_deadline = check_deadline(deadline)

    def set_bandwidth(self, bandwidth: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def put(self, packet: Packet) -> Packet:
        """Enqueue ``packet`` now (its arrival): sets seq, t_enqueue and deadline; returns it."""
        now = self.env.now
        packet.seq = self._seq
        self._seq += 1
        packet.t_enqueue = now
        packet.deadline = now + self._rel_deadline
        self.arrived += 1
        self.arrived_bits += packet.bits
        self._enqueue(packet, now)
        return packet

    def queued(self) -> list[Packet]:
        """Packets still queued, in service order (FIFO: arrival order), e.g. to report them
        at the end of a run."""
        return [p for p in self._q if not p._gone]

    @property
    def queued_packets(self) -> int:
        """Number of packets still queued."""
        return self.arrived - self.delivered - self.dropped

    @property
    def queued_bits(self) -> float:
        """Bits of the packets still queued (whole packets, served part included)."""
        return float(sum(p.bits for p in self._q if not p._gone))

    def stats(self) -> dict[str, float]:
        """Counters: arrived / delivered / dropped / queued, in packets and in bits."""
        return {
            "arrived": self.arrived,
            "delivered": self.delivered,
            "dropped": self.dropped,
            "queued_packets": self.queued_packets,
            "arrived_bits": self.arrived_bits,
            "delivered_bits": self.delivered_bits,
            "dropped_bits": self.dropped_bits,
            "queued_bits": self.queued_bits,
        }

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, arrived={self.arrived}, "
                f"delivered={self.delivered}, dropped={self.dropped})")

    # -- machinery ---------------------------------------------------------------------------

    def _enqueue(self, packet: Packet, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _advance(self, now: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _finish(self, p: Packet, t: float, dropped: bool) -> None:
        """Record that ``p`` left at ``t`` (== env.now) and call ``on_depart``."""
        p.t_depart = t
        p.dropped = dropped
        p._gone = True
        if dropped:
            self.dropped += 1
            self.dropped_bits += p.bits
        else:
            self.delivered += 1
            self.delivered_bits += p.bits
        cb = self.on_depart
        if cb is not None:
            cb(p, t, dropped)

    def _wake_at(self, t: float) -> None:
        """Make sure ``_advance`` runs at exactly ``t`` (unless a wake-up is due earlier)."""
        if t >= self._timer_at:
            return
        env = self.env
        ev = Wake(env, self._on_wake)
        heappush(env._queue, (t, self._priority, next(env._eid), ev))  # schedule_at, inlined
        self._timer = ev
        self._timer_at = t

    def _on_wake(self, ev: Event) -> None:
        if ev is not self._timer:
            return  # superseded by an earlier wake-up
        self._timer = None
        self._timer_at = INF
        self._advance(self.env.now)


def check_bandwidth(w: float) -> float:
    """``w`` as a float bandwidth [Hz]: finite and > 0, else ValueError."""
    w = float(w)
    if not (w > 0 and math.isfinite(w)):
        raise ValueError(f"bandwidth must be a finite bandwidth > 0 Hz, got {w!r}")
    return w


class Wake(Event):
    """An event born triggered (ok, value None) with one ``callback``; see :func:`schedule_at`."""

    def __init__(self, env: simpy.Environment, callback: Callable[[Event], None]) -> None:
        self.env = env
        self.callbacks = [callback]
        self._ok = True
        self._value = None


def schedule_at(env: simpy.Environment, ev: Event, priority: int, t: float) -> None:
    """Queue ``ev`` at exactly ``t`` [s] (>= now) with ``priority``.

    What ``env.schedule(ev, priority, delay)`` does for the delay with ``now + delay
    == t`` (SimPy queues ``(now + delay, priority, eid, ev)``), without computing it.
    """
    heappush(env._queue, (t, priority, next(env._eid), ev))
