"""The compiled frame queue: one link's FIFO queue with frame bits drawn as packets need them.

Units: data in bit, bandwidth in Hz, frames are indices ``k`` of one link's frame
grid (frame ``k`` starts at ``k T_f``).

``_cosim_frames`` (``cosim/network/_frames.c``, built by ``setup.py`` where a C
compiler is found) runs the frame link's rules (docs/model.md section 3.4,
:class:`cosim.network.link.FrameLink`) packet by packet in C, computing each
frame's bits from its counter-based draws (:mod:`cosim.network.counter`) with
the operations of :meth:`cosim.network.service.FrameService.bits_at` in numpy's
order. :func:`frame_kernel` hands it to :class:`cosim.network.lindley.FrameQueue`
only where that gives the very same frame bits:

* the module is built;
* the service is one it computes: awgn or Rayleigh fading, with ``"fbl"`` or
  ``"shannon"`` rates, or ``"paper"`` (constant bits); not Nakagami fading;
* its bits equal :meth:`FrameService.bits_at`'s, float for float, on a check
  sample of 4096 frames (65536 more where most of them are decoding errors): the
  C library's ``log1p`` and ``log2`` are the ones numpy calls on this machine; a
  numpy built with its own vectorised versions would differ in the last bit
  somewhere, and the numpy queue is used instead.
"""

from __future__ import annotations

import numpy as np

from cosim.network.service import FrameService
from cosim.theory.fbl import LOG2E, qinv

try:  # the compiled queue (setup.py builds it where a C compiler is found)
    import _cosim_frames as _c
except ImportError:  # pragma: no cover - an install without a C compiler: the numpy queue
    _c = None

__all__ = ["FrameKernel", "frame_kernel", "built"]

_CHECK = np.concatenate((np.arange(1024, dtype=np.int64),
                         (np.arange(1, 3073, dtype=np.int64) * 2654435761) % (1 << 40)))
"""Frames whose bits are compared with numpy's before the kernel is trusted (4096)."""


def built() -> bool:
    """Whether the install built ``_cosim_frames``."""
    return _c is not None


class FrameKernel:
    """The compiled frame bits and queue of one :class:`FrameService` at one bandwidth.

    ``mean``: about the mean bits per frame (its batch sizes; a cost choice only), by
    default :meth:`FrameService.rough_mean_bits`.
    """

    __slots__ = ("_keys", "_par")

    def __init__(self, frames: FrameService, bandwidth: float,
                 mean: float | None = None) -> None:
        gain_key, err_key = frames.stream_keys
        if frames.fading == "nakagami":
            raise ValueError("the compiled frame queue has no Nakagami fading")
        keys = [k for k in (gain_key, err_key) if k is not None]
        self._keys = (np.concatenate(keys) if keys else np.empty(0)).astype(np.uint64)
        self._par = np.array([
            gain_key is not None, frames.rate_model == "shannon", err_key is not None,
            frames.snr, float(frames.blocklength), float(qinv(frames.error_prob)),
            frames.error_prob, frames.nominal_bits(bandwidth), LOG2E**2,
            frames.rough_mean_bits(bandwidth) if mean is None else mean],
            dtype=float)

    def bits(self, frames: np.ndarray) -> np.ndarray:
        """Bits served by ``frames`` (int64 indices >= 0, any order) [bit]."""
        fr = np.ascontiguousarray(frames, dtype=np.int64).ravel()
        out = np.empty(fr.size)
        _c.bits(fr, self._keys, self._par, out)
        return out

    def queue(self, t_enq: np.ndarray, need: np.ndarray, tf: float, deadline: float, kc: int,
              left: float, last: int) -> tuple[np.ndarray, np.ndarray, int, int, float, int]:
        """Packets put at ``t_enq`` [s] (non-decreasing) with ``need`` bits, FIFO, frames of
        ``tf`` s, relative deadline ``deadline`` [s] (inf: none).

        Frame grid as :mod:`cosim.network.frame_grid` has it. The link's state
        before them is frame ``kc`` (the frame that served the last resolved
        packet, -1 for none) with ``left`` bits unused; events past frame
        boundary ``last`` do not happen. Returns ``(t_out, dropped, resolved,
        kc, left, drawn)``: per packet the time [s] of its departure or drop,
        ``k * tf`` at frame boundary ``k`` (NaN: still queued), and whether it
        was dropped; how many packets were resolved (the rest stay queued); the
        state after them; and the frames whose bits were computed.
        """
        t_enq = np.ascontiguousarray(t_enq, dtype=float)
        need = np.ascontiguousarray(need, dtype=float)
        t_out = np.empty(t_enq.size)
        drop = np.zeros(t_enq.size, dtype=bool)
        done, kc, left, drawn = _c.queue(t_enq, need, t_out, drop, self._keys, self._par,
                                         float(tf), float(deadline), int(kc), float(left),
                                         int(last))
        return t_out, drop, done, kc, left, drawn


_CHECKED: dict[tuple, bool] = {}
"""Check outcomes of this process by the service's parameters (the seeds aside: the
check is of the C library's functions against numpy's on that service's range of rates),
so each replication of a Monte Carlo worker does not pay it again (about 1 ms)."""


def frame_kernel(frames: FrameService, bandwidth: float,
                 mean: float | None = None) -> FrameKernel | None:
    """The compiled queue for ``frames`` at ``bandwidth`` Hz (``mean`` as for
    :class:`FrameKernel`), or None where it would not give :meth:`FrameService.bits_at`'s
    frame bits (see the module docstring)."""
    if _c is None or frames.fading == "nakagami":
        return None
    kernel = FrameKernel(frames, bandwidth, mean)
    key = (frames.fading, frames.rate_model, frames.snr, frames.blocklength,
           frames.error_prob, bandwidth if frames.bandwidth_dependent else None)
    same = _CHECKED.get(key)
    if same is None:
        same = _same_bits(kernel, frames, bandwidth)
        if len(_CHECKED) >= 1024:
            _CHECKED.clear()
        _CHECKED[key] = same
    return kernel if same else None


def _same_bits(kernel: FrameKernel, frames: FrameService, bandwidth: float) -> bool:
    """Whether ``kernel`` computes ``frames``' bits float for float on the check sample."""
    ref = frames.bits_at(_CHECK, bandwidth)
    if not np.array_equal(kernel.bits(_CHECK), ref):
        return False  # pragma: no cover - a numpy whose log1p or log2 is not the C library's
    if np.count_nonzero(ref) < _CHECK.size // 4:  # mostly decoding errors: check more rates
        more = np.arange(1 << 16, dtype=np.int64) + (1 << 41)
        return bool(np.array_equal(kernel.bits(more), frames.bits_at(more, bandwidth)))
    return True
