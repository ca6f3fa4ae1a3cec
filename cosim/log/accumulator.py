"""The streaming accumulator of ``cosim replay``: a run's figures from its MCAP log.

The log is read once, streaming (:class:`cosim.log.LogReader`, one chunk in
memory at a time); nothing keeps the messages. What is kept grows by a few
bytes per packet, cycle or solve: delays, cycle times and solve times as
compact float64 buffers (exact quantiles, the same numbers as ``cosim run``),
one byte per round for "had a drop", and, for ``--plot`` only, time series
thinned to at most :data:`MAX_POINTS` rows each by stride doubling.

Figures (SI units: s, Hz, bit; solve times in ms), all computed from the
messages with :mod:`cosim.summary`, so that they equal ``cosim run --json``:

- loop: ``rounds``, ``rounds_lost``, ``loss_rate`` (from ``/loop/cycle``
  ``lost``), ``cycle_time_*`` (from ``/loop/cycle`` ``cycle_time``),
  ``round_drop_rate`` (rounds with a dropped packet, up to the record);
- links: per link ``delivered``, ``dropped``, ``drop_rate``, ``delay_mean``,
  ``delay_p50``, ``delay_p99``, ``delay_p999``, ``delay_max`` from the packet
  topics; ``arrived``/``queued``: the uplink from ``/sensing/sample`` (exact),
  the downlink inferred (commands released: open loop, a round whose uplink
  packets all left with one delivered; closed loop, a ``/control/p1`` record
  with a ``u_sequence``); ``D_max`` [s], the analytical bound in force at the
  end (last ``/control/p1`` ``D_u_max``/``D_d_max``, else
  :func:`cosim.budget.design_allocation` of the logged scenario) and ``eps``;
- control: ``p1_status`` (counts), ``p1_solve_ms_p50``/``_p99``/``_max``
  (``wall_solve_ms``), ``final_state`` (last ``/plant/state`` x), and
  ``settling_time`` [s]: the first logged plant time t_k such that
  ``|position| < SETTLING_FRACTION |x0 position|`` at t_k and at every later
  logged step (:data:`cosim.summary.SETTLING_FRACTION`; x0 = the scenario's
  ``plant.x0``; for ``plant.model = "lti"`` the state norm |X| against |x0|);
  null if the last logged step is not below the threshold or x0's position is 0.

A ``RUN.mcap.<pid>.<random>.part`` file (a crashed run) is read up to its last intact chunk
(:func:`resolve_path` finds it when only the ``.part`` file exists). Log
comparison is :mod:`cosim.log.compare`; verification by re-run
:func:`cosim.runner.verify_log`; the text and the figure :mod:`cosim.cli.replay`.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import numpy as np

from cosim.names import LINKS
from cosim.summary import (
    SETTLING_FRACTION,
    link_summary,
    loop_summary,
    quantile,
)

__all__ = ["LINKS", "MAX_POINTS", "REQUIRED_TOPICS", "Replay", "Thinned", "logged_value"]

#: Rows kept per plotted time series (older rows are thinned by stride doubling).
MAX_POINTS = 20_000
#: Topics every cosim log has (the plant state is written at t = 0).
REQUIRED_TOPICS = ("/plant/state",)

# --- compact streaming containers ---------------------------------------------------------


class Thinned:
    """A time series of fixed-width float rows, at most ``max_rows`` kept.

    Every ``stride``-th row is kept; when the buffer is full, every other kept
    row is dropped and the stride doubles. ``stride`` tells the reader (and
    the figure) how thin the series is.
    """

    def __init__(self, width: int, max_rows: int = MAX_POINTS) -> None:
        self.width = width
        self.max_rows = max_rows
        self.stride = 1
        self._n = 0
        self._buf = array("d")

    def add(self, *row: float) -> None:
        if self._n % self.stride == 0:
            self._buf.extend(row)
            if len(self._buf) >= self.width * self.max_rows:
                rows = np.frombuffer(self._buf, dtype=float).reshape(-1, self.width)[::2]
                self._buf = array("d", rows.tobytes())
                self.stride *= 2
        self._n += 1

    def rows(self) -> np.ndarray:
        """The kept rows as an (n, width) float array."""
        return np.frombuffer(self._buf, dtype=float).reshape(-1, self.width).copy()


def _f(x: Any) -> float:
    """A logged number as float (null -> NaN)."""
    return math.nan if x is None else float(x)


def _norm(x: list[Any]) -> float:
    """Euclidean norm of a logged state (a null entry -> NaN)."""
    return math.sqrt(sum(_f(v) ** 2 for v in x))


class _Link:
    """Running figures of one link."""

    __slots__ = ("delays", "delivered", "dropped", "arrived", "released", "ok_series",
                 "drop_series")

    def __init__(self) -> None:
        self.delays = array("d")  # delivered packets' delays [s], in log order
        self.delivered = 0
        self.dropped = 0
        self.arrived = 0  # uplink: samples; downlink: commands released (inferred)
        self.released: set[int] = set()  # downlink: rounds whose command has not left yet
        self.ok_series = Thinned(2)  # t_depart [s], delay [s]
        self.drop_series = Thinned(2)


class Replay:
    """Accumulates a log's figures one message at a time (:meth:`feed`).

    :param meta: the log's parsed metadata (:attr:`LogReader.metadata`).
    :param series: also keep the thinned time series (:attr:`plant`, :attr:`p1_series`,
        each link's ``ok_series``/``drop_series``) for the figure.
    """

    def __init__(self, meta: dict[str, Any], *, series: bool = False) -> None:
        self.meta = meta
        sc = meta.get("scenario") or {}
        self.mode = logged_value(sc, "run.mode", "closed-loop")
        self.ks = int(logged_value(sc, "sensing.ks", 1) or 1)
        x0 = logged_value(sc, "plant.x0", None)
        #: an LTI plant settles on the state norm |X|, the AGV on its position
        self.lti = logged_value(sc, "plant.model", "agv") == "lti"
        self.x0_pos = math.nan
        if isinstance(x0, list) and x0:
            self.x0_pos = _norm(x0) if self.lti else _f(x0[0])
        self.series = series
        self.counts: dict[str, int] = {}
        self.links = {name: _Link() for name in LINKS}
        self.cycle_times = array("d")
        self.n_rounds = 0
        self.n_sensed = 0  # rounds with at least one sample (numbered from 0)
        self.n_lost = 0
        self.n_round_drop = 0
        self.round_drop = bytearray()  # 1 if round j had a dropped packet
        self.uplink_open: dict[int, list[int]] = {}  # round -> [left, delivered]
        self.p1_status: dict[str, int] = {}
        self.solve_ms = array("d")
        self.d_max_p1: dict[str, float] = {}  # link -> last D_max [s] of /control/p1
        self.eps_p1: dict[str, float] = {}  # link -> last eps of /control/p1
        self.final_state: list[float | None] | None = None
        self.final_u: float | None = None
        self.settled_since: float | None = None
        self.t_first: float | None = None
        self.t_last = math.nan
        self.plant = Thinned(5)  # t, position, velocity, acceleration, u
        self.p1_series = Thinned(6)  # t, W_u, W_d, eps_c, D_u_max, D_d_max
        self._dispatch = {
            "/plant/state": self._plant,
            "/sensing/sample": self._sample,
            "/net/uplink/packet": self._uplink,
            "/net/downlink/packet": self._downlink,
            "/control/p1": self._p1,
            "/loop/cycle": self._cycle,
        }

    # -- per topic ---------------------------------------------------------------------------

    def feed(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        """Account for one message (``t``: log time [s])."""
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.t_last = t
        handler = self._dispatch.get(topic)
        if handler is not None:
            handler(t, msg)

    def _plant(self, t: float, msg: dict[str, Any]) -> None:
        x = msg["x"]
        self.final_state = list(x)
        u = msg["u"]
        self.final_u = u
        pos = _norm(x) if self.lti else _f(x[0])
        if self.t_first is None:
            self.t_first = t
            if math.isnan(self.x0_pos):
                self.x0_pos = pos
        if abs(pos) < SETTLING_FRACTION * abs(self.x0_pos):
            if self.settled_since is None:  # the step time as the run computed it (m T_d)
                self.settled_since = float(msg.get("t", t))
        else:
            self.settled_since = None
        if self.series:
            u0 = u[0] if isinstance(u, list) else u  # the first input of several
            self.plant.add(t, _f(x[0]), _f(x[1]) if len(x) > 1 else math.nan,
                           _f(x[2]) if len(x) > 2 else math.nan, _f(u0))

    def _sample(self, t: float, msg: dict[str, Any]) -> None:
        self.links["uplink"].arrived += 1
        j = int(msg["round"])
        if j >= self.n_sensed:
            self.n_sensed = j + 1  # rounds are numbered from 0 in sensing order

    def _packet(self, link: _Link, t: float, msg: dict[str, Any]) -> bool:
        dropped = bool(msg["dropped"])
        delay = float(msg["delay"])
        if dropped:
            link.dropped += 1
            j = int(msg["round"])
            if j >= len(self.round_drop):
                self.round_drop.extend(bytes(j + 1 - len(self.round_drop) + 1024))
            self.round_drop[j] = 1
            if self.series:
                link.drop_series.add(t, delay)
        else:
            link.delivered += 1
            link.delays.append(delay)
            if self.series:
                link.ok_series.add(t, delay)
        return dropped

    def _uplink(self, t: float, msg: dict[str, Any]) -> None:
        dropped = self._packet(self.links["uplink"], t, msg)
        j = int(msg["round"])
        state = self.uplink_open.setdefault(j, [0, 0])
        state[0] += 1
        state[1] += 0 if dropped else 1
        if state[0] >= self.ks:
            del self.uplink_open[j]
            if self.mode == "open-loop" and state[1] > 0:
                self._release(j)

    def _release(self, j: int) -> None:
        down = self.links["downlink"]
        down.arrived += 1
        down.released.add(j)

    def _downlink(self, t: float, msg: dict[str, Any]) -> None:
        down = self.links["downlink"]
        self._packet(down, t, msg)
        j = int(msg["round"])
        if j in down.released:
            down.released.discard(j)
        else:  # a command the inference missed: count it as released
            down.arrived += 1

    def _p1(self, t: float, msg: dict[str, Any]) -> None:
        status = str(msg["status"])
        self.p1_status[status] = self.p1_status.get(status, 0) + 1
        ms = msg.get("wall_solve_ms")
        if ms is not None:
            self.solve_ms.append(float(ms))
        for link, key, eps in (("uplink", "D_u_max", "eps_u"), ("downlink", "D_d_max", "eps_d")):
            if msg.get(key) is not None:
                self.d_max_p1[link] = float(msg[key])
            if msg.get(eps) is not None:
                self.eps_p1[link] = float(msg[eps])
        if self.mode != "open-loop" and msg.get("u_sequence") is not None:
            self._release(int(msg["round"]))
        if self.series:
            self.p1_series.add(t, _f(msg.get("W_u")), _f(msg.get("W_d")), _f(msg.get("eps_c")),
                               _f(msg.get("D_u_max")), _f(msg.get("D_d_max")))

    def _cycle(self, t: float, msg: dict[str, Any]) -> None:
        self.n_rounds += 1
        if msg["lost"]:
            self.n_lost += 1
        ct = msg["cycle_time"]
        if ct is not None and math.isfinite(ct):
            self.cycle_times.append(float(ct))
        j = int(msg["round"])
        if j < len(self.round_drop) and self.round_drop[j]:
            self.n_round_drop += 1

    # -- results -----------------------------------------------------------------------------

    def summary(self, allocation: dict[str, Any] | None) -> dict[str, Any]:
        """The figures as one dict (keys of ``cosim run --json`` plus replay's own)."""
        ct = np.frombuffer(self.cycle_times, dtype=float)
        loop = loop_summary(ct, self.n_rounds, self.n_lost)
        loop["round_drop_rate"] = (self.n_round_drop / self.n_rounds if self.n_rounds
                                   else math.nan)
        loop["rounds_unresolved"] = max(0, self.n_sensed - self.n_rounds)
        links: dict[str, Any] = {}
        for name, ln in self.links.items():
            queued = ln.arrived - ln.delivered - ln.dropped
            if name == "downlink":
                queued = len(ln.released)
                ln.arrived = ln.delivered + ln.dropped + queued
            s = link_summary(np.frombuffer(ln.delays, dtype=float), ln.arrived, ln.delivered,
                             ln.dropped, queued)
            key = "D_u_max" if name == "uplink" else "D_d_max"
            if name in self.d_max_p1:
                s["D_max"], s["D_max_source"] = self.d_max_p1[name], "/control/p1"
            elif allocation is not None:
                s["D_max"], s["D_max_source"] = allocation[key], "allocation"
            else:
                s["D_max"], s["D_max_source"] = math.nan, "unknown"
            if name in self.eps_p1:
                s["eps"] = self.eps_p1[name]
            else:
                s["eps"] = allocation["eps_u" if name == "uplink" else "eps_d"] if allocation \
                    else math.nan
            links[name] = s
        solve = np.frombuffer(self.solve_ms, dtype=float)
        sc = self.meta.get("scenario") or {}
        return {
            "mode": self.mode,
            "seed": self.meta.get("seed"),
            "duration": logged_value(sc, "run.duration", math.nan),
            "t_first": self.t_first,
            "t_last": self.t_last,
            **loop,
            "final_state": self.final_state,
            "final_u": self.final_u,
            "settling_time": self.settled_since,
            "settling_threshold": SETTLING_FRACTION * abs(self.x0_pos),
            "p1_status": dict(self.p1_status),
            "p1_solve_ms_p50": quantile(solve, 0.5),
            "p1_solve_ms_p99": quantile(solve, 0.99),
            "p1_solve_ms_max": float(solve.max()) if solve.size else math.nan,
            "packets": {k: v["arrived"] for k, v in links.items()},
            "links": links,
            "predicted": allocation,
            "messages": dict(self.counts),
        }


def logged_value(data: dict[str, Any], dotted: str, default: Any) -> Any:
    """The value of a dotted key (``"run.mode"``) in a logged scenario dict, or ``default``."""
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node
