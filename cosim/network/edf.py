"""The waiting line of an EDF link: packets by absolute deadline, ties by arrival.

Units: deadlines in s; frame indices are those of the link's frame grid.

:class:`DeadlineQueue` holds the packets of a link that wait behind the packet
in service, ordered by ``(deadline, seq)``: earliest absolute deadline first,
equal deadlines in arrival order (so equal deadlines give exactly FIFO). It is
the queue of :class:`cosim.network.link.EdfFrameLink` and
:class:`cosim.network.server.EdfServerLink` (``scheduler = "edf"``, docs/model.md
section 3.4). Packets that left the link meanwhile (``_gone``, e.g. dropped
while waiting) are discarded lazily when they reach the front.
"""

from __future__ import annotations

from collections.abc import Iterator
from heapq import heappop, heappush
from typing import Any

from cosim.network.packet import Packet

__all__ = ["DeadlineQueue"]


class DeadlineQueue:
    """Waiting packets, earliest absolute deadline first (ties: lower ``seq`` first).

    Cost: ``O(log n)`` per push and pop (a binary heap keyed ``(deadline, seq)``).
    """

    __slots__ = ("_heap",)

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Packet]] = []

    def push(self, p: Packet) -> None:
        """Add ``p`` (its ``deadline`` [s] and ``seq`` set by ``Link.put``)."""
        heappush(self._heap, (p.deadline, p.seq, p))

    def _clean(self) -> None:
        heap = self._heap
        while heap and heap[0][2]._gone:
            heappop(heap)

    def __bool__(self) -> bool:
        self._clean()
        return bool(self._heap)

    def pop(self) -> Packet | None:
        """The first live packet in EDF order, removed; None if there is none."""
        self._clean()
        return heappop(self._heap)[2] if self._heap else None

    def pop_queued_by(self, k: int) -> Packet | None:
        """The first live packet in EDF order among those queued at the start of frame ``k``
        (``_ka <= k``), removed; None if there is none.

        Later packets (``_ka > k``) met before it are put back; there are at
        most the packets put during one frame, and none when deadlines grow
        with the arrival order (constant relative deadline).
        """
        heap = self._heap
        later: list[tuple[float, int, Packet]] = []
        found = None
        while heap:
            item = heappop(heap)
            p = item[2]
            if p._gone:
                continue
            if p._ka <= k:
                found = p
                break
            later.append(item)
        for item in later:
            heappush(heap, item)
        return found

    def live(self) -> Iterator[Packet]:
        """The live packets in EDF order (not removed)."""
        return (item[2] for item in sorted(self._heap) if not item[2]._gone)


class EdfOrder:
    """What an EDF link reports of its queue: the packet in service (``_head``) first,
    then the waiting ones (``_wait``, a :class:`DeadlineQueue`) in deadline order.
    Mixed into the EDF frame link and server."""

    _head: Any
    _wait: DeadlineQueue

    def queued(self) -> list[Any]:
        """Packets still queued, in service order (the one in service first)."""
        h = self._head
        return ([] if h is None else [h]) + list(self._wait.live())

    @property
    def queued_bits(self) -> float:
        """Bits of the packets still queued (whole packets, the one in service included)."""
        return float(sum(p.bits for p in self.queued()))
