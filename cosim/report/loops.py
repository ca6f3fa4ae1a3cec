"""The report of a validation of several loops: views per loop and the capacity table.

A scenario section is *multi-loop* when some sweep point runs several loops
(:mod:`cosim.montecarlo.loops`). Its points are then shown loop by loop:
:func:`loop_views` gives, per loop name (in order of first appearance), the
points where that loop runs with the loop's own one-loop analysis and model, so
that the one-loop figures and tables apply unchanged. A point of one loop in
such a sweep (``loops.agv.count = 1``) is that loop, named as the scenario names
it (``agv-0``). :func:`capacity_rows` sums up each point over its loops: is the
network stage feasible (predicted capacity), the worst predicted eps_c, and the
worst measured share of rounds with a drop and of rounds lost against eps_max
(simulated capacity).
"""

from __future__ import annotations

from typing import Any

from cosim.fmt import num
from cosim.montecarlo.loops import is_multi
from cosim.scenario import from_json

#: columns of :func:`capacity_rows`
CAPACITY_HEAD = ["point", "sweep", "loops", "network stage", "worst predicted eps_c",
                 "worst rounds with a drop (95 % CI)", "worst rounds lost (95 % CI)",
                 "worst cycle p99 / D_c,max", "simulated: every loop within eps_max"]


def section_is_multi(models: list[dict[str, Any]]) -> bool:
    """True when some point of the section runs several loops."""
    return any(is_multi(m) for m in models)


def per_loop(scenario_json: str, overrides: dict[str, Any], model: dict[str, Any],
             analysis: dict[str, Any]) -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """{loop name: (one-loop analysis, model)} of one analysed point (``curves=True``)."""
    if is_multi(model):
        out = {}
        for name, a in analysis["loops"].items():
            a = dict(a, overrides=overrides, failed=analysis.get("failed", 0))
            out[name] = (a, model["loops"][name])
        return out
    name = from_json(scenario_json).with_overrides(overrides).loop_scenarios()[0][0]
    return {name or "loop": (analysis, model)}


def loop_views(points: list[dict[str, Any]]) -> dict[str, list[tuple[int, dict[str, Any],
                                                                        dict[str, Any]]]]:
    """Per loop name: [(point index, its analysis, its model)] where the loop runs.

    ``points``: per point, ``loops`` as :func:`per_loop` gives it."""
    out: dict[str, list[tuple[int, dict[str, Any], dict[str, Any]]]] = {}
    for i, p in enumerate(points):
        for name, (a, m) in p["loops"].items():
            out.setdefault(name, []).append((i, a, m))
    return out


def infeasible(loops: dict[str, tuple[dict[str, Any], dict[str, Any]]]) -> bool:
    """True when the point's network stage is infeasible (a loop on the fallback)."""
    return any(not m["feasible"] for _a, m in loops.values())


def _ci(est: Any, ci: list[Any]) -> str:
    return f"{num(est, 3)} [{num(ci[0], 3)}, {num(ci[1], 3)}]"


def _within(lp: list[dict[str, Any]], eps_max: float | None) -> str:
    """Does every loop's share of rounds with a drop stay within eps_max (95 % CI)?"""
    if not eps_max or not lp:
        return ""
    if all(m["any_drop_rate_ci"][1] is not None and m["any_drop_rate_ci"][1] <= eps_max
           for m in lp):
        return "yes"
    if any(m["any_drop_rate_ci"][0] is not None and m["any_drop_rate_ci"][0] > eps_max
           for m in lp):
        return "no"
    return "unclear"


def capacity_rows(points: list[dict[str, Any]], labels: list[str],
                  eps_max: float | None) -> list[list[str]]:
    """One row per point (columns :data:`CAPACITY_HEAD`), the worst loop of each."""
    rows = []
    for i, (p, lab) in enumerate(zip(points, labels, strict=True)):
        loops = p["loops"]
        models = [m for _a, m in loops.values()]
        eps = [m["eps_c"] for m in models if m["eps_c"] is not None]
        lp = [a["measured"]["loop"] for a, _m in loops.values() if a["replications"]]
        worst_d = max(lp, key=lambda m: m["any_drop_rate"] or 0.0, default=None)
        worst_l = max(lp, key=lambda m: m["round_loss"] or 0.0, default=None)
        ratio = [a["measured"]["loop"]["cycle_time_p99"] / m["D_c_max"]
                 for a, m in loops.values() if a["replications"] and m["D_c_max"]
                 and a["measured"]["loop"]["cycle_time_p99"] is not None]
        rows.append([
            str(i), lab, str(len(loops)),
            "infeasible (fallback)" if infeasible(loops) else "feasible",
            num(max(eps), 3) if eps else "",
            _ci(worst_d["any_drop_rate"], worst_d["any_drop_rate_ci"]) if worst_d else "",
            _ci(worst_l["round_loss"], worst_l["round_loss_ci"]) if worst_l else "",
            num(max(ratio), 3) if ratio else "",
            _within(lp, eps_max),
        ])
    return rows
