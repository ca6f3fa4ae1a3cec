"""The links of a loop or of a cell: building one, and one loop's share of a shared link.

Under ``network.sharing = "fdma"`` each :class:`~cosim.engine.loop.Loop`
builds its own uplink and downlink (:func:`build_link`). Under ``"shared"``
the :class:`~cosim.engine.cell.Cell` builds one uplink and one downlink for
every loop (:func:`shared_links`, from the first loop's link specs and random
streams); each loop sees them through a :class:`LinkShare`, which counts that
loop's packets, and every departure is dispatched to the loop whose round the
packet belongs to (``Round.loop``). The queue is one for all loops, FIFO or
EDF by absolute deadline (``network.scheduler``; docs/model.md section 3.10).
Times in s, bandwidths in Hz.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import simpy

from cosim.network.fixed_link import FixedFrameLink
from cosim.network.ideal import IdealLink
from cosim.network.link import make_link
from cosim.network.packet import Packet
from cosim.spec import LinkSpec, LoopSpec

OnDepart = Callable[[Packet, float, bool], None]


def build_link(env: simpy.Environment, ls: LinkSpec, on_depart: OnDepart,
               scheduler: str = "fifo", fixed: bool = False) -> Any:
    """The SimPy link of ``ls`` (ideal, frame or verification server); ``scheduler`` is
    the order of its queue ("fifo" or "edf"); ``fixed``: its bandwidth and deadline will
    never change (open loop), so a FIFO frame link is a
    :class:`~cosim.network.fixed_link.FixedFrameLink` (FrameLink's events, cheaper)."""
    if ls.ideal:
        return IdealLink(env, ls.name, on_depart=on_depart)
    return make_link(
        env, ls.name, service=ls.service, bandwidth=ls.bandwidth,
        blocklength=ls.blocklength, deadline=ls.deadline, on_depart=on_depart,
        snr=ls.snr, error_prob=ls.error_prob, fading=ls.fading, nakagami_m=ls.nakagami_m,
        rate_model=ls.rate_model, mu=ls.mu, rate=ls.rate, fading_seed=ls.fading_seed,
        error_seed=ls.error_seed, service_seed=ls.service_seed, scheduler=scheduler,
        fifo_frame_link=FixedFrameLink if fixed else None)


def _uplink_dispatch(p: Packet, t: float, dropped: bool) -> None:
    p.meta[0].loop.uplink.depart(p, t, dropped)  # meta: (round, sensor, sample)


def _downlink_dispatch(p: Packet, t: float, dropped: bool) -> None:
    p.meta.loop.downlink.depart(p, t, dropped)  # meta: the round


def shared_links(env: simpy.Environment, spec: LoopSpec) -> tuple[Any, Any]:
    """(uplink, downlink) shared by every loop of a cell, built from ``spec``'s link specs
    (the first loop's: its bandwidths, deadlines and random streams) and its
    ``scheduler`` (``network.scheduler``: "fifo" or "edf")."""
    return (build_link(env, spec.uplink, _uplink_dispatch, spec.scheduler),
            build_link(env, spec.downlink, _downlink_dispatch, spec.scheduler))


class LinkShare:
    """One loop's view of a shared ``link``: it puts that loop's packets and counts them.

    ``arrived``, ``delivered``, ``dropped`` and ``queued_packets`` count this
    loop's packets only; :meth:`depart` (called by the shared link's dispatcher)
    counts a departure and hands it to ``on_depart``.
    """

    __slots__ = ("link", "on_depart", "arrived", "delivered", "dropped")

    def __init__(self, link: Any, on_depart: OnDepart) -> None:
        self.link = link
        self.on_depart = on_depart
        self.arrived = self.delivered = self.dropped = 0

    @property
    def queued_packets(self) -> int:
        """This loop's packets still in the shared queue."""
        return self.arrived - self.delivered - self.dropped

    def put(self, packet: Packet) -> Packet:
        """Put ``packet`` on the shared link now."""
        self.arrived += 1
        return self.link.put(packet)

    def depart(self, p: Packet, t: float, dropped: bool) -> None:
        """``p`` (of this loop) left the shared link at ``t`` [s]."""
        if dropped:
            self.dropped += 1
        else:
            self.delivered += 1
        self.on_depart(p, t, dropped)

    def set_bandwidth(self, bandwidth: float) -> None:
        """The shared link's bandwidth [Hz] (it changes it for every loop)."""
        self.link.set_bandwidth(bandwidth)

    def set_deadline(self, deadline: float) -> None:
        """The shared link's relative deadline [s] (for every loop's packets)."""
        self.link.set_deadline(deadline)
