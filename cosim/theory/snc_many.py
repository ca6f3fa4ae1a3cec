"""The SNC delay bound of one frame link for many release jitters at once (a speed-up).

The deadline split of :mod:`cosim.theory.snc_design` needs the downlink's bound
at many deadlines D_d, each with the release jitter of its own D_u. One call of
:func:`cosim.theory.snc.log_delay_bound` per distinct jitter costs mostly call
overhead; :func:`log_jitter_bounds` evaluates all of them in one pass, the same
terms and the same theta grid (docs/model.md section "SNC bounds"), and differs
from them only by the rounding of the sum over the terms (a few ulp). The split
uses it as a filter and takes every figure it returns from the exact bound
(:func:`cosim.theory.snc_design.log_round_losses`). Units: s, bit, theta in 1/bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cosim.theory import snc
from cosim.theory.snc_arrivals import Arrivals, _frames, walk_periods

#: absolute error [ln units] that :func:`log_jitter_bounds` may have per unit of |ln b| + 1
#: (the rounding of a sum of a few terms and of the snap to 1 is ~1e-12 at most; generous)
TOLERANCE = 1e-10


def jitter_terms(arr: Arrivals, frame_time: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(h [bit], f [frames]) of the terms of periodic-jitter arrivals on frames of
    ``frame_time`` s with ``steps`` periods per walk step: those of
    :func:`~cosim.theory.snc_arrivals.frame_terms` (the rounds released before the tagged
    one's frame, then one term per period of the walk step; per f the largest head),
    without building its records (their order may differ)."""
    per, jit, beta = arr.period, arr.jitter, arr.packet_bits
    m1 = math.ceil(jit / per) if jit > 0 else 0
    best: dict[int, float] = {0: m1 * beta} if m1 > 0 else {}
    for m in range(m1, m1 + steps):
        f, h = _frames((m * per - jit) / frame_time), (m + 1) * beta
        best[f] = max(best.get(f, h), h)
    return np.array(list(best.values())), np.array(list(best.keys()), dtype=float)


def log_jitter_bounds(arrs: Sequence[Arrivals], svc: snc.Service,
                      deadlines: np.ndarray) -> np.ndarray | None:
    """ln of the round-loss bound of one packet per round released with ``arrs[i]``'s
    jitter, at deadline ``deadlines[i]`` [s], for every i (up to rounding: see the module
    docstring); None where this pass does not apply (then call the exact bound): not a
    stable frame link, not periodic-jitter arrivals with an envelope, a deadline < 0 or
    infinite (a deadline 0 loses everything: 0)."""
    d = np.asarray(deadlines, dtype=float)
    if (svc.kind != "frames" or d.size == 0 or not np.all((d >= 0) & np.isfinite(d))
            or any(a.kind != "periodic-jitter" or not a.enveloped for a in arrs)):
        return None
    if snc.decay_exponent(arrs[0], svc) <= 0:  # unstable (theta* is the jitter's as well)
        return None
    th, kap = snc._theta_grid(snc._walk_key(arrs[0]), svc)
    key = snc._walk_key(arrs[0])
    steps = walk_periods(arrs[0].period / svc.frame_time)
    terms: dict[Arrivals, tuple[np.ndarray, np.ndarray]] = {}
    for a in arrs:
        if a not in terms:
            if snc._walk_key(a) != key:  # one theta grid: as the exact bound's
                return None
            terms[a] = jitter_terms(a, svc.frame_time, steps)
    k = snc._frames_in(svc, np.minimum(d, 1e300))
    # the bound depends on (jitter, K(D)) only: each distinct pair once
    pairs: dict[tuple[Arrivals, float], int] = {}
    back = np.array([pairs.setdefault((a, float(ki)), len(pairs))
                     for a, ki in zip(arrs, k, strict=True)])
    hs, fk, sizes = [], [], []
    for a, ki in pairs:
        h, f = terms[a]
        hs.append(h)
        fk.append(ki + f)
        sizes.append(h.size)
    hh, ff = np.concatenate(hs), np.concatenate(fk)
    e = (hh[:, None] * th[None, :] + ff[:, None] * kap[None, :]).min(axis=1)
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    m = np.maximum.reduceat(e, starts)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        s = np.log(np.add.reduceat(np.exp(e - np.repeat(m, sizes)), starts)) + m
    out = snc.snap_one(np.minimum(0.0, s))[back]
    return np.where(d > 0, out, 0.0)  # D = 0: everything lost
