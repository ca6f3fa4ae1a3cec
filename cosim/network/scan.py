"""The clamped Lindley scan: ``x_p = min(max(x_{p-1}, alpha_p), beta_p)`` for all p at once.

Units: those of ``alpha`` and ``beta`` (positions in bit, for
:class:`cosim.network.lindley.FrameQueue`, whose frame-level recursion between
two moving barriers, docs/model.md section 3.4, is this scan).

Clamps compose into clamps, ``clamp(clamp(x, a1, b1), a2, b2) = clamp(x,
max(a1, a2), min(max(b1, a2), b2))``, an associative operation on pairs, so
all prefixes come from a parallel (Hillis-Steele) scan in ``log2(n)`` numpy
passes. Only ``max`` and ``min`` are involved: the scan is exactly the
sequential recursion. Without upper barriers (no deadlines, ``beta = inf``) it is one
``numpy.maximum.accumulate`` (the classic ``W_k = max_j`` form), and when no
barrier binds the same single pass is used (checked, not assumed).
"""

from __future__ import annotations

import math

import numpy as np

INF = math.inf

__all__ = ["clamp_scan"]


def clamp_scan(alpha: np.ndarray, beta: np.ndarray, x0: float = -INF, *,
               overwrite: bool = False) -> np.ndarray:
    """``x_p = min(max(x_{p-1}, alpha_p), beta_p)`` for all p, with ``x_{-1} = x0``.

    Exact (only min and max): a single running maximum when no upper barrier
    binds, otherwise a Hillis-Steele scan of clamp compositions. ``overwrite``:
    ``alpha`` and ``beta`` (float64 arrays) may be used as the scan's scratch.
    """
    n = alpha.size
    if n == 0:
        return np.empty(0)
    a = alpha if overwrite else alpha.astype(float, copy=True)
    b = beta if overwrite else beta.astype(float, copy=True)
    v = min(max(x0, a[0]), b[0])
    a[0] = b[0] = v  # a constant map: every prefix composition is then constant
    x = np.maximum.accumulate(a)
    if bool(np.all(x <= b)):
        return x  # no barrier binds (and constants never have to reset a running max)
    s = 1
    while s < n:
        na = np.maximum(a[:-s], a[s:])
        nb = np.minimum(np.maximum(b[:-s], a[s:]), b[s:])
        a[s:] = na
        b[s:] = nb
        s *= 2
    return b
