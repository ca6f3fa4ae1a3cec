"""Frame bits of one link at one bandwidth, drawn only at the frames asked for.

Units: data in bit, bandwidth in Hz, frame indices are integers (int64).
:class:`FrameBits` reads :meth:`cosim.network.service.FrameService.bits_at` (frame
``k``'s bits are a pure function of ``k``: counter-based draws, docs/model.md
section 3.4, "Frame draws"), so the numpy frame queue evaluates busy frames only:
single frames by index, or ranges of frames laid end to end on one compressed
axis (:meth:`FrameBits.ranges`), as :class:`cosim.network.lindley.FrameQueue`
needs them.
"""

from __future__ import annotations

import numpy as np

from cosim.network.service import FrameService

__all__ = ["FrameBits"]


_FEW_RANGES = 16
"""FrameBits.ranges: up to this many ranges are drawn one by one, as contiguous frames."""

_PIECE = 8192
"""FrameBits.ranges: frames drawn per call of a long range (bounds the temporaries' size)."""


class FrameBits:
    """Bits served by chosen frames of a :class:`FrameService` at one bandwidth [Hz].

    A view of :meth:`FrameService.bits_at` (so bit for bit its :meth:`bits`):
    only the frames asked for are evaluated (counter-based, random access; their
    words may come from their whole span where they fill much of it), so idle
    frames between far-apart packets cost nothing.
    """

    def __init__(self, frames: FrameService, bandwidth: float) -> None:
        self.frames = frames
        self.bandwidth = float(bandwidth)
        self.serves = frames.serves(self.bandwidth)
        self.typical = frames.nominal_bits(self.bandwidth)  # bits of a frame at g = 1
        self.mean = frames.rough_mean_bits(self.bandwidth)  # about E[S], bits per frame

    def at(self, fr: np.ndarray) -> np.ndarray:
        """Bits of frames ``fr`` (int64 array; cheapest non-decreasing)."""
        return self.frames.bits_at(fr, self.bandwidth)

    def ranges(self, lo: np.ndarray, hi: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Bits of the frames of ranges ``[lo_i, hi_i)`` laid end to end (range i from ``off[i]``).

        A few ranges are drawn one by one as contiguous frames (:meth:`FrameService.bits`,
        no index array); many short ones in one random-access draw (:meth:`at`).
        """
        if lo.size > _FEW_RANGES:
            fr = np.repeat(lo - off[:-1], hi - lo) + np.arange(int(off[-1]), dtype=np.int64)
            return self.at(fr)
        out = np.empty(int(off[-1]))
        bits, w = self.frames.bits, self.bandwidth
        for a, b, o in zip(lo.tolist(), hi.tolist(), off.tolist(), strict=False):
            for k in range(a, b, _PIECE):  # pieces: the temporaries stay small (in cache)
                e = min(k + _PIECE, b)
                out[o + k - a:o + e - a] = bits(k, e, w)
        return out
