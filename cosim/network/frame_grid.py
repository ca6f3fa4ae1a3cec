"""The frame grid of a link as arrays: first frames, drop frames and the last boundary.

Units: time in s, frame duration ``tf`` in s, frame indices are integers (int64).
These are :class:`cosim.network.link.FrameLink`'s own frame-grid rules (docs/model.md
section 3.4: frame ``k`` starts at ``k T_f``, a packet is queued from the first
frame start at or after its enqueueing and dropped at the start of the frame
holding its deadline) for one bandwidth epoch from ``t = 0``, evaluated for
many packets at once, with the same float expressions, so frame indices and the
times ``k * tf`` are the link's exactly; and the end of a run (section 3.1: link
events at or before it happen, none later) as the last frame boundary that
counts. Used by :class:`cosim.network.lindley.FrameQueue`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["drop_frames", "first_frames", "last_boundary"]


def first_frames(t: np.ndarray, tf: float) -> np.ndarray:
    """Index of the first frame start ``k * tf`` at or after each time ``t`` [s] (int64)."""
    t = np.asarray(t, dtype=float)
    with np.errstate(invalid="ignore"):
        k = np.ceil(t / tf)
    k = np.where(t > 0.0, k, 0.0).astype(np.int64)
    while True:
        m = (k > 0) & ((k - 1) * tf >= t)
        if not m.any():
            break
        k[m] -= 1
    while True:
        m = k * tf < t
        if not m.any():
            break
        k[m] += 1
    return k


def drop_frames(deadline: np.ndarray, ka: np.ndarray, tf: float, beyond: int) -> np.ndarray:
    """Drop frame of each packet: the frame containing its ``deadline`` [s], or ``ka`` if later.

    Deadlines past the start of frame ``beyond`` (and infinite ones) give ``beyond``.
    """
    dl = np.asarray(deadline, dtype=float)
    far = ~(dl < (beyond + 2.0) * tf)
    k = np.trunc(np.where(far, 0.0, dl) / tf).astype(np.int64)
    while True:
        m = ~far & ((k + 1) * tf <= dl)
        if not m.any():
            break
        k[m] += 1
    while True:
        m = ~far & (k >= 0) & (k * tf > dl)
        if not m.any():
            break
        k[m] -= 1
    k = np.maximum(k, ka)
    return np.where(far, beyond, np.minimum(k, beyond))


def last_boundary(t_end: float, tf: float) -> int:
    """Largest ``k`` with ``k * tf <= t_end`` (frame boundaries at which events still count)."""
    if not math.isfinite(t_end) or t_end < 0:
        raise ValueError(f"the end of the run must be a finite time >= 0 s, got {t_end!r}")
    k = int(t_end / tf)
    while (k + 1) * tf <= t_end:
        k += 1
    while k > 0 and k * tf > t_end:
        k -= 1
    return k
