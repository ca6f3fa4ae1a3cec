"""What an engine returns: a run's counters, per-packet delays, closed rounds and trajectory.

Both engines fill a :class:`RunResult`; its :meth:`~RunResult.summary` is the
dict of ``cosim run --json`` (docs/model.md section 4) and the Monte Carlo
worker reduces it to a record, so neither re-derives what the engine decided.
Times in s, data in bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cosim.names import LINKS
from cosim.spec import LoopSpec
from cosim.summary import (
    combine_loops,
    link_summary,
    loop_summary,
    settling_signal,
    settling_time,
)
from cosim.theory import PREDICTED_KEYS


@dataclass(frozen=True)
class LinkCounts:
    """Packets put on a link, and how many were delivered, dropped or still queued at the end."""

    arrived: int
    delivered: int
    dropped: int
    queued: int


@dataclass(frozen=True)
class ClosedRounds:
    """The rounds a run closed, in closing order (one entry per round).

    ``j``: round index; ``cycle_time``: command delivery minus t_j [s], NaN if
    lost; ``lost``: the command never arrived; ``any_drop``: one of its packets
    (a sample or the command) was dropped; ``t_applied``: first use of one of its
    commands [s], NaN if none (the vector engine models no actuator: all NaN).
    """

    j: np.ndarray
    cycle_time: np.ndarray
    lost: np.ndarray
    any_drop: np.ndarray
    t_applied: np.ndarray


class RunResult:
    """One run of one loop (see the module docstring).

    ``delays[link]``, ``departures[link]``, ``departed_bits[link]``: the delivered
    packets' delays, delivery times and sizes, in delivery order.
    ``cycle_delivered``: the delivered rounds' cycle times in closing order;
    ``n_rounds``, ``n_lost``, ``n_any_drop``: counts over the closed rounds;
    :attr:`rounds` lists them (computed on first use where an engine defers it).
    ``trajectory``: X_m per plant step, (steps + 1, n); ``commands``: U_m.
    ``solves``: per P1 solve (round, slack [J], J, status, wall_solve_ms);
    ``p_l``: the Lyapunov matrix of Theorem 3 (None in open loop).
    """

    def __init__(self, spec: LoopSpec, *, counts: dict[str, LinkCounts],
                 delays: dict[str, np.ndarray], departures: dict[str, np.ndarray],
                 departed_bits: dict[str, np.ndarray], cycle_delivered: np.ndarray,
                 n_rounds: int, n_lost: int, n_any_drop: int,
                 rounds: ClosedRounds | Callable[[], ClosedRounds], rounds_unresolved: int,
                 trajectory: np.ndarray, commands: np.ndarray, p1_status: dict[str, int],
                 solves: list[tuple[int, float, float, str, float]],
                 p_l: np.ndarray | None, wall_seconds: float) -> None:
        self.spec = spec
        self.counts = counts
        self.delays = delays
        self.departures = departures
        self.departed_bits = departed_bits
        self.cycle_delivered = cycle_delivered
        self.n_rounds = n_rounds
        self.n_lost = n_lost
        self.n_any_drop = n_any_drop
        self._rounds = rounds
        self.rounds_unresolved = rounds_unresolved
        self.trajectory = trajectory
        self.commands = commands
        self.p1_status = p1_status
        self.solves = solves
        self.p_l = p_l
        self.wall_seconds = wall_seconds

    @property
    def rounds(self) -> ClosedRounds:
        """The closed rounds in closing order."""
        if callable(self._rounds):
            self._rounds = self._rounds()
        return self._rounds

    def summary(self) -> dict[str, Any]:
        """The run's figures: the dict of ``cosim run --json``."""
        sp = self.spec
        links = {name: link_summary(self.delays[name], c.arrived, c.delivered, c.dropped,
                                    c.queued)
                 for name, c in self.counts.items()}
        n, n_lost, n_drop = self.n_rounds, self.n_lost, self.n_any_drop
        loop = loop_summary(self.cycle_delivered, n, n_lost, n_drop)
        loop["rounds_unresolved"] = self.rounds_unresolved  # still in flight at the end
        traj = self.trajectory
        settling = math.nan
        if sp.closed:
            settling = settling_time(np.arange(len(traj)) * sp.dt,
                                     settling_signal(sp.plant_model, traj))
        return {
            "mode": sp.mode,
            "seed": sp.seed,
            "duration": sp.duration,
            **loop,
            "final_state": [float(v) for v in traj[-1]] if len(traj) else list(sp.x0),
            "settling_time": settling,
            "p1_status": dict(self.p1_status),
            "packets": {k: v["arrived"] for k, v in links.items()},
            "links": links,
            "predicted": {**sp.alloc.as_dict(PREDICTED_KEYS), "allocation": sp.alloc_status},
            "wall_seconds": self.wall_seconds,
        }


class CellResult:
    """The results of every loop of a run (one for a scenario without ``[[loops]]``).

    :meth:`summary` is ``cosim run --json``: the loop's own summary for one
    loop; for several, ``loops`` = {name: that loop's summary} with the totals
    beside it (rounds and losses summed, the worst loop's loss rate, packets
    per link summed, P1 statuses summed).
    """

    def __init__(self, results: list[RunResult]) -> None:
        self.results = results

    @property
    def single(self) -> bool:
        """True for the one loop of a scenario without ``[[loops]]``."""
        return len(self.results) == 1 and not self.results[0].spec.name

    def summary(self) -> dict[str, Any]:
        """The run's figures (see the class docstring)."""
        if self.single:
            return self.results[0].summary()
        per = {r.spec.name: r.summary() for r in self.results}
        return {**combine_loops(per, LINKS), "wall_seconds": self.results[0].wall_seconds}
