"""The ideal network (``network.ideal = true``): lossless, zero delay.

Every packet is delivered at the instant it is put, so control oracles (LQR
over a perfect network) can be run through the same loop.
"""

from __future__ import annotations

import math
from typing import Any

from cosim.network.packet import OnDepart, Packet


class IdealLink:
    """Delivers each packet on ``put`` (``on_depart(packet, now, False)``)."""

    def __init__(self, env: Any, name: str, *, on_depart: OnDepart | None = None) -> None:
        self.env = env
        self.name = name
        self.on_depart = on_depart
        self.arrived = self.delivered = self.dropped = 0
        self.queued_packets = 0
        self._seq = 0

    def put(self, packet: Packet) -> Packet:
        """Deliver ``packet`` now."""
        now = self.env.now
        packet.seq = self._seq
        self._seq += 1
        packet.t_enqueue = packet.t_depart = now
        packet.deadline = math.inf
        self.arrived += 1
        self.delivered += 1
        if self.on_depart is not None:
            self.on_depart(packet, now, False)
        return packet

    def set_bandwidth(self, bandwidth: float) -> None:
        """Bandwidth does not matter on an ideal link."""

    def set_deadline(self, deadline: float) -> None:
        """Deadlines do not matter on an ideal link."""
