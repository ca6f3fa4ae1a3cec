"""Both bounds side by side at one allocation: the paper's exp(-theta C d) and the SNC bound.

What ``cosim bounds`` prints beside the allocation (docs/model.md section
2.12, the ``snc`` block of section 4.3). Per link, at the allocation's W_i and
D_i,max [s]: the effective-capacity violation exp(-theta_i C_i D_i,max) and
the SNC delay-violation and loss bounds at D_i,max; the delay [s] at which
each reaches the design eps_i, 1e-3 and 1e-6. For the loop: eps_c of both
(from the per-link losses at D_u,max, D_d,max: the paper's 1 - (1 - eps_u)(1 -
eps_d), the SNC's union bound min(1, eps_u + eps_d)) and the SNC cycle-time
bound at D_c,max. Probabilities are plain numbers (they underflow to 0 far out; their
log10 is given beside).
"""

from __future__ import annotations

import math
from typing import Any

from cosim.theory import snc
from cosim.theory.allocation import Allocation, NetworkModel
from cosim.theory.bounds import log_loop_loss, log_loop_loss_union
from cosim.theory.snc_design import SncBound, log_round_loss

#: violation levels at which both bounds' delays are reported
LEVELS = (("1e-3", 1e-3), ("1e-6", 1e-6))

_LN10 = math.log(10)


def _ec_link(theta: float, cap: float, d_max: float, l_eps: float) -> dict[str, Any]:
    a = theta * cap
    out: dict[str, Any] = {"log10_at_D_max": -a * d_max / _LN10,
                           "at_D_max": math.exp(-a * d_max),
                           "delay_at_eps": l_eps / a if l_eps > 0 else math.nan}
    for tag, p in LEVELS:
        out[f"delay_at_{tag}"] = -math.log(p) / a
    return out


def _snc_link(arr: Any, svc: Any, d_max: float, eps: float) -> dict[str, Any]:
    pos = d_max > 0
    ld = float(snc.log_delay_bound(arr, svc, d_max)) if pos else 0.0
    ll = float(snc.log_loss_bound(arr, svc, d_max)) if pos else 0.0
    lr = log_round_loss(arr, svc, d_max)
    out: dict[str, Any] = {
        "log10_delay_at_D_max": ld / _LN10, "delay_at_D_max": math.exp(ld),
        "log10_loss_at_D_max": ll / _LN10, "loss_at_D_max": math.exp(ll),
        "log10_round_loss_at_D_max": lr / _LN10, "round_loss_at_D_max": math.exp(lr),
        "delay_at_eps": float(snc.delay_quantile(arr, svc, eps)) if 0 < eps < 1 else math.nan,
    }
    for tag, p in LEVELS:
        out[f"delay_at_{tag}"] = float(snc.delay_quantile(arr, svc, p))
    return out


def side_by_side(net: NetworkModel, alloc: Allocation, design: SncBound) -> dict[str, Any]:
    """The ``snc`` block of ``cosim bounds --json`` at ``alloc`` (see the module docstring).

    ``design``: the SNC bound of the scenario's arrivals (used whichever bound
    ``net`` designs with). ``bound``: the one the network stage designed with;
    ``links``: per link ``W`` [Hz], ``D_max`` [s], ``eps`` (the design's) and the
    ``effective_capacity`` and ``snc`` figures (per packet: the delay-violation
    and loss bounds at D_max and the delays [s] at eps, 1e-3, 1e-6; per round:
    ``round_loss_at_D_max``, the eps_i the SNC design uses); ``loop``: ``D_c_max``
    [s], eps_c of both and the SNC cycle-time bound at D_c,max.
    """
    links: dict[str, Any] = {}
    losses: dict[str, tuple[float, float]] = {}
    pairs: dict[str, tuple[Any, Any]] = {}
    for name, lm, w, d_max, eps, l_eps, cap in (
        ("uplink", net.uplink, alloc.W_u, alloc.D_u_max, alloc.eps_u, alloc.l_u, alloc.C_u),
        ("downlink", net.downlink, alloc.W_d, alloc.D_d_max, alloc.eps_d, alloc.l_d, alloc.C_d),
    ):
        if not math.isfinite(l_eps):
            l_eps = -math.log(eps) if eps > 0 else math.inf
        row: dict[str, Any] = {"W": w, "D_max": d_max, "eps": eps,
                               "log10_eps": -l_eps / _LN10}
        links[name] = row
        if not (w > 0 and cap > 0 and math.isfinite(d_max)):
            continue
        resolve_u = max(alloc.D_u_max, net.uplink.frame_time(alloc.W_u))
        arr, svc = pairs[name] = design.link(net, name, w, resolve_u)
        row["effective_capacity"] = _ec_link(lm.theta, cap, d_max, l_eps)
        row["snc"] = _snc_link(arr, svc, d_max, eps)
        losses[name] = (lm.theta * cap * d_max, -log_round_loss(arr, svc, d_max))
    loop: dict[str, Any] = {"D_c_max": alloc.D_c_max}
    if len(losses) == 2:
        for key, i, comb in (("effective_capacity", 0, log_loop_loss),
                             ("snc", 1, log_loop_loss_union)):  # union: no independence
            lg = float(comb(losses["uplink"][i], losses["downlink"][i]))
            loop[key] = {"eps_c": math.exp(lg), "log10_eps_c": lg / _LN10}
        (au, su), (ad, sd) = pairs["uplink"], pairs["downlink"]
        lc = float(snc.log_cycle_bound(au, su, ad, sd, alloc.D_c_max, deadline_u=alloc.D_u_max,
                                       deadline_d=alloc.D_d_max, compute=design.compute))
        loop["snc"].update({"cycle_at_D_c_max": math.exp(lc),
                            "log10_cycle_at_D_c_max": lc / _LN10})
    return {"bound": "effective-capacity" if net.bound is None else "snc", "links": links,
            "loop": loop}
