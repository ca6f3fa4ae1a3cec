"""The SNC bound as curves for the report's CCDF figures (docs/model.md section 2.12).

The stored point model carries the SNC bound at a few delays only, so the
curves are computed here from the point's scenario: its loop spec
(:func:`cosim.spec.loop_specs`) with the bandwidths and enforced deadlines of
the stored model (what the replications ran with), turned into SNC objects by
:func:`cosim.snc_model.snc_loop`. Per link, Pr{D > d} <= the delay bound at
min(d, deadline) (dropped packets count as late, as the measured CCDF);
for the loop, the cycle-time bound. Delays in s.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from cosim.scenario import from_json
from cosim.snc_model import SncUnsupported, snc_loop
from cosim.spec import loop_specs
from cosim.theory import snc

#: points per curve
POINTS = 240


def _stored(spec: Any, model: dict[str, Any]) -> Any:
    """``spec`` with each link's bandwidth [Hz] and deadline [s] as the stored model has them."""
    links = {}
    for name in ("uplink", "downlink"):
        lm, ln = model["links"][name], getattr(spec, name)
        w = lm.get("W") or ln.bandwidth
        dl = lm.get("deadline")
        links[name] = replace(ln, bandwidth=float(w),
                              deadline=float("inf") if dl is None else float(dl))
    return replace(spec, **links)


def snc_curves(scenario_json: str, overrides: dict[str, Any], model: dict[str, Any],
               loop: str = "") -> dict[str, Any] | None:
    """{"uplink": (d, p), "downlink": (d, p), "cycle": (d, p)}: the SNC bounds [d in s]
    of one loop of a stored point, or None when its links have no SNC model."""
    try:
        specs = loop_specs(from_json(scenario_json).with_overrides(overrides))
        spec = next(s for s in specs if s.name == loop) if loop else specs[0]
        lp = snc_loop(_stored(spec, model))
    except (SncUnsupported, StopIteration, ValueError):
        return None
    out: dict[str, Any] = {}
    for name, arr, svc, dl in (("uplink", lp.arr_u, lp.svc_u, lp.deadline_u),
                               ("downlink", lp.arr_d, lp.svc_d, lp.deadline_d)):
        grid = np.asarray(model["links"][name]["grid"], dtype=float)
        grid = grid[grid > 0]
        if grid.size < 2:
            continue
        d = np.geomspace(grid[0], grid[-1], POINTS)
        out[name] = (d, np.asarray(snc.delay_bound(arr, svc, np.minimum(d, dl))))
    dc = model.get("D_c_max") or model.get("D_0") or 0.15
    d = np.geomspace(1e-5, 3.0 * max(dc, model.get("D_0") or dc), POINTS // 2)
    lc = snc.log_cycle_bound(lp.arr_u, lp.svc_u, lp.arr_d, lp.svc_d, d,
                             deadline_u=lp.cycle_cap_u, deadline_d=lp.deadline_d,
                             compute=lp.compute, splits=64)
    out["cycle"] = (d, np.exp(np.asarray(lc)))
    return out
