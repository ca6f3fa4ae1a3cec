"""Stochastic network calculus bounds that hold: delay, loss and cycle time of the links.

Units: bits, seconds, theta in 1/bit (per-packet servers: 1/s). docs/model.md
section "SNC bounds" states the assumptions and the proofs.

A link's service is :class:`Service`: i.i.d. frames of ``frame_time`` s
whose bits S follow the fading FBL law of :mod:`cosim.theory.capacity`
(kappa(theta) = ln E[e^{-theta S}], the quadrature ``effective_capacity``
does), or the verification server's Exp(mu) service per packet. Its
arrivals are :class:`~cosim.theory.snc_arrivals.Arrivals`.

For a tagged packet, the work that can still be ahead of it is a head of
known size plus the supremum M* of a random walk with i.i.d. increments
(per walk step: the arrivals minus the service of the whole frames surely in
it). Kingman's martingale bound gives Pr{M* > x} <= e^{-theta* x} with
theta* the positive root of E[e^{theta* (A - S)}] = 1, so

    Pr{D > d} <= E[min(1, e^{theta* (h - S_K)})]
              <= min_{0 <= theta <= theta*} e^{theta h} phi(theta)^K

with S_K the service of the K whole frames surely between the packet's first
frame and t + d (Chernoff on the future frames; per-packet servers: the
expectation in closed form). Terms of one tagged packet are joined by a union
bound and averaged over the tagged packet's place in its batch
(:mod:`cosim.theory.snc_arrivals`). Everything is a bound on the no-drop
queue, which dominates the dropping one packet by packet, so it also bounds
the delay CCDF (drops counted late) and the drop rate of the simulation.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq
from scipy.special import gammainc, gammaincc, logsumexp

from cosim.theory.snc_arrivals import ETA, Arrivals, frame_terms, packet_terms
from cosim.theory.snc_service import Service, exponential_service, frame_service

__all__ = ["Arrivals", "Service", "frame_service", "exponential_service", "log_delay_bound",
           "delay_bound", "delay_quantile", "log_loss_bound", "log_cycle_bound", "decay_exponent"]

#: points of a frame law's theta grid (geometric over 13 decades: 2.3 % apart)
MASTER = 1300
#: the bounds use the grid from THETA_LO theta* to theta*
THETA_LO = 1e-6
#: per-packet server's theta grid (Poisson heads)
GRID = 400
#: log-bounds above this are rounded to 0: a bound of 1 - 2e-16 is 1 up to rounding, and
#: against a measured share of exactly 1 it would trip the comparison (docs/model.md 8.4)
LOG_ONE = -1e-12


def snap_one(lg: np.ndarray) -> np.ndarray:
    """``lg`` (ln of bounds, <= 0) with values above :data:`LOG_ONE` set to 0 exactly."""
    return np.where(lg > LOG_ONE, 0.0, lg)


# -- frames: kappa on a grid, theta*, the plan ------------------------------------------------


@lru_cache(maxsize=256)
def _master(law: Service) -> tuple[np.ndarray, np.ndarray]:
    """(theta grid [1/bit], kappa on it) of one frame law: theta E[S] from 1e-8 to 1e5.

    Between grid points kappa is taken on the chord, which lies above the
    convex kappa: every bound computed from it stays a bound.
    """
    mean = law.mean_bits()
    th = np.geomspace(1e-8, 1e5, MASTER) / max(mean, 1e-300)
    return th, law.log_mgf(th)


def _law(svc: Service) -> Service:
    """The frame law of ``svc`` (its frame duration dropped: kappa does not depend on it)."""
    return Service("frames", 0.0, svc.snr, svc.blocklength, svc.error_prob, svc.fading,
                   svc.nakagami_m, svc.rate_model, svc.frame_bits)


def _chord_root(th: np.ndarray, g: np.ndarray) -> tuple[float, int]:
    """Root of a convex g (g(0) = 0) from its grid values, on the chord: <= the true root.

    Returns (root, i): the root lies between th[i] and th[i + 1]; (0, -1) if g
    is never < 0 on the grid (unstable), (th[-1], len - 1) if it never rises.
    """
    neg = g < 0
    if not neg[0]:
        return 0.0, -1
    up = np.flatnonzero(~neg)
    if up.size == 0:
        return float(th[-1]), th.size - 1
    i = int(up[0]) - 1
    t0, t1, g0, g1 = th[i], th[i + 1], g[i], g[i + 1]
    return float(t0 + (t1 - t0) * (-g0) / (g1 - g0)), i


def _walk_g(arr: Arrivals, svc: Service, th: np.ndarray, kap: np.ndarray) -> np.ndarray:
    """E-exponent of one walk step on the grid: ln E[e^{theta (A - S)}]."""
    beta = arr.packet_bits
    if arr.kind == "poisson":
        with np.errstate(over="ignore"):
            return arr.packets / arr.period * svc.frame_time * np.expm1(th * beta) + kap
    t = frame_terms(arr, svc.frame_time)
    return th * (t.step_packets * beta) + t.step_frames * kap


@lru_cache(maxsize=4096)
def decay_exponent(arr: Arrivals, svc: Service) -> float:
    """theta* of the walk (1/bit for frames, 1/s for a per-packet server); 0 if unstable.

    Frames: theta a + N kappa(theta) = 0 per step of a bits and N frames, or,
    for Poisson sources, lambda T_f (e^{theta beta} - 1) + kappa(theta) = 0 per
    frame (taken on the chord of the grid: at most the root, so valid).
    Per-packet server: k ln(mu/(mu - theta)) = theta T per period of k
    packets; Poisson: mu - lambda. inf: the walk never rises.
    """
    if not arr.enveloped:
        return 0.0
    if svc.kind == "exponential":
        mu, lam = svc.mu, arr.packets / arr.period
        if arr.kind == "poisson":
            return max(0.0, mu - lam)
        t = packet_terms(arr)
        k, tau = t.step_packets, t.step_time
        if k / mu >= tau:
            return 0.0
        return float(brentq(lambda th: k * math.log(mu / (mu - th)) - th * tau,
                            1e-12 * mu, mu * (1 - 1e-15), xtol=1e-300, rtol=1e-13))
    return _frame_decay(_walk_key(arr), svc)


def _walk_key(arr: Arrivals) -> Arrivals:
    """``arr`` as far as its walk step goes: a periodic-jitter source's step (one packet
    per period against the frames surely in it) does not depend on its jitter, so every
    jitter shares one theta* (and one grid of :func:`_plan`)."""
    if arr.kind == "periodic-jitter" and arr.jitter != 0.0:
        return Arrivals(arr.kind, arr.packet_bits, arr.packets, arr.period, 0.0)
    return arr


@lru_cache(maxsize=4096)
def _frame_decay(arr: Arrivals, svc: Service) -> float:
    """theta* [1/bit] of a frame link with an envelope (:func:`decay_exponent`)."""
    th, kap = _master(_law(svc))
    root, i = _chord_root(th, _walk_g(arr, svc, th, kap))
    return math.inf if i == th.size - 1 else root


@lru_cache(maxsize=4096)
def _plan(arr: Arrivals, svc: Service, position: int | None):
    """Cached pieces of a frame link's bound: theta grid (<= theta*), kappa, terms."""
    if decay_exponent(arr, svc) <= 0:
        return np.zeros(1), np.zeros(1), None
    th, kap = _theta_grid(_walk_key(arr), svc)
    if arr.kind == "poisson":
        return th, kap, None
    t = frame_terms(arr, svc.frame_time, position)
    uniq, first, inv = np.unique(np.asarray(t.pos), return_index=True, return_inverse=True)
    logw = np.log(np.asarray(t.weight)[first])
    return th, kap, (np.asarray(t.h), np.asarray(t.f), inv, uniq.size, logw)


@lru_cache(maxsize=4096)
def _theta_grid(arr: Arrivals, svc: Service) -> tuple[np.ndarray, np.ndarray]:
    """(theta grid [1/bit] from THETA_LO theta* to theta*, kappa on it) of a stable frame
    link (``arr`` its :func:`_walk_key`: the grid depends on the arrivals only through
    theta*)."""
    mth, mkap = _master(_law(svc))
    top = min(decay_exponent(arr, svc), mth[-1])
    sel = (mth >= top * THETA_LO) & (mth < top)
    th = np.concatenate(([0.0], mth[sel], [top]))
    kap = np.concatenate(([0.0], mkap[sel], [float(np.interp(top, mth, mkap))]))
    return th, kap


def _lse_rows(e: np.ndarray, group: np.ndarray, ngroups: int) -> np.ndarray:
    """log sum exp of the columns of ``e`` (rows x columns) within each column group."""
    m = e.max(axis=1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    ind = np.zeros((e.shape[1], ngroups))
    ind[np.arange(e.shape[1]), group] = 1.0
    with np.errstate(divide="ignore"):
        return np.log(np.exp(e - m) @ ind) + m


def _frames_in(svc: Service, d: np.ndarray) -> np.ndarray:
    """K(d): whole frames surely between a packet's first frame and its arrival + d."""
    return np.maximum(0.0, np.floor(d / svc.frame_time - ETA) - 1.0)


def _log_frames(arr: Arrivals, svc: Service, d: np.ndarray, position: int | None) -> np.ndarray:
    th, kap, terms = _plan(arr, svc, position)
    if th.size == 1:  # unstable: no bound
        return np.zeros(d.shape)
    if terms is None:
        return _log_poisson_frames(arr, svc, d, th, kap)
    h, f, inv, npos, logw = terms
    # the bound depends on d only through K(d): evaluate each K once
    k, back = np.unique(_frames_in(svc, d), return_inverse=True)
    # exponent[K, term, theta] = theta h + (K + f) kappa, minimised over the grid
    e = (h[None, :, None] * th[None, None, :]
         + (k[:, None, None] + f[None, :, None]) * kap[None, None, :]).min(axis=2)
    # per position: union over its terms (log-sum-exp through an indicator), capped at 1
    out = np.minimum(0.0, _lse_rows(e, inv, npos))
    out = np.minimum(0.0, _lse_rows(out + logw[None, :], np.zeros(npos, dtype=int), 1)[:, 0])
    return out[back.ravel()]


def _log_poisson_frames(arr: Arrivals, svc: Service, d: np.ndarray, th: np.ndarray,
                        kap: np.ndarray) -> np.ndarray:
    """Poisson sources (PASTA): the tagged packet, a Poisson head, a per-frame walk.

    Jitter 0: the arrival's phase w in its frame is uniform; the head is
    Poisson(lambda (1 - w) T_f) and K = floor(d/T_f - w), integrated over w in
    two pieces (one theta each). Jitter J > 0: the head is Poisson(lambda (J +
    T_f)) and K the worst alignment's.
    """
    beta, lam, tf = arr.packet_bits, arr.packets / arr.period, svc.frame_time
    with np.errstate(over="ignore"):
        x = np.expm1(th * beta)  # e^{theta beta} - 1 >= 0
    delta = d / tf
    if arr.jitter > 0:
        c = lam * (arr.jitter + tf)
        k, back = np.unique(_frames_in(svc, d), return_inverse=True)
        e = th[None, :] * beta + c * x[None, :] + k[:, None] * kap[None, :]
        return np.minimum(0.0, e.min(axis=1))[back.ravel()]
    c = lam * tf
    cx = np.maximum(c * x, 1e-300)
    small = (c * x < 1e-12)[None, :]
    kf = np.floor(delta)
    split = np.clip(delta - kf - ETA, 0.0, 1.0)
    parts = []
    for w0, w1, kk in ((np.zeros_like(split), split, kf),
                       (split, np.ones_like(split), np.maximum(0.0, kf - 1.0))):
        span = w1 - w0
        with np.errstate(divide="ignore", invalid="ignore"):
            # int_{w0}^{w1} e^{c x (1 - w)} dw = e^{c x (1 - w0)} (1 - e^{-c x (w1 - w0)}) / (c x)
            integ = (cx[None, :] * (1.0 - w0[:, None])
                     + np.log(-np.expm1(-cx[None, :] * span[:, None])) - np.log(cx)[None, :])
            lspan = np.log(span)
        integ = np.where(small, lspan[:, None], integ)
        e = (th * beta)[None, :] + kk[:, None] * kap[None, :] + integ
        e = np.where(span[:, None] > 0, e, -np.inf)
        parts.append(np.minimum(lspan, e.min(axis=1)))
    return np.minimum(0.0, np.logaddexp(parts[0], parts[1]))


# -- per-packet server ----------------------------------------------------------------------


def _log_exponential(arr: Arrivals, svc: Service, d: np.ndarray, position: int | None):
    mu = svc.mu
    ts = decay_exponent(arr, svc)
    if ts <= 0:
        return np.zeros(d.shape)
    if arr.kind == "poisson" and arr.jitter > 0:
        # head: the tagged packet and Poisson(lambda J) others, Chernoff with theta <= theta*
        lam = arr.packets / arr.period
        th = ts * np.geomspace(THETA_LO, 1.0 - 1e-9, GRID)
        e = (-th[None, :] * d[:, None] + np.log(mu / (mu - th))[None, :]
             + (lam * arr.jitter * th / (mu - th))[None, :])
        return np.minimum(0.0, e.min(axis=1))
    t = packet_terms(arr, position)
    pos = np.asarray(t.pos)
    uniq = np.unique(pos)
    lg = math.log(mu / (mu - ts))
    out = np.full((d.size, uniq.size), -np.inf)
    for h, f, walk, p in zip(t.h, t.f, t.walk, pos, strict=True):
        s = d + f
        with np.errstate(divide="ignore"):
            tail = np.log(gammaincc(h, mu * s))  # Pr{Gamma(h, mu) > s}
            if walk:  # E[min(1, e^{theta* (G_h - s)})], exactly
                rest = -ts * s + h * lg + np.log(gammainc(h, (mu - ts) * s))
                tail = np.logaddexp(tail, rest)
        j = int(np.searchsorted(uniq, p))
        out[:, j] = np.logaddexp(out[:, j], tail)
    logw = np.log(np.array([t.weight[int(np.flatnonzero(pos == u)[0])] for u in uniq]))
    return np.minimum(0.0, logsumexp(np.minimum(out, 0.0) + logw[None, :], axis=1))


# -- public bounds --------------------------------------------------------------------------


def _as_delays(d) -> tuple[np.ndarray, bool]:
    a = np.asarray(d, dtype=float)
    if np.any(np.isnan(a)):
        raise ValueError("d must be a delay >= 0 s, got NaN")
    return np.atleast_1d(a).ravel(), a.ndim == 0


def _log_bound(arr: Arrivals, svc: Service, d, position: int | None = None) -> np.ndarray:
    dd, _ = _as_delays(d)
    out = np.zeros(dd.size)
    if not arr.enveloped:  # arrivals without an envelope: no bound
        return out
    ok = dd >= 0
    if np.any(ok):
        di = np.minimum(dd[ok], 1e300)
        if svc.kind == "exponential":
            out[ok] = _log_exponential(arr, svc, di, position)
        else:
            out[ok] = _log_frames(arr, svc, di, position)
    return snap_one(out)


def log_delay_bound(arr: Arrivals, svc: Service, d, *, position: int | None = None):
    """ln of an upper bound on Pr{D > d} per packet (<= 0), theta optimised at each d [s].

    ``d`` may be an array (the result then is one). ``position`` (batch
    arrivals, 1..k_s): the bound for that place in the batch instead of the
    average over places.
    """
    out = _log_bound(arr, svc, d, position)
    return float(out[0]) if np.ndim(d) == 0 else out.reshape(np.shape(d))


def delay_bound(arr: Arrivals, svc: Service, d, *, position: int | None = None):
    """exp(:func:`log_delay_bound`): an upper bound on Pr{D > d}, at most 1."""
    out = np.exp(_log_bound(arr, svc, d, position))
    return float(out[0]) if np.ndim(d) == 0 else out.reshape(np.shape(d))


def log_loss_bound(arr: Arrivals, svc: Service, deadline: float) -> float:
    """ln of a bound on the drop probability under the link's drop rule, deadline D [s].

    A frame link drops a packet at the start of the frame that contains its
    absolute deadline unless it departed by then; a departure is at a frame
    end, so a packet is dropped only if its no-drop sojourn exceeds D, and the
    drop rate is at most Pr{D_nodrop > D} (the verification server: dropped
    iff its completion would exceed the deadline, the same event).
    """
    if math.isinf(deadline):
        return -math.inf if decay_exponent(arr, svc) > 0 else 0.0
    return float(_log_bound(arr, svc, float(deadline))[0])


def delay_quantile(arr: Arrivals, svc: Service, eps: float, *,
                   position: int | None = None) -> float:
    """Smallest d [s] with :func:`delay_bound` <= eps (inf if the link is unstable)."""
    if not 0 < eps <= 1:
        raise ValueError("eps must be a probability in (0, 1]")
    target = math.log(eps)
    if decay_exponent(arr, svc) <= 0:
        return math.inf

    def ok(x: float) -> bool:
        return float(_log_bound(arr, svc, x, position)[0]) <= target

    scale = svc.frame_time if svc.kind == "frames" else 1.0 / svc.mu
    hi = scale
    while not ok(hi):
        hi *= 2.0
        if hi > 1e9 * scale:
            return math.inf
    lo = 0.0
    if svc.kind == "frames" and arr.kind != "poisson":
        # the bound changes only where K(d) steps: d = (K + 1 + ETA) T_f
        k_lo, k_hi = 0, int(math.floor(hi / scale - ETA)) - 1
        while k_hi - k_lo > 1:
            mid = (k_lo + k_hi) // 2
            if ok((mid + 1 + 2 * ETA) * scale):
                k_hi = mid
            else:
                k_lo = mid
        for k in (k_lo, k_hi):
            if ok((k + 1 + 2 * ETA) * scale):
                return (k + 1 + 2 * ETA) * scale
        return hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-12 * hi:
            break
    return hi


def _last_packet(arr: Arrivals) -> tuple[int | None, float]:
    """(position, offset [s] after the round's start) of a round's last packet."""
    if arr.kind == "batch":
        return int(arr.packets), 0.0
    if arr.kind == "staggered":
        return None, (arr.packets - 1) * arr.period / arr.packets
    return None, 0.0


def log_cycle_bound(arr_u: Arrivals, svc_u: Service, arr_d: Arrivals, svc_d: Service, d, *,
                    deadline_u: float = math.inf, deadline_d: float = math.inf,
                    compute: float = 0.0, splits: int = 256):
    """ln of a bound on Pr{cycle time > d} [s]: uplink round, compute, then downlink.

    Composition: a union bound over the split of d. The round is ready when its
    last uplink packet is resolved (x after the round's start: the last
    packet's offset plus its sojourn); the command is put at most ``compute`` s later
    and its downlink sojourn. For every x, {cycle > d} is contained in {last
    uplink packet's sojourn > min(x - offset, D_u)} or {downlink sojourn >
    min(d - x - compute, D_d)} (a lost round, by drops, is in the first or the
    second set; delivered packets meet their deadline), so Pr{cycle > d} <=
    min_x [B_u + B_d]. The union needs no independence between the links (the
    downlink's arrivals are bounded by ``arr_d`` whatever the uplink does), so
    it is valid; a min-plus convolution of the two services would need the
    downlink's arrivals to be the uplink's departures bit for bit, which they
    are not (one command per round). Array ``d`` gives an array.
    """
    dd, _ = _as_delays(d)
    pos, off = _last_packet(arr_u)
    out = np.empty(dd.size)
    for i, di in enumerate(dd):
        span = di - compute - off
        if not span >= 0:
            out[i] = 0.0
            continue
        x = np.linspace(0.0, span, splits)
        up = np.minimum(x, deadline_u)
        dn = np.minimum(span - x, deadline_d)
        lu = _log_bound(arr_u, svc_u, up, pos)
        ld = _log_bound(arr_d, svc_d, dn)
        out[i] = min(0.0, float(np.logaddexp(lu, ld).min()))
    out = snap_one(out)
    return float(out[0]) if np.ndim(d) == 0 else out.reshape(np.shape(d))
