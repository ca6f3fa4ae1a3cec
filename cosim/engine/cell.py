"""A cell: several loops of one scenario in one SimPy environment (the SimPy engine).

Each loop is a :class:`~cosim.engine.loop.Loop` with its own sensors,
controller and actuator, and its own links (FDMA: its share of the band, from
the joint network stage) or, under ``network.sharing = "shared"``, the one
uplink and one downlink the cell builds for all of them
(:func:`cosim.engine.links.shared_links`). They share the clock, so their
events interleave in time as they would on one band, and a log gets every
loop's topics under ``/loop/<name>`` (a shared link's packets under
``/net/<link>/packet``, each with its ``loop``). ``[edge] cores = K``: one
``simpy.Resource`` of K cores for every loop's controller (not set: each
controller its own solver, as without it).
A scenario without ``[[loops]]`` is a cell of one loop, run exactly as that
loop alone. ``realtime``: a :class:`~cosim.engine.pacing.Pacer` paces the
run to wall time (it only sleeps). Times in s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import simpy

from cosim.engine.links import shared_links
from cosim.engine.loop import Loop
from cosim.engine.pacing import Pacer
from cosim.engine.result import CellResult
from cosim.engine.stepper import run_until
from cosim.spec import LoopSpec


class Cell:
    """The loops of ``specs`` in one environment, ready to :meth:`run`.

    ``log``: a :class:`cosim.log.LogWriter` or None; ``progress``: called with
    the simulated time [s] now and then (by the first loop); ``realtime``:
    simulated seconds per wall second (None: as fast as it goes).
    """

    def __init__(self, specs: Sequence[LoopSpec], *, log: Any = None,
                 progress: Callable[[float], None] | None = None,
                 realtime: float | None = None) -> None:
        if not specs:
            raise ValueError("a cell needs at least one loop")
        self.realtime = realtime
        self.env = simpy.Environment()
        first = specs[0]
        #: the edge server's cores shared by the controllers (None: unlimited)
        self.core = None if first.cores is None else simpy.Resource(self.env, first.cores)
        #: the shared (uplink, downlink), or None when every loop has its own
        self.links = shared_links(self.env, first) if (
            len(specs) > 1 and first.sharing == "shared") else None
        # the first loop alone reports progress and flushes the shared log (each second)
        self.loops = [Loop(s, env=self.env, log=log, progress=progress if i == 0 else None,
                           links=self.links, core=self.core,
                           flush_every=1.0 if i == 0 else math.inf)
                      for i, s in enumerate(specs)]

    def run(self) -> CellResult:
        """Simulate every loop to the end of the run and return their results."""
        clocks = [lp.start() for lp in self.loops]
        pacer = None if self.realtime is None else Pacer(self.env, self.realtime)
        w0 = time.perf_counter()
        until = clocks[0] if len(clocks) == 1 else self.env.all_of(clocks)
        if all(lp.lean for lp in self.loops):  # SimPy's loop inlined: the same events
            run_until(self.env, until)
        else:
            self.env.run(until=until)
        if pacer is not None:  # the last instant, too, no earlier than its wall time
            pacer.wait_until(self.env.now)
        wall = time.perf_counter() - w0
        return CellResult([lp.finish(wall) for lp in self.loops])

    def summary(self) -> dict[str, Any]:
        """The figures so far (for a run stopped by a signal)."""
        return CellResult([lp.result() for lp in self.loops]).summary()
