"""cosim: a discrete-event network-control co-simulator.

The analytical model (finite-blocklength rates, effective capacity, the
delay/loss bounds of the two queues in tandem, the stability inequality and
the network stage of P1) lives in :mod:`cosim.theory`; scenarios in
:mod:`cosim.scenario`; the packet engines in :mod:`cosim.engine`; the command
line in :mod:`cosim.cli`. The Python API (:mod:`cosim.api`):
:func:`load_scenario`, :func:`simulate`, :func:`bounds`, :func:`replay` and
:func:`validate`; bad input raises an :class:`InputError` (:mod:`cosim.errors`):
:class:`ScenarioError` (the scenario and the arguments), :class:`LogError` (a log file),
``StoreError`` (a validation store) or :class:`EngineError` (an engine that cannot run
the scenario).

The API names are imported on first use, so that ``import cosim`` (and the
command line's start, which installs its signal handlers first) stays light.
"""

from __future__ import annotations

from typing import Any

from cosim.errors import EngineError, InputError, LogError, ScenarioError
from cosim.version import __version__

__all__ = ["EngineError", "InputError", "LogError", "ScenarioError", "Simulation",
           "__version__", "bounds", "load_scenario", "replay", "simulate", "validate"]

_API = ("Simulation", "bounds", "load_scenario", "replay", "simulate", "validate")


def __getattr__(name: str) -> Any:
    if name in _API:
        from cosim import api

        return getattr(api, name)
    raise AttributeError(f"module 'cosim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
