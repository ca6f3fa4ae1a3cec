"""The vectorised engine (``cosim run --engine vector``): open-loop scenarios with numpy.

Units: time in s, data in bit, bandwidth in Hz.

It computes, for an open-loop scenario (``run.mode = "open-loop"``), the same
per-packet outcomes as the SimPy loop (:class:`cosim.loop.Loop`): which packets
of the uplink and of the downlink are delivered or dropped, and when, and from
them the same summary as :meth:`cosim.loop.Loop.summary`. The queues are
solved by :mod:`cosim.network.lindley` (the frame-level Lindley recursion with
deadlines as a clamp scan; see its docstring); this module reproduces the
loop's arrivals and its wiring exactly:

* **Frames**: each link's :class:`~cosim.network.service.FrameService` is built
  as :func:`cosim.network.link.make_link` builds it, with the seeds
  ``component_seed(seed, "<link>.fading")`` and ``"<link>.errors"``, so frame
  ``k`` serves the very same bits; frame ``k`` starts at ``k n / W``.
* **Arrival times** are SimPy's own floats: a process that waits until the
  absolute time ``t`` is resumed at ``now + (t - now)`` (which is ``t`` except
  where the subtraction rounds, early in a run); synchronous rounds at step
  ``m = j r`` (time ``m T_d``, ``k_s`` packets), staggered sensor ``i`` at
  ``(j r) T_d + i T_s / k_s``, or ``(j r + i r / k_s) T_d`` when that is a
  plant step (if ``<= duration + 1e-12``), Poisson arrivals
  from ``component_rng(seed, "arrivals")`` drawn exactly as
  ``Loop._poisson`` draws them (one ``exponential(T_s)`` per packet, summed in
  order). Sensor noise does not matter for delays and is not drawn.
* **Downlink**: when the last packet of a round leaves the uplink (delivered or
  dropped; FIFO resolution times never decrease), one ``N gamma``-bit packet
  is put on the downlink at that instant if at least one sample arrived;
  otherwise the round is lost.
* **End of run**: the loop stops after the actuator of step ``floor(duration
  / T_d + 1e-9)``, time ``T_end``; every link event at or before ``T_end``
  happens (link events come first at an instant), none later: packets not
  resolved by then are ``queued``, rounds not resolved are not counted.
* **Rounds** are closed in round order (a delivered round closes at step
  ``max(m_j + N, first step at or after its delivery)``, non-decreasing in
  ``j``), so the cycle-time mean sums in the loop's order.

Runs are processed in chunks of rounds (``chunk_packets`` uplink packets),
each queue carrying its state over, so memory is bounded by the chunk plus
one float per delivered packet (the delays, kept for exact quantiles).
Closed-loop scenarios are refused (``ValueError`` naming ``run.mode``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from itertools import chain, repeat
from typing import Any

import numpy as np

from cosim.budget import design_allocation, network_model
from cosim.network.lindley import FrameQueue, ServerQueue
from cosim.network.service import FrameService
from cosim.scenario import Scenario
from cosim.streams import component_rng, component_seed
from cosim.summary import link_summary, loop_summary

INF = math.inf
LINKS = ("uplink", "downlink")

__all__ = ["run_vector", "link_outcomes", "check_scenario", "LINKS"]


def check_scenario(sc: Scenario) -> None:
    """Raise ValueError unless the vector engine can run ``sc`` (open-loop only)."""
    mode = sc["run"]["mode"]
    if mode != "open-loop":
        raise ValueError(f"run.mode: the vector engine runs open-loop scenarios only, "
                         f"got {mode!r} (use --engine simpy)")


class _IdealQueue:
    """``network.ideal``: every packet leaves, delivered, the instant it is put."""

    censored = False

    def run(self, t_enq: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(t_enq, dtype=float).copy(), np.zeros(len(t_enq), dtype=bool)


class _Setup:
    """The scenario's constants, as :class:`cosim.loop.Loop` derives them."""

    def __init__(self, sc: Scenario, seed: int | None) -> None:
        check_scenario(sc)
        self.sc = sc
        self.seed = int(sc["run"]["seed"] if seed is None else seed)
        run, plant, sensing, ctl = sc["run"], sc["plant"], sc["sensing"], sc["control"]
        self.duration = float(run["duration"])
        self.dt = float(plant["dt"])
        self.period = float(sensing["period"])
        self.ratio = int(round(self.period / self.dt))
        self.steps = int(math.floor(self.duration / self.dt + 1e-9))
        self.t_end = self.steps * self.dt
        self.ks = int(sensing["ks"])
        self.beta = float(sensing["packet_bits"])
        self.horizon = int(ctl["horizon"])
        self.command_bits = self.horizon * float(ctl["command_bits"])
        self.arrivals = sensing["arrivals"]
        self.phase = sensing["phase"]
        self.x0 = np.array(plant["x0"], dtype=float).tolist()
        self.net_model = network_model(sc)
        self.alloc, self.alloc_status = design_allocation(sc, self.net_model)

    def queue(self, name: str):
        """The vectorised queue of link ``name``, built like the loop's link."""
        sc, a = self.sc, self.alloc
        if sc["network"]["ideal"]:
            return _IdealQueue()
        net, spec = sc["network"], sc["network"][name]
        bandwidth = a.W_u if name == "uplink" else a.W_d
        d_max = a.D_u_max if name == "uplink" else a.D_d_max
        deadline = spec["deadline"] if spec["deadline"] is not None else d_max
        if not deadline > 0 or math.isnan(deadline):
            deadline = INF
        service = spec["service"]
        if service == "fading":
            seeds = {"fading_seed": component_seed(self.seed, f"{name}.fading"),
                     "error_seed": component_seed(self.seed, f"{name}.errors")}
            frames = FrameService(
                float(spec["snr"]), int(net["blocklength"]), float(spec["decoding_error"]),
                fading=net["fading"], nakagami_m=float(net["nakagami_m"]),
                rate_model=net["rate_model"], **seeds)
            return FrameQueue(frames, float(bandwidth), float(deadline), t_end=self.t_end,
                              **seeds)
        if service in ("exponential", "deterministic"):
            return ServerQueue(service, mu=spec["mu"], rate=spec["rate"],
                               seed=component_seed(self.seed, f"{name}.service"),
                               deadline=float(deadline), t_end=self.t_end)
        raise ValueError(f"network.{name}.service: the vector engine has no {service!r} service")


# -- SimPy's clock: a process waiting until absolute times -----------------------------------------


def _resume_times(ideal: np.ndarray, prev0: float) -> np.ndarray:
    """Times at which a process resumes when it waits, in turn, until each of ``ideal`` [s].

    SimPy schedules ``now + (t - now)``; that is ``t`` whenever the previous
    resume time was exactly the previous target (Sterbenz), so only the few
    places where the chain strays are recomputed one by one.
    """
    n = ideal.size
    if n == 0:
        return ideal.copy()
    prev = np.empty(n)
    prev[0] = prev0
    prev[1:] = ideal[:-1]
    now = prev + (ideal - prev)
    pos = 0
    while pos < n - 1:
        dev = np.flatnonzero(now[pos:-1] != ideal[pos:-1])
        if dev.size == 0:
            break
        d = pos + int(dev[0])
        now[d + 1] = now[d] + (ideal[d + 1] - now[d])
        pos = d + 1
    return now


class _Chunk:
    """One chunk of rounds: their uplink packets (contiguous per round) and round data."""

    __slots__ = ("t_put", "first", "count", "complete", "t_sense", "j")

    def __init__(self, t_put, first, count, complete, t_sense, j) -> None:
        self.t_put = t_put  # uplink put times, in put (seq) order [s]
        self.first = first  # index of each round's first packet in t_put
        self.count = count  # packets of each round in t_put
        self.complete = complete  # all k_s samples were taken
        self.t_sense = t_sense  # t_j [s]
        self.j = j  # round index


def _chunks(st: _Setup, chunk_packets: int) -> Iterator[_Chunk]:
    """The run's uplink arrivals, round by round, as the loop makes them."""
    ks = st.ks
    if st.arrivals == "poisson":
        yield from _poisson_chunks(st, chunk_packets)
        return
    rounds = max(1, chunk_packets // ks)
    n_rounds = st.steps // st.ratio + 1  # rounds sensed at steps m = j r <= steps
    if st.phase == "synchronous":
        for j0 in range(0, n_rounds, rounds):
            j = np.arange(j0, min(n_rounds, j0 + rounds), dtype=np.int64)
            m = j * st.ratio
            t = m * st.dt
            prev = np.where(m > 0, (m - 1) * st.dt, 0.0)  # the clock's previous step
            t = prev + (t - prev)
            count = np.full(j.size, ks, dtype=np.int64)
            yield _Chunk(np.repeat(t, ks), np.arange(j.size, dtype=np.int64) * ks, count,
                         np.ones(j.size, dtype=bool), j * st.period, j)
        return
    # staggered: sensor i samples at t_j + i T_s / ks while that is <= duration + 1e-12
    last_now = np.zeros(ks)
    j0 = 0
    while True:
        j = np.arange(j0, j0 + rounds, dtype=np.int64)
        r = st.ratio
        ideal = np.empty((j.size, ks))
        for i in range(ks):  # the Loop's expression: on the plant grid, m T_d
            if (i * r) % ks == 0:
                ideal[:, i] = (j * r + i * r // ks) * st.dt
            else:
                ideal[:, i] = (j * r) * st.dt + i * st.period / ks
        now = np.empty_like(ideal)
        for i in range(ks):
            now[:, i] = _resume_times(ideal[:, i], last_now[i])
        taken = (ideal <= st.duration + 1e-12) & (now <= st.t_end)
        last_now = now[-1].copy()
        count = taken.sum(axis=1)
        keep = count > 0
        if not keep.any():
            return
        j, count, now, taken = j[keep], count[keep], now[keep], taken[keep]
        first = np.concatenate(([0], np.cumsum(count)[:-1]))
        yield _Chunk(now[taken], first, count, count == ks, j * st.period, j)
        if not keep.all():
            return
        j0 += rounds


def _poisson_chunks(st: _Setup, chunk_packets: int) -> Iterator[_Chunk]:
    """Poisson verification arrivals (k_s = 1): ``t += exponential(T_s)`` while <= duration."""
    rng = component_rng(st.seed, "arrivals")
    t_last, now_last, j0 = 0.0, 0.0, 0
    size = max(1, chunk_packets)
    while True:
        gaps = rng.exponential(st.period, size)
        t = np.cumsum(np.concatenate(([t_last], gaps)))[1:]
        inside = t <= st.duration
        end = int(np.argmin(inside)) if not inside.all() else size
        t = t[:end]
        now = _resume_times(t, now_last)
        ok = now <= st.t_end
        n = int(np.argmin(ok)) if not ok.all() else end
        if n:
            j = np.arange(j0, j0 + n, dtype=np.int64)
            yield _Chunk(now[:n], np.arange(n, dtype=np.int64), np.ones(n, dtype=np.int64),
                         np.ones(n, dtype=bool), t[:n], j)
        if n < size:
            return
        t_last, now_last, j0 = float(t[-1]), float(now[-1]), j0 + n


# -- the tandem ------------------------------------------------------------------------------------


class _Tally:
    """Counters and kept arrays of one run."""

    def __init__(self, keep_packets: bool) -> None:
        self.keep = keep_packets
        self.arrived = {k: 0 for k in LINKS}
        self.delivered = {k: 0 for k in LINKS}
        self.dropped = {k: 0 for k in LINKS}
        self.delays: dict[str, list[np.ndarray]] = {k: [] for k in LINKS}
        self.packets: dict[str, dict[str, list[np.ndarray]]] = {
            k: {"t_enqueue": [], "t_depart": [], "dropped": [], "round": []} for k in LINKS}
        self.rounds = 0
        self.sensed = 0  # rounds with at least one sample (numbered from 0)
        self.rounds_lost = 0
        self.round_drops = 0
        self.cycle: list[np.ndarray] = []

    def link(self, name: str, t_in, t_out, dropped, rnd) -> None:
        done = ~np.isnan(t_out)
        ok = done & ~dropped
        self.arrived[name] += t_in.size
        self.delivered[name] += int(ok.sum())
        self.dropped[name] += int((done & dropped).sum())
        self.delays[name].append(t_out[ok] - t_in[ok])
        if self.keep:
            p = self.packets[name]
            p["t_enqueue"].append(t_in)
            p["t_depart"].append(t_out)
            p["dropped"].append(dropped & done)
            p["round"].append(rnd)


def _simulate(st: _Setup, tally: _Tally, chunk_packets: int) -> None:
    up, dn = st.queue("uplink"), st.queue("downlink")
    for ch in _chunks(st, chunk_packets):
        if ch.t_put.size == 0:
            continue
        tally.sensed = max(tally.sensed, int(ch.j.max()) + 1)
        t_out, drop = up.run(ch.t_put, np.full(ch.t_put.size, st.beta))
        tally.link("uplink", ch.t_put, t_out, drop, np.repeat(ch.j, ch.count))
        done = ~np.isnan(t_out)
        first = ch.first
        n_done = np.add.reduceat(done.astype(np.int64), first)
        ready = ch.complete & (n_done == ch.count)
        t_ready = np.maximum.reduceat(np.where(done, t_out, -INF), first)
        samples = np.add.reduceat((done & ~drop).astype(np.int64), first)
        up_drop = np.add.reduceat((done & drop).astype(np.int64), first) > 0
        send = ready & (samples > 0)
        no_samples = ready & (samples == 0)
        d_in = t_ready[send]
        d_out, d_drop = dn.run(d_in, np.full(d_in.size, st.command_bits))
        tally.link("downlink", d_in, d_out, d_drop, ch.j[send])
        d_done = ~np.isnan(d_out)
        delivered = d_done & ~d_drop
        lost_dn = d_done & d_drop
        tally.rounds += int(no_samples.sum()) + int(d_done.sum())
        tally.rounds_lost += int(no_samples.sum()) + int(lost_dn.sum())
        tally.round_drops += (int(no_samples.sum()) + int(lost_dn.sum())
                              + int((up_drop[send] & delivered).sum()))
        tally.cycle.append(d_out[delivered] - ch.t_sense[send][delivered])


def _cat(parts: list[np.ndarray], dtype: Any = float) -> np.ndarray:
    return np.concatenate(parts) if parts else np.empty(0, dtype=dtype)


def run_vector(sc: Scenario, seed: int | None = None, *, chunk_packets: int = 1 << 15,
               delays: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Simulate open-loop scenario ``sc`` and return :meth:`cosim.loop.Loop.summary`'s dict.

    ``seed`` overrides ``run.seed``. If ``delays`` is a dict, it receives the
    delays [s] of the delivered packets per link (delivery order), for tail
    curves. ``wall_seconds`` is the simulation itself, without set-up.
    """
    st = _Setup(sc, seed)
    tally = _Tally(keep_packets=False)
    w0 = time.perf_counter()
    _simulate(st, tally, chunk_packets)
    wall = time.perf_counter() - w0
    links = {}
    for name in LINKS:
        d = _cat(tally.delays[name])
        if delays is not None:
            delays[name] = d
        queued = tally.arrived[name] - tally.delivered[name] - tally.dropped[name]
        links[name] = link_summary(d, tally.arrived[name], tally.delivered[name],
                                   tally.dropped[name], queued)
    n, n_lost, n_drop = tally.rounds, tally.rounds_lost, tally.round_drops
    loop = loop_summary(_cat(tally.cycle), chain(repeat(True, n_lost), repeat(False, n - n_lost)),
                        chain(repeat(True, n_drop), repeat(False, n - n_drop)))
    a = st.alloc
    return {
        "mode": sc["run"]["mode"],
        "seed": st.seed,
        "duration": st.duration,
        **loop,
        "rounds_unresolved": max(0, tally.sensed - n),
        "final_state": list(st.x0),
        "settling_time": math.nan,  # open loop: the plant does not move
        "p1_status": {},
        "packets": {k: v["arrived"] for k, v in links.items()},
        "links": links,
        "predicted": {"W_u": a.W_u, "W_d": a.W_d, "eps_u": a.eps_u, "eps_d": a.eps_d,
                      "eps_c": a.eps_c, "D_u_max": a.D_u_max, "D_d_max": a.D_d_max,
                      "allocation": st.alloc_status},
        "wall_seconds": wall,
    }


def link_outcomes(sc: Scenario, seed: int | None = None, *,
                  chunk_packets: int = 1 << 15) -> dict[str, dict[str, np.ndarray]]:
    """Per-packet outcomes of both links, indexed by the link's packet seq.

    ``result[link]`` has ``t_enqueue`` and ``t_depart`` [s] (departure or drop
    time; NaN if still queued at the end), ``dropped`` (bool) and ``round``
    (the sensing round, int). ``result["cycle_time"]`` holds the cycle times
    [s] of the delivered rounds in round order. Memory grows with the packets:
    use :func:`run_vector` for long runs.
    """
    st = _Setup(sc, seed)
    tally = _Tally(keep_packets=True)
    _simulate(st, tally, chunk_packets)
    out: dict[str, dict[str, np.ndarray]] = {}
    for name in LINKS:
        p = tally.packets[name]
        out[name] = {"t_enqueue": _cat(p["t_enqueue"]), "t_depart": _cat(p["t_depart"]),
                     "dropped": _cat(p["dropped"], bool), "round": _cat(p["round"], np.int64)}
    out["cycle_time"] = {"cycle_time": _cat(tally.cycle)}
    return out
