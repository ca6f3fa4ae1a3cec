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

Open-loop scenarios may instead run on the vector engine
(:func:`run_replication_vector`, ``cosim validate --engine vector``), which
gives the same record and arrays as the SimPy loop (up to ``wall_*``).

Failure injection for tests (scenario-independent): the parent reads the
environment variable ``COSIM_FAIL_REPS`` and passes it along, so it works on
any executor. Its value is a comma-separated list of ``POINT:REP`` (fail on
the first attempt only, so the retry succeeds), ``POINT:REP:always`` (fail
on every attempt: recorded as failed) or ``POINT:REP:crash`` (the worker
process exits on the first attempt); POINT or REP may be ``*``.
"""

from __future__ import annotations

import json
import math
import os
import time
import traceback
import zlib
from typing import Any

import numpy as np

from cosim import __version__
from cosim.montecarlo.model import SLACK_TOL
from cosim.scenario import Scenario, from_json
from cosim.summary import SETTLING_FRACTION, settling_time, trajectory_metrics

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


def pack_arrays(arrays: dict[str, Any]) -> bytes:
    """zlib-compressed JSON of a dict of float lists (NaN as null)."""
    clean = {k: [None if (v is None or not math.isfinite(v)) else v for v in vals]
             for k, vals in arrays.items()}
    return zlib.compress(json.dumps(clean, separators=(",", ":")).encode(), 6)


def unpack_arrays(blob: bytes | None) -> dict[str, np.ndarray]:
    """Inverse of :func:`pack_arrays` (null becomes NaN)."""
    if not blob:
        return {}
    raw = json.loads(zlib.decompress(blob).decode())
    return {k: np.array([math.nan if v is None else v for v in vals], dtype=float)
            for k, vals in raw.items()}


def _none_if_nan(x: float) -> float | None:
    return None if math.isnan(x) else x


def run_replication(sc: Scenario, model: dict[str, Any], point: int, rep: int,
                    seed: int) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """Simulate one replication and reduce it to its record and arrays.

    Times in s, bits in bit, the cost J in the units of P and R.
    """
    from cosim.loop import Loop

    w0 = time.perf_counter()
    loop = Loop(sc, seed=seed)
    loop.run()
    applied = dict(zip(loop.cycle_rounds, loop.cycle_applied, strict=True))
    counts = {}
    for name in ("uplink", "downlink"):
        link = getattr(loop, name)
        counts[name] = (int(link.arrived), int(link.delivered), int(link.dropped),
                        int(link.queued_packets))
    ct = [math.nan if c is None else float(c) for c in loop.cycle_times]
    traj = np.asarray(loop.trajectory, dtype=float)
    u = np.asarray(loop.commands, dtype=float)

    # Theorem 3: slack 0 (inequality held) against the Lyapunov function's change over the
    # cycle that the round's command governs: from the first step that applied it, r steps on
    stab = {"solves": 0, "held": 0, "cycles": 0, "converged": 0, "held_cycles": 0,
            "held_converged": 0}
    drift: list[float] = []
    held_flags: list[float] = []
    if loop.controller is not None:
        p_l = np.asarray(loop.controller.stage.p_l, dtype=float)
        v = np.einsum("ij,jk,ik->i", traj, p_l, traj)
        ratio = loop.ratio
        for j, slack, _j, _status, _wall in loop.controller.solves:
            held = bool(slack <= SLACK_TOL)
            stab["solves"] += 1
            stab["held"] += held
            t_a = applied.get(j)
            if t_a is None:
                continue  # its command was never used: no cycle to judge
            m = int(round(t_a / loop.dt))
            if m + ratio < v.size:
                conv = bool(v[m + ratio] < v[m])
                stab["cycles"] += 1
                stab["converged"] += conv
                stab["held_cycles"] += held
                stab["held_converged"] += held and conv
                drift.append(float(v[m + ratio] - v[m]))
                held_flags.append(1.0 if held else 0.0)
    return _reduce(
        sc, model, point, rep, seed, counts=counts, delays=loop.delays, cycle_times=ct,
        cycle_lost=int(sum(bool(x) for x in loop.cycle_lost)),
        cycle_any_drop=int(sum(bool(x) for x in loop.cycle_any_drop)),
        traj=traj, u=u, p1_status=dict(loop.p1_status), stab=stab, drift=drift,
        held_flags=held_flags, duration=loop.duration,
        t_dep=np.asarray(loop.departures["uplink"], dtype=float),
        bits=np.asarray(loop.departed_bits["uplink"], dtype=float),
        w0=w0, wall_sim=float(loop.wall_seconds))


def run_replication_vector(sc: Scenario, model: dict[str, Any], point: int, rep: int,
                           seed: int) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """:func:`run_replication` of an open-loop scenario, from the vector engine.

    The same record and arrays as the SimPy loop gives (up to ``wall_*``), from
    :func:`cosim.network.vector.link_outcomes`: link counts and delays (delivery
    order); the rounds closed as :class:`cosim.loop.Loop` closes them (a round
    lost for want of samples when its last uplink packet is resolved, one whose
    command is dropped at the drop, a delivered one at the actuator of step
    ``max(m_j + N, first step at or after delivery)``, the rest of the delivered
    ones at the end; rounds still in flight are not counted), which fixes the
    order of the ``cycle_time`` array; the plant at rest at x0 with zero commands
    (open loop); no controller, so no P1 solves and no stability cycles.
    Closed-loop scenarios raise ValueError (naming ``run.mode``).
    """
    from cosim.network.vector import _resume_times, check_scenario, link_outcomes

    check_scenario(sc)
    w0 = time.perf_counter()
    out = link_outcomes(sc, seed)
    wall_sim = time.perf_counter() - w0
    run, plant, sensing, ctl = sc["run"], sc["plant"], sc["sensing"], sc["control"]
    duration = float(run["duration"])
    dt = float(plant["dt"])
    ratio = int(round(float(sensing["period"]) / dt))
    steps = int(math.floor(duration / dt + 1e-9))
    ks = int(sensing["ks"])
    horizon = int(ctl["horizon"])
    beta = float(sensing["packet_bits"])

    counts: dict[str, tuple[int, int, int, int]] = {}
    delays: dict[str, np.ndarray] = {}
    t_dep = np.empty(0)
    for name in ("uplink", "downlink"):
        lk = out[name]
        done = ~np.isnan(lk["t_depart"])
        ok = done & ~lk["dropped"]
        n_in, n_ok, n_drop = lk["t_enqueue"].size, int(ok.sum()), int((done & lk["dropped"]).sum())
        counts[name] = (n_in, n_ok, n_drop, n_in - n_ok - n_drop)
        idx = np.flatnonzero(ok)
        idx = idx[np.argsort(lk["t_depart"][idx], kind="stable")]  # delivery order
        delays[name] = lk["t_depart"][idx] - lk["t_enqueue"][idx]
        if name == "uplink":
            t_dep = lk["t_depart"][idx]

    # rounds, as the loop closes them: (time, phase, round) sorts them in closing order
    up, dn = out["uplink"], out["downlink"]
    n_rounds = int(max(up["round"].max(initial=-1), dn["round"].max(initial=-1))) + 1
    u_done = ~np.isnan(up["t_depart"])
    n_pk = np.bincount(up["round"], minlength=n_rounds)
    n_done = np.bincount(up["round"], weights=u_done, minlength=n_rounds)
    n_ok = np.bincount(up["round"], weights=u_done & ~up["dropped"], minlength=n_rounds)
    up_drop = np.bincount(up["round"], weights=up["dropped"], minlength=n_rounds) > 0
    no_samples = np.flatnonzero((n_pk == ks) & (n_done == n_pk) & (n_ok == 0))
    t_ready = np.full(n_rounds, -math.inf)
    np.maximum.at(t_ready, up["round"][u_done], up["t_depart"][u_done])
    d_done = ~np.isnan(dn["t_depart"])
    d_lost = d_done & dn["dropped"]
    d_ok = d_done & ~dn["dropped"]
    j_ok = dn["round"][d_ok]
    if sensing["arrivals"] == "poisson":  # one packet per round, sensed when it is put
        first = np.searchsorted(up["round"], j_ok)
        m_j = np.floor(up["t_enqueue"][first] / dt + 1e-9).astype(np.int64)
    else:
        m_j = j_ok * ratio
    clock = _resume_times(np.arange(steps + 1) * dt, 0.0)  # the actuator's instants
    m0 = np.searchsorted(clock, dn["t_depart"][d_ok], side="left")
    m_c = np.maximum(m_j + horizon, m0)
    at_end = m_c > steps
    t_close = np.where(at_end, math.inf, clock[np.minimum(m_c, steps)])
    key_t = np.concatenate((t_ready[no_samples], dn["t_depart"][d_lost], t_close))
    key_p = np.concatenate((np.ones(no_samples.size + int(d_lost.sum())),
                            np.where(at_end, 9.0, 5.0)))
    key_j = np.concatenate((no_samples, dn["round"][d_lost], j_ok))
    ct_ok = out["cycle_time"]["cycle_time"]  # delivered rounds, round order
    ct_all = np.concatenate((np.full(key_j.size - j_ok.size, math.nan), ct_ok))
    order = np.lexsort((key_j, key_p, key_t))
    any_drop = no_samples.size + int(d_lost.sum()) + int(up_drop[j_ok].sum())

    x0 = np.array(plant["x0"], dtype=float)
    traj = np.tile(x0, (steps + 1, 1))
    stab = {"solves": 0, "held": 0, "cycles": 0, "converged": 0, "held_cycles": 0,
            "held_converged": 0}
    return _reduce(
        sc, model, point, rep, seed, counts=counts, delays=delays,
        cycle_times=[float(x) for x in ct_all[order]],
        cycle_lost=int(key_j.size - j_ok.size), cycle_any_drop=any_drop,
        traj=traj, u=np.zeros(steps + 1), p1_status={}, stab=stab, drift=[],
        held_flags=[], duration=duration, t_dep=t_dep, bits=np.full(t_dep.size, beta),
        w0=w0, wall_sim=wall_sim)


def _reduce(sc: Scenario, model: dict[str, Any], point: int, rep: int, seed: int, *,
            counts: dict[str, tuple[int, int, int, int]], delays: dict[str, Any],
            cycle_times: list[float], cycle_lost: int, cycle_any_drop: int,
            traj: np.ndarray, u: np.ndarray, p1_status: dict[str, int],
            stab: dict[str, int], drift: list[float], held_flags: list[float],
            duration: float, t_dep: np.ndarray, bits: np.ndarray, w0: float,
            wall_sim: float) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """The record and arrays of one replication from what either engine measured.

    ``counts[link]``: (arrived, delivered, dropped, queued); ``delays[link]``: the
    delivered packets' delays in delivery order; ``cycle_times``: per closed
    round in closing order, NaN if lost; ``t_dep``/``bits``: the uplink's
    deliveries.
    """
    links: dict[str, Any] = {}
    arrays: dict[str, list[float]] = {}
    for name in ("uplink", "downlink"):
        arrived, delivered, dropped, queued = counts[name]
        d = np.sort(np.asarray(delays[name], dtype=float))
        grid = np.asarray(model["links"][name]["grid"], dtype=float)
        gt = d.size - np.searchsorted(d, grid, side="right")
        links[name] = {
            "arrived": arrived, "delivered": delivered, "dropped": dropped, "queued": queued,
            "delivered_gt": [int(x) for x in gt],
            "delay_mean": float(d.mean()) if d.size else None,
            "delay_max": float(d[-1]) if d.size else None,
        }
        arrays[f"delay_{name}"] = [float(x) for x in delays[name]]
    ct_arr = np.asarray(cycle_times, dtype=float)
    dc = model["D_c_max"]
    delivered_ct = ct_arr[np.isfinite(ct_arr)]
    loop_rec = {
        "rounds": len(cycle_times),
        "lost": cycle_lost,
        "any_drop": cycle_any_drop,
        "late": int(np.sum(delivered_ct > dc)) if dc is not None else 0,
    }
    arrays["cycle_time"] = cycle_times

    # control outcome
    ctl = sc["control"]
    p = np.asarray(ctl["P"], dtype=float)
    r = float(np.asarray(ctl["R"], dtype=float).reshape(-1)[0])
    cost = float(np.einsum("ij,jk,ik->", traj, p, traj) + r * np.sum(u * u))
    pos = traj[:, 0]
    control = {
        "J": cost,
        "settling_time": _none_if_nan(settling_time(np.arange(pos.size) * model["dt"], pos,
                                                    SETTLING_FRACTION)),
        "final_error": float(abs(pos[-1])),
        "final_state": [float(v) for v in traj[-1]],
        "p1_status": p1_status,
    }
    control.update({k: _none_if_nan(v) for k, v in
                    trajectory_metrics(np.arange(pos.size) * model["dt"], pos).items()})
    arrays["position"] = [float(v) for v in pos]
    arrays["lyapunov_drift"] = drift
    arrays["held"] = held_flags

    # Theorem 2: bits departed from the uplink per block of length tau
    tau = float(model["departure"]["tau"])
    nb = int(math.floor(duration / tau + 1e-9))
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
        "wall_simulation_seconds": wall_sim,
    }
    return record, arrays


def run_batch(payload: dict[str, Any]) -> list[dict[str, Any]]:
    """Run the replications of one batch (one sweep point) and return their outcomes.

    ``payload``: ``scenario`` (JSON of the point's scenario), ``model`` (see
    :func:`cosim.montecarlo.model.point_model`), ``point``, ``tasks`` (list of
    ``[rep, seed, attempt]``), ``fail`` (the ``COSIM_FAIL_REPS`` text) and
    ``engine`` (``"simpy"``, the default, or ``"vector"``: :func:`run_replication_vector`).
    """
    sc = from_json(payload["scenario"])
    run = run_replication_vector if payload.get("engine", "simpy") == "vector" \
        else run_replication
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
            record, arrays = run(sc, model, point, int(rep), int(seed))
            res.update(ok=True, record=record, arrays=pack_arrays(arrays), error=None)
        except Exception:  # noqa: BLE001 - reported to the parent, which retries
            res.update(ok=False, record=None, arrays=None, error=traceback.format_exc(limit=8))
        res["wall_seconds"] = time.perf_counter() - w0
        out.append(res)
    return out


def warm_up() -> None:
    """Import the heavy modules (SimPy, CasADi) once per worker process."""
    import cosim.control.controller  # noqa: F401
    import cosim.loop  # noqa: F401
