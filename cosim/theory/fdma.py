"""The network stage of several loops sharing one band under FDMA (docs/model.md section 2).

Every loop i has its own uplink and downlink. Jointly, once, the stage
maximises t = -ln(max_i eps_c,i) subject to sum_i (W_u,i + W_d,i) <= W_0 [Hz]
and each loop's own constraints (C >= lambda, D_c,max <= D_0 of that loop,
eps_c,i <= eps_max of that loop). Each model's own ``bandwidth_total`` is
ignored: the shared W_0 counts.

Method. Let t_i(W) be the best -ln eps_c of loop i alone at total bandwidth W
(``network_stage``, which uses all of W). It increases with W, so loop i
reaches a level t at a least bandwidth W_i(t) (an inner root on W), and the
joint optimum is the largest t with sum_i W_i(max(t, ln 1/eps_max,i)) <= W_0
(an outer root on t). Identical loops are solved once (deduplicated), and
when all loops are identical the outer root is W_i = W_0 / M in closed form,
so M copies get exactly the single-loop stage at W_0 / M. Infeasibility is
decided before the outer search: the loops' least feasible bandwidths
("bandwidth", "frames") or their bandwidths at eps_max ("eps_max") do not fit
in W_0. Past the capacity each loop gets a share of W_0 in proportion to its
minimum bandwidth and today's ``fallback_allocation`` at that share.

Under a design bound (``NetworkModel.bound``, docs/model.md section 2.12) distinct
loops get the shares of the joint stage under exp(-theta C d), each designed with
its bound at its share, when that is feasible; otherwise the search above decides.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

from scipy.optimize import brentq

from cosim.theory._search import boundary, largest_true, largest_true_near
from cosim.theory.allocation import Allocation, NetworkModel, fallback_allocation, network_stage

#: relative margin above a bandwidth threshold at which a loop is taken to be feasible
_EDGE = 1e-10
#: relative tolerance of the roots on W and t under a design bound (its t(W) steps with the
#: frame counts, so a finer root buys nothing and costs network stages)
DESIGN_REL = 1e-3


@dataclass
class FdmaResult:
    """The joint FDMA network stage: one ``Allocation`` per loop, in the order given.

    feasible: every loop's network stage is feasible at its share; reason:
    "" or why not ("bandwidth", "frames", "eps_max"); t: the optimal
    -ln(max_i eps_c,i) (NaN when infeasible); statuses: per loop "optimal" or
    "infeasible_fallback"; bandwidth_total: W_0 [Hz].
    """

    feasible: bool
    reason: str
    t: float
    allocations: list[Allocation]
    statuses: list[str]
    bandwidth_total: float

    @property
    def log10_eps_worst(self) -> float:
        """log10 of the worst loop's eps_c (of the allocations returned)."""
        return max(a.log10_eps_c for a in self.allocations)


class _Loop:
    """One distinct loop model: t(W), the least bandwidths and the inverse W(t), memoised."""

    def __init__(self, net: NetworkModel, count: int) -> None:
        self.net = net
        self.count = count
        # ln(1/eps_max), aimed a hair above so that round-off cannot leave eps_c > eps_max
        self.t_min = -math.log(net.eps_max) * (1 + 1e-10) if net.eps_max < 1 else -math.inf
        self._t: dict[float, float] = {}

    @cached_property
    def _thresholds(self) -> tuple[float, float, str]:
        return _least_bandwidth(self.net)

    @property
    def w_bw(self) -> float:
        """Least total bandwidth [Hz] meeting C_u >= lambda_u and C_d >= lambda_d."""
        return self._thresholds[0]

    @property
    def w_feas(self) -> float:
        """A total bandwidth [Hz] just above the threshold, where the stage is feasible."""
        return self._thresholds[1]

    @property
    def frames_bound(self) -> bool:
        """Whether the frame-aware limits, not the rates, set w_feas."""
        return self._thresholds[2] == "frames"

    def stage(self, w: float, eps_max: float | None = None) -> Allocation:
        """``network_stage`` of this loop alone at total bandwidth w [Hz]."""
        return network_stage(replace(self.net, bandwidth_total=w,
                                     eps_max=self.net.eps_max if eps_max is None else eps_max))

    def t(self, w: float) -> float:
        """Best -ln eps_c at total bandwidth w [Hz] (eps_max ignored); -inf if infeasible."""
        if w not in self._t:
            a = self.stage(w, eps_max=1.0)
            self._t[w] = -a.log10_eps_c * math.log(10) if a.feasible else -math.inf
        return self._t[w]

    def bandwidth_for(self, t: float, w_max: float) -> float:
        """Least W [Hz] in [w_feas, w_max] with t(W) >= t; inf if even w_max falls short."""
        t = max(t, self.t_min)
        lo = self.w_feas
        if self.t(lo) >= t:
            return lo
        if self.t(w_max) < t:
            return math.inf
        rel = 1e-13 if self.net.bound is None else DESIGN_REL
        return brentq(lambda w: self.t(w) - t, lo, w_max, xtol=rel * w_max, rtol=max(rel, 1e-14))


def _least_bandwidth(net: NetworkModel) -> tuple[float, float, str]:
    """(W_bw, W_feas, reason) [Hz]: the bandwidth threshold of the network stage.

    W_bw is the least total bandwidth that meets C_u >= lambda_u and C_d >=
    lambda_d (network_stage's "bandwidth" test); W_feas >= W_bw is a bandwidth
    at which the stage is feasible with eps_max ignored (also "frames");
    reason is the one that holds just below W_feas.
    """
    up, dn = net.uplink, net.downlink
    w_u_min = up.min_bandwidth(net.lambda_u)
    hi = w_u_min + dn.min_bandwidth(net.lambda_d(w_u_min))  # lambda_d falls as W_u grows
    lo = w_u_min + dn.min_bandwidth(net.lambda_d(hi))

    def reason_at(w: float) -> str:  # the design bound cannot matter with eps_max = 1
        a = network_stage(replace(net, bandwidth_total=w, eps_max=1.0, bound=None))
        return "" if a.feasible else (a.reason or "bandwidth")

    if hi - lo > 1e-12 * hi:  # lambda_d varies with W_u here: bisect the bandwidth test
        hi = boundary(lambda w: reason_at(w) == "bandwidth", lo, hi)
    w_bw = hi
    w = w_bw * (1 + _EDGE)
    if reason_at(w) == "":
        return w_bw, w, "bandwidth"
    lo, hi = w, 2 * w  # frames: frame times n/W and the batch clearance shrink as W grows
    while reason_at(hi) != "":
        lo, hi = hi, 2 * hi
        if hi > 1e30:
            return w_bw, math.inf, "frames"
    return w_bw, boundary(lambda w: reason_at(w) != "", lo, hi), "frames"


def _group(models: Sequence[NetworkModel]) -> tuple[list[_Loop], list[int]]:
    """Distinct loops (their bandwidth_total ignored) and each model's index among them."""
    index: dict[NetworkModel, int] = {}
    which = []
    for m in models:
        key = replace(m, bandwidth_total=1.0)
        which.append(index.setdefault(key, len(index)))
    counts = [which.count(j) for j in range(len(index))]
    return [_Loop(k, c) for k, c in zip(index, counts, strict=True)], which


def fdma_stage(models: Sequence[NetworkModel], bandwidth_total: float) -> FdmaResult:
    """The joint FDMA network stage of ``models`` sharing W_0 = ``bandwidth_total`` [Hz].

    Minimises max_i eps_c,i (maximises t = -ln of it) subject to sum_i (W_u,i
    + W_d,i) <= W_0 and each loop's own constraints. Feasible: per loop the
    ``network_stage`` allocation at its bandwidth share, status "optimal".
    Infeasible: per loop ``fallback_allocation`` at a share of W_0 in
    proportion to its minimum bandwidth, status "infeasible_fallback".
    """
    models = list(models)
    w0 = float(bandwidth_total)
    if not models:
        raise ValueError("fdma_stage needs at least one loop")
    if not (w0 > 0 and math.isfinite(w0)):
        raise ValueError(f"bandwidth_total must be a positive number of Hz, got {w0!r}")
    loops, which = _group(models)
    if len(loops) == 1:
        return _identical(loops[0], len(models), w0)
    allocs = _design_shares(loops, w0)
    if allocs is None:
        reason = _infeasible(loops, w0)
        if reason:
            return _fallback(loops, which, w0, reason)
        w = _equalise(loops, w0)
        allocs = [loops[j].stage(w[j]) for j in range(len(loops))]
    bad = [a.reason for a in allocs if not a.feasible]
    if bad:  # only at the very edge of feasibility, from round-off
        return _fallback(loops, which, w0, bad[0])
    t = min(-a.log10_eps_c * math.log(10) for a in allocs)
    return FdmaResult(True, "", t, [_copy(allocs[j]) for j in which],
                      ["optimal"] * len(which), w0)


def _design_shares(loops: list[_Loop], w0: float) -> list[Allocation] | None:
    """Under a design bound: each loop's stage at the shares of W_0 [Hz] that the joint
    stage under exp(-theta C d) gives (a few network stages instead of hundreds: the
    design bound's t(W) steps with the frame counts, so its own max-min roots are slow);
    None when there is no design bound, or the shares are not feasible with it (then the
    exact search decides)."""
    if all(lp.net.bound is None for lp in loops):
        return None
    plain = [replace(lp.net, bound=None) for lp in loops]
    models = [m for m, lp in zip(plain, loops, strict=True) for _ in range(lp.count)]
    res = fdma_stage(models, w0)
    if not res.feasible:
        return None
    first = [sum(lp.count for lp in loops[:j]) for j in range(len(loops))]
    allocs = [lp.stage(res.allocations[i].W_u + res.allocations[i].W_d)
              for lp, i in zip(loops, first, strict=True)]
    return allocs if all(a.feasible for a in allocs) else None


def _identical(loop: _Loop, m: int, w0: float) -> FdmaResult:
    """M identical loops: each gets the single-loop stage (or its fallback) at W_0 / M."""
    a = loop.stage(w0 / m)
    if a.feasible:
        t = -a.log10_eps_c * math.log(10)
        return FdmaResult(True, "", t, [_copy(a) for _ in range(m)], ["optimal"] * m, w0)
    fb = fallback_allocation(replace(loop.net, bandwidth_total=w0 / m))
    return FdmaResult(False, a.reason, math.nan, [_copy(fb) for _ in range(m)],
                      ["infeasible_fallback"] * m, w0)


def _infeasible(loops: list[_Loop], w0: float) -> str:
    """Why the loops cannot all be feasible in W_0 [Hz], or "" if they can."""
    if sum(lp.count * lp.w_bw for lp in loops) >= w0:
        return "bandwidth"
    if sum(lp.count * lp.w_feas for lp in loops) > w0:
        return "frames" if any(lp.frames_bound for lp in loops) else "bandwidth"
    need = 0.0
    for lp in loops:
        need += lp.count * lp.bandwidth_for(lp.t_min, w0 / lp.count)
        if need > w0:
            return "eps_max"
    return ""


def _equalise(loops: list[_Loop], w0: float) -> list[float]:
    """Per distinct loop the bandwidth [Hz] of the max-min optimum; they sum to W_0."""

    def excess(t: float) -> float:
        return sum(lp.count * lp.bandwidth_for(t, w0 / lp.count) for lp in loops) - w0

    t_lo = min(lp.t_min for lp in loops)
    if not math.isfinite(t_lo):
        t_lo = min(lp.t(lp.w_feas) for lp in loops)
    t_hi = min(lp.t(w0 / lp.count) for lp in loops)
    t_star = t_lo
    if t_hi > t_lo and excess(t_lo) < 0:
        rel = 1e-13 if all(lp.net.bound is None for lp in loops) else DESIGN_REL
        t_star = brentq(excess, t_lo, t_hi, xtol=rel * abs(t_hi), rtol=max(rel, 1e-14))
    w = [lp.bandwidth_for(t_star, w0 / lp.count) for lp in loops]
    scale = w0 / sum(lp.count * wj for lp, wj in zip(loops, w, strict=True))
    return [wj * scale for wj in w]  # the root's residual (~1e-13) spread over all loops


def _fallback(loops: list[_Loop], which: list[int], w0: float, reason: str) -> FdmaResult:
    """Per loop the fallback allocation at a share of W_0 proportional to its minimum bandwidth."""
    total = sum(lp.count * lp.w_bw for lp in loops)
    fbs = [fallback_allocation(replace(lp.net, bandwidth_total=w0 * lp.w_bw / total))
           for lp in loops]
    return FdmaResult(False, reason, math.nan, [_copy(fbs[j]) for j in which],
                      ["infeasible_fallback"] * len(which), w0)


def _copy(a: Allocation) -> Allocation:
    """A distinct object per loop (a loop's allocation is never another loop's object)."""
    return replace(a)


def max_loops(model: NetworkModel, bandwidth_total: float | None = None,
              limit: int = 10**9) -> int:
    """The largest number M of copies of ``model`` feasible together under FDMA at W_0 [Hz].

    W_0 is ``bandwidth_total`` or the model's own. M copies are feasible iff the
    single-loop stage at W_0 / M is (eps_c <= eps_max included), which only
    gets harder as M grows: a doubling search and a bisection on M (under a
    design bound: galloping out from the count under exp(-theta C d)). 0 if
    not even one loop fits; at most ``limit``.
    """
    w0 = float(model.bandwidth_total if bandwidth_total is None else bandwidth_total)

    def ok(m: int) -> bool:
        return network_stage(replace(model, bandwidth_total=w0 / m)).feasible

    if model.bound is not None:  # gallop out from the count under exp(-theta C d) (cheap)
        guess = max_loops(replace(model, bound=None), w0, limit)
        return largest_true_near(ok, guess, limit + 1)
    if not ok(1):
        return 0
    # start from the bandwidth threshold: more copies than W_0 / W_bw cannot fit
    w_bw = _least_bandwidth(model)[0]
    top = min(limit, max(1, int(w0 / w_bw)))
    if ok(top):
        return top
    return largest_true(ok, 1, top)
