"""The replications of one sweep point seed by seed, and their medians over seeds.

:mod:`cosim.montecarlo.analysis` pools the replications of a point to judge the
bounds; this module keeps them apart, for figures and tables that show the
spread between seeds (``tools/reproduce_paper.py``, Fig. 3). From the stored
rows of a point (:meth:`cosim.montecarlo.store.Store.records`) it takes, per
replication: the uplink sample drop rate and the downlink drop rate
(dropped / (delivered + dropped)), the samples delivered per round, the round
loss rate, the median cycle time [s], the P1 statuses, the settling time [s]
and the trajectory metrics of :func:`cosim.summary.trajectory_metrics`
(overshoot [m], time to half way [s], jitter RMS [m]) that the worker put in
the record, and the position trajectory [m]. Rates are averaged over seeds,
times and distances are medians over seeds (a run that never settles or never
gets half way counts as infinitely slow).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.budget import bounds_report
from cosim.montecarlo.analysis import bands
from cosim.montecarlo.codec import unpack_arrays
from cosim.scenario import Scenario
from cosim.summary import quantile


def _rate(num: int, den: int) -> float:
    return num / den if den else math.nan


def _finite(x: Any) -> float:
    """A stored number, with null (never reached) as +inf."""
    return math.inf if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def replication_figures(record: dict[str, Any], arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The per-replication figures of one stored record and its unpacked arrays."""
    up, dn = record["links"]["uplink"], record["links"]["downlink"]
    rounds = int(record["loop"]["rounds"])
    ct = np.asarray(arrays.get("cycle_time", []), dtype=float)
    ctl = record["control"]
    return {
        "seed": int(record["seed"]),
        "sample_drop_rate": _rate(up["dropped"], up["delivered"] + up["dropped"]),
        "downlink_drop_rate": _rate(dn["dropped"], dn["delivered"] + dn["dropped"]),
        "samples_per_round": _rate(up["delivered"], rounds),
        "loss_rate": _rate(record["loop"]["lost"], rounds),
        "cycle_time_p50": quantile(ct[np.isfinite(ct)], 0.5),
        "p1_status": dict(ctl["p1_status"]),
        "settling_time": _finite(ctl["settling_time"]),
        "time_to_half": _finite(ctl["time_to_half"]),
        "overshoot": float(ctl["overshoot"]),
        "jitter_rms": float(ctl["jitter_rms"]),
    }



def _median_of(key: str, doc: str) -> property:
    """A read-only property: :meth:`PointRuns.median_all` of record ``key``."""
    return property(lambda self: self.median_all(key), doc=doc)


@dataclass
class PointRuns:
    """The ok replications of one sweep point, ordered by seed.

    ``value``: the swept value; ``runs``: :func:`replication_figures` per
    replication; ``positions``: (replications, plant steps) [m]; ``dt``: plant
    step [s]; ``allocation``: the design allocation's status; ``pred``:
    :func:`point_bounds`; ``label``: the value as a table or legend shows it.
    """

    value: float
    runs: list[dict[str, Any]]
    positions: np.ndarray
    dt: float
    allocation: str
    pred: dict[str, Any]
    label: str = ""

    def mean(self, key: str) -> float:
        """Mean over seeds of a per-replication figure (non-finite ones left out)."""
        v = [r[key] for r in self.runs if r[key] is not None and math.isfinite(r[key])]
        return float(np.mean(v)) if v else math.nan

    def median(self, key: str) -> float:
        """Median over seeds of a per-replication figure (non-finite ones left out)."""
        v = [r[key] for r in self.runs if r[key] is not None and math.isfinite(r[key])]
        return float(np.median(v)) if v else math.nan

    def per_seed(self, key: str) -> list[float]:
        """A per-replication figure, seed by seed."""
        return [float(r[key]) for r in self.runs]

    def median_all(self, key: str) -> float:
        """Median over every seed (inf, never reached, included: NaN if no seed)."""
        v = self.per_seed(key)
        return float(np.median(v)) if v else math.nan

    settling = _median_of("settling_time", "Median settling time [s] over seeds "
                          "(inf if most seeds never settle).")
    t_half = _median_of("time_to_half", "Median time [s] to get half way to the target.")
    overshoot = _median_of("overshoot", "Median overshoot past the target [m] over seeds.")
    jitter = _median_of("jitter_rms", "Median jitter RMS [m] over seeds.")

    @property
    def p1_status(self) -> dict[str, int]:
        """P1 solve statuses summed over seeds."""
        out: dict[str, int] = {}
        for r in self.runs:
            for k, n in r["p1_status"].items():
                out[k] = out.get(k, 0) + int(n)
        return out

    def band(self) -> dict[str, Any]:
        """Median and 10-90 % band of the position over seeds (:func:`analysis.bands`)."""
        return bands(self.positions, self.dt)


def point_bounds(sc: Scenario) -> dict[str, Any]:
    """The analytical model at a point (:func:`cosim.budget.bounds_report`): ``knee``
    (k_s*), ``feasible`` (network stage), ``eps_u``, ``eps_c``, ``D_u_max`` [s],
    ``batch_u`` (one batch's clearance [s]) and ``below_batch`` (D_u,max below it)."""
    b = bounds_report(sc.loop_scenarios()[0][1])  # a file of one loop
    return {"knee": int(b["ks_knee"]), "feasible": bool(b["feasible"]),
            "eps_u": b["eps_u"], "eps_c": b["eps_c"], "D_u_max": b["D_u_max"],
            "batch_u": b["batch_clearance_u"],
            "below_batch": bool(b["uplink_deadline_below_batch"]), "note": ""}


def point_runs(value: float, model: dict[str, Any], sc: Scenario,
               rows: Sequence[tuple[dict[str, Any], bytes | None]],
               label: str = "") -> PointRuns:
    """:class:`PointRuns` of a point from its stored rows (record, arrays blob),
    its stored model and its scenario."""
    recs = [(rec, unpack_arrays(blob)) for rec, blob in rows]
    recs.sort(key=lambda ra: int(ra[0]["seed"]))
    if not recs:
        raise ValueError(f"no stored replication at {value!r}")
    pos = [a["position"] for _, a in recs]
    m = min(p.size for p in pos)
    return PointRuns(float(value), [replication_figures(r, a) for r, a in recs],
                     np.vstack([p[:m] for p in pos]), float(model["dt"]),
                     str(model["allocation"]), point_bounds(sc), label)


def max_gap(a: PointRuns, b: PointRuns) -> tuple[float, float]:
    """Largest gap [m] between two points' median trajectories, and when [s] it occurs."""
    n = min(a.positions.shape[1], b.positions.shape[1])
    d = np.abs(np.median(a.positions[:, :n], 0) - np.median(b.positions[:, :n], 0))
    i = int(np.argmax(d))
    return float(d[i]), i * a.dt


def correlation(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson correlation, NaN when either side is constant or has fewer than 3 values."""
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])
