"""Links against independent truth: queueing theory, hand-computed frames, a naive reference.

The naive reference (:func:`reference_frames`) walks the frame grid one frame
at a time, exactly as docs/model.md section 3 words it; the links must reproduce
it to the float, while doing no per-frame work themselves.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import simpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from cosim.network.link import FrameLink, make_link
from cosim.network.packet import Packet
from cosim.network.server import ServerLink
from cosim.network.service import BIT_TOL, FrameService

# -- helpers ---------------------------------------------------------------------------------------


class Recorder:
    """on_depart callback keeping (seq, t_depart, dropped) and checking env.now == t_depart."""

    def __init__(self, env: simpy.Environment) -> None:
        self.env = env
        self.rows: list[tuple[int, float, bool]] = []
        self.packets: list[Packet] = []

    def __call__(self, p: Packet, t: float, dropped: bool) -> None:
        assert self.env.now == t
        assert p.t_depart == t and p.dropped == dropped
        self.rows.append((p.seq, t, dropped))
        self.packets.append(p)

    def by_seq(self) -> dict[int, tuple[float, bool]]:
        return {s: (t, d) for s, t, d in self.rows}


def put_at(env, link, t, bits, meta=None):
    """Process putting one packet at absolute time t (one timeout from 0: env.now == t)."""

    def proc():
        yield env.timeout(t)
        link.put(Packet(bits, meta))

    env.process(proc())


def schedule_at(env, t, fn):
    def proc():
        yield env.timeout(t)
        fn()

    env.process(proc())


def urgent_at(env, t, fn):
    """Call fn() at time t before the ordinary (NORMAL) events of that instant."""
    ev = simpy.Event(env)
    ev._ok, ev._value = True, None
    ev.callbacks.append(lambda _e: fn())
    env.schedule(ev, simpy.events.URGENT, t)


def bits_source(svc, bandwidth=None):
    """frame_bits(k, W) for the reference, from one precomputed array grown on demand."""
    cache = {"a": svc.bits(0, 1024, bandwidth)}

    def frame_bits(k, _w):
        a = cache["a"]
        if k >= len(a):
            cache["a"] = a = svc.bits(0, 2 * k + 1, bandwidth)
        return float(a[k])

    return frame_bits


def reference_frames(arrivals, n, w0, frame_bits, changes=(), deadline_changes=(), d0=math.inf):
    """Frame-by-frame truth. ``arrivals``: (t, bits) in put order; ``changes``: (t, W) sorted;
    ``deadline_changes``: (t, D) sorted, applied to packets put at or after t (D = d0 before);
    ``frame_bits(k, W)``: bits of frame k run at bandwidth W. Returns [(t_depart, dropped)]."""
    arrivals = list(arrivals)
    out: list[tuple[float, bool] | None] = [None] * len(arrivals)
    te, ke, tf, w = 0.0, 0, n / w0, w0
    ci, ai, k = 0, 0, 0
    queue: deque[list] = deque()
    left_to_do = len(arrivals)
    while left_to_do:
        s = te + (k - ke) * tf  # start of frame k (same expression as the link's)
        while ci < len(changes) and changes[ci][0] < s:  # a change during frame k-1 (or before)
            if ke != k:
                te, ke = s, k
            w = changes[ci][1]
            tf = n / w
            ci += 1
        end = te + (k + 1 - ke) * tf
        while ai < len(arrivals) and arrivals[ai][0] <= s:
            t, bits = arrivals[ai]
            dd = d0
            for tc, dc in deadline_changes:
                if tc <= t:
                    dd = dc
            queue.append([ai, float(bits), t + dd])
            ai += 1
        kept = deque()
        for item in queue:
            if item[2] < end:
                out[item[0]] = (s, True)
                left_to_do -= 1
            else:
                kept.append(item)
        queue = kept
        budget = frame_bits(k, w)
        while queue and budget > 0.0:
            head = queue[0]
            if head[1] <= budget + BIT_TOL:
                budget = max(budget - head[1], 0.0)
                out[head[0]] = (end, False)
                left_to_do -= 1
                queue.popleft()
            else:
                head[1] -= budget
                budget = 0.0
        k += 1
        assert k < 10_000_000
    return out


def run_frame_link(service, w0, arrivals, changes=(), deadline=math.inf, deadline_changes=(),
                   changes_first=False):
    """Drive a FrameLink with puts at the given times; returns (link, recorder).

    ``changes_first``: bandwidth changes come before the puts of the same instant."""
    env = simpy.Environment()
    rec = Recorder(env)
    link = FrameLink(env, "l", frames=service, bandwidth=w0, deadline=deadline, on_depart=rec)
    for t, bits in arrivals:
        put_at(env, link, t, bits)
    for t, w in changes:
        (urgent_at if changes_first else schedule_at)(env, t, lambda w=w: link.set_bandwidth(w))
    for t, d in deadline_changes:  # before the puts of the same instant, as the reference
        urgent_at(env, t, lambda d=d: link.set_deadline(d))
    env.run()
    return link, rec


def shannon_awgn(n=100, snr=3.0):
    """2 bit per channel use at snr = 3: 200 bits per frame of 100 channel uses, exactly."""
    return FrameService(snr, n, fading="awgn", rate_model="shannon")


def poisson_times(rng, lam, count):
    return np.cumsum(rng.exponential(1.0 / lam, count))


# -- verification servers: queueing theory ---------------------------------------------------------


def _mm1_tandem(seed, lam, mu1, mu2, count):
    env = simpy.Environment()
    s_src, s1, s2 = np.random.SeedSequence(seed).spawn(3)
    soj: dict[int, tuple[float, float]] = {}

    def dep2(p, t, dropped):
        assert not dropped and env.now == t
        soj[p.meta.seq] = (p.meta.delay, p.delay)

    l2 = make_link(env, "d", service="exponential", bandwidth=1.0, mu=mu2, service_seed=s2,
                   on_depart=dep2)
    l1 = make_link(env, "u", service="exponential", bandwidth=1.0, mu=mu1, service_seed=s1,
                   on_depart=lambda p, t, d: l2.put(Packet(p.bits, meta=p)))
    rng = np.random.default_rng(s_src)

    def source():
        for gap in rng.exponential(1.0 / lam, count):
            yield env.timeout(gap)
            l1.put(Packet(1000))

    env.process(source())
    env.run()
    a = np.array([soj[i] for i in range(2000, count)])
    return a[:, 0], a[:, 1]


THIN = 50  # successive sojourns are correlated; KS needs (nearly) independent samples


def test_mm1_sojourn_is_exponential():
    lam, mu = 0.5, 1.0
    s1, _ = _mm1_tandem(11, lam, mu, 2.0, 200_000)
    law = stats.expon(scale=1.0 / (mu - lam))
    assert stats.kstest(s1[::THIN], law.cdf).pvalue > 0.01
    assert s1.mean() == pytest.approx(1.0 / (mu - lam), rel=0.03)


def test_tandem_mm1_reich():
    lam, mu1, mu2 = 0.5, 1.0, 1.25
    s1, s2 = _mm1_tandem(12, lam, mu1, mu2, 200_000)
    a1, a2 = mu1 - lam, mu2 - lam

    def hypoexp_cdf(t):
        return 1.0 - (a2 * np.exp(-a1 * t) - a1 * np.exp(-a2 * t)) / (a2 - a1)

    e2e = s1 + s2
    assert stats.kstest(e2e[::THIN], hypoexp_cdf).pvalue > 0.01
    assert e2e.mean() == pytest.approx(1.0 / a1 + 1.0 / a2, rel=0.03)
    assert stats.kstest(s2[::THIN], stats.expon(scale=1.0 / a2).cdf).pvalue > 0.01
    assert abs(np.corrcoef(s1, s2)[0, 1]) < 0.04  # Reich: sojourns at the two nodes independent


def test_exponential_service_reproducible_by_seq():
    a = _mm1_tandem(5, 0.5, 1.0, 2.0, 3000)
    b = _mm1_tandem(5, 0.5, 1.0, 2.0, 3000)
    c = _mm1_tandem(6, 0.5, 1.0, 2.0, 3000)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_deterministic_batch_and_periodic():
    env = simpy.Environment()
    rec = Recorder(env)
    link = make_link(env, "u", service="deterministic", bandwidth=1.0, rate=10_000.0,
                     on_depart=rec)
    for _ in range(3):
        put_at(env, link, 0.0, 1000)
    # periodic: one 500-bit packet every 0.25 s from t = 1, each served in 0.05 s
    for j in range(4):
        put_at(env, link, 1.0 + 0.25 * j, 500)
    env.run()
    t = [row[1] for row in rec.rows]
    assert t[:3] == [0.1, 0.2, 0.3]
    assert t[3:] == pytest.approx([1.05, 1.30, 1.55, 1.80], abs=1e-12)
    assert [p.delay for p in rec.packets[3:]] == pytest.approx([0.05] * 4, abs=1e-12)
    assert not any(row[2] for row in rec.rows)


def test_deterministic_deadline_drops_at_head():
    env = simpy.Environment()
    rec = Recorder(env)
    link = ServerLink(env, "u", kind="deterministic", rate=10_000.0, deadline=0.25,
                      on_depart=rec)
    for _ in range(4):
        put_at(env, link, 0.0, 1000)
    env.run()
    # 0.1, 0.2 delivered; the third would finish at 0.3 > 0.25: dropped when it reaches the
    # head (0.2); so is the fourth; nothing is served in between.
    assert rec.rows == [(0, 0.1, False), (1, 0.2, False), (2, 0.2, True), (3, 0.2, True)]
    assert link.stats()["dropped_bits"] == 2000


# -- frame service: hand-computed departures -------------------------------------------------------


def test_frame_alignment_by_hand():
    # n = 100 channel uses at W = 800 Hz: T_f = 0.125 s (exact in binary), 200 bits per frame.
    svc = shannon_awgn()
    assert np.all(svc.bits(0, 50) == 200.0)
    arrivals = [
        (0.0, 500),  # frames 0, 1, 2 (100 bits of frame 2 left) -> departs at 0.375
        (0.0, 50),  # queued at frame 0's start: uses frame 2's leftover -> 0.375
        (0.05, 40),  # arrived mid-frame 0, still queued at frame 2's start -> 0.375
        (0.3, 10),  # arrived in frame 2: not queued at its start -> frame 3 -> 0.5
        (1.3, 150),  # idle link, mid-frame 10: waits for frame 11 -> departs at 1.5
        (2.5, 1000),  # exactly at frame 20's start: frames 20..24 -> 3.125
        (2.5, 200),  # frame 25 -> 3.25
        (2.5, 1),  # frame 26 -> 3.375 (frame 25 has no leftover)
    ]
    link, rec = run_frame_link(svc, 800.0, arrivals)
    got = [t for _, t, _ in sorted(rec.rows)]
    assert got == [0.375, 0.375, 0.375, 0.5, 1.5, 3.125, 3.25, 3.375]
    # several packets of one frame depart together, in FIFO order
    assert [s for s, _, _ in rec.rows] == list(range(8))
    assert link.delivered == 8 and link.queued_packets == 0


def test_decoding_errors_delay_service():
    svc = FrameService(10.0, 100, 0.2, fading="awgn", rate_model="fbl", error_seed=7,
                       block_size=64)
    bits = svc.bits(0, 2000)
    lost = bits == 0.0
    assert 0.1 < lost.mean() < 0.3  # e = 0.2 of the frames are lost
    assert np.all(lost == (svc.uniforms(0, 2000) < 0.2))
    ok = bits[~lost]
    assert np.allclose(ok, ok[0])  # awgn: every error-free frame serves the same bits
    rng = np.random.default_rng(3)
    times = np.sort(rng.uniform(0.0, 100.0, 300))
    arrivals = [(float(t), int(b)) for t, b in zip(times, rng.integers(50, 900, 300), strict=True)]
    link, rec = run_frame_link(svc, 1000.0, arrivals)
    truth = reference_frames(arrivals, 100, 1000.0, bits_source(svc))
    assert [rec.by_seq()[i] for i in range(len(arrivals))] == truth
    # without errors everything leaves no later, and some packets strictly earlier
    clean = reference_frames(arrivals, 100, 1000.0, lambda k, w: float(ok[0]))
    delays = [a[0] - b[0] for a, b in zip(truth, clean, strict=True)]
    assert min(delays) >= 0.0 and max(delays) > 0.0


def test_deadline_drops_heavy_rayleigh_load():
    n, w = 200, 100e3  # T_f = 2 ms
    svc = FrameService(20.0, n, 1e-3, fading="rayleigh", rate_model="fbl", fading_seed=1,
                       error_seed=2)
    mean_rate = svc.mean_bits() * w / n  # bit/s
    rng = np.random.default_rng(4)
    lam = 1.2 * mean_rate / 1000  # overloaded: packets/s of 1000 bits
    times = poisson_times(rng, lam, 20_000)
    arrivals = [(float(t), 1000) for t in times]
    d0, t_change = 0.02, float(times[10_000])
    link, rec = run_frame_link(svc, w, arrivals, deadline=d0,
                               deadline_changes=[(t_change, 0.05)])
    tf = n / w
    res = rec.by_seq()
    dropped = [p for p in rec.packets if p.dropped]
    delivered = [p for p in rec.packets if not p.dropped]
    assert len(dropped) > 1000 and len(delivered) > 10_000
    for p in delivered:
        assert p.t_depart <= p.deadline
        k = round(p.t_depart / tf)
        assert p.t_depart == k * tf  # a frame end
    for p in dropped:
        k = round(p.t_depart / tf)
        assert p.t_depart == k * tf  # a frame start
        assert p.t_enqueue <= p.t_depart and p.deadline < (k + 1) * tf
        # not droppable at an earlier frame start at which it was queued
        assert p.deadline >= p.t_depart or (k - 1) * tf < p.t_enqueue
    # deadlines follow set_deadline
    assert all(p.deadline - p.t_enqueue == pytest.approx(0.05 if p.t_enqueue >= t_change
                                                          else 0.02) for p in rec.packets)
    st_ = link.stats()
    assert st_["arrived"] == st_["delivered"] + st_["dropped"] + st_["queued_packets"]
    assert st_["arrived_bits"] == st_["delivered_bits"] + st_["dropped_bits"] + st_["queued_bits"]
    assert st_["queued_packets"] == 0  # the run drains: every packet is delivered or dropped
    truth = reference_frames(arrivals, n, w, bits_source(svc), d0=d0,
                             deadline_changes=[(t_change, 0.05)])
    assert [res[i] for i in range(len(arrivals))] == truth


def test_conservation_with_packets_left_at_the_end():
    env = simpy.Environment()
    svc = FrameService(20.0, 200, 1e-3, fading="rayleigh", fading_seed=1, error_seed=2)
    link = FrameLink(env, "u", frames=svc, bandwidth=100e3, deadline=0.01)
    rng = np.random.default_rng(8)
    for t in poisson_times(rng, 1500.0, 3000):
        put_at(env, link, float(t), 1000)
    env.run(until=1.0)
    s = link.stats()
    assert s["queued_packets"] > 0 and s["dropped"] > 0
    assert s["arrived"] == s["delivered"] + s["dropped"] + s["queued_packets"]
    assert s["arrived_bits"] == s["delivered_bits"] + s["dropped_bits"] + s["queued_bits"]
    q = link.queued()
    assert len(q) == s["queued_packets"] and all(math.isnan(p.t_depart) for p in q)
    assert [p.seq for p in q] == sorted(p.seq for p in q)


def test_drop_of_a_queued_packet_is_reported_at_its_frame_start():
    svc = shannon_awgn()  # T_f = 0.125 s, 200 bits per frame
    env = simpy.Environment()
    rec = Recorder(env)
    link = FrameLink(env, "u", frames=svc, bandwidth=800.0, on_depart=rec)
    put_at(env, link, 0.0, 2000)  # head: frames 0..9, departs at 1.25, no deadline
    schedule_at(env, 0.1, lambda: link.set_deadline(0.3))
    put_at(env, link, 0.1, 100)  # queued from frame 1 (0.125 on), deadline 0.4
    env.run()
    # frame 1 ends at 0.25 <= 0.4, frame 2 ends at 0.375 <= 0.4, frame 3 ends at 0.5 > 0.4:
    # dropped at the start of frame 3 (0.375), long before the head leaves.
    assert rec.rows == [(1, 0.375, True), (0, 1.25, False)]


def test_partially_served_head_drop_frees_the_frame():
    svc = shannon_awgn()  # T_f = 0.125 s, 200 bits per frame
    env = simpy.Environment()
    rec = Recorder(env)
    link = FrameLink(env, "u", frames=svc, bandwidth=800.0, deadline=0.45, on_depart=rec)

    def proc():
        link.put(Packet(1000))  # needs frames 0..4; end(3) = 0.5 > 0.45: dropped at 0.375
        link.set_deadline(1.0)
        link.put(Packet(150))  # frame 3 (the first after the drop) serves it: departs at 0.5
        yield env.timeout(0.4)
        assert link.queued_bits == 150  # the partly served head's bits left the queue

    env.process(proc())
    env.run()
    assert rec.rows == [(0, 0.375, True), (1, 0.5, False)]
    assert link.stats()["dropped_bits"] == 1000 and link.queued_bits == 0


def test_deadline_rules_at_frame_edges():
    svc = shannon_awgn()  # T_f = 0.125 s, 200 bits per frame
    # deadline exactly at a frame end: deliverable (deadline >= departure)
    link, rec = run_frame_link(svc, 800.0, [(0.0, 800)], deadline=0.5)
    assert rec.rows == [(0, 0.5, False)]
    # deadline shorter than a frame: dropped at the first frame start at or after arrival
    link, rec = run_frame_link(svc, 800.0, [(0.5, 100), (0.55, 100)], deadline=0.1)
    assert rec.rows == [(0, 0.5, True), (1, 0.625, True)]
    assert [p.delay for p in rec.packets] == [0.0, 0.625 - 0.55]


# -- bandwidth changes -----------------------------------------------------------------------------


def test_bandwidth_change_takes_effect_at_next_boundary():
    svc = shannon_awgn()
    # T_f = 0.125 s at 800 Hz. At t = 0.3 (inside frame 2) W doubles: frames from 3 on last
    # 0.0625 s, frame 3 starting at 0.375. A 1000-bit packet put at 0 needs frames 0..4.
    link, rec = run_frame_link(svc, 800.0, [(0.0, 1000)], changes=[(0.3, 1600.0)])
    assert rec.rows == [(0, 0.375 + 2 * 0.0625, False)]
    # A change exactly at a frame start (0.25, frame 2) applies from frame 3 as well.
    link, rec = run_frame_link(svc, 800.0, [(0.0, 1000)], changes=[(0.25, 1600.0)])
    assert rec.rows == [(0, 0.5, False)]
    # Slower: a pending departure moves later, the stale wake-up is ignored.
    link, rec = run_frame_link(svc, 800.0, [(0.0, 900), (0.0, 100)], changes=[(0.3, 400.0)])
    assert rec.rows == [(0, 0.375 + 2 * 0.25, False), (1, 0.375 + 2 * 0.25, False)]
    assert link.frame_duration == 0.25
    # Idle link: the grid still moves at the boundary; an arrival waits for the new grid.
    link, rec = run_frame_link(svc, 800.0, [(1.0, 100)], changes=[(0.3, 400.0)])
    # frames from 3 start at 0.375 + j 0.25: the first start at or after 1.0 is 1.125
    assert rec.rows == [(0, 1.375, False)]


def test_bandwidth_change_then_put_at_a_frame_start():
    svc = shannon_awgn()
    env = simpy.Environment()
    rec = Recorder(env)
    link = FrameLink(env, "u", frames=svc, bandwidth=800.0, on_depart=rec)

    def proc():
        yield env.timeout(0.25)  # the start of frame 2
        link.set_bandwidth(1600.0)  # frames from 3 on: 0.0625 s
        link.set_bandwidth(3200.0)  # same boundary, last one wins: 0.03125 s
        link.put(Packet(200))  # queued at frame 2's start: served by frame 2 (old length)
        link.put(Packet(300))  # frame 3 (200 bits) and frame 4: departs at 0.375 + 2 * 0.03125
        yield env.timeout(0.01)
        assert link.frame_at(env.now) == 2

    env.process(proc())
    env.run()
    assert rec.rows == [(0, 0.375, False), (1, 0.4375, False)]


def test_bandwidth_change_from_the_departure_callback():
    svc = shannon_awgn()
    env = simpy.Environment()
    rows = []
    link = FrameLink(env, "u", frames=svc, bandwidth=800.0)

    def on_depart(p, t, dropped):
        rows.append((p.seq, t, dropped))
        if p.seq == 0:  # at 0.25 = start of frame 2: the change applies from frame 3 (0.375)
            link.set_bandwidth(1600.0)

    link.on_depart = on_depart
    put_at(env, link, 0.0, 400)  # frames 0, 1 -> 0.25
    put_at(env, link, 0.0, 500)  # frames 2, 3, 4 (100 of 200) -> 0.375 + 2 * 0.0625
    env.run()
    assert rows == [(0, 0.25, False), (1, 0.5, False)]


def test_bandwidth_change_moves_drop_times():
    svc = shannon_awgn()
    arrivals = [(0.0, 3000), (0.01, 100)]
    # no deadline on the head; the second packet has deadline 0.01 + 0.6
    link, rec = run_frame_link(svc, 800.0, arrivals, deadline=math.inf,
                               deadline_changes=[(0.005, 0.6)], changes=[(0.3, 1600.0)])
    # old grid: dropped at 0.5 (end(4) = 0.625 > 0.61). After the change frames 3.. start at
    # 0.375 + (k-3) 0.0625: end(5) = 0.5625 <= 0.61 < end(6) = 0.625: dropped at start(6)
    assert rec.by_seq()[1] == (0.375 + 3 * 0.0625, True)
    assert rec.by_seq()[0] == (0.375 + 12 * 0.0625, False)


def test_paper_rate_model_frames():
    from cosim.theory.fbl import paper_rate

    w = 100e3
    svc = FrameService(20.0, 200, 1e-3, fading="rayleigh", rate_model="paper")
    s = float(paper_rate(w, 20.0, 200, 1e-3)) * 200 / w
    assert svc.paper_frame_bits(w) == pytest.approx(s)
    assert np.all(svc.bits(0, 10, bandwidth=w) == svc.paper_frame_bits(w))
    # With n = 1 the per-channel-use term of eq. 6 matters at W ~ 1 Hz: S(W) = log2(21) -
    # sqrt(V) Qinv(e) / W bits per frame of 1/W s, so bandwidth changes re-plan the head.
    svc = FrameService(20.0, 1, 1e-3, rate_model="paper")
    assert svc.paper_frame_bits(1.0) < 0.5 * svc.paper_frame_bits(4.0)
    # W: 2 -> 4 at t = 1 (the start of frame 2, before the put: frame 2 keeps S(2), frames 3..
    # last 0.25 s with S(4)), then 4 -> 1 at 2.1 (inside frame 5: frames 6.. last 1 s, S(1)).
    # 20 bits: S(2) + 3 S(4) = 13.7 by frame 5's end, then 5 frames of S(1) = 1.3: frames
    # 6..10, departure 2.25 + 5 = 7.25.
    arrivals, changes = [(1.0, 20)], [(1.0, 4.0), (2.1, 1.0)]
    link, rec = run_frame_link(svc, 2.0, arrivals, changes=changes, changes_first=True)
    assert rec.rows == [(0, 7.25, False)]
    assert reference_frames(arrivals, 1, 2.0, lambda k, ww: svc.paper_frame_bits(ww),
                            changes) == [(7.25, False)]
    rng = np.random.default_rng(21)
    for case in range(40):
        # on a grid of 0.25 s every time is also a frame start (T_f in {1, 0.5, 0.25} s), so
        # puts and changes coincide with frame starts and with each other
        grid = 0.25 if case % 2 else 0.0
        raw = rng.integers(0, 80, 16) * 0.25 if grid else rng.uniform(0.0, 20.0, 16)
        times = np.sort(raw[:12])
        arrivals = [(float(t), int(b)) for t, b in zip(times, rng.integers(1, 12, 12),
                                                       strict=True)]
        changes = sorted((float(t), float(ww)) for t, ww in
                         zip(raw[12:], rng.choice([1.0, 2.0, 4.0], 4), strict=True))
        deadline = float(rng.choice([math.inf, 3.0, 6.0]))
        truth = reference_frames(arrivals, 1, 2.0, lambda k, ww: svc.paper_frame_bits(ww),
                                 changes, d0=deadline)
        for first in (False, True):
            link, rec = run_frame_link(svc, 2.0, arrivals, changes=changes, deadline=deadline,
                                       changes_first=first)
            got = rec.by_seq()
            assert [got[i] for i in range(len(arrivals))] == truth


# -- reproducibility -------------------------------------------------------------------------------


@pytest.mark.parametrize("fading,model", [("rayleigh", "fbl"), ("nakagami", "shannon"),
                                          ("awgn", "fbl")])
def test_frame_bits_by_index(fading, model):
    def make():
        return FrameService(20.0, 200, 1e-2, fading=fading, nakagami_m=2.0, rate_model=model,
                            fading_seed=np.random.SeedSequence(99), error_seed=100,
                            block_size=64)

    whole = make().bits(10, 1000)
    svc = make()
    pieces = [(900, 1000), (10, 77), (500, 900), (77, 128), (128, 500)]
    parts = {k0: svc.bits(k0, k1) for k0, k1 in pieces}
    assert np.array_equal(np.concatenate([parts[k0] for k0 in sorted(parts)]), whole)
    assert np.array_equal(make().cumulative_bits(10, 1000), np.cumsum(whole))
    one_by_one = np.array([make().bits(k, k + 1)[0] for k in (999, 10, 500)])
    assert np.array_equal(one_by_one, whole[[989, 0, 490]])
    other = FrameService(20.0, 200, 1e-2, fading=fading, nakagami_m=2.0, rate_model=model,
                         fading_seed=98, error_seed=101, block_size=64).bits(10, 1000)
    assert not np.array_equal(other, whole) or fading == "awgn" and model == "shannon"


def test_stream_contract_regenerates_frames():
    # The contract changed in 0.2.0 (random access: frame k's uniform is output k of numpy's
    # Philox(key) stream, turned into a gain by inversion), so this test now rebuilds frames
    # by the new contract (cosim/network/counter.py, docs/model.md 3.4), frame by frame.
    ss_f, ss_e = np.random.SeedSequence(5), np.random.SeedSequence(6)
    svc = FrameService(20.0, 200, 1e-3, fading="rayleigh", fading_seed=ss_f, error_seed=ss_e)
    key_f = ss_f.generate_state(2, np.uint64)
    key_e = ss_e.generate_state(2, np.uint64)
    frames = [0, 1, 2, 383, 384, 511, 4095, 4096, 10**6, 2**40 + 3]

    def uniform(key, k):  # block k // 4 of the stream (numpy increments the counter first)
        return np.random.Generator(np.random.Philox(key=key, counter=k // 4)).random(4)[k % 4]

    g = np.array([-np.log1p(-uniform(key_f, k)) for k in frames])
    u = np.array([uniform(key_e, k) for k in frames])
    from cosim.theory.fbl import fbl_rate

    expect = np.where(u >= 1e-3, 200 * fbl_rate(20.0 * g, 200, 1e-3), 0.0)
    assert np.array_equal(svc.bits_at(np.array(frames)), expect)
    assert np.array_equal(np.array([svc.bits(k, k + 1)[0] for k in frames]), expect)


def test_finish_frame_matches_searchsorted():
    svc = FrameService(20.0, 200, 0.05, fading="rayleigh", fading_seed=1, error_seed=2,
                       block_size=32)
    rng = np.random.default_rng(0)
    for _ in range(200):
        k0 = int(rng.integers(0, 300))
        need = float(rng.uniform(1.0, 20_000.0))
        c = svc.cumulative_bits(k0, k0 + 200)
        i = int(np.searchsorted(c, need - BIT_TOL))
        kf, left = svc.finish_frame(k0, need)
        assert kf == k0 + i and left == pytest.approx(c[i] - need, abs=1e-6)


def test_same_seed_same_departures():
    def once(seed):
        svc = FrameService(20.0, 200, 1e-3, fading="rayleigh", fading_seed=seed,
                           error_seed=seed + 1)
        rng = np.random.default_rng(1)
        arrivals = [(float(t), 1000) for t in poisson_times(rng, 2500.0, 2000)]
        _, rec = run_frame_link(svc, 1.54e6, arrivals, deadline=0.004)
        return rec.rows

    assert once(3) == once(3)
    assert once(3) != once(4)


# -- property: random arrival patterns against the naive reference ---------------------------------


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    gaps=st.lists(st.sampled_from([0.0, 0.0, 0.001, 0.0013, 0.002, 0.005, 0.02]), min_size=1,
                  max_size=60),
    sizes=st.lists(st.integers(1, 3000), min_size=60, max_size=60),
    deadline=st.sampled_from([math.inf, 0.0005, 0.0015, 0.002, 0.0041, 0.01, 0.03]),
    on_grid=st.booleans(),
    changes=st.lists(st.tuples(st.one_of(st.floats(0.0, 0.2),
                                         st.integers(0, 100).map(lambda i: i * 0.002)),
                               st.sampled_from([50e3, 100e3, 300e3])), max_size=3),
    changes_first=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_property_random_arrivals(gaps, sizes, deadline, on_grid, changes, changes_first, seed):
    n, w0 = 200, 100e3  # T_f = 2 ms
    svc = FrameService(20.0, n, 0.05, fading="rayleigh", fading_seed=seed, error_seed=seed + 1,
                       block_size=16)
    if on_grid:  # arrivals at frame starts of the initial grid (i * T_f, as the link computes)
        times = np.cumsum(np.round(np.array(gaps) / 0.002)) * (n / w0)
    else:
        times = np.cumsum(gaps)
    arrivals = [(float(t), sizes[i]) for i, t in enumerate(times)]
    changes = sorted(changes)
    link, rec = run_frame_link(svc, w0, arrivals, changes=changes, deadline=deadline,
                               changes_first=changes_first)
    truth = reference_frames(arrivals, n, w0, bits_source(svc), changes, d0=deadline)
    got = rec.by_seq()
    assert [got[i] for i in range(len(arrivals))] == truth
    s = link.stats()
    assert s["arrived"] == s["delivered"] + s["dropped"] + s["queued_packets"] == len(arrivals)
    assert s["arrived_bits"] == s["delivered_bits"] + s["dropped_bits"] + s["queued_bits"]
    delivered = [(p.seq, p.t_depart) for p in rec.packets if not p.dropped]
    assert [t for _, t in sorted(delivered)] == sorted(t for _, t in delivered)  # FIFO
    assert all(p.t_depart <= p.deadline for p in rec.packets if not p.dropped)
    if not changes:  # single grid: departures at frame ends, drops at frame starts
        tf = n / w0
        assert all(p.t_depart == round(p.t_depart / tf) * tf for p in rec.packets)


def test_mean_bits_kept_per_parameters_not_per_link():
    """E[S] is integrated once per parameter set: a second link with the same parameters gets
    the very same float, a link with another SNR or fading law its own (not a stale one), and
    each equals the quadrature done afresh (and, for AWGN, the closed form n r(snr) (1 - e))."""
    def svc(snr, fading="rayleigh", m=1.0):
        return FrameService(snr, 200, 1e-3, fading=fading, nakagami_m=m, rate_model="fbl",
                            fading_seed=1, error_seed=2)

    from cosim.theory.fbl import fbl_rate

    a, b, c, d = svc(20.0), svc(20.0), svc(10.0), svc(20.0, "nakagami", 2.0)
    ea, eb, ec, ed = a.mean_bits(), b.mean_bits(), c.mean_bits(), d.mean_bits()
    assert ea == eb == a._integrate_mean_bits(1.0 - 1e-3)
    assert ec == c._integrate_mean_bits(1.0 - 1e-3) and ec < ea
    assert ed == d._integrate_mean_bits(1.0 - 1e-3) and ed != ea
    awgn = svc(20.0, "awgn")
    assert awgn.mean_bits() == pytest.approx(200 * float(fbl_rate(20.0, 200, 1e-3)) * (1 - 1e-3),
                                             rel=1e-12)
