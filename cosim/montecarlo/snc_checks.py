"""The SNC bounds of a sweep point (predicted in the model) and their verdicts.

Units: s, probabilities. docs/model.md section "SNC bounds".

:func:`snc_predictions` (called by :func:`cosim.montecarlo.model.loop_model`)
stores, per link, theta* [1/bit, or 1/s for a verification server], the loss
bound at the enforced deadline, the delays [s] where the bound is 1e-3 and
1e-6, and the bound at each check delay (those of ``delay_violation`` and the
two SNC points); for the loop, the cycle-time bound at D_c,max, D_0 and at its
own 1e-3 and 1e-6 points. A link whose SNC model does not exist (ideal,
deterministic or shared links, the joint P1 changing the allocation during
the run, a measured compute delay) gets ``{"available": false, "why": ...}``;
so does the cycle under a compute delay > 0 (stale rounds are lost).

:func:`snc_verdicts` judges them against the replications:

* ``snc_delay`` (link, at = d in s, ``point`` = "check" | "1e-3" | "1e-6"):
  Pr{D > d} with dropped packets counted late, as ``delay_violation``, but
  counted from the delivered delays themselves (exact at any d).
* ``snc_loss`` (link, at = the deadline in s): the drop rate.

* ``snc_cycle`` (at = d in s): the share of rounds whose command was not
  delivered within d (lost rounds count as late).

The estimate is the pooled share; its interval (:func:`honest_share`) is the
widest of three, because near saturation one busy period spans many rounds and
no single packet or round is an independent sample: the per-round interval of
:func:`clustered` (a round's k_s uplink packets are one sample:
``round_packets``), the t interval of batch means over :data:`BATCHES` long
blocks of rounds per replication (pooled over the replications), and, with two
replications or more, the t interval of the replications' own estimates.
``snc_loss`` has no batch means (the drops' positions are not stored).
docs/model.md section 8.6.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from cosim.montecarlo.stats import clopper_pearson, make_verdict, t_interval
from cosim.names import LINKS
from cosim.snc_model import SncUnsupported, snc_loop
from cosim.spec import LoopSpec
from cosim.theory import snc

LEVELS = (("1e-3", 1e-3), ("1e-6", 1e-6))
#: blocks of rounds per replication of the batch-means interval (docs/model.md section 8.6)
BATCHES = 20


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def cycle_quantile(lp, eps: float) -> float:
    """Smallest cycle time d [s] whose SNC bound is <= eps (bisection; inf if none)."""
    target = math.log(eps)

    def ok(x: float) -> bool:
        return snc.log_cycle_bound(lp.arr_u, lp.svc_u, lp.arr_d, lp.svc_d, x,
                                   deadline_u=lp.cycle_cap_u, deadline_d=lp.deadline_d,
                                   compute=lp.compute) <= target

    hi = 1e-3
    while not ok(hi):
        hi *= 2.0
        if hi > 1e6:
            return math.inf
    lo = 0.0
    while hi - lo > 1e-6 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def clustered(k: int, n: int, m: int) -> tuple[float, float, float]:
    """``(k/n, low, high)``: the per-packet share k/n with rounds of m packets as the samples.

    The packets of one round are not independent (a run of bad frames delays
    or drops the whole batch), so the interval is Clopper-Pearson's on
    (k/m late rounds' worth out of n/m rounds), fractional counts allowed: each
    round contributes its late share in [0, 1].
    """
    if not n:
        return math.nan, 0.0, 1.0
    m = max(1, int(m))
    lo, hi = clopper_pearson(k / m, n / m)
    return k / n, lo, hi


def _unavailable(why: str) -> dict[str, Any]:
    return {"available": False, "why": why}


def snc_predictions(spec: LoopSpec, links: dict[str, Any], cycle_at: list[float]
                    ) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Per-link and loop SNC predictions of one loop (see the module docstring).

    ``links``: the model's per-link dicts (their ``check_d`` are reused);
    ``cycle_at``: the cycle delays [s] to check besides the SNC points.
    Returns ({link: snc dict}, cycle snc dict).
    """
    try:
        if spec.closed and spec.control.p1 == "joint":
            raise SncUnsupported("control.p1: the joint P1 changes the allocation during a run")
        lp = snc_loop(spec)
    except (SncUnsupported, ValueError) as exc:
        why = str(exc)
        return {name: _unavailable(why) for name in LINKS}, _unavailable(why)
    out: dict[str, dict[str, Any]] = {}
    for name, arr, svc, dl in (("uplink", lp.arr_u, lp.svc_u, lp.deadline_u),
                               ("downlink", lp.arr_d, lp.svc_d, lp.deadline_d)):
        qs = {tag: snc.delay_quantile(arr, svc, eps) for tag, eps in LEVELS}
        pts = [(float(d), "check") for d in links[name]["check_d"]]
        pts += [(q, tag) for tag, q in qs.items() if math.isfinite(q)]
        pts.sort()
        at = np.array([d for d, _ in pts], dtype=float)
        lb = snc.log_delay_bound(arr, svc, np.minimum(at, dl)) if at.size else np.zeros(0)
        ll = snc.log_loss_bound(arr, svc, dl)
        out[name] = {
            "available": True, "kind": arr.kind, "theta_star": _num(snc.decay_exponent(arr, svc)),
            "deadline": _num(dl), "log_loss": _num(ll), "loss": math.exp(ll),
            **{f"d_{tag}": _num(q) for tag, q in qs.items()},
            "points": [{"at": d, "point": tag, "log_bound": _num(b), "bound": math.exp(b)}
                       for (d, tag), b in zip(pts, lb, strict=True)],
        }
    if lp.compute > 0:
        return out, _unavailable("control.compute_delay: a busy solver loses rounds as stale, "
                                 "which the cycle bound does not cover")
    cq = {tag: cycle_quantile(lp, eps) for tag, eps in LEVELS}
    cpts = sorted({(float(d), "check") for d in cycle_at if d is not None and d > 0}
                  | {(q, tag) for tag, q in cq.items() if math.isfinite(q)})
    cat = np.array([d for d, _ in cpts], dtype=float)
    clb = snc.log_cycle_bound(lp.arr_u, lp.svc_u, lp.arr_d, lp.svc_d, cat,
                              deadline_u=lp.cycle_cap_u, deadline_d=lp.deadline_d,
                              compute=lp.compute) if cat.size else np.zeros(0)
    cycle = {
        "available": True, "compute": lp.compute, **{f"d_{tag}": _num(q) for tag, q in cq.items()},
        "points": [{"at": d, "point": tag, "log_bound": _num(b), "bound": math.exp(b)}
                   for (d, tag), b in zip(cpts, clb, strict=True)],
    }
    return out, cycle


def honest_share(k: float, n: float, m: int, reps: list[float],
                 batches: list[float]) -> tuple[float, float, float]:
    """``(k/n, low, high)``: the pooled share with the widest of three intervals.

    :func:`clustered` (rounds of ``m`` packets as the samples), the t interval
    of the batch means ``batches`` (late shares of long blocks of rounds) and
    that of the replications' estimates ``reps``; each of the latter two only
    with two values or more. Clipped to [0, 1]. docs/model.md section 8.6.
    """
    est, lo, hi = clustered(k, n, m)
    for vals in (batches, reps):
        if len(vals) >= 2:
            t_lo, t_hi = t_interval(vals)
            lo, hi = min(lo, max(0.0, t_lo)), max(hi, min(1.0, t_hi))
    return est, lo, hi


class _Blocks:
    """One replication's sequence cut into contiguous blocks of about equal length.

    ``values``: delays or cycle times [s] in delivery / round order (NaN = never
    delivered); ``blocks``: how many (at most one per ``per_round`` values).
    :meth:`late` gives each block's count of values not within d.
    """

    def __init__(self, values: np.ndarray, per_round: int, blocks: int = BATCHES) -> None:
        v = np.asarray(values, dtype=float)
        nb = min(blocks, v.size // max(1, per_round))
        parts = np.array_split(v, nb) if nb >= 2 else []
        self.sizes = np.array([p.size for p in parts], dtype=float)
        self.sorted = [np.sort(p[np.isfinite(p)]) for p in parts]

    def late(self, d: float) -> np.ndarray:
        """Per block, the values above d or NaN (a count, float array)."""
        ok = np.array([np.searchsorted(x, d, side="right") for x in self.sorted], dtype=float)
        return self.sizes - ok


def snc_verdicts(model: dict[str, Any], recs: list[dict[str, Any]],
                 arrs: list[dict[str, np.ndarray]]) -> list[dict[str, Any]]:
    """``snc_delay``, ``snc_loss`` per link and ``snc_cycle`` of one loop (module docstring).

    Models stored before the SNC bounds existed have none: no verdicts then.
    """
    out: list[dict[str, Any]] = []
    for name in LINKS:
        sn = model["links"][name].get("snc")
        if not sn or not sn.get("available"):
            continue
        deliv = [r["links"][name]["delivered"] for r in recs]
        drop = [r["links"][name]["dropped"] for r in recs]
        n_r = [a + b for a, b in zip(deliv, drop, strict=True)]
        n, dropped = sum(n_r), sum(drop)
        m = int(model.get("ks", 1)) if name == "uplink" else 1
        rate, lo, hi = honest_share(dropped, n, m, [b / t for b, t in zip(drop, n_r,
                                                                          strict=True) if t], [])
        out.append(make_verdict("snc_loss", sn["loss"], rate, lo, hi, link=name,
                                at=sn["deadline"], dropped=dropped, packets=n))
        if not arrs:
            continue
        seqs = [np.asarray(a[f"delay_{name}"], dtype=float) for a in arrs]
        blocks = [_Blocks(x, m) for x in seqs]
        d = np.sort(np.concatenate(seqs))
        for p in sn["points"]:
            late = int(d.size - np.searchsorted(d, p["at"], side="right")) + dropped
            reps, bm = [], []
            for x, b, k_drop, tot in zip(seqs, blocks, drop, n_r, strict=True):
                if not tot:
                    continue
                reps.append((int(np.sum(x > p["at"])) + k_drop) / tot)
                if b.sizes.size:  # drops spread evenly over the blocks (positions not stored)
                    bm.extend(b.late(p["at"]) / b.sizes * (x.size / tot) + k_drop / tot)
            est, lo_d, hi_d = honest_share(late, n, m, reps, bm)
            out.append(make_verdict("snc_delay", p["bound"], est, lo_d, hi_d, link=name,
                                    at=p["at"], point=p["point"], round_packets=m))
    cy = model.get("snc_cycle")
    if cy and cy.get("available") and arrs:
        cts = [np.asarray(a["cycle_time"], dtype=float) for a in arrs]
        blocks = [_Blocks(c, 1) for c in cts]
        ct = np.concatenate(cts)
        ok = np.sort(ct[np.isfinite(ct)])
        rounds = ct.size
        for p in cy["points"]:
            late = rounds - int(np.searchsorted(ok, p["at"], side="right"))
            reps = [float(np.mean(~(c <= p["at"]))) for c in cts if c.size]
            bm = [x for b in blocks if b.sizes.size for x in b.late(p["at"]) / b.sizes]
            est, lo_c, hi_c = honest_share(late, rounds, 1, reps, bm)
            out.append(make_verdict("snc_cycle", p["bound"], est, lo_c, hi_c, at=p["at"],
                                    point=p["point"], rounds=rounds))
    return out
