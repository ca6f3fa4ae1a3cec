"""The network stage designed with the SNC bound (docs/model.md section 2.12).

:class:`SncBound` is a :class:`~cosim.theory.allocation.DesignBound`: put in
``NetworkModel.bound``, it makes :func:`~cosim.theory.allocation.network_stage`
(and with it ``knee``, ``fdma_stage`` and ``max_loops``) take eps_i as the
stochastic network calculus loss bound of :mod:`cosim.theory.snc` at D_i
for the link's arrivals and W_i, instead of exp(-theta_i C_i D_i). The
constraints stay those of P1 (C_i(theta_i) >= lambda_i, D_u + D_d <= D_0,
W_u + W_d <= W_0, eps_c <= eps_max, the frame-aware limits).

The arrivals follow from the :class:`NetworkModel` and two words of the
scenario (``sensing.phase``, ``sensing.arrivals``), so that ``with_ks`` and
the FDMA searches see the arrivals of every k_s:

* uplink: k_s packets of beta bits every T_s, synchronous or staggered; or
  beta-bit packets as a Poisson stream of rate 1/T_s (k_s = 1);
* downlink: one packet of N gamma bits per round, released when the round is
  ready: at most the last sensor's offset + D_u + the compute delay after the
  round's start (a jitter that depends on the split, rounded up to T_s / 64).

eps_i is the bound on the loss of a *round* (some packet of it dropped:
:func:`log_round_loss`), so that the union bound eps_c = min(1, eps_u + eps_d)
bounds the rounds with a drop whatever the dependence between the links' losses
(the product form would need them independent, and they are not: both follow
the same round's timing), and eps_u also bounds the per-sample drop rate.

The deadline split: for fixed W_u, W_d, ln eps_c(D_u) on zooming grids of
``SPLIT_GRID`` deadlines (the bounds are decreasing in D_i, so all of D_0 is
used; they step at frame boundaries, which sets the resolution). Units: s, Hz, bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from cosim.theory import snc, snc_many
from cosim.theory.allocation import LinkModel, NetworkModel
from cosim.theory.bounds import log_loop_loss_union
from cosim.theory.snc_arrivals import sensor_arrivals

#: deadlines per level of the deadline split's zooming grid, and at most this many levels
SPLIT_GRID = 17
SPLIT_LEVELS = 4
#: bandwidth candidates per link at most (frame-count steps; more: the grid alone)
MAX_CANDIDATES = 12
#: the downlink's release jitter is rounded up to a multiple of this many T_s (cached arrivals)
JITTER_STEP = 1 / 64
#: sensing phases and arrival kinds the uplink arrivals are built for
PHASES = ("synchronous", "staggered")
ARRIVALS = ("periodic", "poisson")


@dataclass(frozen=True)
class SncBound:
    """The SNC loss bound as the network stage's design bound.

    phase: ``sensing.phase`` ("synchronous" or "staggered"); arrivals:
    ``sensing.arrivals`` ("periodic" or "poisson"); compute: the controller's
    compute delay [s] before a command is sent; grid, xatol: the outer
    search over W_u of :func:`~cosim.theory.allocation.network_stage` (W_u points
    scanned, then Brent to xatol W_0).
    """

    phase: str = "synchronous"
    arrivals: str = "periodic"
    compute: float = 0.0
    grid: int = 9
    xatol: float = 1e-6

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"phase must be one of {PHASES}, got {self.phase!r}")
        if self.arrivals not in ARRIVALS:
            raise ValueError(f"arrivals must be one of {ARRIVALS}, got {self.arrivals!r}")

    def link(self, net: NetworkModel, link: str, bandwidth: float,
             resolve_u: float = 0.0) -> tuple[snc.Arrivals, snc.Service]:
        """(Arrivals, Service) of ``link`` ("uplink" or "downlink") at W_i [Hz]; the
        downlink's arrivals are those when an uplink packet is resolved (delivered or
        dropped) at most ``resolve_u`` s after its arrival (max(D_u, T_f,u))."""
        lm = net.uplink if link == "uplink" else net.downlink
        arr = (uplink_arrivals(self, _traffic(net)) if link == "uplink"
               else downlink_arrivals(self, _traffic(net), resolve_u))
        return arr, _service(lm, float(bandwidth))

    def log_eps(self, net: NetworkModel, link: str, bandwidth: float, deadline: float,
                resolve_u: float | None = None) -> float:
        """ln eps_i: the SNC bound on the loss of a round's packets on ``link`` at W_i
        [Hz] and deadline D_i [s] (:func:`log_round_loss`). The downlink's arrivals are
        those of ``resolve_u`` [s] (see :meth:`link`; default: the network stage's,
        max(D_0 - D_d, T_f,u) with W_u = W_0 - W_d)."""
        lm = net.uplink if link == "uplink" else net.downlink
        if link == "uplink":
            resolve_u = 0.0
        elif resolve_u is None:
            w_u = net.bandwidth_total - bandwidth
            frame_u = net.uplink.frame_time(w_u) if w_u > 0 else math.inf
            resolve_u = max(net.cycle_deadline - deadline, frame_u)
        return _log_eps(self, _traffic(net), link, lm, float(bandwidth), float(deadline),
                        float(resolve_u))

    def deadline_for(self, net: NetworkModel, link: str, bandwidth: float, eps: float,
                     resolve_u: float = 0.0) -> float:
        """The least deadline D_i [s] whose loss bound is at most ``eps`` at W_i [Hz]
        (the downlink's arrivals those of ``resolve_u`` [s], see :meth:`link`)."""
        target = math.log(eps)

        def f(d: float) -> float:
            return self.log_eps(net, link, bandwidth, d, resolve_u) - target

        hi = max(net.cycle_deadline, 1e-6)
        while f(hi) > 0:
            hi *= 2
            if hi > 1e6:
                return math.inf
        lo = 0.0
        while hi - lo > 1e-12 * hi:  # the bound is monotone in d: bisection
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
        return hi

    def candidates(self, net: NetworkModel, lo: float, hi: float) -> list[float]:
        """W_u [Hz] in [lo, hi] just past where a link gains a whole frame per period T_s
        (W_i = k n / T_s; the bounds jump there), when at most MAX_CANDIDATES per link."""
        out: list[float] = []
        w0 = net.bandwidth_total
        for lm, up in ((net.uplink, True), (net.downlink, False)):
            step = lm.blocklength / net.period  # Hz per frame per period
            w_lo, w_hi = (lo, hi) if up else (w0 - hi, w0 - lo)
            ks = np.arange(math.ceil(w_lo / step), math.floor(w_hi / step) + 1)
            if 0 < ks.size <= MAX_CANDIDATES:
                w = (ks + 1e-5) * step  # past the frame counts' slack (snc_arrivals.ETA)
                out += [float(x) for x in (w if up else w0 - w)]
        return [x for x in out if lo <= x <= hi]

    def split(self, net: NetworkModel, w_u: float, w_d: float, lo_u: float,
              lo_d: float) -> tuple[float, float, float]:
        """(D_u [s], l_u, l_d): the uplink deadline in [lo_u, D_0 - lo_d] minimising
        eps_c = min(1, eps_u + eps_d) with D_d = D_0 - D_u, and l_i = -ln eps_i."""
        return _split(self, net, float(w_u), float(w_d), float(lo_u), float(lo_d))


@lru_cache(maxsize=4096)
def _split(bound: SncBound, net: NetworkModel, w_u: float, w_d: float, lo_u: float,
           lo_d: float) -> tuple[float, float, float]:
    """:meth:`SncBound.split` by zooming grids.

    Each level evaluates both links' bounds on SPLIT_GRID deadlines at once and
    narrows to the two cells around the best, until a cell is below a quarter of
    the shorter frame (the bounds step only at frame boundaries) or SPLIT_LEVELS
    levels. The downlink's arrivals at each D_u are those of its own release
    jitter (rounded up to JITTER_STEP T_s, so neighbouring D_u share them).
    """
    d0 = net.cycle_deadline
    tr = _traffic(net)
    svc_u, svc_d = _service(net.uplink, w_u), _service(net.downlink, w_d)
    arr_u = uplink_arrivals(bound, tr)
    a, b = lo_u, d0 - lo_d
    if b <= a:
        b = a
    stop = 0.25 * min(svc_u.frame_time, svc_d.frame_time)
    best: tuple[float, float, float, float] | None = None
    for _ in range(SPLIT_LEVELS):
        xs = np.linspace(a, b, SPLIT_GRID)
        lu = log_round_losses(arr_u, svc_u, xs)
        k, g, ld = _level_best(bound, tr, svc_u.frame_time, svc_d, xs, d0, lu)
        if best is None or g[k] < best[0]:
            best = (float(g[k]), float(xs[k]), -float(lu[k]), -float(ld[k]))
        if not g[k] < 0 or b - a <= stop:  # eps_c = 1 everywhere, or resolved to the frame
            break
        a, b = float(xs[max(k - 1, 0)]), float(xs[min(k + 1, SPLIT_GRID - 1)])
    assert best is not None
    return best[1], best[2], best[3]


def _level_best(bound: SncBound, tr: _Traffic, frame_u: float, svc_d: snc.Service,
                xs: np.ndarray, d0: float, lu: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(k, g, ld) of one level of the split on the uplink deadlines ``xs`` [s]: the first
    index of the least ln eps_c, ln eps_c (``g``) and the downlink's ln eps_d (``ld``),
    exact at k (elsewhere they may be a few ulp off).

    The same k and the same figures at k as :func:`_downlink_losses` on all of ``xs``
    (a speed-up only): the downlink bounds of all jitters at once
    (:func:`~cosim.theory.snc_many.log_jitter_bounds`, a few ulp off) find the points
    within :data:`~cosim.theory.snc_many.TOLERANCE` of the least, where alone the exact
    least can be; only their jitters are evaluated exactly.
    """
    arrs = [downlink_arrivals(bound, tr, max(float(x), frame_u)) for x in xs]
    dd = d0 - xs
    ld = snc_many.log_jitter_bounds(arrs, svc_d, dd)
    if ld is None:  # not for this pass: every jitter exactly
        ld = _downlink_losses(bound, tr, frame_u, svc_d, xs, d0)
        g = log_loop_loss_union(-lu, -ld)
        return int(np.argmin(g)), g, ld
    g = log_loop_loss_union(-lu, -ld)
    low = float(g.min())
    cand = np.flatnonzero(g <= low + snc_many.TOLERANCE * max(1.0, abs(low)))
    for arr in {arrs[i] for i in cand}:
        idx = np.array([i for i, a in enumerate(arrs) if a == arr])
        ld[idx] = log_round_losses(arr, svc_d, dd[idx])
    g = log_loop_loss_union(-lu, -ld)
    return int(cand[np.argmin(g[cand])]), g, ld


def _downlink_losses(bound: SncBound, tr: _Traffic, frame_u: float, svc_d: snc.Service,
                     d_u: np.ndarray, d0: float) -> np.ndarray:
    """ln of the downlink's round-loss bound at D_d = D_0 - D_u for each D_u [s] of ``d_u``,
    its arrivals released by max(D_u, T_f,u) (one bound evaluation per distinct jitter)."""
    arrs = [downlink_arrivals(bound, tr, max(float(x), frame_u)) for x in d_u]
    out = np.empty(d_u.size)
    for arr in set(arrs):
        idx = np.array([i for i, a in enumerate(arrs) if a == arr])
        out[idx] = log_round_losses(arr, svc_d, d0 - d_u[idx])
    return out


@dataclass(frozen=True)
class _Traffic:
    """What the arrivals depend on: k_s, beta [bit], N gamma [bit], T_s [s]."""

    ks: int
    beta: float
    command: float
    period: float


def _traffic(net: NetworkModel) -> _Traffic:
    return _Traffic(net.ks, net.beta, net.horizon * net.gamma, net.period)


def uplink_arrivals(bound: SncBound, tr: _Traffic) -> snc.Arrivals:
    """The uplink's :class:`~cosim.theory.snc.Arrivals`: the sensors' packets."""
    return sensor_arrivals(bound.arrivals, bound.phase, tr.beta, tr.ks, tr.period)


def round_spread(bound: SncBound, tr: _Traffic, resolve_u: float) -> float:
    """Latest release of a round's command after the round's start [s]: the last sensor's
    offset (staggered: (k_s - 1) T_s / k_s), its resolution at most ``resolve_u`` s after
    its arrival (max(D_u, T_f,u)) and the compute delay; rounded up to JITTER_STEP T_s."""
    off = (tr.ks - 1) * tr.period / tr.ks if bound.phase == "staggered" else 0.0
    x = off + resolve_u + bound.compute
    if not math.isfinite(x):  # no uplink deadline: the release is unbounded (no envelope)
        return math.inf
    q = JITTER_STEP * tr.period
    return max(x, math.ceil(x / q) * q)


def downlink_arrivals(bound: SncBound, tr: _Traffic, resolve_u: float) -> snc.Arrivals:
    """The downlink's :class:`~cosim.theory.snc.Arrivals`: one N gamma-bit command per round,
    released at most :func:`round_spread` after the round's start."""
    jit = round_spread(bound, tr, resolve_u)
    kind = "poisson" if bound.arrivals == "poisson" else "periodic-jitter"
    return snc.Arrivals(kind, tr.command, 1.0, tr.period, jit)


@lru_cache(maxsize=4096)
def _service(lm: LinkModel, bandwidth: float) -> snc.Service:
    return snc.frame_service(lm, bandwidth)


def log_round_losses(arr: snc.Arrivals, svc: snc.Service, deadlines: np.ndarray) -> np.ndarray:
    """ln of a bound on Pr{some packet of a round is dropped} at each deadline D [s].

    Synchronous batch: the batch's last packet (FIFO: a drop of any packet of
    the batch means the last one is dropped too, as they share the deadline);
    staggered: the union over the k_s packets; one packet per round: its own.
    Each also bounds the per-packet drop rate (the loss bound of
    :func:`cosim.theory.snc.log_loss_bound` is the no-drop delay bound at D).
    A deadline <= 0 loses everything (0); an infinite one nothing of a stable link.
    """
    d = np.asarray(deadlines, dtype=float)
    out = np.zeros(d.shape)
    fin = (d > 0) & np.isfinite(d)
    if np.any(fin):
        if arr.kind == "batch":
            lg = snc.log_delay_bound(arr, svc, d[fin], position=int(arr.packets))
        else:
            lg = snc.log_delay_bound(arr, svc, d[fin])
            if arr.kind == "staggered":
                lg = lg + math.log(arr.packets)
        out[fin] = snc.snap_one(np.minimum(0.0, lg))
    inf = np.isinf(d) & (d > 0)
    if np.any(inf):
        out[inf] = snc.log_loss_bound(arr, svc, math.inf)
    return out


def log_round_loss(arr: snc.Arrivals, svc: snc.Service, deadline: float) -> float:
    """:func:`log_round_losses` at one deadline D [s]."""
    return float(log_round_losses(arr, svc, np.array([float(deadline)]))[0])


@lru_cache(maxsize=65536)
def _log_eps(bound: SncBound, tr: _Traffic, link: str, lm: LinkModel, bandwidth: float,
             deadline: float, resolve_u: float) -> float:
    arr = (uplink_arrivals(bound, tr) if link == "uplink"
           else downlink_arrivals(bound, tr, resolve_u))
    return log_round_loss(arr, _service(lm, bandwidth), deadline)


def cache_clear() -> None:
    """Forget every cached service and bound (for benchmarks)."""
    for f in (_service, _log_eps, _split):
        f.cache_clear()
