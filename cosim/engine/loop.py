"""The SimPy engine: one control loop wired into a SimPy environment.

Plant steps m at m T_d, sensing rounds j at j T_s (T_s = r T_d), the uplink
and downlink :mod:`cosim.network.link` queues, the edge controller (closed
loop) or the fixed-allocation releaser (open loop), and the actuator. Events
at one instant follow the order of :mod:`cosim.events`. Every message of
docs/model.md section 4 goes to the :class:`~cosim.log.LogWriter` if one is
given. Everything the loop needs comes from its :class:`~cosim.spec.LoopSpec`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import simpy

from cosim import events
from cosim.control.controller import ControllerPort, EdgeController
from cosim.engine.actuator import LazyActuator
from cosim.engine.lean import LeanPath
from cosim.engine.links import LinkShare, build_link
from cosim.engine.result import ClosedRounds, LinkCounts, RunResult
from cosim.engine.sources import PoissonSource
from cosim.engine.stepper import run_until
from cosim.log.loop_log import LoopLog
from cosim.names import LINKS
from cosim.network.packet import Packet
from cosim.round import BareRound, Round
from cosim.spec import LinkSpec, LoopSpec, resolve_deadline

INF = math.inf
_isfinite = math.isfinite


class Loop:
    """The loop of ``spec``, ready to :meth:`run`.

    ``log``: a :class:`cosim.log.LogWriter` or None, flushed (chunk closed and
    fsynced) every ``flush_every`` wall-clock seconds so that a killed process
    loses at most that much; ``progress``: called with the simulated time (s)
    now and then.

    :meth:`run` returns a :class:`~cosim.engine.result.RunResult`; during the
    run the loop keeps ``delays[link]`` and ``departures[link]`` (delivered
    packets' delays and delivery times, s, in delivery order),
    ``departed_bits[link]``, ``trajectory`` (X_m per plant step), ``commands``
    (U_m per step: a number, or m of them) and per closed round (in closing order) ``cycle_rounds``,
    ``cycle_times``, ``cycle_lost``, ``cycle_any_drop`` and ``cycle_applied``
    (s, None if never applied).

    ``links``: the (uplink, downlink) a cell shares among its loops
    (``network.sharing = "shared"``; :mod:`cosim.engine.links`), None for the
    loop's own; their packets are logged to ``/net/<link>/packet`` with a
    ``loop`` field. ``core``: the ``simpy.Resource`` of the edge server's cores
    shared by the cell's controllers (None: unlimited).

    An open-loop loop without a log runs lean (``lean``, None: then; False:
    never): the plant rests and every command is zero, so sensor noise is not
    drawn and the actuator is evaluated only at the steps where its choice can
    change (:class:`~cosim.engine.actuator.LazyActuator`), its FIFO frame links are
    :class:`~cosim.network.fixed_link.FixedFrameLink` and its callbacks those of
    :class:`~cosim.engine.lean.LeanPath` (docs/model.md section 3.9); the results are
    the same as with the per-step clock.
    """

    def __init__(self, spec: LoopSpec, *, log: Any = None,
                 progress: Callable[[float], None] | None = None,
                 flush_every: float = 1.0, env: simpy.Environment | None = None,
                 links: tuple[Any, Any] | None = None,
                 core: simpy.Resource | None = None, lean: bool | None = None) -> None:
        self.spec = spec
        #: where link packets are logged, and the ``loop`` field they carry (shared links)
        self._net_log, self._net_loop = log, spec.name if links is not None else None
        if log is not None and spec.name:  # one of several loops: its topics under /loop/<name>
            log = LoopLog(log, spec.name)
        if links is None:
            self._net_log = log
        self.log = log
        self.progress = progress
        self.flush_every = flush_every
        self.env = env if env is not None else simpy.Environment()
        self.closed = spec.closed
        self.duration = spec.duration
        self.dt = spec.dt
        self.period = spec.period
        self.ratio = spec.ratio
        self.steps = spec.steps
        #: times closer than this [s] count as the same instant for the actuator
        self.simultaneous = 1e-9 * self.dt
        self.ks = spec.ks
        self.sigma = spec.sigma
        self.horizon = spec.horizon
        self.x = np.array(spec.x0, dtype=float)
        #: m, values per command; one input keeps U a float (and the log a number)
        self.inputs = spec.inputs
        self.u: float | np.ndarray = 0.0 if self.inputs == 1 else np.zeros(self.inputs)
        ctl = spec.control
        #: the actuator's limits (None: none), [input units]
        self.u_box = (ctl.u_min, ctl.u_max) if ctl.bounded else None
        #: open loop, no log: no sensor noise, no per-step clock event
        self.lean = not self.closed and log is None and lean is not False
        if links is None:
            self.uplink = self._make_link(spec.uplink, self._uplink_depart)
            self.downlink = self._make_link(spec.downlink, self._downlink_depart)
        else:
            self.uplink = LinkShare(links[0], self._uplink_depart)
            self.downlink = LinkShare(links[1], self._downlink_depart)
        self.sensor_rngs = [spec.rng("sensor", i) for i in range(self.ks)]
        self.rounds: dict[int, Round | BareRound] = {}  # bare: the lean path's (round.py)
        self.cycle_times: list[float | None] = []
        self.cycle_lost: list[bool] = []
        self.cycle_any_drop: list[bool] = []
        self.cycle_rounds: list[int] = []  # round index of each closed round, in close order
        self.cycle_applied: list[float | None] = []  # first time one of its commands was used
        self.delays: dict[str, list[float]] = {k: [] for k in LINKS}
        self.departures: dict[str, list[float]] = {k: [] for k in LINKS}
        self.departed_bits: dict[str, list[float]] = {k: [] for k in LINKS}
        self.trajectory: list[list[float]] = []
        self.commands: list[Any] = []
        self.delivered_rounds: list[Round] = []  # commands at the device, oldest first
        self.actuator = spec.control.actuator
        self.p1_status: dict[str, int] = {}
        self.controller: EdgeController | None = None
        self.on_ready: Callable[[Round], None] = self._release_open_loop
        self._last_flush = time.perf_counter()
        if self.closed:
            self.controller = EdgeController(spec, ControllerPort(
                env=self.env, send_command=self.send_command, lose=self.lose,
                apply_allocation=self._apply_allocation, count=self._count_status,
                log=log, core=core))
            self.on_ready = self.controller.on_ready
        self.wall_seconds = math.nan
        #: open loop: the zero commands every round sends (one read-only sequence)
        self._zeros: Any = [0.0] * self.horizon if self.inputs == 1 else \
            np.zeros((self.horizon, self.inputs))
        self._act = LazyActuator(
            self._close_round, steps=self.steps, dt=self.dt, lag=self.simultaneous,
            horizon=self.horizon, ratio=self.ratio,
            fresh=self.actuator != "buffer") if self.lean else None
        #: the lean path's callbacks, in place of the general ones
        self._lean = LeanPath(self) if self.lean else None
        if self._lean is not None:
            self.uplink.on_depart = self._lean.uplink_depart
            self.downlink.on_depart = self._lean.downlink_depart
            self._act.close = self._lean.close

    # -- construction -----------------------------------------------------------------------
    def _make_link(self, ls: LinkSpec, on_depart: Callable[[Packet, float, bool], None]):
        return build_link(self.env, ls, on_depart, fixed=self.lean)

    # -- what the controller may do to the loop ---------------------------------------------
    def _apply_allocation(self, w_u: float, w_d: float, d_u: float, d_d: float) -> None:
        """Bandwidths [Hz] from each link's next frame on; deadlines [s] for packets
        enqueued from now on."""
        up, dn = self.spec.uplink, self.spec.downlink
        self.uplink.set_bandwidth(w_u)
        self.downlink.set_bandwidth(w_d)
        self.uplink.set_deadline(resolve_deadline(up.deadline_key, d_u))
        self.downlink.set_deadline(resolve_deadline(dn.deadline_key, d_d))

    def _count_status(self, status: str) -> None:
        self.p1_status[status] = self.p1_status.get(status, 0) + 1

    # -- sensing ----------------------------------------------------------------------------
    def _new_round(self, j: int, t: float, m: int) -> Round:
        rnd = Round(j, t, m, self.ks, loop=self)
        self.rounds[j] = rnd
        return rnd

    def _sample(self, rnd: Round, sensor: int, t: float) -> None:
        x = self.x
        if self.lean:  # open loop: no one reads the samples
            self.uplink.put(Packet(self.spec.beta, (rnd, sensor, None)))
            return
        y = x + self.sensor_rngs[sensor].normal(0.0, self.sigma, x.size) if self.sigma > 0 \
            else x.copy()
        if self.log is not None:
            self.log.write("/sensing/sample", t, {"t": t, "sensor": sensor, "round": rnd.j,
                                                  "y": y.tolist()})
        p = Packet(self.spec.beta, (rnd, sensor, y))
        self.uplink.put(p)

    def _staggered(self, sensor: int):
        env, ks = self.env, self.ks
        r = self.ratio
        j = 0
        while True:
            # from integer indices; on the plant grid, the clock's own expression m * T_d
            if (sensor * r) % ks == 0:
                t = (j * r + sensor * r // ks) * self.dt
            else:
                t = (j * r) * self.dt + sensor * self.period / ks
            if t > self.duration + 1e-12:
                return
            yield events.at_phase(env, t - env.now, events.SENSORS)
            rnd = self.rounds.get(j) or self._new_round(j, j * self.period, j * self.ratio)
            self._sample(rnd, sensor, env.now)
            j += 1

    def _poisson(self, j: int, t: float) -> None:
        """The j-th Poisson arrival, at ``t`` [s] (:class:`~cosim.engine.sources.PoissonSource`)."""
        rnd = self._new_round(j, t, int(math.floor(t / self.dt + 1e-9)))
        self._sample(rnd, 0, t)

    # -- links ------------------------------------------------------------------------------
    def _uplink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        rnd, sensor, y = p.meta
        log = self._net_log
        if log is not None:  # the message inline (no call but the write): one per packet
            te, dl = p.t_enqueue, p.deadline
            msg = {
                "t": t, "seq": p.seq, "round": rnd.j, "sensor": sensor, "bits": p.bits,
                "t_enqueue": te, "t_depart": t, "deadline": dl if _isfinite(dl) else None,
                "delay": t - te, "dropped": dropped}
            if self._net_loop is not None:
                msg["loop"] = self._net_loop
            log.write("/net/uplink/packet", t, msg)
        if dropped:
            rnd.any_drop = True
        else:
            rnd.samples.append(y)
            self.delays["uplink"].append(t - p.t_enqueue)
            self.departures["uplink"].append(t)
            self.departed_bits["uplink"].append(p.bits)
        rnd.resolved += 1
        if rnd.resolved == rnd.expected:
            rnd.t_ready = t
            self.on_ready(rnd)

    def send_command(self, rnd: Round, u_sequence: list[float]) -> None:
        """Put round ``rnd``'s command packet (N gamma bits) on the downlink now."""
        # several inputs: one array, whose rows the actuator applies without copying
        rnd.u_sequence = u_sequence if self.inputs == 1 else np.asarray(u_sequence, dtype=float)
        p = Packet(self.spec.command_bits, rnd)
        rnd.command = p
        self.downlink.put(p)

    def lose(self, rnd: Round, reason: str) -> None:
        """Round ``rnd``'s command will never be delivered (no samples, dropped, stale)."""
        rnd.lost = True
        self._close_round(rnd)

    def _release_open_loop(self, rnd: Round) -> None:
        if rnd.samples:
            self.send_command(rnd, self._zeros)
        else:
            self.lose(rnd, "no samples")

    def _downlink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        rnd: Round = p.meta
        log = self._net_log
        if log is not None:
            te, dl = p.t_enqueue, p.deadline
            msg = {
                "t": t, "seq": p.seq, "round": rnd.j, "bits": p.bits, "t_enqueue": te,
                "t_depart": t, "deadline": dl if _isfinite(dl) else None, "delay": t - te,
                "dropped": dropped}
            if self._net_loop is not None:
                msg["loop"] = self._net_loop
            log.write("/net/downlink/packet", t, msg)
        if dropped:
            rnd.any_drop = True
            self.lose(rnd, "downlink drop")
            return
        self.delays["downlink"].append(t - p.t_enqueue)
        self.departures["downlink"].append(t)
        self.departed_bits["downlink"].append(p.bits)
        rnd.t_delivered = t
        self.delivered_rounds.append(rnd)

    def _close_round(self, rnd: Round) -> None:
        if rnd.done:
            return
        rnd.done = True
        ct = None if rnd.lost else rnd.t_delivered - rnd.t_sense
        self.cycle_times.append(ct)
        self.cycle_lost.append(rnd.lost)
        self.cycle_any_drop.append(rnd.any_drop)
        self.cycle_rounds.append(rnd.j)
        self.cycle_applied.append(rnd.t_applied)
        self.rounds.pop(rnd.j, None)
        if self.log is not None:
            t = self.env.now
            self.log.write("/loop/cycle", t, {
                "t": t, "round": rnd.j, "t_sense": rnd.t_sense, "t_applied": rnd.t_applied,
                "cycle_time": ct, "lost": rnd.lost})

    # -- actuator ---------------------------------------------------------------------------
    def _actuate(self, m: int) -> float | np.ndarray:
        """U_m from the delivered command sequences (docs/model.md section 3, Actuator),
        clipped to the command limits."""
        return self._clip(self._select(m, self.env.now))

    def _clip(self, u: float | np.ndarray) -> float | np.ndarray:
        """Command ``u`` clipped to the actuator's limits (if any)."""
        box = self.u_box
        if box is None:
            return u
        if self.inputs == 1:
            return float(min(max(u, box[0][0]), box[1][0]))
        return np.clip(u, box[0], box[1])

    def _select(self, m: int, t_now: float) -> float | np.ndarray:
        """The command the actuator's rule picks for step ``m``, at ``t_now`` [s] (0 if none)."""
        n = self.horizon
        chosen: Round | None = None
        keep: list[Round] = []
        for rnd in self.delivered_rounds:
            k = m - rnd.m
            if k >= n:  # expired: none of its commands can be used any more
                self._close_round(rnd)
                continue
            keep.append(rnd)
            if self.actuator == "buffer":
                ok = 0 <= k
            else:  # fresh-only: covers the r steps from the first step at or after delivery
                m0 = math.ceil((rnd.t_delivered - self.simultaneous) / self.dt)
                ok = m0 <= m < m0 + self.ratio and k >= 0
            if ok and (chosen is None or rnd.j > chosen.j):
                chosen = rnd
        self.delivered_rounds = keep
        if chosen is None:
            return 0.0 if self.inputs == 1 else np.zeros(self.inputs)
        if chosen.t_applied is None:
            chosen.t_applied = t_now
        if self.inputs > 1:
            return chosen.u_sequence[m - chosen.m]
        return float(chosen.u_sequence[m - chosen.m])

    # -- the clock --------------------------------------------------------------------------
    def _clock(self):
        env = self.env
        sync = self.spec.phase == "synchronous"
        periodic = self.spec.arrivals == "periodic"
        log = self.log
        at, bt = self.spec.at, self.spec.bt
        for m in range(self.steps + 1):
            t = m * self.dt
            yield events.at_phase(env, t - env.now, events.PLANT)
            if m > 0 and self.closed:
                if self.inputs == 1:
                    self.x = at @ self.x + bt[:, 0] * self.u
                else:
                    self.x = at @ self.x + bt @ self.u
            if periodic and sync and m % self.ratio == 0:
                j = m // self.ratio
                rnd = self._new_round(j, j * self.period, m)
                for i in range(self.ks):
                    self._sample(rnd, i, t)
            # a delivery "at" the step instant counts for it even when its float time lands
            # a hair after m T_d (frame grids and the step grid are computed separately)
            yield events.at_phase(env, self.simultaneous, events.ACTUATOR)
            self.u = self._actuate(m)
            x = self.x.tolist()
            self.trajectory.append(x)
            self.commands.append(self.u)
            if log is not None:
                u = self.u if self.inputs == 1 else self.u.tolist()
                log.write("/plant/state", t, {"t": t, "x": x, "u": u})
                now = time.perf_counter()
                if now - self._last_flush >= self.flush_every:
                    log.flush()
                    self._last_flush = now
            if self.progress is not None and m % 20 == 0:
                self.progress(t)

    def run(self) -> RunResult:
        """Simulate ``run.duration`` seconds and return the result."""
        clock = self.start()
        w0 = time.perf_counter()
        if self.lean:
            run_until(self.env, clock)
        else:
            self.env.run(until=clock)
        return self.finish(time.perf_counter() - w0)

    def start(self) -> simpy.Process:
        """Start the loop's processes in its environment; the plant clock's process."""
        env = self.env
        if self.spec.arrivals == "poisson":
            lean = self._lean
            PoissonSource(env, self.spec.rng("arrivals"), self.period, self.duration,
                          self._poisson if lean is None else lean.poisson,
                          None if lean is None else lean.on_batch)
        elif self.spec.phase == "staggered":
            for i in range(self.ks):
                env.process(self._staggered(i))
        if self._lean is not None:
            if self.progress is not None:
                env.process(self._lean.ticker())
            return env.process(self._lean.clock())
        return env.process(self._clock())

    def finish(self, wall_seconds: float) -> RunResult:
        """Close the rounds still at the device and return the result of the run."""
        self.wall_seconds = wall_seconds
        if self._act is not None:
            self.delivered_rounds = self._act.finish()
            zero: Any = 0.0 if self.inputs == 1 else np.zeros(self.inputs)
            u = self._clip(zero)
            # the resting plant and the constant command, as arrays (no list of rows to convert)
            self.trajectory = np.repeat(self.x[None], self.steps + 1, axis=0)
            self.commands = np.repeat(np.asarray(u, dtype=float)[None], self.steps + 1, axis=0)
        for rnd in list(self.delivered_rounds):
            self._close_round(rnd)
        self.delivered_rounds = []
        return self.result()

    def result(self) -> RunResult:
        """What the run has measured so far (all of it after :meth:`run`)."""
        counts = {name: LinkCounts(int(link.arrived), int(link.delivered), int(link.dropped),
                                   int(link.queued_packets))
                  for name, link in (("uplink", self.uplink), ("downlink", self.downlink))}
        ct = np.array(self.cycle_times, dtype=float)  # None (lost, never applied): NaN
        lost = np.array(self.cycle_lost, dtype=bool)
        any_drop = np.array(self.cycle_any_drop, dtype=bool)
        rounds = ClosedRounds(
            j=np.array(self.cycle_rounds, dtype=np.int64), cycle_time=ct, lost=lost,
            any_drop=any_drop,
            t_applied=np.array(self.cycle_applied, dtype=float))
        ctl = self.controller
        return RunResult(
            self.spec, counts=counts,
            delays={k: np.array(v, dtype=float) for k, v in self.delays.items()},
            departures={k: np.array(v, dtype=float) for k, v in self.departures.items()},
            departed_bits={k: np.array(v, dtype=float) for k, v in self.departed_bits.items()},
            cycle_delivered=ct[~np.isnan(ct)], n_rounds=len(ct), n_lost=int(lost.sum()),
            n_any_drop=int(any_drop.sum()), rounds=rounds,
            rounds_unresolved=len(self.rounds),
            trajectory=np.array(self.trajectory, dtype=float).reshape(-1, len(self.spec.x0)),
            commands=np.array(self.commands, dtype=float), p1_status=dict(self.p1_status),
            solves=list(ctl.solves) if ctl is not None else [],
            p_l=ctl.p_l if ctl is not None else None,
            wall_seconds=self.wall_seconds)

    def summary(self) -> dict[str, Any]:
        """The run's figures so far (docs/model.md section 4, ``cosim run --json``)."""
        return self.result().summary()
