"""The frame link: a bit queue served frame by frame (SimPy), FIFO or EDF, and ``make_link``.

Units: time in s, data in bit, bandwidth in Hz, deadlines in s.

Semantics of :class:`FrameLink` (docs/model.md section 3). Frames run back to back
on the link's own clock from t = 0; frame ``k`` starts at ``t_e + (k - k_e)
T_f`` where ``(t_e, k_e)`` is the start of the current bandwidth epoch and
``T_f = n / W``. At each frame start, packets put at or before that instant are
queued; every queued packet whose deadline is earlier than that frame's end is
dropped (drop time = the frame start) and its bits leave the queue; then the
frame serves its bits FIFO. A packet departs at the end of the frame that
serves its last bit; leftover bits of a frame go to the next packet that was
queued at the frame start; a decoding-error frame serves 0 bits.

Cost grows with packets, not frames: one SimPy event per departure, drop or
change of plan. The frame in which the head finishes is found by bisection
over the cumulative bits of the frames from its first one on, drawn only
there (:meth:`FrameService.finish_frame`: idle frames are never drawn); drops are
ordered by deadline in a heap, each packet's drop time fixed arithmetically
from the frame grid when it is put (and recomputed if the bandwidth changes).

Events and the ``on_depart`` callback follow the rules shared by every link
(:mod:`cosim.network.packet`). :class:`EdfFrameLink` serves the waiting
packets earliest absolute deadline first under the same frame rules
(``scheduler = "edf"``). :func:`make_link` builds a scenario link's
:class:`FrameLink` or verification :class:`~cosim.network.server.ServerLink`
(or their EDF variants).
"""

from __future__ import annotations

import math
from heapq import heappop, heappush
from typing import Any

import numpy as np
import simpy
from simpy.events import URGENT

from cosim.names import SCHEDULERS, SERVICES
from cosim.network.counter import DEFAULT_BLOCK
from cosim.network.edf import DeadlineQueue, EdfOrder
from cosim.network.packet import INF, Link, OnDepart, Packet, check_bandwidth
from cosim.network.server import EdfServerLink, ServerLink
from cosim.network.service import BIT_TOL, NEVER, FrameService

__all__ = ["FrameLink", "EdfFrameLink", "make_link", "SERVICES", "SCHEDULERS"]


class FrameLink(Link):
    """FIFO bit queue served by the frames of a :class:`FrameService` (``service = "fading"``).

    ``frames`` gives the bits of frame k; ``bandwidth`` W (Hz) sets ``T_f =
    n / W``; ``deadline`` is the relative deadline (s) of packets put from now
    on. See the module docstring for the semantics.
    """

    def __init__(
        self,
        env: simpy.Environment,
        name: str,
        *,
        frames: FrameService,
        bandwidth: float,
        deadline: float = INF,
        on_depart: OnDepart | None = None,
        priority: int = URGENT,
    ) -> None:
        bandwidth = check_bandwidth(bandwidth)
        super().__init__(env, name, bandwidth=bandwidth, deadline=deadline,
                         on_depart=on_depart, priority=priority)
        if env.now != 0:
            raise ValueError("a FrameLink's frames start at t = 0: create it before running")
        self.frames = frames
        self.blocklength = frames.blocklength
        self._n = float(frames.blocklength)
        self._paper = frames.bandwidth_dependent
        #: the head's search, ``(k_start, need, W) -> (k, left)``: the frames' own unless "paper"
        self._find = self._search if self._paper else frames.finish_frame
        # Frame grid: start(k) = te + (k - ke) * Tf for k >= ke; start(ke - 1) = prev_start.
        self._tf = self._n / bandwidth
        self._te = 0.0
        self._ke = 0
        self._prev_start = -INF
        self._s_before = 0.0  # paper: bits of frame ke - 1
        # Service position: frame kc with `left` unused bits (for packets queued at its start).
        self._kc = -1
        self._left = 0.0
        # Head: finishing frame, bits left in it after the head, departure time.
        self._head: Packet | None = None
        self._kf = NEVER
        self._hleft = 0.0
        self._tdep = INF
        self._h_ks = 0  # paper re-planning: the head's search started at frame _h_ks ...
        self._h_need = 0.0  # ... needing _h_need bits from there
        self._heap: list[tuple[float, int, Packet]] = []

    # -- frame grid --------------------------------------------------------------------------

    @property
    def frame_duration(self) -> float:
        """Duration T_f = n / W [s] of frames from the current epoch on."""
        return self._tf

    def frame_start(self, k: int) -> float:
        """Start time [s] of frame ``k`` (frames of the current epoch and the one before it)."""
        if k < self._ke - 1:
            raise ValueError(f"frame {k} precedes the current bandwidth epoch")
        if k == self._ke - 1:
            return self._prev_start
        return self._te + (k - self._ke) * self._tf

    def frame_at(self, t: float) -> int:
        """Index of the frame containing ``t`` (start <= t < end); t must not precede frame ke-1."""
        te, ke, tf = self._te, self._ke, self._tf
        if t < te:
            return ke - 1
        k = ke + int((t - te) / tf)
        while te + (k + 1 - ke) * tf <= t:
            k += 1
        while k > ke and te + (k - ke) * tf > t:
            k -= 1
        return k

    def _first_start_at_or_after(self, t: float) -> int:
        te, ke, tf = self._te, self._ke, self._tf
        if t <= te:
            return ke - 1 if t <= self._prev_start else ke
        k = ke + math.ceil((t - te) / tf)
        while k > ke and te + (k - 1 - ke) * tf >= t:
            k -= 1
        while te + (k - ke) * tf < t:
            k += 1
        return k

    def _drop_time(self, p: Packet) -> float:
        """Start of the first frame >= p's first frame whose end is later than its deadline."""
        te, ke, tf = self._te, self._ke, self._tf
        dl = p.deadline
        if dl < te:
            k = ke - 1
        else:
            k = ke + int((dl - te) / tf)
            while te + (k + 1 - ke) * tf <= dl:
                k += 1
            while k >= ke and te + (k - ke) * tf > dl:
                k -= 1
        if p._ka > k:
            k = p._ka
        return self._prev_start if k == ke - 1 else te + (k - ke) * tf

    # -- bandwidth -----------------------------------------------------------------------------

    def set_bandwidth(self, bandwidth: float) -> None:
        """New bandwidth W [Hz]; it takes effect at the next frame boundary after now.

        Frames from that boundary on last ``n / W``. Frame bits are indexed by
        frame (they do not depend on W, except for ``rate_model = "paper"``,
        whose head-of-line packet is re-planned).
        """
        bandwidth = check_bandwidth(bandwidth)
        now = self.env.now
        k_now = self.frame_at(now)
        new_epoch = k_now + 1 != self._ke
        remaining = 0.0
        replan = (self._paper and self._head is not None
                  and (self._kf == NEVER or self._kf > k_now))
        if replan:  # bits the head receives in frames _h_ks..k_now, at the old bit rates
            ks, served = self._h_ks, 0.0
            if ks <= k_now:
                if ks == self._ke - 1:
                    served += self._s_before
                    ks += 1
                if k_now >= ks:
                    served += (k_now - ks + 1) * self.frames.paper_frame_bits(self.bandwidth)
            remaining = self._h_need - served
        if new_epoch:
            if self._paper:
                self._s_before = self.frames.paper_frame_bits(self.bandwidth)
            self._prev_start = self._te + (k_now - self._ke) * self._tf
            self._te = self._te + (k_now + 1 - self._ke) * self._tf
            self._ke = k_now + 1
        self.bandwidth = bandwidth
        self._tf = self._n / bandwidth
        if replan:
            self._h_ks = self._ke
            self._h_need = remaining
            self._kf, self._hleft = self._search(self._ke, remaining)
        if self._head is not None:
            kf = self._kf
            self._tdep = INF if kf == NEVER else self.frame_start(kf + 1)
        heap = self._heap
        for _, _, p in heap:
            if not p._gone:
                p._td = self._drop_time(p)
        t = self._tdep
        while heap and heap[0][2]._gone:
            heappop(heap)
        if heap and heap[0][2]._td < t:
            t = heap[0][2]._td
        if t < INF:
            self._wake_at(t)

    # -- queue -----------------------------------------------------------------------------------

    def _search(self, k_start: int, need: float, _bandwidth: float | None = None
                ) -> tuple[int, float]:
        """``frames.finish_frame`` at the current bandwidth, with the paper model's bits of
        frame ke - 1 accounted for."""
        if self._paper and k_start < self._ke:
            s = self._s_before
            if need <= s + BIT_TOL:
                left = s - need
                return k_start, (left if left > 0.0 else 0.0)
            need -= s
            k_start = self._ke
        return self.frames.finish_frame(k_start, need, self.bandwidth)

    def _admit(self, p: Packet, now: float) -> float:
        """Fix ``p``'s first frame and drop time; the drop time if it is now the earliest."""
        p._ka = self._first_start_at_or_after(now)
        if p.deadline < INF:
            p._td = td = self._drop_time(p)
            heappush(self._heap, (p.deadline, p.seq, p))
            if self._heap[0][2] is p:
                return td
        return INF

    def _enqueue(self, p: Packet, now: float) -> None:
        t = self._admit(p, now)
        self._q.append(p)
        if self._head is None:  # the queue held no live packet (and so, no packet): p is next
            self._plan_head(p)
            if self._tdep < t:
                t = self._tdep
        if t < INF:
            self._wake_at(t)

    def _start_head(self) -> None:
        """Make the first live queued packet the head and find the frame that completes it."""
        q = self._q
        while q and q[0]._gone:
            q.popleft()
        if not q:
            self._head = None
            self._tdep = INF
            return
        self._plan_head(q[0])

    def _plan_head(self, p: Packet) -> None:
        """Make ``p`` the head: find the frame that completes it and its departure time [s].

        ``p`` takes the leftover of frame ``_kc`` if it was queued at that
        frame's start, else it is served from frame ``max(_kc + 1, p._ka)`` on.
        """
        self._head = p
        kc = self._kc
        if p._ka <= kc and self._left > 0.0:  # queued at the start of frame kc: use its leftover
            left = self._left
            if p.bits <= left + BIT_TOL:
                kf, hleft = kc, left - p.bits
                if hleft < 0.0:
                    hleft = 0.0
            else:
                self._h_ks, self._h_need = kc + 1, p.bits - left
                kf, hleft = self._find(kc + 1, p.bits - left, self.bandwidth)
        else:
            ks = kc + 1 if p._ka <= kc else p._ka
            self._h_ks, self._h_need = ks, p.bits
            kf, hleft = self._find(ks, p.bits, self.bandwidth)
        self._kf = kf
        self._hleft = hleft
        if kf == NEVER:
            self._tdep = INF
        else:
            k = kf + 1
            self._tdep = (self._prev_start if k == self._ke - 1
                          else self._te + (k - self._ke) * self._tf)

    def _advance(self, now: float) -> None:
        heap = self._heap
        while True:
            while heap and heap[0][2]._gone:
                heappop(heap)
            tx = heap[0][2]._td if heap else INF
            td = self._tdep
            if td <= tx:
                if td > now:
                    break
                p = self._head
                self._q.popleft()
                self._kc = self._kf
                self._left = self._hleft
                p._gone = True
                self._start_head()
                self._finish(p, td, False)
            else:
                if tx > now:
                    break
                p = heappop(heap)[2]
                p._gone = True
                if p is self._head:
                    self._q.popleft()
                    self._kc = self.frame_at(tx) - 1  # frames before the drop went to p
                    self._left = 0.0
                    self._start_head()
                self._finish(p, tx, True)
        t = td if td < tx else tx
        if t < INF:
            self._wake_at(t)


class EdfFrameLink(EdfOrder, FrameLink):
    """:class:`FrameLink` serving its waiting packets earliest absolute deadline first.

    Non-preemptive at packet level. The head is in service once the first
    frame of its plan has started (the frame whose leftover it takes, or the
    frame its service starts in); it then keeps the link until it departs or
    is dropped. Every other queued packet waits in a :class:`DeadlineQueue`,
    ``(deadline, seq)`` order. A head whose first frame has not started yet
    (the link was idle, or that frame starts now) gives way to a packet put
    before that frame starts with an earlier deadline. The frame rules are
    :class:`FrameLink`'s: drops at frame starts, and a frame's leftover goes
    to the first waiting packet in EDF order that was queued at the frame's
    start. Equal deadlines are served in arrival order, so with one relative
    deadline for every packet the results are :class:`FrameLink`'s
    (docs/model.md section 3.4). Cost: one event per departure or drop, as
    for :class:`FrameLink` (whose event loop it runs), plus ``O(log n)`` per
    packet for the order.
    """

    scheduler = "edf"

    def __init__(self, env: simpy.Environment, name: str, **kwargs: Any) -> None:
        super().__init__(env, name, **kwargs)
        self._wait = DeadlineQueue()  # every queued packet but the head; _q holds the head alone
        self._h_k0 = 0  # the head's first frame: in service once that frame has started

    def _enqueue(self, p: Packet, now: float) -> None:
        t = self._admit(p, now)
        h = self._head
        if h is not None and (self._h_k0 < p._ka or p.deadline >= h.deadline):
            self._wait.push(p)  # h is in service, or goes first anyway
        else:
            if h is not None:  # h's first frame has not started and p's deadline is earlier
                self._wait.push(h)
            self._plan(p)
            if self._tdep < t:
                t = self._tdep
        if t < INF:
            self._wake_at(t)

    def _plan(self, p: Packet) -> None:
        q = self._q  # the head alone, so FrameLink._advance pops it on departure or drop
        q.clear()
        q.append(p)
        kc = self._kc
        self._h_k0 = kc if (p._ka <= kc and self._left > 0.0) else max(kc + 1, p._ka)
        self._plan_head(p)

    def _start_head(self) -> None:
        """Make the next packet in EDF order the head (the leftover's taker first)."""
        w = self._wait
        p = w.pop_queued_by(self._kc) if self._left > 0.0 else None
        if p is None:
            p = w.pop()
        if p is None:
            self._head = None
            self._tdep = INF
            return
        self._plan(p)


def make_link(
    env: simpy.Environment,
    name: str,
    *,
    service: str | FrameService = "fading",
    bandwidth: float,
    blocklength: int | None = None,
    deadline: float = INF,
    on_depart: OnDepart | None = None,
    snr: float | None = None,
    error_prob: float = 1e-3,
    fading: str = "rayleigh",
    nakagami_m: float = 1.0,
    rate_model: str = "fbl",
    mu: float | None = None,
    rate: float | None = None,
    fading_seed: np.random.SeedSequence | int | None = None,
    error_seed: np.random.SeedSequence | int | None = None,
    service_seed: np.random.SeedSequence | int | None = None,
    block_size: int = DEFAULT_BLOCK,
    priority: int = URGENT,
    scheduler: str = "fifo",
    fifo_frame_link: type[FrameLink] | None = None,
) -> Link:
    """Build the link for a scenario's per-link ``service``.

    ``"fading"`` (or a ready :class:`FrameService`): a :class:`FrameLink`
    (needs ``snr``, ``blocklength``; seeds ``fading_seed`` unless awgn,
    ``error_seed`` for fbl). ``"exponential"`` (``mu``, ``service_seed``) and
    ``"deterministic"`` (``rate``): a :class:`ServerLink`. ``scheduler`` is
    the order of the waiting packets: ``"fifo"`` (those classes) or ``"edf"``
    (:class:`EdfFrameLink`, :class:`EdfServerLink`). ``fifo_frame_link``: the class of a
    FIFO frame link (a :class:`FrameLink` subclass; None: FrameLink itself).
    """
    if scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {scheduler!r}")
    edf = scheduler == "edf"
    frame_link = EdfFrameLink if edf else (fifo_frame_link or FrameLink)
    if isinstance(service, FrameService):
        return frame_link(env, name, frames=service, bandwidth=bandwidth, deadline=deadline,
                          on_depart=on_depart, priority=priority)
    if service == "fading":
        if snr is None or blocklength is None:
            raise ValueError("service 'fading' needs snr and blocklength")
        frames = FrameService(snr, blocklength, error_prob, fading=fading, nakagami_m=nakagami_m,
                              rate_model=rate_model, fading_seed=fading_seed,
                              error_seed=error_seed, block_size=block_size)
        return frame_link(env, name, frames=frames, bandwidth=bandwidth, deadline=deadline,
                          on_depart=on_depart, priority=priority)
    if service in ("exponential", "deterministic"):
        server_link = EdfServerLink if edf else ServerLink
        return server_link(env, name, kind=service, mu=mu, rate=rate, seed=service_seed,
                           bandwidth=bandwidth, deadline=deadline, on_depart=on_depart,
                           priority=priority, block_size=block_size)
    raise ValueError(f"service must be one of {SERVICES}, got {service!r}")
