"""Frames drawn ahead at chosen indices, and the search for a packet's finishing frame in them.

Units: data in bit; frames are indices ``k`` of one link's frame grid.

A :class:`FramePlan` holds the bits of chosen frames of one
:class:`~cosim.network.service.FrameService`, drawn in one call
(:meth:`~cosim.network.service.FrameService.bits_at`) ahead of the packets that
will most likely need them (docs/model.md section 3.9): sorted runs of
consecutive frames, the cumulative bits of all of them in that order, and per
frame the end of its run. :meth:`FramePlan.finish` answers what
:meth:`~cosim.network.service.FrameService.finish_frame` answers, from the
planned bits while the packet's frames are planned and from the service's own
search past them. Frame bits are a function of the frame index, so a plan
changes what is drawn when, never a result.
"""

from __future__ import annotations

from bisect import bisect_left

import numpy as np

from cosim.network.service import BIT_TOL, FrameService

__all__ = ["FramePlan"]

_EMPTY = np.empty(0, dtype=np.int64)

_NEAR = 16
"""Planned frames: a search looks this far past the cursor before bisecting the rest."""

_PAST = 1 << 62
"""A frame index above every frame: the sentinel ending the search's list of planned frames."""


class FramePlan:
    """Planned frames of ``service`` and the search in them (see the module docstring).

    ``lookahead`` (frames) becomes the service's own :attr:`FrameService.lookahead`
    (the window past planned frames: small, since a plan serves most searches).
    The service must not depend on the bandwidth (not ``"paper"``).
    """

    __slots__ = ("service", "_search", "_starts", "_ends", "_fa", "_ca", "_ea", "_fr", "_cum",
                 "_end", "_p", "misses")

    def __init__(self, service: FrameService, lookahead: int) -> None:
        if service.bandwidth_dependent:
            raise ValueError("a FramePlan needs frame bits independent of the bandwidth")
        self.service = service
        service.lookahead = lookahead
        self._search = service.finish_frame
        self._starts = self._ends = _EMPTY  # the planned runs [start, end) of frames, sorted
        self._fa = _EMPTY  # planned frames, sorted, unique
        self._ca = np.empty(0)  # their inclusive cumulative bits
        self._ea = _EMPTY  # per planned frame, the position one past the end of its run
        # for the search: the frames and sums as lists (Python numbers, cheaper to index and
        # bisect than the arrays), the frames ending with a sentinel above every frame; the
        # run ends, read by fewer searches than there are planned frames, as a memoryview
        self._fr: list[int] = [_PAST]
        self._cum: list[float] = []
        self._end: memoryview = memoryview(self._ea)
        self._p = 0  # cursor: position of the first planned frame >= the last search's start
        #: searches not served from the plan alone (a cost figure)
        self.misses = 0

    def draw(self, starts: np.ndarray, ends: np.ndarray, k_now: int) -> None:
        """Plan frames ``[starts[i], ends[i])`` for each i (int64 arrays; runs may overlap),
        keeping the planned runs that end after frame ``k_now`` (the frame running now:
        no later search starts before it).

        Overlapping and adjacent runs merge; every frame of the new plan is drawn,
        in one :meth:`FrameService.bits_at` call.
        """
        keep = self._ends > k_now
        if keep.any():
            starts = np.concatenate((self._starts[keep], starts))
            ends = np.concatenate((self._ends[keep], ends))
        if starts.size == 0:
            self._set(_EMPTY, _EMPTY, _EMPTY, _EMPTY, np.empty(0))
            return
        order = np.argsort(starts, kind="stable")
        s, e = starts[order], np.maximum.accumulate(ends[order])
        first = np.empty(s.size, dtype=bool)  # a run starting past every earlier run's end
        first[0] = True
        np.greater(s[1:], e[:-1], out=first[1:])
        gi = np.flatnonzero(first)
        gs = s[gi]
        ge = e[np.append(gi[1:] - 1, s.size - 1)]
        length = ge - gs
        pos_end = np.cumsum(length)
        frames = np.arange(int(pos_end[-1]), dtype=np.int64)
        frames += np.repeat(gs - (pos_end - length), length)
        self._set(gs, ge, frames, np.repeat(pos_end, length),
                  np.cumsum(self.service.bits_at(frames)))

    def _set(self, gs: np.ndarray, ge: np.ndarray, frames: np.ndarray, end: np.ndarray,
             cum: np.ndarray) -> None:
        self._starts, self._ends = gs, ge
        self._fa, self._ea, self._ca = frames, end, cum
        self._fr, self._end, self._cum = frames.tolist(), memoryview(end), cum.tolist()
        self._fr.append(_PAST)
        self._p = 0

    def finish(self, k_start: int, need: float,
               bandwidth: float | None = None) -> tuple[int, float]:
        """:meth:`FrameService.finish_frame`'s ``(k, left)`` for ``need`` bits from frame
        ``k_start`` on: from the planned bits of ``k_start``'s run, and past its end (or if
        ``k_start`` is not planned) from the service's search. ``bandwidth`` is passed on."""
        fr = self._fr
        p = self._p
        if fr[p] < k_start:  # the heads move on by a few planned frames
            n = len(fr) - 1
            near = p + _NEAR if p + _NEAR < n else n
            p = bisect_left(fr, k_start, p + 1, near)
            if p == near < n:
                p = bisect_left(fr, k_start, near, n)
            self._p = p
        if fr[p] != k_start:  # not planned (the sentinel included)
            self.misses += 1
            return self._search(k_start, need, bandwidth)
        cum = self._cum
        target = (cum[p - 1] if p else 0.0) + need
        x = target - BIT_TOL
        if cum[p] >= x:  # it finishes in its first frame
            i = p
        else:
            e = self._end[p]
            i = bisect_left(cum, x, p + 1, e)
            if i == e:
                self.misses += 1
                return self._search(fr[e - 1] + 1, target - cum[e - 1], bandwidth)
        left = cum[i] - target
        return fr[i], (left if left > 0.0 else 0.0)

    def idle_finish(self, starts: np.ndarray, need: float) -> np.ndarray:
        """Per frame of ``starts`` (int64 array), the frame where ``need`` bits served from
        it on complete, from the planned bits as if the link were idle there: a hint (the
        queue ahead is ignored); -1 where ``starts[i]`` is not planned or its run ends first."""
        fa, ca = self._fa, self._ca
        if fa.size == 0:
            return np.full(starts.size, -1, dtype=np.int64)
        p = np.minimum(np.searchsorted(fa, starts), fa.size - 1)
        base = np.where(p > 0, ca[p - 1], 0.0)
        i = np.searchsorted(ca, base + (need - BIT_TOL))
        ok = (fa[p] == starts) & (i < self._ea[p])
        return np.where(ok, fa[np.minimum(i, fa.size - 1)], -1)
