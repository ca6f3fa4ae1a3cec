"""The network stage of P1: the bandwidth and loss split that minimises eps_c.

Decision variables: W_u, W_d [Hz] and l_i = -ln eps_i (no upper cap, so eps_i
far below 1e-308 stays representable). Constraints: C_u >= lambda_u,
C_d >= lambda_d, D_u + D_d <= D_0 with D_i = l_i / (theta_i C_i) [s],
W_u + W_d <= W_0 and eps_c <= eps_max; with ``frame_aware`` also
D_d >= T_f,d and D_u >= T_f,u + k_s beta / C_u (a deadline shorter than a
frame, or than one batch's clearance, delivers nothing).

Both eps_i fall as W_i grows, so the optimum uses all of W_0; for a given
split, ln(1 - eps_c) = ln(1 - e^-l_u) + ln(1 - e^-l_d) is concave in D_u, so
the deadline split is the root of a monotone function. The outer search over
W_u is a grid scan refined by bounded Brent. Infeasibility is decided
analytically (bandwidth) before any search.

``NetworkModel.bound`` (None: the paper's exp(-theta C d) above) may name
another :class:`DesignBound`, e.g. the stochastic network calculus bound of
:mod:`cosim.theory.snc_design` (docs/model.md section 2.12): eps_i is then that
bound's loss at D_i for the link's arrivals and W_i, the deadline split is its
own, and the constraints and the outer search are the same.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from typing import Any, Protocol

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from cosim.theory._search import largest_true, largest_true_near
from cosim.theory.bounds import (
    decay_rate,
    downlink_arrival_rate,
    log_loop_loss_union,
)
from cosim.theory.capacity import effective_capacity
from cosim.theory.fbl import qinv


@dataclass(frozen=True)
class LinkModel:
    """Physical model of one link: the service its frames give.

    snr: mean SNR (linear); blocklength: channel uses per frame; error_prob:
    decoding error e; theta: QoS exponent of the design [1/bit].
    """

    snr: float
    blocklength: float
    error_prob: float
    theta: float
    fading: str = "rayleigh"
    nakagami_m: float = 1.0
    rate_model: str = "fbl"

    def capacity(self, theta: float, bandwidth: float) -> float:
        """C(theta) [bit/s] at bandwidth [Hz]."""
        if self.rate_model != "paper":
            return _per_hz(self, float(theta)) * bandwidth
        return float(self._c(theta, bandwidth))

    def _c(self, theta: float, bandwidth: float) -> float:
        return effective_capacity(theta, bandwidth, self.snr, self.blocklength,
                                  self.error_prob, self.fading, self.nakagami_m, self.rate_model)

    def design_capacity(self, bandwidth: float) -> float:
        """C(theta_i) [bit/s] at the design exponent."""
        return self.capacity(self.theta, bandwidth)

    def min_bandwidth(self, rate: float) -> float:
        """Smallest W [Hz] with C(theta_i, W) >= rate [bit/s]."""
        if self.rate_model != "paper":
            return rate / self.capacity(self.theta, 1.0)
        # the paper's R = W log2(1+snr) - sqrt(V/L) Qinv(e) is affine in W
        v = 1.0 - 1.0 / (1.0 + self.snr) ** 2
        offset = math.sqrt(v / self.blocklength) * float(qinv(self.error_prob))
        return (rate + offset) / math.log2(1.0 + self.snr)

    def frame_time(self, bandwidth: float) -> float:
        """Frame duration T_f = n / W [s]."""
        return self.blocklength / bandwidth

    def decay_rate(self, arrival_rate: float, bandwidth: float) -> float:
        """theta* [1/bit] with C(theta*, W) = arrival_rate; NaN if unstable."""
        if self.rate_model == "paper":
            return math.inf if arrival_rate < self.capacity(self.theta, bandwidth) else math.nan
        return float(decay_rate(arrival_rate, lambda th: self.capacity(th, bandwidth)))


@lru_cache(maxsize=4096)
def _per_hz(link: LinkModel, theta: float) -> float:
    """C(theta)/W [bit/s/Hz] of a linear-in-W link (cached per link and theta)."""
    return float(link._c(theta, 1.0))


class DesignBound(Protocol):
    """A loss bound the network stage designs with instead of exp(-theta C d).

    It must be hashable and picklable (a frozen dataclass): it is part of the
    :class:`NetworkModel`, which is a dictionary key and goes to worker processes.
    ``grid`` and ``xatol`` set the outer search over W_u (:func:`network_stage`).
    """

    grid: int
    xatol: float

    def log_eps(self, net: NetworkModel, link: str, bandwidth: float, deadline: float) -> float:
        """ln eps_i of ``link`` ("uplink" or "downlink") at W_i [Hz] and D_i [s]."""
        ...

    def split(self, net: NetworkModel, w_u: float, w_d: float, lo_u: float,
              lo_d: float) -> tuple[float, float, float]:
        """(D_u [s], l_u, l_d): the uplink deadline in [lo_u, D_0 - lo_d] minimising eps_c
        at W_u, W_d [Hz] (D_d = D_0 - D_u) and l_i = -ln eps_i there."""
        ...

    def candidates(self, net: NetworkModel, lo: float, hi: float) -> Sequence[float]:
        """Uplink bandwidths [Hz] in [lo, hi] the outer search scans besides its grid."""
        ...


@dataclass(frozen=True)
class NetworkModel:
    """The two links, the traffic and the limits of the network stage.

    ks: sensors; beta: sensing packet [bit]; gamma: one command [bit];
    horizon: commands per packet N; period: T_s [s]; bandwidth_total: W_0
    [Hz]; cycle_deadline: D_0 [s]; eps_max: cap on eps_c; bound: the design
    bound (None: the paper's exp(-theta C d); else a :class:`DesignBound`).
    """

    uplink: LinkModel
    downlink: LinkModel
    ks: int
    beta: float
    gamma: float
    horizon: int
    period: float
    bandwidth_total: float
    cycle_deadline: float
    eps_max: float = 0.1
    departure_model: str = "chang"
    frame_aware: bool = False
    bound: Any = None  # DesignBound | None

    def log_eps(self, link: str, bandwidth: float, deadline: float) -> float:
        """ln eps_i of ``link`` at W_i [Hz] and D_i [s] under the design bound."""
        if self.bound is not None:
            return float(self.bound.log_eps(self, link, bandwidth, deadline))
        lm = self.uplink if link == "uplink" else self.downlink
        return -lm.theta * lm.design_capacity(bandwidth) * deadline

    @property
    def lambda_u(self) -> float:
        """Uplink arrival rate beta k_s / T_s [bit/s] (eq. 4)."""
        return self.beta * self.ks / self.period

    @property
    def scale(self) -> float:
        """Downlink bits per uplink bit, N gamma / (beta k_s)."""
        return self.horizon * self.gamma / (self.beta * self.ks)

    def lambda_d(self, w_u: float) -> float:
        """Downlink arrival rate [bit/s] at uplink bandwidth w_u [Hz] (Theorem 2)."""
        up = self.uplink
        if self.departure_model == "paper":
            theta, theta_q = self.downlink.theta, up.theta
        else:
            theta = self.scale * self.downlink.theta
            # theta*_u >= theta iff C_u(theta) >= lambda_u: no root finding needed then
            if up.capacity(theta, w_u) >= self.lambda_u:
                return self.scale * self.lambda_u
            theta_q = up.decay_rate(self.lambda_u, w_u)
        return downlink_arrival_rate(self.lambda_u, self.scale, theta, theta_q,
                                     lambda x: up.capacity(x, w_u))

    def with_ks(self, ks: int) -> NetworkModel:
        """The same network with another number of sensors."""
        return replace(self, ks=int(ks))


#: the fields of an allocation that a run reports as its prediction (``predicted``)
PREDICTED_KEYS = ("W_u", "W_d", "eps_u", "eps_d", "eps_c", "D_u_max", "D_d_max")


@dataclass(frozen=True)
class Allocation:
    """A network-stage solution; deadlines in s, bandwidths in Hz, rates in bit/s."""

    feasible: bool
    reason: str
    W_u: float
    W_d: float
    eps_u: float
    eps_d: float
    eps_c: float
    log10_eps_c: float
    D_u_max: float
    D_d_max: float
    D_c_max: float
    C_u: float
    C_d: float
    lambda_u: float
    lambda_d: float
    l_u: float = math.nan
    l_d: float = math.nan

    def as_dict(self, keys: Sequence[str] | None = None) -> dict:
        """Plain dict (for JSON): every field, or only ``keys`` in that order."""
        if keys is None:
            return asdict(self)
        return {k: getattr(self, k) for k in keys}


def _log_expm1(x: float) -> float:
    """ln(e^x - 1), stable for large x."""
    return x + math.log1p(-math.exp(-x)) if x > 30 else math.log(math.expm1(x))


def _split_deadline(a_u: float, a_d: float, d0: float, lo_u: float, lo_d: float) -> float:
    """Uplink deadline D_u [s] maximising (1-e^-a_u D_u)(1-e^-a_d (D_0-D_u))."""
    lo, hi = lo_u, d0 - lo_d
    if hi <= lo:
        return lo

    log_a_u, log_a_d = math.log(a_u), math.log(a_d)
    log, log1p, exp, expm1 = math.log, math.log1p, math.exp, math.expm1

    def phi(du: float) -> float:  # d/dD_u of ln(1-eps_c), as a difference of logs
        # _log_expm1 inlined (the same operations, so the same root: a speed-up only)
        x = a_u * du
        if x < 1e-300:
            x = 1e-300
        y = a_d * (d0 - du)
        if y < 1e-300:
            y = 1e-300
        lx = x + log1p(-exp(-x)) if x > 30 else log(expm1(x))
        ly = y + log1p(-exp(-y)) if y > 30 else log(expm1(y))
        return log_a_u - lx - log_a_d + ly

    f_lo, f_hi = phi(max(lo, 1e-15 * d0)), phi(min(hi, d0 * (1 - 1e-15)))
    if f_lo <= 0:
        return lo
    if f_hi >= 0:
        return hi
    return brentq(phi, max(lo, 1e-15 * d0), min(hi, d0 * (1 - 1e-15)), xtol=1e-16, rtol=1e-15)


class _Stage:
    """Evaluates the best eps_c for a given uplink bandwidth."""

    def __init__(self, net: NetworkModel) -> None:
        self.net = net

    def evaluate(self, w_u: float) -> Allocation:
        net = self.net
        up, dn = net.uplink, net.downlink
        w_d = net.bandwidth_total - w_u
        lam_u = net.lambda_u
        lam_d = net.lambda_d(w_u)
        c_u = up.design_capacity(w_u)
        c_d = dn.design_capacity(w_d) if w_d > 0 else 0.0
        bad = Allocation(False, "capacity", w_u, w_d, 1.0, 1.0, 1.0, 0.0, math.nan, math.nan,
                         math.nan, c_u, c_d, lam_u, lam_d)
        if c_u < lam_u * (1 - 1e-12) or c_d < lam_d * (1 - 1e-12) or c_d <= 0:
            return bad
        a_u, a_d = up.theta * c_u, dn.theta * c_d
        lo_u = lo_d = 0.0
        if net.frame_aware:
            lo_u = up.frame_time(w_u) + net.ks * net.beta / c_u
            lo_d = dn.frame_time(w_d)
        d0 = net.cycle_deadline
        if lo_u + lo_d > d0:
            return replace(bad, reason="frames")
        if net.bound is None:
            du = _split_deadline(a_u, a_d, d0, lo_u, lo_d)
            dd = d0 - du
            l_u, l_d = a_u * du, a_d * dd
        else:
            du, l_u, l_d = net.bound.split(net, w_u, w_d, lo_u, lo_d)
            dd = d0 - du
        lg = loop_log_loss(net, l_u, l_d)
        return Allocation(True, "", w_u, w_d, math.exp(-l_u), math.exp(-l_d), math.exp(lg),
                          lg / math.log(10), du, dd, du + dd, c_u, c_d, lam_u, lam_d, l_u, l_d)


def loop_log_loss(net: NetworkModel, l_u: float, l_d: float) -> float:
    """ln eps_c from l_i = -ln eps_i: 1 - (1 - eps_u)(1 - eps_d) under the paper's bound
    (its independence assumption), the union bound min(1, eps_u + eps_d) under a design
    bound (valid without it). docs/model.md section 2.12."""
    if net.bound is None:
        return _log_loop_loss(float(l_u), float(l_d))
    return float(log_loop_loss_union(l_u, l_d))


def _log_loop_loss(l_u: float, l_d: float) -> float:
    """:func:`~cosim.theory.bounds.log_loop_loss` of two numbers: the same ufuncs in the
    same order (so the same bits), without its array checks (a speed-up only)."""
    a, b = -l_u, -l_d
    s = np.logaddexp(a, b)
    if s == -math.inf:  # both l infinite: eps_c = 0
        return -math.inf
    return float(s + np.log1p(-np.exp(a + b - s)))


def network_stage(net: NetworkModel, grid: int | None = None) -> Allocation:
    """The allocation minimising eps_c under the network constraints of P1.

    ``grid``: the W_u points scanned before the Brent refinement (default 33,
    or the design bound's own ``grid``; the refinement stops at ``xatol`` W_0,
    1e-9 or the bound's).

    Returns ``feasible = False`` with ``reason`` "bandwidth" (lambda_u/c_u +
    lambda_d/c_d > W_0), "frames" (frame-aware deadlines do not fit in D_0)
    or "eps_max" (the best eps_c exceeds eps_max); the fields then describe
    the closest point that was examined.
    """
    up, dn = net.uplink, net.downlink
    w0 = net.bandwidth_total
    if grid is None:
        grid = 33 if net.bound is None else net.bound.grid
    xatol = 1e-9 if net.bound is None else net.bound.xatol
    w_u_min = up.min_bandwidth(net.lambda_u)
    stage = _Stage(net)
    if not w_u_min < w0:
        return replace(stage.evaluate(min(w_u_min, w0)), feasible=False, reason="bandwidth")
    w_hi = w0 - dn.min_bandwidth(net.lambda_d(w0))  # lambda_d can only fall as W_u grows
    if w_u_min + dn.min_bandwidth(net.lambda_d(w_hi)) > w0 * (1 + 1e-12) or w_hi <= w_u_min:
        return replace(stage.evaluate(w_u_min), feasible=False, reason="bandwidth")
    lo, hi = w_u_min, w_hi
    xs = np.linspace(lo, hi, grid)
    if net.bound is not None:  # where the bound jumps (frames per period), scanned too
        xs = np.union1d(xs, net.bound.candidates(net, lo, hi))
    best_x, best = None, None
    for x in xs:
        a = stage.evaluate(float(x))
        if a.feasible and (best is None or a.log10_eps_c < best.log10_eps_c):
            best_x, best = float(x), a
    if best is None:
        return replace(stage.evaluate(float(xs[len(xs) // 2])), feasible=False)
    step = (hi - lo) / (grid - 1)
    a_lo, a_hi = max(lo, best_x - step), min(hi, best_x + step)

    def objective(x: float) -> float:
        r = stage.evaluate(x)
        return r.log10_eps_c if r.feasible else 0.0

    if a_hi > a_lo:
        res = minimize_scalar(objective, bounds=(a_lo, a_hi), method="bounded",
                              options={"xatol": xatol * w0})
        cand = stage.evaluate(float(res.x))
        if cand.feasible and cand.log10_eps_c <= best.log10_eps_c:
            best = cand
    if best.eps_c > net.eps_max:
        best = replace(best, feasible=False, reason="eps_max")
    return best


def knee(net: NetworkModel, ks_max: int = 1_000_000) -> int:
    """k_s*: the largest number of sensors for which the network stage is feasible (0: none).

    Under a design bound the search starts from the knee of exp(-theta C d)
    (cheap) and gallops out from it: the same k_s*, fewer network stages.
    """

    def ok(ks: int) -> bool:
        return network_stage(net.with_ks(ks)).feasible

    if net.bound is not None:
        return largest_true_near(ok, knee(replace(net, bound=None), ks_max), ks_max + 1)
    if not ok(1):
        return 0
    lo, hi = 1, 2
    while hi <= ks_max and ok(hi):
        lo, hi = hi, hi * 2
    return largest_true(ok, lo, min(hi, ks_max + 1))


def fallback_allocation(net: NetworkModel) -> Allocation:
    """Allocation used when the network stage is infeasible (status infeasible_fallback).

    The downlink bandwidth and deadline of the network-stage solution at
    k_s = k_s* (the knee); the rest of W_0 to the uplink with deadline
    D_0 - D_d; eps_c of that solution. When not even k_s = 1 is feasible,
    W_0 is split in proportion to the minimum bandwidths and D_0 in halves.
    """
    ks_star = knee(net)
    if ks_star == 0:
        return _proportional_fallback(net)
    ref = network_stage(net.with_ks(ks_star))
    w_d = ref.W_d
    w_u = net.bandwidth_total - w_d
    c_u = net.uplink.design_capacity(w_u)
    d_u = net.cycle_deadline - ref.D_d_max
    return Allocation(False, "infeasible_fallback", w_u, w_d, ref.eps_u, ref.eps_d, ref.eps_c,
                      ref.log10_eps_c, d_u, ref.D_d_max, net.cycle_deadline, c_u, ref.C_d,
                      net.lambda_u, net.lambda_d(w_u), ref.l_u, ref.l_d)


def _proportional_fallback(net: NetworkModel) -> Allocation:
    """W_0 split in proportion to the minimum bandwidths, D_0 in halves (no k_s feasible)."""
    up, dn = net.uplink, net.downlink
    need_u = up.min_bandwidth(net.lambda_u)
    need_d = dn.min_bandwidth(net.lambda_d(need_u))
    w_u = net.bandwidth_total * need_u / (need_u + need_d)
    w_d = net.bandwidth_total - w_u
    d = net.cycle_deadline / 2
    c_u, c_d = up.design_capacity(w_u), dn.design_capacity(w_d)
    if net.bound is None:
        l_u, l_d = up.theta * c_u * d, dn.theta * c_d * d
    else:
        l_u, l_d = -net.log_eps("uplink", w_u, d), -net.log_eps("downlink", w_d, d)
    lg = loop_log_loss(net, l_u, l_d)
    return Allocation(False, "infeasible_fallback", w_u, w_d, math.exp(-l_u), math.exp(-l_d),
                      math.exp(lg), lg / math.log(10), d, d, 2 * d, c_u, c_d, net.lambda_u,
                      net.lambda_d(w_u), l_u, l_d)
