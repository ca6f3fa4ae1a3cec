"""The vector engine (``--engine vector``): open-loop scenarios as arrays (numpy, C).

Units: time in s, data in bit, bandwidth in Hz.

It computes, for an open-loop loop spec (``run.mode = "open-loop"``), the same
per-packet outcomes as the SimPy engine (:class:`cosim.engine.loop.Loop`):
which packets of the uplink and of the downlink are delivered or dropped, and
when, and from them the same :class:`~cosim.engine.result.RunResult`. The
frame queues are solved by :class:`cosim.network.lindley.FrameQueue` (the
compiled queue of :mod:`cosim.network.frame_kernel` where the install built it,
else the frame-level Lindley recursion with deadlines as a clamp scan; see its
docstring), the
verification servers by :mod:`cosim.network.server_queue`, the arrivals by
:mod:`cosim.engine.arrivals`; the wiring is the loop's:

* **Frames**: each link's :class:`~cosim.network.service.FrameService` is built
  from the same :class:`~cosim.spec.LinkSpec` (seeds included) as the loop's
  link, so frame ``k`` serves the very same bits; frame ``k`` starts at
  ``k n / W``.
* **Downlink**: when the last packet of a round leaves the uplink (delivered or
  dropped; FIFO resolution times never decrease), one ``N gamma``-bit packet
  is put on the downlink at that instant if at least one sample arrived;
  otherwise the round is lost.
* **End of run**: the loop stops after the actuator of step ``floor(duration
  / T_d + 1e-9)``, time ``T_end``; every link event at or before ``T_end``
  happens (link events come first at an instant), none later: packets not
  resolved by then are ``queued``, rounds not resolved are not counted.
* **Rounds close** as the loop closes them: a round lost for want of samples
  when its last uplink packet is resolved, one whose command is dropped at the
  drop, a delivered one at the actuator of step ``max(m_j + N, first step at
  or after its delivery)``, and delivered ones whose step lies past the end at
  the end. Delivered rounds therefore close in round order (their cycle-time
  mean sums in the loop's order); the full closing order, lost rounds
  included, is sorted out only when :attr:`RunResult.rounds` is asked for.

Runs are processed in chunks of rounds (``chunk_packets`` uplink packets),
each queue carrying its state over, so memory is bounded by the chunk plus a
few floats per delivered packet and per round.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from cosim.engine.arrivals import chunks, resume_times
from cosim.engine.result import ClosedRounds, LinkCounts, RunResult
from cosim.names import LINKS, SERVICES
from cosim.network.lindley import FrameQueue
from cosim.network.server_queue import ServerQueue
from cosim.network.service import FrameService
from cosim.spec import LinkSpec, LoopSpec

INF = math.inf

__all__ = ["run_vector", "link_outcomes", "vector_ready"]


def vector_ready(spec: LoopSpec) -> str | None:
    """Why the vector engine cannot run ``spec`` (a one-line reason naming the key), or None."""
    if spec.mode != "open-loop":
        return (f"run.mode: the vector engine runs open-loop scenarios only, "
                f"got {spec.mode!r} (use --engine simpy)")
    for ls in spec.links:
        if not ls.ideal and ls.service not in SERVICES:
            return f"network.{ls.name}.service: the vector engine has no {ls.service!r} service"
    return None


class _IdealQueue:
    """``network.ideal``: every packet leaves, delivered, the instant it is put."""

    censored = False

    def run(self, t_enq: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(t_enq, dtype=float).copy(), np.zeros(len(t_enq), dtype=bool)


def _queue(ls: LinkSpec, t_end: float):
    """The vectorised queue of one link, built from the link's spec as the loop builds it."""
    if ls.ideal:
        return _IdealQueue()
    if ls.service == "fading":
        frames = FrameService(ls.snr, ls.blocklength, ls.error_prob, fading=ls.fading,
                              nakagami_m=ls.nakagami_m, rate_model=ls.rate_model,
                              fading_seed=ls.fading_seed, error_seed=ls.error_seed)
        return FrameQueue(frames, ls.bandwidth, ls.deadline, t_end=t_end)
    return ServerQueue(ls.service, mu=ls.mu, rate=ls.rate, seed=ls.service_seed,
                       deadline=ls.deadline, t_end=t_end)


class _Tally:
    """Counters and kept arrays of one run."""

    def __init__(self, keep_packets: bool) -> None:
        self.keep = keep_packets
        self.arrived = {k: 0 for k in LINKS}
        self.delivered = {k: 0 for k in LINKS}
        self.dropped = {k: 0 for k in LINKS}
        self.delays: dict[str, list[np.ndarray]] = {k: [] for k in LINKS}
        self.departures: dict[str, list[np.ndarray]] = {k: [] for k in LINKS}
        self.packets: dict[str, dict[str, list[np.ndarray]]] = {
            k: {"t_enqueue": [], "t_depart": [], "dropped": [], "round": []} for k in LINKS}
        self.sensed = 0  # rounds with at least one sample (numbered from 0)
        # closed rounds: the lost ones (round, close time) and the delivered ones
        self.lost_j: list[np.ndarray] = []
        self.lost_t: list[np.ndarray] = []
        self.ok_j: list[np.ndarray] = []
        self.ok_m: list[np.ndarray] = []
        self.ok_t: list[np.ndarray] = []
        self.ok_drop: list[np.ndarray] = []
        self.cycle: list[np.ndarray] = []

    def link(self, name: str, t_in, t_out, dropped, j: np.ndarray,
             count: np.ndarray | None = None) -> None:
        """Count one link's packets of a chunk: rounds ``j``, ``count[i]`` packets of round
        ``j[i]`` (None: one each), repeated per packet only where packets are kept."""
        done = ~np.isnan(t_out)
        ok = done & ~dropped
        self.arrived[name] += t_in.size
        self.delivered[name] += int(ok.sum())
        self.dropped[name] += int((done & dropped).sum())
        self.delays[name].append(t_out[ok] - t_in[ok])
        self.departures[name].append(t_out[ok])  # FIFO: delivery order is put order
        if self.keep:
            p = self.packets[name]
            p["t_enqueue"].append(t_in)
            p["t_depart"].append(t_out)
            p["dropped"].append(dropped & done)
            p["round"].append(j if count is None else np.repeat(j, count))


def _simulate(spec: LoopSpec, tally: _Tally, chunk_packets: int) -> None:
    up, dn = _queue(spec.uplink, spec.t_end), _queue(spec.downlink, spec.t_end)
    poisson = spec.arrivals == "poisson"
    for ch in chunks(spec, chunk_packets):
        if ch.t_put.size == 0:
            continue
        tally.sensed = max(tally.sensed, int(ch.j.max()) + 1)
        t_out, drop = up.run(ch.t_put, np.full(ch.t_put.size, spec.beta))
        tally.link("uplink", ch.t_put, t_out, drop, ch.j, ch.count)
        done = ~np.isnan(t_out)
        if ch.t_put.size == ch.j.size:  # one packet per round (k_s = 1): the packets are it
            ready = ch.complete & done
            t_ready = t_out
            up_drop = done & drop
            send = ready & ~drop
            no_samples = ready & drop
        else:
            first = ch.first
            n_done = np.add.reduceat(done.astype(np.int64), first)
            ready = ch.complete & (n_done == ch.count)
            t_ready = np.maximum.reduceat(np.where(done, t_out, -INF), first)
            samples = np.add.reduceat((done & ~drop).astype(np.int64), first)
            up_drop = np.add.reduceat((done & drop).astype(np.int64), first) > 0
            send = ready & (samples > 0)
            no_samples = ready & (samples == 0)
        d_in = t_ready[send]
        d_out, d_drop = dn.run(d_in, np.full(d_in.size, spec.command_bits))
        j_send = ch.j[send]
        tally.link("downlink", d_in, d_out, d_drop, j_send)
        d_done = ~np.isnan(d_out)
        delivered = d_done & ~d_drop
        lost_dn = d_done & d_drop
        tally.lost_j += [ch.j[no_samples], j_send[lost_dn]]
        tally.lost_t += [t_ready[no_samples], d_out[lost_dn]]
        t_sense = ch.t_sense[send][delivered]
        j_ok = j_send[delivered]
        tally.ok_j.append(j_ok)
        tally.ok_m.append(np.floor(t_sense / spec.dt + 1e-9).astype(np.int64) if poisson
                          else j_ok * spec.ratio)
        tally.ok_t.append(d_out[delivered])
        tally.ok_drop.append(up_drop[send][delivered])
        tally.cycle.append(d_out[delivered] - t_sense)


def _cat(parts: list[np.ndarray], dtype: Any = float) -> np.ndarray:
    return np.concatenate(parts) if parts else np.empty(0, dtype=dtype)


def _closing_order(spec: LoopSpec, tally: _Tally) -> ClosedRounds:
    """The closed rounds sorted by (close time, event phase, round), as the loop closes them."""
    lost_j, lost_t = _cat(tally.lost_j, np.int64), _cat(tally.lost_t)
    ok_j, ok_m, ok_t = _cat(tally.ok_j, np.int64), _cat(tally.ok_m, np.int64), _cat(tally.ok_t)
    clock = resume_times(np.arange(spec.steps + 1) * spec.dt, 0.0)  # the actuator's instants
    m0 = np.searchsorted(clock, ok_t, side="left")
    m_c = np.maximum(ok_m + spec.horizon, m0)
    at_end = m_c > spec.steps
    t_close = np.where(at_end, INF, clock[np.minimum(m_c, spec.steps)])
    key_t = np.concatenate((lost_t, t_close))
    key_p = np.concatenate((np.ones(lost_j.size), np.where(at_end, 9.0, 5.0)))
    key_j = np.concatenate((lost_j, ok_j))
    ct = np.concatenate((np.full(lost_j.size, math.nan), _cat(tally.cycle)))
    drop = np.concatenate((np.ones(lost_j.size, dtype=bool), _cat(tally.ok_drop, bool)))
    order = np.lexsort((key_j, key_p, key_t))
    return ClosedRounds(j=key_j[order], cycle_time=ct[order], lost=np.isnan(ct[order]),
                        any_drop=drop[order], t_applied=np.full(order.size, math.nan))


def run_vector(spec: LoopSpec, *, chunk_packets: int = 1 << 15) -> RunResult:
    """Simulate open-loop ``spec``; ValueError (naming the key) if it is not one.

    ``wall_seconds`` is the simulation itself, without set-up.
    """
    why = vector_ready(spec)
    if why is not None:
        raise ValueError(why)
    tally = _Tally(keep_packets=False)
    w0 = time.perf_counter()
    _simulate(spec, tally, chunk_packets)
    wall = time.perf_counter() - w0
    counts = {name: LinkCounts(tally.arrived[name], tally.delivered[name], tally.dropped[name],
                               tally.arrived[name] - tally.delivered[name]
                               - tally.dropped[name])
              for name in LINKS}
    delays = {name: _cat(tally.delays[name]) for name in LINKS}
    departures = {name: _cat(tally.departures[name]) for name in LINKS}
    tally.delays = tally.departures = {}  # the rounds closure keeps the tally: free these
    bits = {"uplink": spec.beta, "downlink": spec.command_bits}
    n_lost = sum(int(x.size) for x in tally.lost_j)
    n_ok = sum(int(x.size) for x in tally.ok_j)
    n_drop = n_lost + sum(int(x.sum()) for x in tally.ok_drop)
    steps = spec.steps + 1
    return RunResult(
        spec, counts=counts, delays=delays,
        departures=departures,
        departed_bits={name: np.full(delays[name].size, bits[name]) for name in LINKS},
        cycle_delivered=_cat(tally.cycle), n_rounds=n_lost + n_ok, n_lost=n_lost,
        n_any_drop=n_drop, rounds=lambda: _closing_order(spec, tally),
        rounds_unresolved=max(0, tally.sensed - n_lost - n_ok),
        # open loop: the plant rests at x0 under zero commands
        trajectory=np.tile(np.asarray(spec.x0, dtype=float), (steps, 1)),
        commands=np.zeros(steps if spec.inputs == 1 else (steps, spec.inputs)), p1_status={},
        solves=[], p_l=None, wall_seconds=wall)


def link_outcomes(spec: LoopSpec, *,
                  chunk_packets: int = 1 << 15) -> dict[str, dict[str, np.ndarray]]:
    """Per-packet outcomes of both links, indexed by the link's packet seq (for tests).

    ``result[link]`` has ``t_enqueue`` and ``t_depart`` [s] (departure or drop
    time; NaN if still queued at the end), ``dropped`` (bool) and ``round``
    (the sensing round, int). ``result["cycle_time"]`` holds the cycle times
    [s] of the delivered rounds in round order. Memory grows with the packets:
    use :func:`run_vector` for long runs.
    """
    tally = _Tally(keep_packets=True)
    _simulate(spec, tally, chunk_packets)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in LINKS:
        p = tally.packets[name]
        out[name] = {"t_enqueue": _cat(p["t_enqueue"]), "t_depart": _cat(p["t_depart"]),
                     "dropped": _cat(p["dropped"], bool), "round": _cat(p["round"], np.int64)}
    out["cycle_time"] = {"cycle_time": _cat(tally.cycle)}
    return out
