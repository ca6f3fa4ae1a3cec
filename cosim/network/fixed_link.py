"""The FIFO frame link of a lean open-loop run: fixed bandwidth and deadline, no drop heap.

Units: time in s, data in bit, bandwidth in Hz, deadlines in s.

:class:`FixedFrameLink` is :class:`~cosim.network.link.FrameLink` (docs/model.md
section 3.4, same frames, same drop rule, same events) for a link whose bandwidth
and relative deadline never change, as in an open-loop run (section 3.9). Then
every packet's deadline is ``t_enqueue + D`` and its first frame is the first
frame start at or after ``t_enqueue``, both non-decreasing in arrival order, so
drop times (the frame start of the frame holding the deadline, or the first
frame if later) are non-decreasing too: the head of the line is always a packet
whose drop comes first. Two consequences, which :class:`FrameLink` reaches
through its deadline heap:

- a packet is dropped only as the head (at the instant it becomes the head, at
  the latest), so the head's departure or drop is the link's next event;
- a put behind a head never moves that event.

So the link keeps no heap, and schedules exactly :class:`FrameLink`'s wake-ups:
one when a put finds the link idle, one at the end of each instant whose events
leave a head, each at the head's departure (if not after its drop time) or drop.
Events at one instant are FrameLink's too (deliveries in FIFO order, then drops;
docs/model.md section 3.2), and so is the order of the wake-ups among other
events (each is queued at the same moment, so its SimPy event id sits at the
same place). One wake-up is pending at a time: the link reuses one event.
"""

from __future__ import annotations

from heapq import heappush
from math import ceil
from typing import Any

import simpy

from cosim.network.frame_plan import FramePlan
from cosim.network.link import FrameLink
from cosim.network.packet import INF, Packet, Wake
from cosim.network.service import BIT_TOL, NEVER

__all__ = ["FixedFrameLink"]


class FixedFrameLink(FrameLink):
    """A FIFO :class:`FrameLink` whose bandwidth and relative deadline are fixed (see the module
    docstring); :meth:`set_bandwidth` and :meth:`set_deadline` refuse a change."""

    def __init__(self, env: simpy.Environment, name: str, **kwargs: Any) -> None:
        super().__init__(env, name, **kwargs)
        self._wake = Wake(env, self._on_wake)
        self._callbacks = self._wake.callbacks
        self._queue = env._queue
        self._eid = env._eid
        self._tnext = INF  # the time of the head's next event: its departure or its drop
        self._hdrops = False  # whether that event is its drop
        self._hkd = 0  # the frame starting at the head's drop time

    def set_bandwidth(self, bandwidth: float) -> None:
        """Refused: the bandwidth of this link is fixed (ValueError)."""
        raise ValueError("a FixedFrameLink's bandwidth is fixed")

    def set_deadline(self, deadline: float) -> None:
        """Refused unless unchanged: the relative deadline of this link is fixed (ValueError)."""
        if float(deadline) != self._rel_deadline:
            raise ValueError("a FixedFrameLink's deadline is fixed")

    def search_in(self, plan: FramePlan) -> None:
        """Find the heads' finishing frames with ``plan`` (the frames' own answers, drawn
        ahead: docs/model.md section 3.9); ``plan`` must be of this link's frames."""
        if plan.service is not self.frames:
            raise ValueError("a plan of another link's frames")
        self._find = plan.finish

    def put(self, packet: Packet) -> Packet:
        """Enqueue ``packet`` now (its arrival): sets seq, t_enqueue and deadline; returns it."""
        now = self.env._now
        packet.seq = n = self.arrived  # the packets put before it (Link's seq counter)
        self.arrived = n + 1
        packet.t_enqueue = now
        packet.deadline = now + self._rel_deadline
        self.arrived_bits += packet.bits
        self._q.append(packet)
        if self._head is None:
            t = self._plan(packet)
            if t < self._timer_at:  # queue the wake-up at t (``Link._wake_at``)
                ev = self._wake
                ev.callbacks = self._callbacks
                self._timer_at = t
                heappush(self._queue, (t, self._priority, next(self._eid), ev))
        return packet

    def _plan(self, p: Packet) -> float:
        """Make ``p`` the head: the frame that completes it, its departure and, if that is
        after its deadline, its drop time (FrameLink's ``_plan_head`` and ``_drop_time``);
        returns the time of its next event [s] (inf: none).

        Frame k starts at k T_f. ``p``'s first frame (the first start at or after its
        enqueueing, ``_ka``) is never computed in full where a comparison settles it.
        """
        self._head = p
        tf, kc, t0, bits = self._tf, self._kc, p.t_enqueue, p.bits
        if kc * tf >= t0:  # queued at the start of frame kc (kc = -1: never)
            left = self._left
            if left <= 0.0:
                kf, hleft = self._find(kc + 1, bits, self.bandwidth)
            elif bits <= left + BIT_TOL:  # it takes frame kc's leftover
                kf, hleft = kc, left - bits
                if hleft < 0.0:
                    hleft = 0.0
            else:
                kf, hleft = self._find(kc + 1, bits - left, self.bandwidth)
        else:  # served from its first frame, kc + 1 or later
            ks = kc + 1
            if ks * tf < t0:  # FrameLink._first_start_at_or_after(t0) at te = ke = 0, inlined
                ks = ceil(t0 / tf)  # (a call per arrival at an idle link costs 3 % of a round)
                while ks > 0 and (ks - 1) * tf >= t0:
                    ks -= 1
                while ks * tf < t0:
                    ks += 1
            kf, hleft = self._find(ks, bits, self.bandwidth)
        self._kf = kf
        self._hleft = hleft
        tdep = INF if kf == NEVER else (kf + 1) * tf
        dl = p.deadline
        if tdep <= dl:  # departs by its deadline, so before any drop
            self._hdrops = False
            self._tnext = tdep
            return tdep
        p._ka = self._first_start_at_or_after(t0)  # FrameLink's drop rule, from here on
        p._td = tx = self._drop_time(p)
        self._hkd = self.frame_at(tx)
        if tdep <= tx:
            self._hdrops = False
            self._tnext = tdep
            return tdep
        self._hdrops = True
        self._tnext = tx
        return tx

    def _on_wake(self, _ev: Any) -> None:
        """The link's events now: departures of the heads due (in FIFO order), then drops."""
        self._timer_at = INF
        now = self.env._now
        q, cb = self._q, self.on_depart
        while True:
            p = self._head
            if p is None:
                return
            t = self._tnext
            if t > now:
                break
            if self._hdrops:
                self._kc = self._hkd - 1  # frames before the drop went to p
                self._left = 0.0
                dropped = True
                self.dropped += 1
                self.dropped_bits += p.bits
            else:
                self._kc = self._kf
                self._left = self._hleft
                dropped = False
                self.delivered += 1
                self.delivered_bits += p.bits
            q.popleft()
            if q:
                self._plan(q[0])
            else:
                self._head = None
            p.t_depart = t
            p.dropped = dropped
            p._gone = True
            if cb is not None:
                cb(p, t, dropped)
        if t < self._timer_at:  # queue the wake-up at t (``Link._wake_at``)
            ev = self._wake
            ev.callbacks = self._callbacks
            self._timer_at = t
            heappush(self._queue, (t, self._priority, next(self._eid), ev))
