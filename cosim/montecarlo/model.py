"""What the analytical model predicts at one sweep point, and the grids it is checked on.

:func:`point_model` evaluates, once per point (in the parent process), the
allocation in force (from the point's :class:`~cosim.spec.LoopSpec`) and from it, per
link: the design exponent theta_i [1/bit], the capacity C_i = C(theta_i, W_i)
[bit/s], the arrival rate lambda_i [bit/s], the true decay rate theta*_i
[1/bit] (C_i(theta*) = lambda_i), D_i,max [s], eps_i, the frame time [s], the
deadline actually enforced [s], the delays d [s] at which the Theorem 1
violation bound is checked and the grid of d [s] on which each replication
counts its delays (CCDF). For the loop: eps_c, D_c,max [s]. For Theorem 2:
the block length tau [s] of the departure process and the thetas [1/bit] at
which the empirical effective bandwidth is compared with Chang's L_u(theta)
(theta_q = theta*_u). The SNC bounds (``links[i]["snc"]``, ``snc_cycle``) are
:func:`cosim.montecarlo.snc_checks.snc_predictions`'.

The model is stored with the point (JSON, NaN and inf as null) and handed to
the workers, so that all replications of a point count on the same grid. A
point of several loops has one such model per loop, ``{"loops": {name: model}}``
(:mod:`cosim.montecarlo.loops`); a point of one loop has the model itself.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.montecarlo.snc_checks import snc_predictions
from cosim.scenario import Scenario
from cosim.spec import LoopSpec, loop_specs
from cosim.theory import uplink_departure_rate

#: predicted violation levels at which Pr{D > d} is checked (besides D_max/2 and D_max)
CHECK_LEVELS = (1e-1, 1e-2, 1e-3)
#: the CCDF grid reaches this many times D_max
GRID_SPAN = 3.0
#: departure blocks: tau = BLOCK_PERIODS T_s, shortened so a replication has >= MIN_BLOCKS
BLOCK_PERIODS = 10
MIN_BLOCKS = 4
#: a P1 slack at or below this [J] counts as "the inequality held"
SLACK_TOL = 1e-9


def _num(x: Any) -> float | None:
    """A finite float, or None (the JSON form of NaN / inf)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _check_delays(a: float | None, d_max: float | None) -> list[float]:
    """The d [s] where Pr{D > d} is checked: exp(-a d) at CHECK_LEVELS, D_max/2, D_max."""
    out: list[float] = []
    if a is not None and a > 0:
        out += [-math.log(p) / a for p in CHECK_LEVELS]
    if d_max is not None and d_max > 0:
        out += [d_max / 2, d_max]
        out = [d for d in out if d <= d_max * (1 + 1e-12)]
    return sorted({float(d) for d in out if d > 0})


def _grid(d_ref: float, frame: float | None, checks: list[float]) -> list[float]:
    """CCDF grid [s]: 0, a linear grid to GRID_SPAN d_ref, a geometric grid from a
    quarter frame (resolving delays of a few frames) and the check points."""
    top = GRID_SPAN * d_ref
    pts = [np.linspace(0.0, top, 61)]
    lo = frame / 4 if frame and 0 < frame / 4 < top else top / 1e3
    pts.append(np.geomspace(lo, top, 60))
    pts.append(np.asarray(checks, dtype=float))
    g = np.unique(np.concatenate(pts))
    return [float(x) for x in g]


def point_model(sc: Scenario) -> dict[str, Any]:
    """Predictions and grids of one sweep point (see the module docstring): the
    one-loop model, or ``{"loops": {name: model}}`` for a point of several loops."""
    specs = loop_specs(sc)
    if len(specs) == 1:
        return loop_model(specs[0])
    return {"loops": {spec.name: loop_model(spec) for spec in specs}}


def loop_model(spec: LoopSpec) -> dict[str, Any]:
    """Predictions and grids of one loop, from its spec (allocation included)."""
    net, alloc, status = spec.net_model, spec.alloc, spec.alloc_status
    up, dn = net.uplink, net.downlink
    d0 = spec.cycle_deadline
    links: dict[str, Any] = {}
    for name, model, w, lam, cap, eps, d_max in (
        ("uplink", up, alloc.W_u, alloc.lambda_u, alloc.C_u, alloc.eps_u, alloc.D_u_max),
        ("downlink", dn, alloc.W_d, alloc.lambda_d, alloc.C_d, alloc.eps_d, alloc.D_d_max),
    ):
        w = _num(w)
        cap = _num(cap)
        lam = _num(lam)
        theta = float(model.theta)
        theta_star = None
        if w and lam and w > 0:
            try:
                theta_star = _num(model.decay_rate(lam, w))
            except (ValueError, ZeroDivisionError):
                theta_star = None
        frame = _num(model.frame_time(w)) if w else None
        deadline = getattr(spec, name).deadline
        d_max = _num(d_max)
        a = theta * cap if cap else None
        checks = _check_delays(a, d_max)
        d_ref = d_max if d_max and d_max > 0 else d0
        links[name] = {
            "W": w, "theta": theta, "C": cap, "lambda": lam, "theta_star": theta_star,
            "eps": _num(eps), "D_max": d_max, "deadline": _num(deadline), "frame": frame,
            "check_d": checks, "grid": _grid(d_ref, frame, checks),
        }
    period = spec.period
    duration = spec.duration
    k = max(1, min(BLOCK_PERIODS, int(duration / period / MIN_BLOCKS + 1e-9)))
    tau = k * period
    thetas: list[dict[str, Any]] = []
    ts_u = links["uplink"]["theta_star"]
    if net.departure_model == "paper":
        thetas.append({"label": "theta_d", "theta": float(dn.theta)})
    else:
        thetas.append({"label": "c*theta_d", "theta": float(net.scale * dn.theta)})
    if ts_u:
        thetas += [{"label": "theta*_u", "theta": ts_u}, {"label": "2*theta*_u", "theta": 2 * ts_u}]
    w_u = links["uplink"]["W"]
    for th in thetas:
        if w_u:
            th["L_u"] = _num(uplink_departure_rate(
                net.lambda_u, ts_u if ts_u else math.nan, th["theta"],
                lambda x, w=w_u: up.capacity(x, w)))
        else:
            th["L_u"] = None
    snc_links, snc_cycle = snc_predictions(spec, links, [_num(alloc.D_c_max), d0])
    for name, sn in snc_links.items():
        links[name]["snc"] = sn
    return {
        "allocation": status,
        "feasible": bool(alloc.feasible),
        "ks": net.ks,
        "duration": duration,
        "dt": spec.dt,
        "period": period,
        "x0": list(spec.x0),
        "eps_c": _num(alloc.eps_c),
        "log10_eps_c": _num(alloc.log10_eps_c),
        "D_c_max": _num(alloc.D_c_max),
        "D_0": d0,
        "lambda_u": net.lambda_u,
        "scale": net.scale,
        "links": links,
        "departure": {"tau": tau, "thetas": thetas},
        "snc_cycle": snc_cycle,
    }
