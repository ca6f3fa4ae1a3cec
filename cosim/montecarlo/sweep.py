"""``cosim validate``: N seeded replications of every sweep point, stored and judged.

:func:`validate` loads what the store already holds for the scenario, runs
only the missing (or previously failed) replications in batches on an
executor, writes each batch to the store as it completes, retries a failed
replication once (then records it as failed), and finally analyses every
point (:func:`cosim.montecarlo.analysis.analyse_point`).

Seeds: replication ``r`` of point ``i`` runs with root seed
:func:`replication_seed` ``(run.seed, i, r)``, from
``numpy.random.SeedSequence(run.seed, spawn_key=(i, r))``, so results depend
neither on the executor, the number of workers, the batching nor the order
of completion. With ``seeding = "common"`` (used by ``tools/reproduce_paper.py``)
replication ``r`` of every point runs with root seed ``run.seed + r`` instead
(:func:`common_seed`): common random numbers across the points, so that
differences between points are not seed noise. A store refuses to mix the two:
a stored replication whose seed is not the one the sweep would use raises
ValueError.

Engines: ``engine = "vector"`` runs the replications of open-loop scenarios on
the vectorised engine (:mod:`cosim.engine.vector`),
which gives the very same records and arrays as the SimPy loop (up to
``wall_*`` fields). The engine is therefore not part of a stored replication's
key (scenario digest, point, rep): a store filled by one engine is reused by
the other.

Several loops (docs/model.md section 3.10): a point whose scenario runs several
loops runs the whole cell once per replication and is judged loop by loop, every
verdict with a ``loop`` field (:mod:`cosim.montecarlo.loops`); its ``predicted``
and ``measured`` are keyed by loop name and it has ``n_loops``. Points may differ
in their number of loops (a sweep over ``loops.<name>.count``); a point of one
loop is judged, stored and printed exactly as a scenario without ``[[loops]]``.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cosim.engine import check
from cosim.errors import EngineError, StoreError
from cosim.jsonsafe import clean
from cosim.montecarlo.analysis import analyse_point
from cosim.montecarlo.executors import make_executor
from cosim.montecarlo.model import point_model
from cosim.montecarlo.store import DEFAULT_STORE, Store
from cosim.montecarlo.worker import FAIL_ENV, parse_fail_spec
from cosim.progress import ProgressBar
from cosim.scenario import Scenario
from cosim.spec import loop_specs
from cosim.version import __version__

#: attempts per replication that raised: the first and one retry
MAX_ATTEMPTS = 2
#: a worker process that dies takes the batches running beside it down with it, so a
#: replication caught in a dead worker's batch is tried up to this many times
MAX_BREAKS = 3
#: most replications in one batch
MAX_BATCH = 8


def replication_seed(root: int, point: int, rep: int) -> int:
    """The root seed (63-bit int) of replication ``rep`` of sweep point ``point``."""
    ss = np.random.SeedSequence(int(root), spawn_key=(int(point), int(rep)))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def common_seed(root: int, point: int, rep: int) -> int:
    """The root seed of replication ``rep`` of any point with common random numbers."""
    return int(root) + int(rep)


#: seeding name -> seed of (run.seed, point, rep)
SEEDINGS: dict[str, Callable[[int, int, int], int]] = {
    "spawn": replication_seed, "common": common_seed}


def auto_batch_size(n_tasks: int, workers: int) -> int:
    """Replications per batch: about eight batches per worker (so that the last
    batches balance the load), at most MAX_BATCH."""
    return max(1, min(MAX_BATCH, math.ceil(n_tasks / max(1, 8 * workers))))


def workers_to_start(asked: int, batches: int) -> int:
    """Worker processes [1] to start for ``batches`` batches when ``asked`` were asked for:
    one per batch at most (a process with no batch to run is only start-up cost; a pool
    of ``--workers 100000`` forked that many), none without a batch."""
    return max(0, min(asked, batches))


class CountProgress(ProgressBar):
    """Replications done of a sweep, on stderr (terminal only)."""

    def __init__(self, total: int, label: str = "validate", enabled: bool | None = None) -> None:
        super().__init__(label, enabled=enabled)
        self.total = total

    def update(self, done: int, reused: int, failed: int) -> None:
        """Redraw with ``done`` of ``total`` replications finished."""
        self.draw(done / self.total if self.total else 1.0,
                  f"{done}/{self.total} replications ({reused} reused, {failed} failed) "
                  f"{self.elapsed:6.1f} s", force=done == self.total)


def prepare(sc: Scenario) -> list[tuple[dict[str, Any], Scenario]]:
    """The sweep points of ``sc``: (overrides, scenario of the point)."""
    return [(ov, sc.with_overrides(ov) if ov else sc) for ov in sc.sweep_points()]


def validate(
    sc: Scenario,
    reps: int,
    *,
    executor: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    store: str = DEFAULT_STORE,
    batch_size: int | None = None,
    progress: bool | None = None,
    on_batch: Callable[[int], None] | None = None,
    engine: str = "simpy",
    seeding: str = "spawn",
) -> dict[str, Any]:
    """Run (or resume) the validation of ``sc`` with ``reps`` replications per point.

    Returns the ``cosim validate --json`` object: ``scenario_hash``, ``store``,
    ``replications`` (ok replications now stored for the requested set),
    ``reused`` (of those, how many were already stored), ``failed``
    (replications recorded as failed after their retry), ``retried``, ``ran``,
    ``executor``, ``workers`` (the worker processes started: at most one per batch, 0
    with nothing to run), ``workers_asked`` (``workers`` as given, default
    ``os.cpu_count()``), ``batches`` (run, retries aside), ``wall_seconds`` (all of it),
    ``wall_startup_seconds``
    (starting the pool or cluster) and ``points`` (per point:
    ``overrides``, ``replications``, ``failed``, ``predicted``, ``measured``,
    ``verdicts``) and ``engine``. ``on_batch(n_stored)`` is called after each stored
    batch. ``engine``: ``"simpy"`` or ``"vector"`` (open-loop points only; ValueError
    naming ``run.mode`` otherwise). ``seeding``: ``"spawn"`` (:func:`replication_seed`)
    or ``"common"`` (:func:`common_seed`), see the module docstring.
    """
    if reps < 1:
        raise ValueError("reps must be >= 1")
    if seeding not in SEEDINGS:
        raise ValueError(f"seeding must be one of {', '.join(SEEDINGS)}, got {seeding!r}")
    seed_of = SEEDINGS[seeding]
    w0 = time.perf_counter()
    fail_text = os.environ.get(FAIL_ENV, "")
    parse_fail_spec(fail_text)  # refuse a malformed hook before anything runs
    points = prepare(sc)
    for ov, psc in points:  # refuse what the engine cannot run before anything runs
        try:
            for spec in loop_specs(psc):
                check(spec, engine)
        except EngineError as exc:
            raise EngineError(f"{exc}{f' at sweep point {ov}' if ov else ''}") from None
    digest = sc.digest()
    root = int(sc["run"]["seed"])
    with Store(store) as st:
        # the stored model of a point wins (its replications were counted against it); a new
        # point's model goes through JSON as the stored one would
        stored = {p["point"]: p["model"] for p in st.points(digest)}
        models = [stored[i] if i in stored else json.loads(json.dumps(clean(point_model(psc))))
                  for i, (_ov, psc) in enumerate(points)]
        status = st.statuses(digest)
        _check_seeds(st, digest, len(points), root, seed_of)
        todo: dict[int, list[int]] = {}
        reused = 0
        for i in range(len(points)):
            for r in range(reps):
                if status.get((i, r)) == "ok":
                    reused += 1
                else:
                    todo.setdefault(i, []).append(r)
        n_todo = sum(len(v) for v in todo.values())
        total = reps * len(points)
        counts = {"ran": 0, "failed": 0, "retried": 0}
        bar = CountProgress(total, enabled=progress)
        bar.update(reused, reused, 0)
        kind = executor
        asked = int(workers or os.cpu_count() or 1)
        size = batch_size or auto_batch_size(n_todo, asked)
        payloads = [_payload(points[i][1], models[i], i,
                             [(r, seed_of(root, i, r), 1) for r in rs[k:k + size]],
                             fail_text, engine)
                    for i, rs in todo.items() for k in range(0, len(rs), size)]
        n_workers = workers_to_start(asked, len(payloads))
        t_start = 0.0
        if n_todo:
            t0 = time.perf_counter()
            ex = make_executor(kind, n_workers, scheduler)  # may fail: nothing written yet
            t_start = time.perf_counter() - t0
            try:
                st.put_scenario(digest, sc.source, sc.to_json(),
                                [(ov, m) for (ov, _psc), m in zip(points, models, strict=True)])
                _drive(ex, payloads, st, digest, counts, bar, reused, on_batch)
            except BaseException:
                ex.close(abort=True)
                bar.close()
                raise
            ex.close()
        bar.close()
        st_now = st.statuses(digest)
        done = sum(1 for i in range(len(points)) for r in range(reps)
                   if st_now.get((i, r)) == "ok")
        failed = sum(1 for i in range(len(points)) for r in range(reps)
                     if st_now.get((i, r)) == "failed")
        out_points = []
        for i, (ov, _psc) in enumerate(points):
            rows = st.records(digest, i, reps)
            summary = analyse_point(models[i], rows)
            summary["overrides"] = ov
            summary["failed"] = sum(1 for r in range(reps) if st_now.get((i, r)) == "failed")
            out_points.append(summary)
    return {
        "scenario": sc.source,
        "scenario_hash": digest,
        "store": str(store),
        "reps": reps,
        "replications": done,
        "reused": reused,
        "failed": failed,
        "retried": counts["retried"],
        "ran": counts["ran"],
        "executor": kind,
        "engine": engine,
        "workers": n_workers,
        "workers_asked": asked,
        "batches": len(payloads),
        "wall_seconds": time.perf_counter() - w0,
        "wall_startup_seconds": t_start,
        "points": out_points,
    }


def _check_seeds(st: Store, digest: str, n_points: int, root: int,
                 seed_of: Callable[[int, int, int], int]) -> None:
    """StoreError if a stored ok replication of ``digest`` ran with another seed."""
    for i in range(n_points):
        for rec, _ in st.records(digest, i, with_arrays=False):
            if rec.get("cosim_version") != __version__:
                continue  # stale: it is run again
            want = seed_of(root, i, int(rec["rep"]))
            if int(rec["seed"]) != want:
                raise StoreError(
                    f"{st.path}: replication {rec['rep']} of point {i} is stored with seed "
                    f"{rec['seed']}, this sweep's seeding gives {want}; use another store")


def _payload(psc: Scenario, model: dict[str, Any], point: int, tasks: list[tuple[int, int, int]],
             fail_text: str, engine: str = "simpy") -> dict[str, Any]:
    return {"scenario": psc.to_json(), "model": model, "point": point,
            "tasks": [list(t) for t in tasks], "fail": fail_text, "engine": engine}


def _drive(ex: Any, payloads: list[dict[str, Any]], st: Store, digest: str,
           counts: dict[str, int], bar: CountProgress, reused: int,
           on_batch: Callable[[int], None] | None) -> None:
    """Submit every batch, retry failures, store each finished batch as one transaction.

    A replication that raised is retried once (MAX_ATTEMPTS); one whose batch
    was lost with its worker process up to MAX_BREAKS times. The attempt
    number sent to the worker counts both.
    """
    in_flight: dict[Any, dict[str, Any]] = {}
    errors: dict[tuple[int, int], int] = {}
    breaks: dict[tuple[int, int], int] = {}
    for p in payloads:
        in_flight[ex.submit(p)] = p
    finished = reused
    while in_flight:
        for h in ex.wait(list(in_flight), timeout=0.5):
            payload = in_flight.pop(h)
            try:
                outcomes = ex.result(h)
                lost = False
            except Exception as exc:  # the worker died: no task of the batch has a result
                ex.recover(h)
                lost = True
                outcomes = [{"point": payload["point"], "rep": rep, "seed": seed,
                             "attempt": attempt, "ok": False, "record": None, "arrays": None,
                             "error": f"batch lost with its worker: {exc!r}",
                             "wall_seconds": 0.0}
                            for rep, seed, attempt in payload["tasks"]]
            final = []
            for o in outcomes:
                key = (o["point"], o["rep"])
                if not o["ok"]:
                    tally = breaks if lost else errors
                    tally[key] = tally.get(key, 0) + 1
                give_up = errors.get(key, 0) >= MAX_ATTEMPTS or breaks.get(key, 0) >= MAX_BREAKS
                if o["ok"] or give_up:
                    final.append(o)
                    counts["ran" if o["ok"] else "failed"] += 1
                else:
                    counts["retried"] += 1
                    retry = dict(payload, tasks=[[o["rep"], o["seed"], o["attempt"] + 1]])
                    in_flight[ex.submit(retry)] = retry
            if final:
                st.put_outcomes(digest, final)
                finished += len(final)
                if on_batch is not None:
                    on_batch(finished)
            bar.update(finished, reused, counts["failed"])
