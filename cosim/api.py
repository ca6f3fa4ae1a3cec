"""The Python API: what the command line does, as functions for notebooks and scripts.

Units are SI throughout (s, bit, Hz, bit/s; docs/model.md section 1). Bad
input raises a :class:`cosim.InputError` (the error that ``cosim`` turns into
exit status 2, with the same one-line message, naming the dotted key or the
argument): :class:`cosim.ScenarioError` for the scenario, :class:`cosim.LogError`
for a log file, :class:`cosim.EngineError` for an engine that cannot run it.
Integers are ints or numpy integer scalars (not bools, not floats), numbers also
numpy floating scalars, lists also 1-D numpy arrays (:func:`cosim.scenario_values.plain`).

::

    import cosim

    sc = cosim.load_scenario("scenarios/paper-table1.toml", {"sensing.ks": 5})
    run = cosim.simulate(sc, seed=2)
    run.summary["loss_rate"], run.trajectory[-1]      # the dict of `cosim run --json`
    cosim.bounds(sc)["ks_knee"]                        # the dict of `cosim bounds --json`
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cosim.arguments import REPS, SEED, WORKERS, integer
from cosim.errors import ScenarioError
from cosim.jsonsafe import clean
from cosim.scenario import Overrides, Scenario, from_dict, load

__all__ = ["LoopRun", "Simulation", "bounds", "load_scenario", "replay", "simulate", "validate"]

ScenarioLike = Scenario | str | os.PathLike | Mapping[str, Any]


def load_scenario(source: ScenarioLike, overrides: Overrides = ()) -> Scenario:
    """A validated scenario from a TOML path, a nested dict (as TOML gives) or a Scenario.

    ``overrides``: a mapping of dotted keys to values (``{"sensing.ks": 12}``)
    or a list of ``--set`` strings (``["sensing.ks=12"]``).
    """
    if isinstance(source, Scenario):
        if not overrides:
            return source
        return source.with_overrides(overrides)
    if isinstance(source, Mapping):
        return from_dict(dict(source), overrides)
    return load(Path(source), overrides)


class LoopRun:
    """The arrays of one loop of a run (SI units).

    ``t`` (plant step times, s), ``trajectory`` (X_m per step, steps x n),
    ``commands`` (U_m applied per step); per link in ``delays[link]`` and
    ``departures[link]`` the delivered packets' delays and delivery times (s,
    delivery order); per closed round, in closing order, ``rounds`` (index j),
    ``cycle_times`` (s, NaN if lost) and ``lost``. ``result`` is the engine's
    :class:`~cosim.engine.RunResult`.
    """

    ARRAYS = ("t", "trajectory", "commands", "delays", "departures", "rounds", "cycle_times",
              "lost", "result")

    def __init__(self, result: Any) -> None:
        self.result = result
        self.trajectory: np.ndarray = np.asarray(result.trajectory)
        self.t: np.ndarray = np.arange(len(self.trajectory)) * result.spec.dt
        self.commands: np.ndarray = np.asarray(result.commands)
        self.delays: dict[str, np.ndarray] = dict(result.delays)
        self.departures: dict[str, np.ndarray] = dict(result.departures)
        rounds = result.rounds
        self.rounds: np.ndarray = rounds.j
        self.cycle_times: np.ndarray = rounds.cycle_time
        self.lost: np.ndarray = rounds.lost


class Simulation:
    """One simulated run (see :func:`simulate`).

    ``summary``: the dict of ``cosim run --json`` (NaN and inf as None).
    ``loops``: {name: :class:`LoopRun`} for a scenario with ``[[loops]]``; for
    one without, the arrays of :class:`LoopRun` are attributes of the
    simulation itself (``run.trajectory``, ``run.delays["uplink"]``, ...).
    """

    def __init__(self, cell: Any, summary: dict[str, Any]) -> None:
        self.summary = summary
        self.loops: dict[str, LoopRun] = {r.spec.name: LoopRun(r) for r in cell.results}
        self._single = self.loops.get("") if cell.single else None

    def __getattr__(self, name: str) -> Any:
        single = self.__dict__.get("_single")
        if single is not None and not name.startswith("_"):
            return getattr(single, name)
        if name in LoopRun.ARRAYS:
            raise AttributeError(f"{name}: a run of several loops has its arrays per loop, "
                                 f"in .loops[name] (names: {', '.join(self.loops)})")
        raise AttributeError(name)

    def __repr__(self) -> str:
        s = self.summary
        return (f"Simulation({s['mode']}, seed {s['seed']}, {s['duration']:g} s, "
                f"{len(self.loops)} loop(s), {s['rounds']} rounds, loss rate {s['loss_rate']})")


def simulate(scenario: ScenarioLike, *, seed: int | None = None,
             log: str | os.PathLike | None = None, engine: str = "simpy") -> Simulation:
    """Simulate a scenario at packet level (``cosim run``) and return a :class:`Simulation`.

    ``seed`` (an integer in 0..2^63 - 1) overrides ``run.seed``; ``log``: an MCAP file
    to write (``.mcap``), None for none; ``engine``: "simpy" or "vector" (open loop only, no log).
    """
    from cosim.runner import simulate_scenario

    sc = load_scenario(scenario)
    if seed is not None:
        seed = integer("seed", seed, SEED)
    out = None if log is None else str(log)
    if out is not None and not out.endswith(".mcap"):
        raise ScenarioError(f"log: the log file must end in .mcap, got {out!r}")
    cell = simulate_scenario(sc, seed=seed, out=out, engine=engine)
    summary = cell.summary()
    if out is not None:
        summary["log"] = out
    return Simulation(cell, clean(summary))


def bounds(scenario: ScenarioLike) -> dict[str, Any]:
    """The analytical model at a scenario: the dict of ``cosim bounds --json``."""
    from cosim.budget import bounds_report, loops_report

    sc = load_scenario(scenario)
    if sc.n_loops > 1:
        return clean(loops_report(sc))
    return clean(bounds_report(sc.loop_scenarios()[0][1]))


def replay(path: str | os.PathLike) -> dict[str, Any]:
    """A log's figures, from its messages: the dict of ``cosim replay --json``."""
    from cosim.log.replay import replay_log

    summary, _ = replay_log(str(path))
    return clean(summary)


def validate(scenario: ScenarioLike, *, reps: int, executor: str = "local",
             workers: int | None = None, scheduler: str | None = None,
             store: str | os.PathLike | None = None, engine: str = "simpy",
             report: str | os.PathLike | None = None) -> dict[str, Any]:
    """Monte Carlo validation (``cosim validate``): the dict of ``cosim validate --json``.

    ``reps`` replications (1..1000000) of every sweep point, on a local process pool
    (``workers`` 1..1024, default one per core; at most one per batch is started) or
    Dask (``scheduler`` address, or a LocalCluster); results go to the SQLite ``store`` (default
    ``runs/validate.sqlite``) and are reused when run again; ``report``: a
    folder for ``index.html`` and ``summary.md``.
    """
    from cosim.montecarlo.store import DEFAULT_STORE
    from cosim.montecarlo.sweep import validate as run_validation

    reps = integer("reps", reps, REPS)
    if workers is not None:
        workers = integer("workers", workers, WORKERS)
    sc = load_scenario(scenario)
    store = str(store) if store is not None else DEFAULT_STORE
    res = run_validation(sc, reps, executor=executor, workers=workers, scheduler=scheduler,
                         store=store, engine=engine, progress=False)
    if report is not None:
        from cosim.report.html import write_report

        write_report(store, str(report), scenario=res["scenario_hash"], reps=reps)
    return clean(res)
