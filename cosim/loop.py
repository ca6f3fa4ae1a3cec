"""One control loop wired into a SimPy environment.

Plant steps m at m T_d, sensing rounds j at j T_s (T_s = r T_d), the uplink
and downlink :mod:`cosim.network.link` queues, the controller (closed loop)
or the fixed-allocation releaser (open loop), and the actuator. Events at one
instant follow the order of :mod:`cosim.events`. Every message of
DESIGN.md section 4 goes to the :class:`~cosim.log.LogWriter` if one is given.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import simpy

from cosim import events
from cosim.budget import design_allocation, network_model
from cosim.network.ideal import IdealLink
from cosim.network.link import Packet, make_link
from cosim.scenario import Scenario
from cosim.streams import component_rng, component_seed
from cosim.summary import link_summary, loop_summary, settling_time
from cosim.theory import agv_discrete

INF = math.inf


class Round:
    """One sensing round j: its samples, its command packet and its fate."""

    __slots__ = ("j", "t_sense", "m", "expected", "resolved", "samples", "any_drop",
                 "t_ready", "command", "u_sequence", "t_delivered", "t_applied", "lost",
                 "done")

    def __init__(self, j: int, t_sense: float, m: int, expected: int) -> None:
        self.j = j
        self.t_sense = t_sense
        self.m = m  # the plant step at which it was sensed
        self.expected = expected
        self.resolved = 0
        self.samples: list[np.ndarray] = []
        self.any_drop = False
        self.t_ready = math.nan
        self.command: Packet | None = None
        self.u_sequence: list[float] | None = None
        self.t_delivered = math.nan
        self.t_applied: float | None = None
        self.lost = False
        self.done = False


def _none_if_inf(x: float) -> float | None:
    return None if not math.isfinite(x) else x


class Loop:
    """A scenario's loop, ready to :meth:`run`.

    ``log``: a :class:`cosim.log.LogWriter` or None, flushed (chunk closed and
    fsynced) every ``flush_every`` wall-clock seconds so that a killed process
    loses at most that much; ``progress``: called with the simulated time (s)
    now and then.

    After :meth:`run`, besides the summary: ``delays[link]`` and
    ``departures[link]`` (delivered packets' delays and delivery times, s, in
    delivery order), ``departed_bits[link]``, ``trajectory`` (X_m per plant
    step, an (M+1, 3) list), ``commands`` (U_m per step), and per closed round
    (in closing order) ``cycle_rounds``, ``cycle_times``, ``cycle_lost``,
    ``cycle_any_drop`` and ``cycle_applied`` (s, None if never applied).
    """

    def __init__(self, sc: Scenario, *, seed: int | None = None, log: Any = None,
                 progress: Callable[[float], None] | None = None,
                 flush_every: float = 1.0) -> None:
        self.sc = sc
        self.seed = int(sc["run"]["seed"] if seed is None else seed)
        self.log = log
        self.progress = progress
        self.flush_every = flush_every
        self.env = simpy.Environment()
        run, plant, sensing, ctl = sc["run"], sc["plant"], sc["sensing"], sc["control"]
        self.closed = run["mode"] == "closed-loop"
        self.duration = float(run["duration"])
        self.dt = float(plant["dt"])
        self.period = float(sensing["period"])
        self.ratio = int(round(self.period / self.dt))
        self.steps = int(math.floor(self.duration / self.dt + 1e-9))
        #: times closer than this [s] count as the same instant for the actuator
        self.simultaneous = 1e-9 * self.dt
        self.ks = int(sensing["ks"])
        self.sigma = float(sensing["sigma"])
        self.beta = float(sensing["packet_bits"])
        self.horizon = int(ctl["horizon"])
        self.command_bits = self.horizon * float(ctl["command_bits"])
        self.at, self.bt = agv_discrete(float(plant["varsigma"]), self.dt,
                                        plant["discretization"])
        self.x = np.array(plant["x0"], dtype=float)
        self.u = 0.0
        self.net_model = network_model(sc)
        self.alloc, self.alloc_status = design_allocation(sc, self.net_model)
        if sc["network"]["ideal"]:
            self.uplink = IdealLink(self.env, "uplink", on_depart=self._uplink_depart)
            self.downlink = IdealLink(self.env, "downlink", on_depart=self._downlink_depart)
        else:
            self.uplink = self._make_link("uplink", self.alloc.W_u, self.alloc.D_u_max,
                                          self._uplink_depart)
            self.downlink = self._make_link("downlink", self.alloc.W_d, self.alloc.D_d_max,
                                            self._downlink_depart)
        self.sensor_rngs = [component_rng(self.seed, "sensor", i) for i in range(self.ks)]
        self.rounds: dict[int, Round] = {}
        self.cycle_times: list[float | None] = []
        self.cycle_lost: list[bool] = []
        self.cycle_any_drop: list[bool] = []
        self.cycle_rounds: list[int] = []  # round index of each closed round, in close order
        self.cycle_applied: list[float | None] = []  # first time one of its commands was used
        self.delays: dict[str, list[float]] = {"uplink": [], "downlink": []}
        self.departures: dict[str, list[float]] = {"uplink": [], "downlink": []}
        self.departed_bits: dict[str, list[float]] = {"uplink": [], "downlink": []}
        self.trajectory: list[list[float]] = []
        self.commands: list[float] = []
        self.delivered_rounds: list[Round] = []  # commands at the device, oldest first
        self.actuator = ctl["actuator"]
        self.p1_status: dict[str, int] = {}
        self.controller: Any = None  # set by the closed-loop controller
        self.on_ready: Callable[[Round], None] = self._release_open_loop
        self._last_flush = time.perf_counter()
        if self.closed:
            from cosim.control.controller import EdgeController

            self.controller = EdgeController(self)
            self.on_ready = self.controller.on_ready
        self.wall_seconds = math.nan

    # -- construction -----------------------------------------------------------------------
    def _make_link(self, name: str, bandwidth: float, d_max: float,
                   on_depart: Callable[[Packet, float, bool], None]):
        sc = self.sc
        net, spec = sc["network"], sc["network"][name]
        deadline = spec["deadline"] if spec["deadline"] is not None else d_max
        if math.isnan(deadline):
            deadline = INF
        return make_link(
            self.env, name, service=spec["service"], bandwidth=bandwidth,
            blocklength=int(net["blocklength"]), deadline=deadline, on_depart=on_depart,
            snr=float(spec["snr"]), error_prob=float(spec["decoding_error"]),
            fading=net["fading"], nakagami_m=float(net["nakagami_m"]),
            rate_model=net["rate_model"], mu=spec["mu"], rate=spec["rate"],
            fading_seed=component_seed(self.seed, f"{name}.fading"),
            error_seed=component_seed(self.seed, f"{name}.errors"),
            service_seed=component_seed(self.seed, f"{name}.service"),
        )

    # -- sensing ----------------------------------------------------------------------------
    def _new_round(self, j: int, t: float, m: int) -> Round:
        rnd = Round(j, t, m, self.ks)
        self.rounds[j] = rnd
        return rnd

    def _sample(self, rnd: Round, sensor: int, t: float) -> None:
        y = self.x + self.sensor_rngs[sensor].normal(0.0, self.sigma, 3) if self.sigma > 0 \
            else self.x.copy()
        if self.log is not None:
            self.log.write("/sensing/sample", t, {"t": t, "sensor": sensor, "round": rnd.j,
                                                  "y": y.tolist()})
        p = Packet(self.beta, (rnd, sensor, y))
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

    def _poisson(self):
        env = self.env
        rng = component_rng(self.seed, "arrivals")
        j = 0
        t = 0.0
        while True:
            t += float(rng.exponential(self.period))
            if t > self.duration:
                return
            yield env.timeout(t - env.now)
            m = int(math.floor(t / self.dt + 1e-9))
            rnd = self._new_round(j, t, m)
            self._sample(rnd, 0, t)
            j += 1

    # -- links ------------------------------------------------------------------------------
    def _uplink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        rnd, sensor, y = p.meta
        if self.log is not None:
            self.log.write("/net/uplink/packet", t, {
                "t": t, "seq": p.seq, "round": rnd.j, "sensor": sensor, "bits": p.bits,
                "t_enqueue": p.t_enqueue, "t_depart": t, "deadline": _none_if_inf(p.deadline),
                "delay": t - p.t_enqueue, "dropped": dropped})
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
        rnd.u_sequence = u_sequence
        p = Packet(self.command_bits, rnd)
        rnd.command = p
        self.downlink.put(p)

    def lose(self, rnd: Round, reason: str) -> None:
        """Round ``rnd``'s command will never be delivered (no samples, dropped, stale)."""
        rnd.lost = True
        self._close_round(rnd)

    def _release_open_loop(self, rnd: Round) -> None:
        if rnd.samples:
            self.send_command(rnd, [0.0] * self.horizon)
        else:
            self.lose(rnd, "no samples")

    def _downlink_depart(self, p: Packet, t: float, dropped: bool) -> None:
        rnd: Round = p.meta
        if self.log is not None:
            self.log.write("/net/downlink/packet", t, {
                "t": t, "seq": p.seq, "round": rnd.j, "bits": p.bits, "t_enqueue": p.t_enqueue,
                "t_depart": t, "deadline": _none_if_inf(p.deadline), "delay": t - p.t_enqueue,
                "dropped": dropped})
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
    def _actuate(self, m: int) -> float:
        """U_m from the delivered command sequences (DESIGN.md section 3, Actuator)."""
        t_now = self.env.now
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
            return 0.0
        if chosen.t_applied is None:
            chosen.t_applied = t_now
        return float(chosen.u_sequence[m - chosen.m])

    # -- the clock --------------------------------------------------------------------------
    def _clock(self):
        env = self.env
        sync = self.sc["sensing"]["phase"] == "synchronous"
        periodic = self.sc["sensing"]["arrivals"] == "periodic"
        log = self.log
        at, bt = self.at, self.bt
        for m in range(self.steps + 1):
            t = m * self.dt
            yield events.at_phase(env, t - env.now, events.PLANT)
            if m > 0 and self.closed:
                self.x = at @ self.x + bt[:, 0] * self.u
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
                log.write("/plant/state", t, {"t": t, "x": x, "u": self.u})
                now = time.perf_counter()
                if now - self._last_flush >= self.flush_every:
                    log.flush()
                    self._last_flush = now
            if self.progress is not None and m % 20 == 0:
                self.progress(t)

    def run(self) -> dict[str, Any]:
        """Simulate ``run.duration`` seconds and return the summary."""
        env = self.env
        sens = self.sc["sensing"]
        if sens["arrivals"] == "poisson":
            env.process(self._poisson())
        elif sens["phase"] == "staggered":
            for i in range(self.ks):
                env.process(self._staggered(i))
        clock = env.process(self._clock())
        w0 = time.perf_counter()
        env.run(until=clock)
        self.wall_seconds = time.perf_counter() - w0
        for rnd in list(self.delivered_rounds):
            self._close_round(rnd)
        self.delivered_rounds = []
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """The run's figures (DESIGN.md section 4, ``cosim run --json``)."""
        links = {}
        for name, link in (("uplink", self.uplink), ("downlink", self.downlink)):
            links[name] = link_summary(self.delays[name], link.arrived, link.delivered,
                                       link.dropped, link.queued_packets)
        loop = loop_summary(self.cycle_times, self.cycle_lost, self.cycle_any_drop)
        loop["rounds_unresolved"] = len(self.rounds)  # still in flight when the run ended
        a = self.alloc
        return {
            "mode": self.sc["run"]["mode"],
            "seed": self.seed,
            "duration": self.duration,
            **loop,
            "final_state": self.x.tolist(),
            "settling_time": settling_time([m * self.dt for m in range(len(self.trajectory))],
                                           [x[0] for x in self.trajectory])
            if self.closed else math.nan,
            "p1_status": dict(self.p1_status),
            "packets": {k: v["arrived"] for k, v in links.items()},
            "links": links,
            "predicted": {"W_u": a.W_u, "W_d": a.W_d, "eps_u": a.eps_u, "eps_d": a.eps_d,
                          "eps_c": a.eps_c, "D_u_max": a.D_u_max, "D_d_max": a.D_d_max,
                          "allocation": self.alloc_status},
            "wall_seconds": self.wall_seconds,
        }
