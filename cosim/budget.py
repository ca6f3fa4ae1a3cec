"""The analytical model evaluated at a scenario (what ``cosim bounds`` reports).

Bridges :mod:`cosim.scenario` and :mod:`cosim.theory`: builds the
:class:`~cosim.theory.NetworkModel` of a scenario and the allocation in
force before the first P1 solve (closed loop) or throughout (open loop).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from cosim.bounds_pair import side_by_side
from cosim.scenario import Scenario
from cosim.theory import (
    Allocation,
    LinkModel,
    NetworkModel,
    fallback_allocation,
    fdma_stage,
    knee,
    max_loops,
    network_stage,
)
from cosim.theory.allocation import loop_log_loss
from cosim.theory.snc_design import SncBound


def link_model(sc: Scenario, link: str) -> LinkModel:
    """The :class:`LinkModel` of ``link`` ("uplink" or "downlink")."""
    net, ln = sc["network"], sc["network"][link]
    return LinkModel(snr=float(ln["snr"]), blocklength=float(net["blocklength"]),
                     error_prob=float(ln["decoding_error"]), theta=float(ln["theta"]),
                     fading=net["fading"], nakagami_m=float(net["nakagami_m"]),
                     rate_model=net["rate_model"])


def snc_bound(sc: Scenario) -> SncBound:
    """The SNC bound of the scenario's arrivals (``sensing.phase``, ``sensing.arrivals``) and
    the longest time [s] from a round's readiness to its command's put, 2 c in closed loop
    (the wait for the solver and the solve, as :mod:`cosim.snc_model` has it; a "measured"
    c counts as 0, which ``network.bound = "snc"`` refuses)."""
    c = sc["control"]["compute_delay"]
    closed = sc["run"]["mode"] == "closed-loop"
    return SncBound(phase=sc["sensing"]["phase"], arrivals=sc["sensing"]["arrivals"],
                    compute=2.0 * float(c) if closed and c != "measured" else 0.0)


def design_bound(sc: Scenario) -> SncBound | None:
    """The bound of ``network.bound``: None for the paper's exp(-theta C d)
    ("effective-capacity"), :func:`snc_bound` for "snc"."""
    return snc_bound(sc) if sc["network"]["bound"] == "snc" else None


def network_model(sc: Scenario, ks: int | None = None) -> NetworkModel:
    """The network stage's model of the scenario (optionally at another k_s)."""
    s, c, n = sc["sensing"], sc["control"], sc["network"]
    return NetworkModel(
        uplink=link_model(sc, "uplink"),
        downlink=link_model(sc, "downlink"),
        ks=int(s["ks"] if ks is None else ks),
        beta=float(s["packet_bits"]),
        gamma=float(c["command_bits"]),
        horizon=int(c["horizon"]),
        period=float(s["period"]),
        bandwidth_total=float(n["bandwidth_total"]),
        cycle_deadline=float(n["cycle_deadline"]),
        eps_max=float(n["eps_max"]),
        departure_model=n["departure_model"],
        frame_aware=bool(n["frame_aware"]),
        bound=design_bound(sc),
    )


def design_allocation(sc: Scenario, net: NetworkModel | None = None, *,
                      best: Allocation | None = None) -> tuple[Allocation, str]:
    """The allocation before the first solve and its status.

    Closed loop: the network-stage optimum ("optimal"), or the fallback of
    docs/model.md section 2 ("infeasible_fallback"). Open loop: the fixed
    allocation of ``[network.uplink]`` / ``[network.downlink]`` ("fixed"),
    each missing part taken from the network stage.
    """
    net = net or network_model(sc)
    best = best or network_stage(net)
    if sc["run"]["mode"] == "open-loop":
        return _fixed_allocation(sc, net, best), "fixed"
    if best.feasible:
        return best, "optimal"
    return fallback_allocation(net), "infeasible_fallback"


def _fixed_allocation(sc: Scenario, net: NetworkModel, best: Allocation) -> Allocation:
    ups, dns = sc["network"]["uplink"], sc["network"]["downlink"]
    w_u = ups["bandwidth"] if ups["bandwidth"] is not None else best.W_u
    w_d = dns["bandwidth"] if dns["bandwidth"] is not None else best.W_d
    lam_d = net.lambda_d(w_u)
    out: dict[str, Any] = {}
    for name, spec, model, w, d_best in (
        ("u", ups, net.uplink, w_u, best.D_u_max),
        ("d", dns, net.downlink, w_d, best.D_d_max),
    ):
        cap = model.design_capacity(w)
        a = model.theta * cap
        if net.bound is not None:  # the downlink's arrivals follow the uplink's deadline
            resolve_u = max(out["u"][2], net.uplink.frame_time(w_u)) if name == "d" else 0.0
            out[name] = (cap, *_fixed_by_bound(sc, net, name, spec, w, d_best, resolve_u))
            continue
        if spec["eps"] is not None:
            l = -math.log(spec["eps"])
            d = l / a
        elif spec["deadline"] is not None:
            d = spec["deadline"]
            l = a * d
        else:  # the network stage's deadline (chosen at its own bandwidth)
            d = d_best if math.isfinite(d_best) else sc["network"]["cycle_deadline"] / 2
            l = a * d
        out[name] = (cap, l, d)
    (c_u, l_u, d_u), (c_d, l_d, d_d) = out["u"], out["d"]
    lg = loop_log_loss(net, l_u, l_d)
    ok = c_u >= net.lambda_u and c_d >= lam_d
    return Allocation(ok, "" if ok else "capacity", w_u, w_d, math.exp(-l_u), math.exp(-l_d),
                      math.exp(lg), lg / math.log(10), d_u, d_d, d_u + d_d, c_u, c_d,
                      net.lambda_u, lam_d, l_u, l_d)


def _fixed_by_bound(sc: Scenario, net: NetworkModel, short: str, spec: dict[str, Any],
                    w: float, d_best: float, resolve_u: float) -> tuple[float, float]:
    """(l_i, D_i [s]) of a fixed open-loop link under ``net.bound`` (the SNC loss bound;
    ``resolve_u`` [s]: the uplink's max(D_u, T_f,u), which the downlink's arrivals follow)."""
    link = "uplink" if short == "u" else "downlink"
    if spec["eps"] is not None:
        return -math.log(spec["eps"]), net.bound.deadline_for(net, link, w, spec["eps"],
                                                              resolve_u)
    if spec["deadline"] is not None:
        d = spec["deadline"]
    else:
        d = d_best if math.isfinite(d_best) else sc["network"]["cycle_deadline"] / 2
    return -net.bound.log_eps(net, link, w, d, resolve_u), d


def bounds_report(sc: Scenario) -> dict[str, Any]:
    """Everything ``cosim bounds --json`` prints (SI units, see docs/model.md section 4)."""
    net = network_model(sc)
    best = network_stage(net)
    alloc, status = design_allocation(sc, net, best=best)
    up, dn = net.uplink, net.downlink
    c_u = up.design_capacity(alloc.W_u) / alloc.W_u
    c_d = dn.design_capacity(alloc.W_d) / alloc.W_d if alloc.W_d > 0 else math.nan
    lam_d = net.lambda_d(alloc.W_u)
    t_fu, t_fd = up.frame_time(alloc.W_u), dn.frame_time(alloc.W_d)
    batch = net.ks * net.beta / alloc.C_u + t_fu if alloc.C_u > 0 else math.inf
    rep: dict[str, Any] = {
        "mode": sc["run"]["mode"],
        "rate_model": sc["network"]["rate_model"],
        "ks": net.ks,
        "lambda_u": net.lambda_u,
        "lambda_d": lam_d,
        "c_u": c_u,
        "c_d": c_d,
        "theta_u": up.theta,
        "theta_d": dn.theta,
        "theta_star_u": up.decay_rate(net.lambda_u, alloc.W_u),
        "W_u_min": up.min_bandwidth(net.lambda_u),
        "W_d_min": dn.min_bandwidth(lam_d),
        "ks_knee": knee(net),
        "feasible": bool(best.feasible),
        "allocation": status,
        "reason": best.reason,
        "W_u": alloc.W_u,
        "W_d": alloc.W_d,
        "eps_u": alloc.eps_u,
        "eps_d": alloc.eps_d,
        "eps_c": alloc.eps_c,
        "log10_eps_c": alloc.log10_eps_c,
        "D_u_max": alloc.D_u_max,
        "D_d_max": alloc.D_d_max,
        "D_c_max": alloc.D_c_max,
        "D_0": net.cycle_deadline,
        "W_0": net.bandwidth_total,
        "C_u": alloc.C_u,
        "C_d": alloc.C_d,
        "frame_u": t_fu,
        "frame_d": t_fd,
        "batch_clearance_u": batch,
        "uplink_deadline_below_batch": bool(alloc.D_u_max < batch),
        "downlink_deadline_below_frame": bool(alloc.D_d_max < t_fd),
        "max_loops": max_loops(net),
        "allocation_violates": violated_limits(net, alloc),
        "bound": sc["network"]["bound"],
        "snc": side_by_side(net, alloc, snc_bound(sc)),
    }
    return rep


_LIMITS = ("W_0", "D_0", "eps_max", "capacity")


def violated_limits(net: NetworkModel, alloc: Allocation) -> list[str]:
    """The limits of the network stage that ``alloc`` breaks, in this order: ``"W_0"``
    (W_u + W_d above the band), ``"D_0"`` (D_c,max above the cycle deadline),
    ``"eps_max"`` (eps_c above it) and ``"capacity"`` (C_i below lambda_i). Empty for
    the network-stage optimum; a fixed open-loop allocation may break any of them."""
    out = []
    if alloc.W_u + alloc.W_d > net.bandwidth_total * (1.0 + 1e-9):
        out.append("W_0")
    if alloc.D_c_max > net.cycle_deadline * (1.0 + 1e-9):
        out.append("D_0")
    if alloc.eps_c > net.eps_max:
        out.append("eps_max")
    if (alloc.C_u < alloc.lambda_u * (1.0 - 1e-9)  # the stage's optimum sits on C_i = lambda_i
            or alloc.C_d < alloc.lambda_d * (1.0 - 1e-9)):
        out.append("capacity")
    return out


def fdma_allocations(scenarios: list[Scenario]) -> tuple[list[NetworkModel],
                                                          list[tuple[Allocation, str]], Any]:
    """The loops' models, (allocation, status) per loop and the joint FDMA result.

    Closed loop: the joint network stage (status "optimal", or the per-loop
    fallback "infeasible_fallback"). Open loop: each loop's fixed allocation,
    its missing parts from the joint stage.
    """
    models = [network_model(s) for s in scenarios]
    res = fdma_stage(models, float(scenarios[0]["network"]["bandwidth_total"]))
    out = []
    for s, m, a, status in zip(scenarios, models, res.allocations, res.statuses, strict=True):
        out.append(design_allocation(s, m, best=a) if s["run"]["mode"] == "open-loop"
                   else (a, status))
    return models, out, res


def shared_model(models: list[NetworkModel]) -> NetworkModel:
    """The single-loop :class:`NetworkModel` equivalent to ``models`` on one shared pair of links.

    Its traffic is the loops' merged stream (docs/model.md section 2.10, "Several
    loops on shared links"): lambda_u = sum_i beta_i k_s,i / T_s,i [bit/s] and
    N gamma / T_s = sum_i N_i gamma_i / T_s,i [bit/s], written as one sensor
    (k_s = 1, N = 1) sending beta = T_s sum_i lambda_u,i bits per period T_s of
    the first loop. Links, W_0, D_0, eps_max, the departure model and the frame
    option are the first loop's (they are network keys, the same for every loop).
    The approximation: the merged stream is treated as one constant-rate source,
    so the bound is the single-queue bound with the summed arrival rates.
    """
    first = models[0]
    if len(models) == 1:
        return first
    period = first.period
    lam_u = sum(m.lambda_u for m in models)
    cmd = sum(m.horizon * m.gamma / m.period for m in models)  # downlink bits per second
    return replace(first, ks=1, beta=period * lam_u, horizon=1, gamma=period * cmd)


def shared_allocations(scenarios: list[Scenario]) -> tuple[list[NetworkModel],
                                                            list[tuple[Allocation, str]],
                                                            NetworkModel, Allocation]:
    """The loops' models, (allocation, status) per loop, the merged model and its stage.

    ``network.sharing = "shared"``: one uplink and one downlink carry every loop,
    so W_0 is split once between the two links against the aggregate arrivals
    (:func:`shared_model`), and every loop gets that one allocation (closed loop:
    the network stage or its fallback; open loop: the fixed allocation, its
    missing parts from that stage).
    """
    models = [network_model(s) for s in scenarios]
    agg = shared_model(models)
    best = network_stage(agg)
    alloc = design_allocation(scenarios[0], agg, best=best)
    return models, [alloc] * len(scenarios), agg, best


def multi_loop_allocations(scenarios: list[Scenario]) -> list[tuple[Allocation, str]]:
    """(allocation, status) of each of several loops under the scenario's
    ``network.sharing`` (:func:`fdma_allocations` or :func:`shared_allocations`)."""
    if scenarios[0]["network"]["sharing"] == "shared":
        return shared_allocations(scenarios)[1]
    return fdma_allocations(scenarios)[1]


#: per-loop keys of ``cosim bounds --json`` for a scenario of several loops
LOOP_KEYS = ("W_u", "W_d", "eps_u", "eps_d", "eps_c", "D_u_max", "D_d_max", "lambda_u",
             "lambda_d")


def loops_report(sc: Scenario) -> dict[str, Any]:
    """``cosim bounds --json`` of a scenario with ``[[loops]]``: the joint FDMA network stage.

    ``loops``: per loop (copies expanded) its name, allocation status and
    :data:`LOOP_KEYS`, plus k_s, C_u, C_d [bit/s] and log10 eps_c (FDMA: and the
    limits its allocation breaks, :func:`violated_limits` but W_0); ``max_loops``:
    how many copies of the first loop fit W_0 alone (docs/model.md section 2);
    ``allocation_violates``: the limits the allocations in force break together
    (W_0: the loops' bandwidths summed; shared links: the one allocation against the
    merged traffic).
    """
    loops = sc.loop_scenarios()
    w0 = float(sc["network"]["bandwidth_total"])
    if sc["network"]["sharing"] == "shared":
        return _shared_report(sc, loops, w0)
    models, allocs, res = fdma_allocations([lsc for _, lsc in loops])
    rows = []
    for (name, _), m, (a, status) in zip(loops, models, allocs, strict=True):
        row = _loop_row(name, status, m, a)
        row["allocation_violates"] = [v for v in violated_limits(m, a) if v != "W_0"]
        rows.append(row)
    used = sum(r["W_u"] + r["W_d"] for r in rows)
    return {
        **_report_head(sc, w0, len(rows)),
        "feasible": bool(res.feasible),
        "reason": res.reason,
        "log10_eps_c_worst": max(r["log10_eps_c"] for r in rows),
        "bandwidth_used": used,
        "max_loops": max_loops(models[0], w0),
        "allocation_violates": (["W_0"] if used > w0 * (1.0 + 1e-9) else [])
        + sorted({v for r in rows for v in r["allocation_violates"]}, key=_LIMITS.index),
        "loops": rows,
    }


def _report_head(sc: Scenario, w0: float, n: int) -> dict[str, Any]:
    """The keys every ``cosim bounds --json`` of several loops starts with."""
    return {"mode": sc["run"]["mode"], "rate_model": sc["network"]["rate_model"], "W_0": w0,
            "D_0": float(sc["network"]["cycle_deadline"]), "sharing": sc["network"]["sharing"],
            "n_loops": n, "bound": sc["network"]["bound"]}


def _loop_row(name: str, status: str, m: NetworkModel, a: Allocation) -> dict[str, Any]:
    """One loop's row of ``loops``: its allocation status, k_s, LOOP_KEYS, C_u, C_d."""
    return {"name": name, "allocation": status, "ks": m.ks, **a.as_dict(LOOP_KEYS),
            "log10_eps_c": a.log10_eps_c, "C_u": a.C_u, "C_d": a.C_d}


def _shared_report(sc: Scenario, loops: list[tuple[str, Scenario]], w0: float) -> dict[str, Any]:
    """:func:`loops_report` under ``network.sharing = "shared"``: one allocation for all.

    Each row has the shared allocation with the loop's own lambda_u [bit/s] and
    its share of the merged downlink rate, lambda_d N_i gamma_i / T_s,i over
    sum_j N_j gamma_j / T_s,j [bit/s]; ``lambda_u``, ``lambda_d`` beside
    ``loops`` are the merged rates the links were sized for.
    """
    models, allocs, agg, best = shared_allocations([lsc for _, lsc in loops])
    a, status = allocs[0]
    lam_d = agg.lambda_d(a.W_u)
    cmd = [m.horizon * m.gamma / m.period for m in models]
    rows = []
    for (name, _), m, c in zip(loops, models, cmd, strict=True):
        row = _loop_row(name, status, m, a)
        row["lambda_u"], row["lambda_d"] = m.lambda_u, lam_d * c / sum(cmd)
        rows.append(row)
    return {
        **_report_head(sc, w0, len(rows)),
        "allocation_violates": violated_limits(agg, a),
        "scheduler": sc["network"]["scheduler"],
        "feasible": bool(best.feasible),
        "reason": best.reason,
        "lambda_u": agg.lambda_u,
        "lambda_d": lam_d,
        "log10_eps_c_worst": a.log10_eps_c,
        "bandwidth_used": a.W_u + a.W_d,
        "max_loops": max_loops(models[0], w0),
        "loops": rows,
    }
