"""Pool the replications of one sweep point and judge every bound.

Verdicts (each: bound, link, at, predicted, measured, ci_low, ci_high,
ratio, sense, verdict; 95 % intervals, see :mod:`cosim.montecarlo.stats`):

* ``eps_u`` / ``eps_d``: per-packet drop rate of the link (dropped /
  (delivered + dropped), pooled) against the predicted eps_i.
* ``eps_c``: share of rounds in which any packet (a sample or the command)
  was dropped, against eps_c (Theorem 1). ``round_loss``: share of rounds
  whose command never arrived, beside it against the same eps_c.
* ``cycle_time`` (at = D_c,max in s): share of rounds whose command did not
  arrive within D_c,max (lost rounds count as late), against eps_c: Theorem 1
  says Pr{cycle > D_c,max} <= eps_c. ``cycle_time_p99`` (at = 0.99): the 99 %
  quantile of the delivered cycle times [s] with its order-statistic
  interval, against D_c,max, for information beside it.
* ``delay_violation`` (link, at = d in s): Pr{D > d} against exp(-theta C d)
  at the design exponent (``theta = "design"``) and against exp(-theta*
  lambda d) at the true decay rate (``theta = "true"``; ``theta_value`` is the
  exponent in 1/bit). A dropped packet counts as later than every d <= D_max
  (it would have exceeded its deadline D_max), so the estimate is
  (delivered with delay > d + dropped) / (delivered + dropped). Checked at
  the d where the design bound is 0.1, 0.01 and 0.001, at D_max/2 and at D_max.
* ``snc_delay``, ``snc_loss`` (per link) and ``snc_cycle``: the SNC bounds
  (:mod:`cosim.montecarlo.snc_checks`).
* ``departure_eb`` (at = theta in 1/bit): the empirical effective bandwidth
  of the uplink departures, L_hat(theta) = ln(mean exp(theta A)) / (theta
  tau) [bit/s] over the pooled blocks A (bits departed per block of length
  tau), with a percentile bootstrap interval over blocks, against Chang's
  L_u(theta) with theta_q = theta*_u (Theorem 2), at c theta_d (the theta the
  downlink design uses), theta*_u and 2 theta*_u.
* ``stability`` (sense "lower"): share of cycles in which the Lyapunov
  function V = X' P_L X of the true state decreased over the cycle its
  command governs (from the first plant step that applied one of the
  round's commands, T_s / T_d steps on), against the share of P1 solves
  whose Theorem 3 slack was 0 (the inequality held): where the inequality
  holds, Theorem 3 promises decrease, so the converging share should be at
  least the held share. ``held_converged_share`` gives the conditional share.
* ``stability_drift`` (at = None): what Theorem 3 states, in expectation:
  the mean drift V' - V (units of V, i.e. of the cost J) over the cycles
  whose inequality held, with a bootstrap interval over cycles, against 0.
  It is dominated by the approach, where V falls fast; the share above shows
  the noise floor near X = 0, where single cycles often raise V.

A point of several loops is judged loop by loop (:func:`analyse_loops`): every
verdict above, per loop, from that loop's records and model, with a ``loop``
field naming the loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import logsumexp

from cosim.montecarlo.codec import unpack_arrays
from cosim.montecarlo.loops import is_multi, loop_rows
from cosim.montecarlo.snc_checks import snc_verdicts
from cosim.montecarlo.stats import (
    bootstrap_ci,
    make_verdict,
    proportion,
    quantile_ci,
)
from cosim.names import LINKS

EPS_BOUND = {"uplink": "eps_u", "downlink": "eps_d"}


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def _sum(recs: list[dict[str, Any]], *path: str) -> int:
    tot = 0
    for r in recs:
        v: Any = r
        for p in path:
            v = v[p]
        tot += v
    return tot


def empirical_eb(blocks: np.ndarray, theta: float, tau: float) -> tuple[float, float, float]:
    """L_hat(theta) [bit/s] of departures with block bits ``blocks`` [bit] per tau [s],
    with a 95 % bootstrap interval over blocks: ``(estimate, low, high)``."""
    blocks = np.asarray(blocks, dtype=float)
    if blocks.size == 0 or not theta > 0:
        return math.nan, math.nan, math.nan

    def stat(a: np.ndarray) -> np.ndarray:
        return (logsumexp(theta * a, axis=1) - math.log(a.shape[1])) / (theta * tau)

    return bootstrap_ci(blocks, stat)


def analyse_point(model: dict[str, Any], rows: list[tuple[dict[str, Any], bytes | None]],
                  curves: bool = False) -> dict[str, Any]:
    """Pooled measurements and verdicts of one point from its ok replications.

    ``rows``: (record, arrays blob) pairs (:meth:`cosim.montecarlo.store.Store.records`).
    With ``curves``, adds ``curves`` (CCDFs, cycle times, position bands) for the report.
    A point of several loops: see :func:`analyse_loops`.
    """
    if is_multi(model):
        return analyse_loops(model, rows, curves)
    recs = [r for r, _ in rows]
    arrs = [unpack_arrays(a) for _, a in rows] if rows and rows[0][1] is not None else []
    return _analyse(model, recs, arrs, curves)


def analyse_loops(model: dict[str, Any], rows: list[tuple[dict[str, Any], bytes | None]],
                  curves: bool = False) -> dict[str, Any]:
    """:func:`analyse_point` of a point of several loops (:mod:`cosim.montecarlo.loops`).

    Every loop is judged exactly as a one-loop point, from its own records and
    model. Returns ``replications``, ``n_loops``, ``predicted`` and ``measured``
    ({loop name: the one-loop dict}), ``verdicts`` (every loop's, loop by loop,
    each with a ``loop`` field, the loop's name) and ``tally`` (over all of them).
    With ``curves``, ``loops`` = {name: the loop's whole one-loop analysis, curves
    and ``loop``-tagged verdicts included}, for the report.
    """
    per: dict[str, dict[str, Any]] = {}
    for name, (recs, arrs) in loop_rows(model, rows).items():
        a = _analyse(model["loops"][name], recs, arrs, curves)
        a["verdicts"] = [{"loop": name, **v} for v in a["verdicts"]]
        per[name] = a
    verdicts = [v for a in per.values() for v in a["verdicts"]]
    out: dict[str, Any] = {
        "replications": len(rows),
        "n_loops": len(per),
        "predicted": {name: a["predicted"] for name, a in per.items()},
        "measured": {name: a["measured"] for name, a in per.items()},
        "verdicts": verdicts,
        "tally": _tally(verdicts),
    }
    if curves:
        out["loops"] = per
    return out


def _tally(verdicts: list[dict[str, Any]]) -> dict[str, int]:
    return {v: sum(1 for x in verdicts if x["verdict"] == v)
            for v in ("holds", "violated", "inconclusive")}


def _analyse(model: dict[str, Any], recs: list[dict[str, Any]],
             arrs: list[dict[str, np.ndarray]], curves: bool) -> dict[str, Any]:
    """One loop's pooled measurements and verdicts from its records and unpacked arrays."""
    verdicts: list[dict[str, Any]] = []
    predicted = _predicted(model)
    measured: dict[str, Any] = {"links": {}}
    curve_out: dict[str, Any] = {"links": {}}

    # -- per link: drops, delay CCDF, quantiles ---------------------------------------------------
    link_verdicts: list[dict[str, Any]] = []
    for name in LINKS:
        lm = model["links"][name]
        delivered = _sum(recs, "links", name, "delivered")
        dropped = _sum(recs, "links", name, "dropped")
        n = delivered + dropped
        rate, lo, hi = proportion(dropped, n)
        verdicts.append(make_verdict(EPS_BOUND[name], _nan(lm["eps"]), rate, lo, hi, link=name,
                                     dropped=dropped, packets=n))
        grid = np.asarray(lm["grid"], dtype=float)
        gt = np.zeros(grid.size, dtype=np.int64)
        for r in recs:
            gt += np.asarray(r["links"][name]["delivered_gt"], dtype=np.int64)
        late = gt + dropped
        with np.errstate(invalid="ignore", divide="ignore"):
            p_hat = late / n if n else np.full(grid.size, math.nan)
        delays = np.concatenate([a[f"delay_{name}"] for a in arrs]) if arrs else np.array([])
        q = {f"delay_p{tag}": quantile_ci(delays, lev) for tag, lev in
             (("50", 0.5), ("99", 0.99), ("999", 0.999))}
        measured["links"][name] = {
            "delivered": delivered, "dropped": dropped, "drop_rate": rate,
            "drop_rate_ci": [lo, hi],
            **{k: v[0] for k, v in q.items()},
            **{k + "_ci": [v[1], v[2]] for k, v in q.items()},
        }
        theta, cap, lam, ts = lm["theta"], lm["C"], lm["lambda"], lm["theta_star"]
        for d in lm["check_d"]:
            k = int(np.argmin(np.abs(grid - d)))
            est, lo_d, hi_d = proportion(int(late[k]), n)
            if cap:
                link_verdicts.append(make_verdict(
                    "delay_violation", math.exp(-theta * cap * d), est, lo_d, hi_d, link=name,
                    at=d, theta="design", theta_value=theta))
            if ts and lam:
                link_verdicts.append(make_verdict(
                    "delay_violation", math.exp(-ts * lam * d), est, lo_d, hi_d, link=name,
                    at=d, theta="true", theta_value=ts))
        if curves:
            from cosim.montecarlo.stats import clopper_pearson

            c_lo, c_hi = clopper_pearson(late, np.full(grid.size, n))
            curve_out["links"][name] = {
                "grid": grid, "p": p_hat, "lo": c_lo, "hi": c_hi, "n": n,
                "delays": np.sort(delays),
            }

    # -- loop: loss, any drop, cycle time -------------------------------------------------------
    rounds = _sum(recs, "loop", "rounds")
    lost = _sum(recs, "loop", "lost")
    any_drop = _sum(recs, "loop", "any_drop")
    late_rounds = _sum(recs, "loop", "late")
    eps_c = _nan(model["eps_c"])
    r_any, lo, hi = proportion(any_drop, rounds)
    verdicts.append(make_verdict("eps_c", eps_c, r_any, lo, hi, rounds=rounds,
                                 rounds_with_drop=any_drop))
    r_lost, lo_l, hi_l = proportion(lost, rounds)
    verdicts.append(make_verdict("round_loss", eps_c, r_lost, lo_l, hi_l, rounds=rounds,
                                 rounds_lost=lost))
    r_late, lo_c, hi_c = proportion(lost + late_rounds, rounds)
    dc = _nan(model["D_c_max"])
    verdicts.append(make_verdict("cycle_time", eps_c, r_late, lo_c, hi_c,
                                 at=None if math.isnan(dc) else dc, rounds=rounds,
                                 rounds_late=lost + late_rounds))
    ct = np.concatenate([a["cycle_time"] for a in arrs]) if arrs else np.array([])
    ct_ok = ct[np.isfinite(ct)]
    p50 = quantile_ci(ct_ok, 0.5)
    p99 = quantile_ci(ct_ok, 0.99)
    verdicts.append(make_verdict("cycle_time_p99", dc, p99[0], p99[1], p99[2], at=0.99))
    measured["loop"] = {
        "rounds": rounds, "rounds_lost": lost, "rounds_with_drop": any_drop,
        "round_loss": r_lost, "round_loss_ci": [lo_l, hi_l],
        "any_drop_rate": r_any, "any_drop_rate_ci": [lo, hi],
        "late_rate": r_late, "late_rate_ci": [lo_c, hi_c],
        "cycle_time_p50": p50[0], "cycle_time_p50_ci": [p50[1], p50[2]],
        "cycle_time_p99": p99[0], "cycle_time_p99_ci": [p99[1], p99[2]],
    }
    verdicts.extend(link_verdicts)
    verdicts.extend(snc_verdicts(model, recs, arrs))

    # -- Theorem 2: departures -----------------------------------------------------------------
    dep = model["departure"]
    tau = float(dep["tau"])
    blocks = np.concatenate([np.asarray(r["departures"]["block_bits"], dtype=float)
                             for r in recs]) if recs else np.array([])
    eb = []
    for th in dep["thetas"]:
        est, lo_e, hi_e = empirical_eb(blocks, th["theta"], tau)
        verdicts.append(make_verdict("departure_eb", _nan(th["L_u"]), est, lo_e, hi_e,
                                     link="uplink", at=th["theta"], theta=th["label"], tau=tau))
        eb.append({"theta": th["theta"], "label": th["label"], "L_hat": est,
                   "L_hat_ci": [lo_e, hi_e], "L_u": th["L_u"]})
    measured["departure"] = {"tau": tau, "blocks": int(blocks.size),
                             "mean_rate": float(blocks.mean() / tau) if blocks.size else None,
                             "effective_bandwidth": eb}

    # -- Theorem 3 and the control outcome -----------------------------------------------------
    st = {k: _sum(recs, "stability", k) for k in
          ("solves", "held", "cycles", "converged", "held_cycles", "held_converged")}
    held, h_lo, h_hi = proportion(st["held"], st["solves"])
    conv, c_lo2, c_hi2 = proportion(st["converged"], st["cycles"])
    cond, _, _ = proportion(st["held_converged"], st["held_cycles"])
    if st["solves"]:
        verdicts.append(make_verdict("stability", held, conv, c_lo2, c_hi2, sense="lower",
                                     held_ci=[h_lo, h_hi], held_converged_share=cond, **st))
    if arrs and all("lyapunov_drift" in a for a in arrs):
        dr = np.concatenate([a["lyapunov_drift"] for a in arrs])
        hf = np.concatenate([a["held"] for a in arrs]) > 0.5
        dh = dr[hf]
        if dh.size:
            d_est, d_lo, d_hi = bootstrap_ci(dh, lambda a: a.mean(axis=1))
            verdicts.append(make_verdict("stability_drift", 0.0, d_est, d_lo, d_hi,
                                         cycles=int(dh.size)))
    costs = np.array([r["control"]["J"] for r in recs], dtype=float)
    j_est, j_lo, j_hi = bootstrap_ci(costs, lambda a: a.mean(axis=1)) if costs.size else \
        (math.nan,) * 3
    settle = [r["control"]["settling_time"] for r in recs]
    settled = np.array([s for s in settle if s is not None], dtype=float)
    final = np.array([r["control"]["final_error"] for r in recs], dtype=float)
    measured["control"] = {
        "J_mean": j_est, "J_mean_ci": [j_lo, j_hi],
        "settled_share": (settled.size / len(settle)) if settle else None,
        "settling_time_median": float(np.median(settled)) if settled.size else None,
        "final_error_median": float(np.median(final)) if final.size else None,
        "final_error_max": float(final.max()) if final.size else None,
    }
    measured["stability"] = {"held_share": held, "held_share_ci": [h_lo, h_hi],
                             "converged_share": conv, "converged_share_ci": [c_lo2, c_hi2],
                             "held_converged_share": cond, **st}
    out = {
        "replications": len(recs),
        "predicted": predicted,
        "measured": measured,
        "verdicts": verdicts,
        "tally": _tally(verdicts),
    }
    if curves:
        curve_out["cycle_times"] = np.sort(ct_ok)
        curve_out["rounds"] = rounds
        curve_out["rounds_late"] = lost + late_rounds
        curve_out["position"] = _bands(arrs, float(model["dt"]))
        out["curves"] = curve_out
    return out


def _bands(arrs: list[dict[str, np.ndarray]], dt: float) -> dict[str, np.ndarray] | None:
    """Median and 10-90 % band of the position [m] over replications, per plant step."""
    traj = [a["position"] for a in arrs if "position" in a]
    if not traj:
        return None
    m = min(t.size for t in traj)
    return bands(np.vstack([t[:m] for t in traj]), dt)


def bands(x: np.ndarray, dt: float) -> dict[str, Any]:
    """Median and 10-90 % band over replications of positions ``x`` [m], (replications,
    plant steps) with step ``dt`` [s]: ``t`` [s], ``q10``, ``q50``, ``q90``, ``n`` and the
    same quantiles of |x| under ``abs``."""
    q10, q50, q90 = np.quantile(x, [0.1, 0.5, 0.9], axis=0)
    a10, a50, a90 = np.quantile(np.abs(x), [0.1, 0.5, 0.9], axis=0)
    return {"t": np.arange(x.shape[1]) * dt, "q10": q10, "q50": q50, "q90": q90,
            "n": x.shape[0], "abs": {"q10": a10, "q50": a50, "q90": a90}}


def _predicted(model: dict[str, Any]) -> dict[str, Any]:
    up, dn = model["links"]["uplink"], model["links"]["downlink"]
    return {
        "allocation": model["allocation"], "feasible": model["feasible"],
        "W_u": up["W"], "W_d": dn["W"], "eps_u": up["eps"], "eps_d": dn["eps"],
        "eps_c": model["eps_c"], "log10_eps_c": model["log10_eps_c"],
        "D_u_max": up["D_max"], "D_d_max": dn["D_max"], "D_c_max": model["D_c_max"],
        "theta_u": up["theta"], "theta_d": dn["theta"],
        "theta_star_u": up["theta_star"], "theta_star_d": dn["theta_star"],
        "C_u": up["C"], "C_d": dn["C"], "lambda_u": up["lambda"], "lambda_d": dn["lambda"],
    }
