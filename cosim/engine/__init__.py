"""The packet engines, as peers: the SimPy loop and the vectorised open-loop engine.

Both take a :class:`~cosim.spec.LoopSpec` and return a
:class:`~cosim.engine.result.RunResult`; :func:`run` dispatches, and
:func:`check` says beforehand whether an engine can run a spec, so that the
command line, the sweeps and the workers refuse the same things the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from cosim.engine.result import CellResult, RunResult
from cosim.errors import EngineError
from cosim.names import ENGINES
from cosim.spec import LoopSpec

__all__ = ["ENGINES", "CellResult", "EngineError", "RunResult", "check", "run", "run_cell"]


def check(spec: LoopSpec, engine: str = "simpy", *, log: bool = False) -> None:
    """Raise :class:`EngineError` (one line naming the key or option) unless ``engine``
    can run ``spec`` (``log``: with an MCAP log)."""
    if engine not in ENGINES:
        raise EngineError(f"--engine: must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "vector":
        from cosim.engine.vector import vector_ready

        if spec.sharing == "shared" and spec.name:
            raise EngineError("network.sharing: the vector engine cannot run links shared by "
                              "several loops ('shared'; use --engine simpy)")
        if log:
            raise EngineError("--out: the vector engine writes no log (use --engine simpy)")
        why = vector_ready(spec)
        if why is not None:
            raise EngineError(why)


def run(spec: LoopSpec, engine: str = "simpy", *, log: Any = None,
        progress: Callable[[float], None] | None = None) -> RunResult:
    """Simulate ``spec`` with ``engine`` ("simpy" or "vector"; see :func:`check`).

    ``log`` (SimPy only): a :class:`cosim.log.LogWriter`; ``progress``: called
    with the simulated time [s] now and then (SimPy only).
    """
    check(spec, engine, log=log is not None)
    if engine == "vector":
        from cosim.engine.vector import run_vector

        return run_vector(spec)
    from cosim.engine.loop import Loop

    return Loop(spec, log=log, progress=progress).run()


def run_cell(specs: Sequence[LoopSpec], engine: str = "simpy", *, log: Any = None,
             progress: Callable[[float], None] | None = None) -> CellResult:
    """Simulate every loop of a scenario (:func:`cosim.spec.loop_specs`) with ``engine``.

    The SimPy engine runs them in one environment (:class:`cosim.engine.cell.Cell`);
    the vector engine runs each loop on its own, which is the same under FDMA
    (every loop has its own links); it refuses ``network.sharing = "shared"``.
    """
    for spec in specs:
        check(spec, engine, log=log is not None)
    if engine == "vector":
        from cosim.engine.vector import run_vector

        return CellResult([run_vector(spec) for spec in specs])
    from cosim.engine.cell import Cell

    return Cell(specs, log=log, progress=progress).run()
