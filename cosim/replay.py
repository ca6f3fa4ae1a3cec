"""``cosim replay RUN.mcap``: a run's figures read back from its MCAP log.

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
  ``|position| < 0.05 |x0 position|`` at t_k and at every later logged step
  (x0 = the scenario's ``plant.x0``); null if the last logged step is not
  below the threshold or x0's position is 0.

``--verify`` re-runs the logged scenario and seed and compares every message,
topic by topic in log order, ignoring fields named ``wall_*``.

A ``RUN.mcap.part`` file (a crashed run) is read up to its last intact chunk;
``RUN.mcap`` may be given for it when only the ``.part`` file exists.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from array import array
from collections import deque
from collections.abc import Iterator
from itertools import chain, repeat, zip_longest
from typing import Any

import numpy as np

from cosim.log import LogError, LogReader
from cosim.summary import link_summary, loop_summary, quantile

__all__ = ["MAX_POINTS", "Replay", "add_parser", "cmd_replay", "compare_logs", "format_summary",
           "replay_log", "resolve_path", "verify_log"]

#: Rows kept per plotted time series (older rows are thinned by stride doubling).
MAX_POINTS = 20_000
#: Settling threshold as a fraction of the initial position's magnitude [1].
SETTLE_FRACTION = 0.05
#: Topics every cosim log has (the plant state is written at t = 0).
REQUIRED_TOPICS = ("/plant/state",)
LINKS = ("uplink", "downlink")
_LINK_TOPICS = {"/net/uplink/packet": "uplink", "/net/downlink/packet": "downlink"}
_PLOT_EXT = (".png", ".svg")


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
    :param series: also keep the thinned time series for :meth:`figure_data`.
    """

    def __init__(self, meta: dict[str, Any], *, series: bool = False) -> None:
        self.meta = meta
        sc = meta.get("scenario") or {}
        self.mode = _get(sc, "run.mode", "closed-loop")
        self.ks = int(_get(sc, "sensing.ks", 1) or 1)
        x0 = _get(sc, "plant.x0", None)
        self.x0_pos = _f(x0[0]) if isinstance(x0, list) and x0 else math.nan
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
        self.final_u = msg["u"]
        pos = _f(x[0])
        if self.t_first is None:
            self.t_first = t
            if math.isnan(self.x0_pos):
                self.x0_pos = pos
        if abs(pos) < SETTLE_FRACTION * abs(self.x0_pos):
            if self.settled_since is None:
                self.settled_since = t
        else:
            self.settled_since = None
        if self.series:
            self.plant.add(t, pos, _f(x[1]), _f(x[2]), _f(msg["u"]))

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
        lost = chain(repeat(True, self.n_lost), repeat(False, self.n_rounds - self.n_lost))
        loop = loop_summary(ct, lost)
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
            "duration": _get(sc, "run.duration", math.nan),
            "t_first": self.t_first,
            "t_last": self.t_last,
            **loop,
            "final_state": self.final_state,
            "final_u": self.final_u,
            "settling_time": self.settled_since,
            "settling_threshold": SETTLE_FRACTION * abs(self.x0_pos),
            "p1_status": dict(self.p1_status),
            "p1_solve_ms_p50": quantile(solve, 0.5),
            "p1_solve_ms_p99": quantile(solve, 0.99),
            "p1_solve_ms_max": float(solve.max()) if solve.size else math.nan,
            "packets": {k: v["arrived"] for k, v in links.items()},
            "links": links,
            "predicted": allocation,
            "messages": dict(self.counts),
        }

    def figure_data(self, title: str, summary: dict[str, Any]) -> Any:
        """The thinned series for :func:`cosim.report.figures.replay_figure`."""
        from cosim.report.figures import ReplayFigureData

        alloc = summary.get("predicted") or {}
        d_const = {"uplink": _f(alloc.get("D_u_max")), "downlink": _f(alloc.get("D_d_max"))}
        return ReplayFigureData(
            title=title,
            plant=self.plant.rows(),
            plant_stride=self.plant.stride,
            delivered={k: v.ok_series.rows() for k, v in self.links.items()},
            dropped={k: v.drop_series.rows() for k, v in self.links.items()},
            totals={k: (v.delivered, v.dropped) for k, v in self.links.items()},
            strides={k: v.ok_series.stride for k, v in self.links.items()},
            d_max=d_const,
            p1=self.p1_series.rows() if self.p1_status else None,
            settling_time=summary["settling_time"],
            settling_threshold=summary["settling_threshold"],
            truncated=bool(summary.get("truncated")),
        )


def _get(data: dict[str, Any], dotted: str, default: Any) -> Any:
    node: Any = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


# --- reading a log ---------------------------------------------------------------------------


def resolve_path(path: str) -> tuple[str, bool]:
    """The file to read for ``path`` and whether it is the ``.part`` fallback.

    ``RUN.mcap`` that does not exist while ``RUN.mcap.part`` does -> the
    ``.part`` file. A ``.part`` path given directly is read as is.
    """
    if not os.path.exists(path) and os.path.exists(path + ".part"):
        return path + ".part", True
    return path, False


def _messages(reader: LogReader) -> Iterator[tuple[str, float, dict[str, Any]]]:
    for topic, ns, msg in reader.messages():
        if not isinstance(msg, dict):
            raise LogError(f"{reader.path}: {topic} message at t = {ns / 1e9:.9g} s is not a "
                           "JSON object")
        yield topic, ns / 1e9, msg


def _allocation(meta: dict[str, Any], raw_scenario: str) -> tuple[dict[str, Any] | None, str]:
    """design_allocation of the logged scenario as a dict, or (None, why not)."""
    from cosim.budget import design_allocation
    from cosim.scenario import from_json

    try:
        sc = from_json(raw_scenario)
        a, status = design_allocation(sc)
    except Exception as exc:  # an older/newer scenario schema: figures still come from messages
        return None, f"{type(exc).__name__}: {exc}"
    return {"W_u": a.W_u, "W_d": a.W_d, "eps_u": a.eps_u, "eps_d": a.eps_d, "eps_c": a.eps_c,
            "D_u_max": a.D_u_max, "D_d_max": a.D_d_max, "allocation": status}, ""


def replay_log(path: str, *, series: bool = False) -> tuple[dict[str, Any], Replay]:
    """Read ``path`` once and return (summary dict, the :class:`Replay` accumulator).

    :raises LogError: not MCAP, corrupt, no cosim metadata, malformed messages,
        or none of :data:`REQUIRED_TOPICS`.
    """
    reader = LogReader(path)
    meta = reader.metadata
    rp = Replay(meta, series=series)
    topic, t = "", math.nan
    try:
        for topic, t, msg in _messages(reader):
            rp.feed(topic, t, msg)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        if isinstance(exc, LogError):
            raise
        raise LogError(f"{path}: malformed {topic} message at t = {t:.9g} s "
                       f"({type(exc).__name__}: {exc})") from None
    missing = [tp for tp in REQUIRED_TOPICS if tp not in rp.counts]
    if missing:
        if reader.truncated and not rp.counts:
            raise LogError(f"{path}: truncated log with no intact messages (the run was cut "
                           "before its first chunk was written)")
        raise LogError(f"{path}: lacks the topic(s) {', '.join(missing)} (not a cosim run log?)"
                       + (" (truncated log)" if reader.truncated else ""))
    alloc, why = _allocation(meta, reader.raw_metadata["scenario"])
    summary = rp.summary(alloc)
    summary = {"log": path, "truncated": reader.truncated,
               "cosim_version": meta["cosim_version"], **summary}
    if why:
        summary["allocation_error"] = why
    return summary, rp


# --- verify ---------------------------------------------------------------------------------


def _first_diff(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """(field path, value in a, value in b) of the first difference, skipping ``wall_*``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k.startswith("wall_"):
                continue
            field = f"{where}.{k}" if where else k
            if k not in b:
                return field, a[k], "<absent>"
            if k not in a:
                return field, "<absent>", b[k]
            d = _first_diff(a[k], b[k], field)
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            d = _first_diff(x, y, f"{where}[{i}]")
            if d:
                return d
        if len(a) != len(b):
            return f"{where} (length)", len(a), len(b)
        return None
    if type(a) is not type(b) or a != b:
        return where or "<message>", a, b
    return None


_MAX_BACKLOG = 100_000  # messages waiting for their counterpart before giving up


def compare_logs(recorded: str, rerun: str) -> tuple[bool, int, str]:
    """Compare two logs topic by topic in log order.

    Returns (identical, messages compared, one-line verdict). The recorded log
    may be truncated: then its intact messages must be a per-topic prefix of
    the re-run's.
    """
    ra, rb = LogReader(recorded), LogReader(rerun)
    qa: dict[str, deque] = {}
    qb: dict[str, deque] = {}
    index: dict[str, int] = {}
    n = 0
    extra_b = 0

    def match(topic: str) -> str | None:
        nonlocal n
        a_q, b_q = qa.get(topic), qb.get(topic)
        i = index.get(topic, 0)
        while a_q and b_q:
            (ta, ma), (tb, mb) = a_q.popleft(), b_q.popleft()
            i = index.get(topic, 0)
            index[topic] = i + 1
            d = ("log_time", ta, tb) if ta != tb else _first_diff(ma, mb)
            if d is not None:
                field, va, vb = d
                return (f"not verified: {topic} message {i} at t = {ta / 1e9:.9g} s differs in "
                        f"field {field}: log {va!r}, re-run {vb!r}")
            n += 1
        if len(a_q or ()) > _MAX_BACKLOG or len(b_q or ()) > _MAX_BACKLOG:
            return f"not verified: the order of messages differs around {topic} message {i}"
        return None

    a_done = False
    for a, b in zip_longest(ra.messages(), rb.messages()):
        a_done = a_done or a is None
        for item, q in ((a, qa), (b, qb)):
            if item is None:
                continue
            topic, ns, msg = item
            if q is qb and a_done and not qa.get(topic):
                if not ra.truncated:
                    return False, n, (f"not verified: the re-run has more {topic} messages "
                                      f"than the log (first extra at t = {ns / 1e9:.9g} s)")
                extra_b += 1
                continue
            q.setdefault(topic, deque()).append((ns, msg))
            verdict = match(topic)
            if verdict:
                return False, n, verdict
    for topic, q in qa.items():
        if q:
            ns = q[0][0]
            return False, n, (f"not verified: the log has more {topic} messages than the re-run "
                              f"(first extra at t = {ns / 1e9:.9g} s)")
    for topic, q in qb.items():
        if q and not ra.truncated:
            ns = q[0][0]
            return False, n, (f"not verified: the re-run has more {topic} messages than the log "
                              f"(first extra at t = {ns / 1e9:.9g} s)")
    tail = " (the log is truncated: its intact part was compared)" if ra.truncated else ""
    return True, n, f"verified: {n} messages identical{tail}"


def verify_log(path: str) -> tuple[int, str]:
    """Re-run the logged scenario and seed and compare; (exit status, one line).

    0: identical; 1: a difference, or a log from another cosim version.
    :raises cosim.cli.UsageError: the scenario measures compute delay (machine dependent).
    :raises LogError: a bad log.
    """
    from cosim import __version__
    from cosim.cli import UsageError
    from cosim.runner import Interrupted, Progress, run_scenario
    from cosim.scenario import ScenarioError, from_json

    reader = LogReader(path)
    meta = reader.metadata
    if _get(meta["scenario"], "control.compute_delay", 0.0) == "measured":
        raise UsageError(f"--verify: {path} was run with control.compute_delay = 'measured' "
                         "(wall-clock solve times), so a re-run cannot reproduce it")
    if meta["cosim_version"] != __version__:
        return 1, (f"not verified: {path} was written by cosim {meta['cosim_version']}, this is "
                   f"cosim {__version__} (a re-run only reproduces a log of the same version)")
    try:
        sc = from_json(reader.raw_metadata["scenario"])
    except ScenarioError as exc:
        raise LogError(f"{path}: the logged scenario is not valid ({exc})") from None
    with tempfile.TemporaryDirectory(prefix="cosim-verify-") as tmp:
        out = os.path.join(tmp, "rerun.mcap")
        progress = Progress(float(sc["run"]["duration"]), label="re-running")
        try:
            run_scenario(sc, seed=meta["seed"], out=out, progress=progress,
                         handle_signals=True)
        except Interrupted as exc:
            return exc.status, "not verified: interrupted"
        finally:
            progress.close()
        ok, _, line = compare_logs(path, out)
        if not ok:
            rerun_versions = LogReader(out).metadata["versions"]
            changed = [f"{k} {v} vs {rerun_versions.get(k)}" for k, v in
                       meta["versions"].items() if rerun_versions.get(k) != v]
            if changed:
                line += f" (package versions differ: {', '.join(changed)})"
    return (0 if ok else 1), line


# --- text output ----------------------------------------------------------------------------


def _num(x: Any, unit: str = "s") -> str:
    """A value with an SI prefix (ms, kHz, ...); n/a for null/NaN."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return f"{'-' if x < 0 else ''}inf {unit}"
    if x == 0:
        return f"0 {unit}"
    if unit == "s" and abs(x) >= 1:
        return f"{x:.6g} s"
    for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"),
                           (1e-6, "u")):
        if abs(x) >= factor or factor == 1e-6:
            return f"{x / factor:.4g} {prefix}{unit}"
    return f"{x:.4g} {unit}"


def _rate(x: Any) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}"


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable report (what ``cosim replay`` prints without ``--json``)."""
    lines = [f"cosim replay: {s['log']}  ({s['mode']}, seed {s['seed']}, written by cosim "
             f"{s['cosim_version']})"]
    cover = f"log covers {_num(s['t_first'])} to {_num(s['t_last'])}"
    lines.append(f"  duration       {_num(s['duration'])} simulated; {cover}"
                 + ("  [TRUNCATED]" if s["truncated"] else ""))
    lines.append(f"  rounds         {s['rounds']} resolved, {s['rounds_lost']} lost (loop loss "
                 f"rate {_rate(s['loss_rate'])}); rounds with a drop "
                 f"{_rate(s['round_drop_rate'])}")
    lines.append(f"  cycle time     mean {_num(s['cycle_time_mean'])}, p50 "
                 f"{_num(s['cycle_time_p50'])}, p99 {_num(s['cycle_time_p99'])}, max "
                 f"{_num(s['cycle_time_max'])}")
    for name, ln in s["links"].items():
        lines.append(f"  {name:<14} {ln['arrived']} packets: {ln['delivered']} delivered, "
                     f"{ln['dropped']} dropped (rate {_rate(ln['drop_rate'])}, eps "
                     f"{_rate(ln['eps'])}), {ln['queued']} left queued")
        lines.append(f"  {'':<14} delay mean {_num(ln['delay_mean'])}, p50 "
                     f"{_num(ln['delay_p50'])}, p99 {_num(ln['delay_p99'])}, p99.9 "
                     f"{_num(ln['delay_p999'])}, max {_num(ln['delay_max'])}; D_max "
                     f"{_num(ln['D_max'])} ({ln['D_max_source']})")
    if s["p1_status"]:
        counts = ", ".join(f"{k} {v}" for k, v in s["p1_status"].items())
        lines.append(f"  P1             {counts}; solve time p50 {_num(s['p1_solve_ms_p50'], 'ms')}"
                     f", p99 {_num(s['p1_solve_ms_p99'], 'ms')}, max "
                     f"{_num(s['p1_solve_ms_max'], 'ms')} (wall clock)")
    else:
        lines.append("  P1             no /control/p1 messages")
    x = [math.nan if v is None else v for v in (s["final_state"] or [None] * 3)]
    lines.append(f"  final state    position {x[0]:.4g} m, velocity {x[1]:.4g} m/s, "
                 f"acceleration {x[2]:.4g} m/s^2; command u {_rate(s['final_u'])} m/s^2")
    thr = _num(s["settling_threshold"], "m")
    st = s["settling_time"]
    lines.append(f"  settling time  {_num(st) if st is not None else 'not settled'} "
                 f"(|position| < {thr} from then on)")
    return "\n".join(lines)


# --- command line ---------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``cosim replay`` on ``subparsers`` (of :func:`cosim.cli.build_parser`)."""
    p = subparsers.add_parser(
        "replay", help="figures of a run read back from its MCAP log (streaming)",
        description="Read a cosim MCAP log and report loss, cycle times [s], per-link "
                    "delays [s] against D_max [s], P1 statuses and solve times [ms], the final "
                    "state and the settling time [s].")
    p.add_argument("log", metavar="RUN.mcap",
                   help="MCAP log of a run; a crashed run's RUN.mcap.part is read up to its "
                        "last intact chunk (also when RUN.mcap is given and only the .part "
                        "file exists)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (SI units: s, Hz; solve times in ms)")
    p.add_argument("--plot", metavar="FILE", default=None,
                   help="write a figure (.png or .svg): state [m, m/s, m/s^2] and command u "
                        "[m/s^2], per-link delay [ms] against D_max, P1 allocation [Hz] and "
                        "eps_c over time [s]")
    p.add_argument("--verify", action="store_true",
                   help="re-run the logged scenario and seed and check that every message "
                        "(except wall_* fields) is identical; exit 1 naming the first "
                        "difference")
    p.set_defaults(func=cmd_replay)
    return p


def _check_plot_path(path: str) -> None:
    from cosim.cli import UsageError

    ext = os.path.splitext(path)[1].lower()
    if ext not in _PLOT_EXT:
        raise UsageError(f"--plot: the figure file must end in .png or .svg, got {path!r}")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise UsageError(f"--plot: directory {parent!r} does not exist")


def _title(path: str, s: dict[str, Any], meta_sc: dict[str, Any]) -> str:
    stem = os.path.basename(path)
    for suffix in (".part", ".mcap"):
        stem = stem.removesuffix(suffix)
    w0 = _get(meta_sc, "network.bandwidth_total", math.nan)
    return (f"{stem} ({s['mode']}, seed {s['seed']}, k_s = {_get(meta_sc, 'sensing.ks', '?')}, "
            f"W_0 = {_num(float(w0), 'Hz')})")


def _write_plot(path: str, rp: Replay, summary: dict[str, Any], title: str) -> None:
    from cosim.cli import UsageError
    from cosim.report.figures import replay_figure

    ext = os.path.splitext(path)[1].lower()
    tmp = f"{path}.tmp{os.getpid()}{ext}"
    try:
        replay_figure(rp.figure_data(title, summary), tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise UsageError(f"--plot: cannot write {path!r} ({exc.strerror or exc})") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def cmd_replay(args: argparse.Namespace) -> int:
    """``cosim replay``: print a log's figures; optionally plot and verify it.

    Exit status 0 (also for a truncated log, which is said on stderr), 1 when
    ``--verify`` finds a difference, 2 for bad arguments
    (:class:`cosim.cli.UsageError`) or a bad log (:class:`LogError`).
    """
    from cosim.cli import print_json

    if args.plot is not None:
        _check_plot_path(args.plot)
    path, fallback = resolve_path(args.log)
    if fallback:
        print(f"cosim: {args.log} does not exist; reading the partial log {path}",
              file=sys.stderr)
    if args.verify and not args.json and args.plot is None:  # the re-run is all that is asked
        if LogReader(path).truncated:
            print(f"cosim: warning: {path} is truncated (no summary/footer: the run did not "
                  "finish); only its intact part is compared", file=sys.stderr)
        status, line = verify_log(path)
        print(line)
        return status
    summary, rp = replay_log(path, series=args.plot is not None)
    if summary["truncated"]:
        print(f"cosim: warning: {path} is truncated (no summary/footer: the run did not finish); "
              f"read up to t = {summary['t_last']:.6g} s", file=sys.stderr)
    if args.plot is not None:
        _write_plot(args.plot, rp, summary, _title(path, summary, rp.meta["scenario"]))
    status = 0
    if args.verify:
        status, line = verify_log(path)
        summary["verify"] = {"identical": status == 0, "message": line}
        print(line, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print_json(summary)
    elif not args.verify:
        print(format_summary(summary))
    if args.plot is not None:
        print(f"cosim: figure written to {args.plot}", file=sys.stderr)
    return status

