"""The uplink arrivals of a loop, vectorised: the put times the SimPy engine produces.

Units: time in s. Used by the vector engine (:mod:`cosim.engine.vector`) to
reproduce :class:`cosim.engine.loop.Loop`'s arrivals to the bit:

* **Arrival times** are SimPy's own floats: a process that waits until the
  absolute time ``t`` is resumed at ``now + (t - now)`` (which is ``t`` except
  where the subtraction rounds, early in a run; :func:`resume_times`);
  synchronous rounds at step ``m = j r`` (time ``m T_d``, ``k_s`` packets),
  staggered sensor ``i`` at ``(j r) T_d + i T_s / k_s``, or ``(j r + i r / k_s)
  T_d`` when that is a plant step (if ``<= duration + 1e-12``), Poisson arrivals
  from the spec's ``"arrivals"`` stream drawn exactly as the loop draws them
  (one ``exponential(T_s)`` per packet, summed in order). Sensor noise does not
  matter for delays and is not drawn.
* They come in :class:`Chunk` s of whole rounds, so that memory stays bounded.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from cosim.spec import LoopSpec


def resume_times(ideal: np.ndarray, prev0: float) -> np.ndarray:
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


class Chunk:
    """One chunk of rounds: their uplink packets (contiguous per round) and round data."""

    __slots__ = ("t_put", "first", "count", "complete", "t_sense", "j")

    def __init__(self, t_put, first, count, complete, t_sense, j) -> None:
        self.t_put = t_put  # uplink put times, in put (seq) order [s]
        self.first = first  # index of each round's first packet in t_put
        self.count = count  # packets of each round in t_put
        self.complete = complete  # all k_s samples were taken
        self.t_sense = t_sense  # t_j [s]
        self.j = j  # round index


def chunks(st: LoopSpec, chunk_packets: int) -> Iterator[Chunk]:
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
            yield Chunk(np.repeat(t, ks), np.arange(j.size, dtype=np.int64) * ks, count,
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
            now[:, i] = resume_times(ideal[:, i], last_now[i])
        taken = (ideal <= st.duration + 1e-12) & (now <= st.t_end)
        last_now = now[-1].copy()
        count = taken.sum(axis=1)
        keep = count > 0
        if not keep.any():
            return
        j, count, now, taken = j[keep], count[keep], now[keep], taken[keep]
        first = np.concatenate(([0], np.cumsum(count)[:-1]))
        yield Chunk(now[taken], first, count, count == ks, j * st.period, j)
        if not keep.all():
            return
        j0 += rounds


def _poisson_chunks(st: LoopSpec, chunk_packets: int) -> Iterator[Chunk]:
    """Poisson verification arrivals (k_s = 1): ``t += exponential(T_s)`` while <= duration."""
    rng = st.rng("arrivals")
    t_last, now_last, j0 = 0.0, 0.0, 0
    size = max(1, chunk_packets)
    while True:
        gaps = rng.exponential(st.period, size)
        t = np.cumsum(np.concatenate(([t_last], gaps)))[1:]
        inside = t <= st.duration
        end = int(np.argmin(inside)) if not inside.all() else size
        t = t[:end]
        now = resume_times(t, now_last)
        ok = now <= st.t_end
        n = int(np.argmin(ok)) if not ok.all() else end
        if n:
            j = np.arange(j0, j0 + n, dtype=np.int64)
            yield Chunk(now[:n], np.arange(n, dtype=np.int64), np.ones(n, dtype=np.int64),
                         np.ones(n, dtype=bool), t[:n], j)
        if n < size:
            return
        t_last, now_last, j0 = float(t[-1]), float(now[-1]), j0 + n
