"""The edge controller of the closed loop: fuse, solve P1, send the command packet.

One solver used in sequence (docs/model.md section 3): when several rounds are
ready, the newest is solved and older ones are skipped (lost, ``stale``); a
round with no delivered sample sends nothing and is lost. The entries k < d
of a sequence (commands that cannot arrive in time) are fixed to the
previous sequence's commands for those steps. With an edge server of K
cores shared by several loops (``[edge] cores``), a controller holds a core
for each solve's compute delay; the rounds ready meanwhile queue FIFO for the
cores, and the newest-round rule applies once a core is taken. Times in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import simpy

from cosim import events
from cosim.control.estimator import KalmanEstimator, MeanEstimator
from cosim.control.exact import ExactControlStage
from cosim.control.joint import JointStage
from cosim.control.p1 import ControlStage

if TYPE_CHECKING:
    from cosim.round import Round
    from cosim.spec import LoopSpec

#: the allocation fields logged with every solve (``/control/p1``)
ALLOC_KEYS = ("W_u", "W_d", "eps_u", "eps_d", "eps_c", "D_u_max", "D_d_max", "C_u", "C_d",
              "lambda_u", "lambda_d")


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class ControllerPort:
    """All the controller may do to its loop (the loop never shows it more).

    ``env``: the simulation clock (``now``, ``process``, ``timeout``);
    ``send_command(round, u_sequence)``: put the round's command packet on the
    downlink now; ``lose(round, reason)``: the round's command will never arrive;
    ``apply_allocation(W_u, W_d, D_u_max, D_d_max)``: bandwidths [Hz] from the
    next frame, deadlines [s] for packets enqueued from now; ``count(status)``:
    one P1 outcome, for the loop's counters; ``log``: the log writer or None;
    ``core``: the edge server's cores (a ``simpy.Resource`` shared by the loops'
    controllers), or None for unlimited (every controller its own solver).
    """

    env: simpy.Environment
    send_command: Callable[[Round, list[float]], None]
    lose: Callable[[Round, str], None]
    apply_allocation: Callable[[float, float, float, float], None]
    count: Callable[[str], None]
    log: Any = None
    core: simpy.Resource | None = None


class EdgeController:
    """The controller of the loop ``spec`` (closed loop), acting through ``port``."""

    def __init__(self, spec: LoopSpec, port: ControllerPort) -> None:
        self.port = port
        self.dt = spec.dt
        self.horizon = spec.horizon
        ctl = spec.control
        # the joint P1 always solves with IPOPT
        exact = ctl.solver == "exact" and ctl.p1 != "joint"
        #: the solver named in every /control/p1 message
        self.solver = "exact" if exact else "ipopt"
        self.stage = (ExactControlStage if exact else ControlStage)(
            spec.at, spec.bt, ctl.P, ctl.R, s=ctl.S,
            p_l=None if isinstance(ctl.lyapunov, str) else ctl.lyapunov,
            horizon=spec.horizon, stability_constraint=ctl.stability_constraint,
            slack_penalty=ctl.slack_penalty, x_floor=ctl.x_floor,
            **({"u_min": ctl.u_min, "u_max": ctl.u_max} if ctl.bounded else {}))
        self.inputs = spec.inputs
        if ctl.estimator == "kalman":
            self.estimator: MeanEstimator | KalmanEstimator = KalmanEstimator(
                spec.sigma, spec.at, spec.bt)
        else:
            self.estimator = MeanEstimator(spec.sigma)
        self.ideal = spec.ideal
        a = spec.alloc
        self.net_model = spec.net_model
        self.eps_c = 0.0 if self.ideal else float(a.eps_c)
        self.compute_delay = ctl.compute_delay
        self.frame_d = 0.0 if self.ideal else self.net_model.downlink.frame_time(a.W_d)
        self.status = spec.alloc_status  # "optimal" or "infeasible_fallback"
        #: the allocation in force (logged with every solve); the joint P1 changes it
        self.alloc = {**a.as_dict(ALLOC_KEYS), "eps_c": self.eps_c}
        self.joint = None
        if ctl.p1 == "joint" and not self.ideal and self.status == "optimal":
            self.joint = JointStage(self.stage, self.net_model, a)
        self.pending: list[Round] = []
        self.busy = False
        self.prev_m: int | None = None
        self.prev_seq: np.ndarray | None = None
        self.last_solved_m: int | None = None
        self.last_solved_j: int | None = None
        #: per solve: (round, slack [J], J, status, wall_solve_ms)
        self.solves: list[tuple[int, float, float, str, float]] = []

    @property
    def p_l(self) -> np.ndarray:
        """The Lyapunov matrix P_L of Theorem 3 (n x n, units of the cost)."""
        return np.asarray(self.stage.p_l, dtype=float)

    # -- what the controller believes the device applies -------------------------------------
    def planned(self, m: int) -> float | np.ndarray:
        """The previous sequence's command for plant step ``m`` (0 where it has none):
        a number for one input, m numbers for m inputs."""
        if self.inputs > 1:
            if self.prev_seq is None:
                return np.zeros(self.inputs)
            k = m - self.prev_m
            return self.prev_seq[k].copy() if 0 <= k < len(self.prev_seq) else \
                np.zeros(self.inputs)
        if self.prev_seq is None:
            return 0.0
        k = m - self.prev_m
        return float(self.prev_seq[k]) if 0 <= k < len(self.prev_seq) else 0.0

    # -- events ---------------------------------------------------------------------------------
    def on_ready(self, rnd: Round) -> None:
        """Round ``rnd`` has all its samples delivered or dropped."""
        if not rnd.samples:
            self._log_skipped(rnd)
            self.port.lose(rnd, "no samples")
            return
        self.pending.append(rnd)
        if not self.busy:
            self.busy = True
            self.port.env.process(self._serve() if self.port.core is None
                                  else self._serve_on_core(self.port.core))

    def _serve(self):
        env = self.port.env
        yield events.at_phase(env, 0.0, events.CONTROLLER)
        while self.pending:
            yield from self._solve_newest()
        self.busy = False

    def _solve_newest(self):
        """Solve the newest pending round; the older ones (and any already superseded) are
        stale and lost."""
        newest = max(self.pending, key=lambda r: r.j)
        last = self.last_solved_j
        for rnd in self.pending:
            if rnd is not newest or (last is not None and rnd.j <= last):
                self._log_skipped(rnd)
                self.port.lose(rnd, "stale")
        self.pending = []
        if last is None or newest.j > last:
            yield from self._solve(newest)

    def _serve_on_core(self, core: simpy.Resource):
        """:meth:`_serve` on a shared edge server: each solve waits FIFO for one of the
        cores and holds it until its command is sent (its compute delay)."""
        env = self.port.env
        yield events.at_phase(env, 0.0, events.CONTROLLER)
        while self.pending:
            req = core.request()
            yield req
            yield events.at_phase(env, 0.0, events.CONTROLLER)  # keep the order of the instant
            yield from self._solve_newest()
            core.release(req)
        self.busy = False

    def _solve(self, rnd: Round):
        port = self.port
        env = port.env
        xhat, noise_var = self.estimator.update(rnd.samples, rnd.m, self.planned)
        delay = self.compute_delay
        # the command leaves after the compute delay; a measured one is known only afterwards
        known = 0.0 if delay == "measured" else float(delay)
        d = self._committed(env.now + known, rnd)
        u_fixed = [self.planned(rnd.m + k) for k in range(d)]
        shift = 1 if self.last_solved_m is None else max(1, rnd.m - self.last_solved_m)
        if self.joint is not None:
            res = self.joint.solve(xhat, noise_var, d, u_fixed)
            if res.status != "solver_fallback":
                self._apply(res)
        else:
            res = self.stage.solve(xhat, self.eps_c, noise_var, d, u_fixed, shift=shift)
        self.last_solved_m = rnd.m
        self.last_solved_j = rnd.j
        wait = res.wall_solve_ms / 1e3 if delay == "measured" else float(delay)
        if wait > 0:
            yield env.timeout(wait)
            yield events.at_phase(env, 0.0, events.CONTROLLER)  # keep the order of the instant
        status = res.status
        if status != "solver_fallback" and self.status == "infeasible_fallback":
            status = "infeasible_fallback"
        port.count(status)
        self.solves.append((rnd.j, res.slack, res.J, status, res.wall_solve_ms))
        seq = np.asarray(res.u_sequence, dtype=float)
        self.prev_m, self.prev_seq = rnd.m, seq
        if port.log is not None:
            self._log(rnd, xhat, seq, res, status)
        port.send_command(rnd, seq.tolist())

    def _apply(self, res) -> None:
        """Put the joint P1's allocation in force: bandwidths from the next frame on,
        deadlines for packets enqueued from now on."""
        self.port.apply_allocation(res.W_u, res.W_d, res.D_u_max, res.D_d_max)
        self.eps_c = res.eps_c
        self.frame_d = self.net_model.downlink.frame_time(res.W_d)
        self.alloc.update(W_u=res.W_u, W_d=res.W_d, eps_u=res.eps_u, eps_d=res.eps_d,
                          eps_c=res.eps_c, D_u_max=res.D_u_max, D_d_max=res.D_d_max,
                          C_u=res.C_u, C_d=res.C_d)

    def _committed(self, t_send: float, rnd: Round) -> int:
        """d: commands of round ``rnd`` that cannot arrive before their step starts."""
        if self.ideal:
            return 0
        x = (t_send - rnd.t_sense + self.frame_d) / self.dt
        return min(self.horizon, max(0, math.ceil(x - 1e-9)))

    # -- log ------------------------------------------------------------------------------------
    def _alloc_fields(self) -> dict:
        a = dict(self.alloc)
        a["D_u_max"], a["D_d_max"] = _finite(a["D_u_max"]), _finite(a["D_d_max"])
        return a

    def _log(self, rnd: Round, xhat: np.ndarray, seq: np.ndarray, res, status: str) -> None:
        t = self.port.env.now
        self.port.log.write("/control/p1", t, {
            "t": t, "round": rnd.j, "xhat": xhat.tolist(), "n_samples": len(rnd.samples),
            "u_sequence": seq.tolist(), **self._alloc_fields(), "J": res.J, "slack": res.slack,
            "status": status, "iterations": res.iterations, "wall_solve_ms": res.wall_solve_ms,
            "solver": self.solver})

    def _log_skipped(self, rnd: Round) -> None:
        port = self.port
        port.count("skipped")
        if port.log is None:
            return
        t = port.env.now
        port.log.write("/control/p1", t, {
            "t": t, "round": rnd.j, "xhat": None, "n_samples": len(rnd.samples),
            "u_sequence": None, **self._alloc_fields(), "J": None, "slack": None,
            "status": "skipped", "iterations": None, "wall_solve_ms": None,
            "solver": self.solver})
