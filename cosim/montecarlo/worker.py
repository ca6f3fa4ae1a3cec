"""One replication, and a batch of them, as run in a worker process.

:func:`run_batch` is what the executors ship (a module-level function, so
that both the local process pool and Dask can pickle it). A batch holds
replications of one sweep point; each is run by :func:`run_replication` and
comes back as an outcome dict ``{"point", "rep", "seed", "attempt", "ok",
"record", "arrays", "error", "wall_seconds"}``. A replication that raises
is reported with ``ok = False`` and the traceback; it never takes the batch
down with it, and the parent decides whether to retry.

The record holds only deterministic values (a function of scenario, seed and
cosim version) except fields named ``wall_*``; ``arrays`` (zlib-compressed
JSON) holds the per-step position, the cycle times and the delays of every
delivered packet, for the report and the quantile intervals.

Open-loop scenarios may instead run on the vector engine (``cosim validate
--engine vector``), which gives the same record and arrays as the SimPy loop
(up to ``wall_*``): both engines return a :class:`~cosim.engine.RunResult`
with the rounds already closed, and this module only reduces it.

A point of several loops (docs/model.md section 3.10) runs the whole cell once
per replication (:func:`cosim.engine.run_cell`) and reduces every loop's
:class:`~cosim.engine.RunResult` against that loop's own model, exactly as a
one-loop replication is reduced. Its record is ``{"point", "rep", "seed",
"cosim_version", "loops": {name: that loop's one-loop record}, "wall_seconds",
"wall_simulation_seconds"}`` and its arrays are every loop's arrays with keys
``"<name>/<key>"`` (:mod:`cosim.montecarlo.loops`). A point of one loop keeps
the one-loop record and arrays, key for key.

Failure injection for tests (scenario-independent): the parent reads the
environment variable ``COSIM_FAIL_REPS`` and passes it along, so it works on
any executor. Its value is a comma-separated list of ``POINT:REP`` (fail on
the first attempt only, so the retry succeeds), ``POINT:REP:always`` (fail
on every attempt: recorded as failed) or ``POINT:REP:crash`` (the worker
process exits on the first attempt); POINT or REP may be ``*``.
"""

from __future__ import annotations

import math
import os
import time
import traceback
from typing import Any

import numpy as np

from cosim.engine import RunResult, run, run_cell
from cosim.montecarlo.codec import pack_arrays
from cosim.montecarlo.loops import is_multi, nest_arrays
from cosim.montecarlo.model import SLACK_TOL
from cosim.scenario import Scenario, from_json
from cosim.spec import LoopSpec, loop_specs
from cosim.summary import (
    SETTLING_FRACTION,
    settling_signal,
    settling_time,
    trajectory_metrics,
)
from cosim.version import __version__

FAIL_ENV = "COSIM_FAIL_REPS"


class InjectedFailure(RuntimeError):
    """Raised by the ``COSIM_FAIL_REPS`` hook."""


def parse_fail_spec(text: str | None) -> list[tuple[int | None, int | None, str]]:
    """``COSIM_FAIL_REPS`` as (point, rep, mode) triples; None stands for ``*``."""
    out: list[tuple[int | None, int | None, str]] = []
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        parts = item.split(":")
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in
                                        ("once", "always", "crash")):
            raise ValueError(f"{FAIL_ENV}: cannot parse {item!r} (POINT:REP[:always|crash])")
        p, r = (None if x == "*" else int(x) for x in parts[:2])
        out.append((p, r, parts[2] if len(parts) == 3 else "once"))
    return out


def _inject(spec: list[tuple[int | None, int | None, str]], point: int, rep: int,
            attempt: int) -> None:
    for p, r, mode in spec:
        if (p is None or p == point) and (r is None or r == rep):
            if mode == "always" or attempt == 1:
                if mode == "crash":
                    os._exit(17)
                raise InjectedFailure(f"injected failure at point {point} rep {rep} "
                                      f"attempt {attempt} ({FAIL_ENV})")


def _none_if_nan(x: float) -> float | None:
    return None if math.isnan(x) else x


def run_replication(sc: Scenario, model: dict[str, Any], point: int, rep: int,
                    seed: int, engine: str = "simpy"
                    ) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """Simulate one replication with ``engine`` and reduce it to its record and arrays.

    Times in s, bits in bit, the cost J in the units of P and R. Both engines
    give the same record and arrays (up to ``wall_*``) for an open-loop scenario.
    Several loops: the whole cell, one record and arrays per loop nested by name
    (see the module docstring).
    """
    w0 = time.perf_counter()
    specs = loop_specs(sc, seed)
    if not is_multi(model):
        if len(specs) != 1:
            raise ValueError(f"a one-loop model for a point of {len(specs)} loops")
        return _reduce(specs[0], model, point, rep, seed, run(specs[0], engine), w0)
    cell = run_cell(specs, engine)
    loops: dict[str, Any] = {}
    arrays: dict[str, list[float]] = {}
    for res in cell.results:
        name = res.spec.name
        rec, arr = _reduce(res.spec, model["loops"][name], point, rep, seed, res, w0)
        loops[name] = rec
        arrays.update(nest_arrays(name, arr))
    record = {"point": point, "rep": rep, "seed": int(seed), "cosim_version": __version__,
              "loops": loops, "wall_seconds": time.perf_counter() - w0,
              "wall_simulation_seconds": float(cell.results[0].wall_seconds)}
    return record, arrays


def _stability(spec: LoopSpec, res: RunResult) -> tuple[dict[str, int], list[float],
                                                         list[float]]:
    """Theorem 3: slack 0 (inequality held) against the Lyapunov function's change over the
    cycle that the round's command governs: from the first step that applied it, r steps on."""
    stab = {"solves": 0, "held": 0, "cycles": 0, "converged": 0, "held_cycles": 0,
            "held_converged": 0}
    drift: list[float] = []
    held_flags: list[float] = []
    if res.p_l is None:
        return stab, drift, held_flags
    rounds = res.rounds
    applied = dict(zip(rounds.j.tolist(), rounds.t_applied.tolist(), strict=True))
    traj = res.trajectory
    v = np.einsum("ij,jk,ik->i", traj, res.p_l, traj)
    ratio = spec.ratio
    for j, slack, _j, _status, _wall in res.solves:
        held = bool(slack <= SLACK_TOL)
        stab["solves"] += 1
        stab["held"] += held
        t_a = applied.get(j, math.nan)
        if math.isnan(t_a):
            continue  # its command was never used: no cycle to judge
        m = int(round(t_a / spec.dt))
        if m + ratio < v.size:
            conv = bool(v[m + ratio] < v[m])
            stab["cycles"] += 1
            stab["converged"] += conv
            stab["held_cycles"] += held
            stab["held_converged"] += held and conv
            drift.append(float(v[m + ratio] - v[m]))
            held_flags.append(1.0 if held else 0.0)
    return stab, drift, held_flags


def _reduce(spec: LoopSpec, model: dict[str, Any], point: int, rep: int, seed: int,
            res: RunResult, w0: float) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """The record and arrays of one replication from what the engine measured."""
    links: dict[str, Any] = {}
    arrays: dict[str, list[float]] = {}
    for name in ("uplink", "downlink"):
        c = res.counts[name]
        arrived, delivered, dropped, queued = c.arrived, c.delivered, c.dropped, c.queued
        d = np.sort(res.delays[name])
        grid = np.asarray(model["links"][name]["grid"], dtype=float)
        gt = d.size - np.searchsorted(d, grid, side="right")
        links[name] = {
            "arrived": arrived, "delivered": delivered, "dropped": dropped, "queued": queued,
            "delivered_gt": [int(x) for x in gt],
            "delay_mean": float(d.mean()) if d.size else None,
            "delay_max": float(d[-1]) if d.size else None,
        }
        arrays[f"delay_{name}"] = [float(x) for x in res.delays[name]]
    rounds = res.rounds
    ct_arr = rounds.cycle_time
    cycle_times = [float(x) for x in ct_arr]
    dc = model["D_c_max"]
    delivered_ct = ct_arr[np.isfinite(ct_arr)]
    loop_rec = {
        "rounds": len(cycle_times),
        "lost": int(rounds.lost.sum()),
        "any_drop": int(rounds.any_drop.sum()),
        "late": int(np.sum(delivered_ct > dc)) if dc is not None else 0,
    }
    arrays["cycle_time"] = cycle_times

    # control outcome
    traj, u = res.trajectory, res.commands
    p = spec.control.P
    if spec.inputs == 1:
        r = float(np.asarray(spec.control.R, dtype=float).reshape(-1)[0])
        cost = float(np.einsum("ij,jk,ik->", traj, p, traj) + r * np.sum(u * u))
    else:  # U_m' R U_m per step
        uu = u.reshape(len(u), -1)
        cost = float(np.einsum("ij,jk,ik->", traj, p, traj)
                     + np.einsum("ij,jk,ik->", uu, np.asarray(spec.control.R), uu))
    pos = settling_signal(spec.plant_model, traj)  # the position; |X| for an LTI plant
    control = {
        "J": cost,
        "settling_time": _none_if_nan(settling_time(np.arange(pos.size) * model["dt"], pos,
                                                    SETTLING_FRACTION)),
        "final_error": float(abs(pos[-1])),
        "final_state": [float(v) for v in traj[-1]],
        "p1_status": dict(res.p1_status),
    }
    control.update({k: _none_if_nan(v) for k, v in
                    trajectory_metrics(np.arange(pos.size) * model["dt"], pos).items()})
    stab, drift, held_flags = _stability(spec, res)
    arrays["position"] = [float(v) for v in pos]
    arrays["lyapunov_drift"] = drift
    arrays["held"] = held_flags

    # Theorem 2: bits departed from the uplink per block of length tau
    tau = float(model["departure"]["tau"])
    nb = int(math.floor(spec.duration / tau + 1e-9))
    t_dep, bits = res.departures["uplink"], res.departed_bits["uplink"]
    blocks = np.zeros(nb)
    if nb and t_dep.size:
        idx = np.floor(t_dep / tau + 1e-12).astype(int)
        keep = idx < nb
        blocks = np.bincount(idx[keep], weights=bits[keep], minlength=nb)[:nb]
    record = {
        "point": point, "rep": rep, "seed": int(seed), "cosim_version": __version__,
        "links": links, "loop": loop_rec, "control": control, "stability": stab,
        "departures": {"tau": tau, "block_bits": [float(x) for x in blocks]},
        "wall_seconds": time.perf_counter() - w0,
        "wall_simulation_seconds": float(res.wall_seconds),
    }
    return record, arrays


def run_batch(payload: dict[str, Any]) -> list[dict[str, Any]]:
    """Run the replications of one batch (one sweep point) and return their outcomes.

    ``payload``: ``scenario`` (JSON of the point's scenario), ``model`` (see
    :func:`cosim.montecarlo.model.point_model`), ``point``, ``tasks`` (list of
    ``[rep, seed, attempt]``), ``fail`` (the ``COSIM_FAIL_REPS`` text) and
    ``engine`` (``"simpy"``, the default, or ``"vector"``).
    """
    sc = from_json(payload["scenario"])
    engine = payload.get("engine", "simpy")
    model = payload["model"]
    point = int(payload["point"])
    spec = parse_fail_spec(payload.get("fail"))
    out = []
    for rep, seed, attempt in payload["tasks"]:
        w0 = time.perf_counter()
        res: dict[str, Any] = {"point": point, "rep": int(rep), "seed": int(seed),
                               "attempt": int(attempt)}
        try:
            _inject(spec, point, int(rep), int(attempt))
            record, arrays = run_replication(sc, model, point, int(rep), int(seed), engine)
            res.update(ok=True, record=record, arrays=pack_arrays(arrays), error=None)
        except Exception:  # noqa: BLE001 - reported to the parent, which retries
            res.update(ok=False, record=None, arrays=None, error=traceback.format_exc(limit=8))
        res["wall_seconds"] = time.perf_counter() - w0
        out.append(res)
    return out


def warm_up() -> None:
    """Import the heavy modules (SimPy, CasADi) once per worker process."""
    import cosim.engine.loop  # noqa: F401
