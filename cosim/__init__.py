"""cosim: a discrete-event network-control co-simulator.

The analytical model (finite-blocklength rates, effective capacity, the
delay/loss bounds of the two queues in tandem, the stability inequality and
the network stage of P1) lives in :mod:`cosim.theory`; scenarios in
:mod:`cosim.scenario`; the packet engines in :mod:`cosim.engine`; the command
line in :mod:`cosim.cli`. The Python API (:mod:`cosim.api`):
:func:`load_scenario`, :func:`simulate`, :func:`bounds`, :func:`replay` and
:func:`validate`; bad input raises :class:`ScenarioError`.
"""

from cosim.api import Simulation, bounds, load_scenario, replay, simulate, validate
from cosim.errors import EngineError, ScenarioError
from cosim.version import __version__

__all__ = ["EngineError", "ScenarioError", "Simulation", "__version__", "bounds",
           "load_scenario", "replay", "simulate", "validate"]
