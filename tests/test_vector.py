"""The vectorised open-loop engine against the SimPy engine, packet by packet.

The vector engine draws the same frames (same seeds, same counter blocks) and
the same arrival times, so on frame links it must give exactly the same
outcome for every packet: same enqueue time, same departure or drop time (to
the float: both are ``k * T_f``), same drop flag, and the same summary. The
exponential verification server agrees to rounding (its times are sums taken
in another order, about 1e-14 s apart), so there the times are compared to
1e-9 s and the summary to a relative 1e-9; its drop decisions are exact.

Every test runs with each frame queue in turn: the compiled one
(:mod:`cosim.network.frame_kernel`, where the install built it) and the numpy
one (:class:`~cosim.network.lindley.FrameQueue`'s windows, clusters and scan).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import simpy

from cosim import scenario
from cosim.engine import vector
from cosim.engine.loop import Loop
from cosim.network import frame_kernel, lindley
from cosim.network.frame_bits import FrameBits
from cosim.network.frame_grid import drop_frames, first_frames, last_boundary
from cosim.network.lindley import FrameQueue
from cosim.network.link import FrameLink
from cosim.network.packet import Packet
from cosim.network.scan import clamp_scan
from cosim.network.server import ServerLink
from cosim.network.server_queue import ServerQueue
from cosim.network.service import FrameService
from cosim.spec import loop_spec


@pytest.fixture(params=["compiled", "numpy"], autouse=True)
def frame_queue_kind(request, monkeypatch):
    """The compiled frame queue (where built), then the numpy one, for every test."""
    if request.param == "numpy":
        monkeypatch.setattr(lindley, "frame_kernel", lambda *a: None)
    elif frame_kernel.frame_kernel(FrameService(10.0, 100, 0.1, fading_seed=3, error_seed=4),
                                   1e4) is None:
        pytest.skip("no compiled frame queue here (_cosim_frames not built, or numpy's log1p "
                    "and log2 are not the C library's)")
    return request.param


def run_vector(sc: scenario.Scenario, **kw) -> dict:
    """The vector engine's summary of ``sc``."""
    return vector.run_vector(loop_spec(sc), **kw).summary()


def link_outcomes(sc: scenario.Scenario, **kw) -> dict:
    return vector.link_outcomes(loop_spec(sc), **kw)


def make(raw: dict, *overrides: str) -> scenario.Scenario:
    merged = json.loads(json.dumps(raw))
    merged.setdefault("run", {})["mode"] = "open-loop"
    return scenario.from_dict(merged, overrides)


def simpy_run(sc: scenario.Scenario) -> tuple[dict, dict]:
    """Summary and per-link arrays (t_enqueue, t_depart, dropped) by seq from a SimPy run."""
    loop = Loop(loop_spec(sc))
    rec: dict[str, dict[str, list]] = {}
    for name in ("uplink", "downlink"):
        link = getattr(loop, name)
        r = rec[name] = {"t_enqueue": [], "t_depart": [], "dropped": []}
        put, chained = link.put, link.on_depart

        def on_put(p, put=put, r=r):
            r["t_depart"].append(math.nan)  # slot p.seq (an ideal link departs inside put)
            r["dropped"].append(False)
            put(p)
            r["t_enqueue"].append(p.t_enqueue)
            return p

        def on_depart(p, t, dropped, chained=chained, r=r):
            r["t_depart"][p.seq] = t
            r["dropped"][p.seq] = dropped
            chained(p, t, dropped)

        link.put, link.on_depart = on_put, on_depart
    summary = loop.run().summary()
    arrays = {k: {f: np.array(v) for f, v in r.items()} for k, r in rec.items()}
    for name in arrays:
        assert arrays[name]["t_enqueue"].size == getattr(loop, name).arrived
    return summary, arrays


def assert_same_packets(sc: scenario.Scenario, rec: dict, tol: float = 0.0) -> dict:
    """The vector engine's per-packet outcomes equal the SimPy ones (times to ``tol`` s)."""
    out = link_outcomes(sc)
    for name in ("uplink", "downlink"):
        o, r = out[name], rec[name]
        assert o["t_enqueue"].size == r["t_enqueue"].size, name
        left = np.isnan(r["t_depart"])  # still queued at the end of the SimPy run
        assert np.array_equal(left, np.isnan(o["t_depart"])), name
        for key in ("t_enqueue", "t_depart"):
            a, b = r[key][~left], o[key][~left]
            if tol == 0.0:
                assert np.array_equal(a, b), (name, key)
            else:
                assert np.allclose(a, b, rtol=0.0, atol=tol), (name, key)
        assert np.array_equal(r["dropped"], o["dropped"]), name
    return out


def strip(summary: dict) -> dict:
    s = dict(summary)
    s.pop("wall_seconds")
    return json.loads(json.dumps(s, default=str))  # NaN compares equal as "NaN" text


# -- shared cases: exact equality on frame links ------------------------------------------------

CASES = {
    "sync-ks10-110k": {"run": {"duration": 20.0, "seed": 11}, "sensing": {"ks": 10},
                       "network": {"bandwidth_total": 110e3}},
    "sync-ks17-110k-heavy-drops": {"run": {"duration": 20.0, "seed": 11},
                                   "sensing": {"ks": 17},
                                   "network": {"bandwidth_total": 110e3}},
    "sync-ks12-110k-no-deadline": {"run": {"duration": 10.0, "seed": 12}, "sensing": {"ks": 12},
                                   "network": {"bandwidth_total": 110e3,
                                               "uplink": {"deadline": math.inf}}},
    "staggered-ks6": {"run": {"duration": 20.0, "seed": 3},
                      "sensing": {"ks": 6, "phase": "staggered"},
                      "network": {"bandwidth_total": 110e3}},
    "staggered-ks12-awgn-errors": {
        "run": {"duration": 10.0, "seed": 2}, "sensing": {"ks": 12, "phase": "staggered"},
        "network": {"fading": "awgn", "uplink": {"decoding_error": 0.2, "bandwidth": 7e4,
                                                 "deadline": 0.04},
                    "downlink": {"decoding_error": 0.3, "bandwidth": 5e3, "deadline": 0.02}}},
    "poisson-ks1-rayleigh": {
        "run": {"duration": 20.0, "seed": 9}, "plant": {"dt": 0.002},
        "sensing": {"ks": 1, "arrivals": "poisson", "period": 0.002},
        "network": {"uplink": {"bandwidth": 2.2e5, "deadline": 0.02},
                    "downlink": {"bandwidth": 3e4, "deadline": 0.01}}},
    "poisson-ks1-nakagami-no-deadline": {
        "run": {"duration": 20.0, "seed": 6}, "plant": {"dt": 0.005},
        "sensing": {"ks": 1, "arrivals": "poisson", "period": 0.005},
        "network": {"fading": "nakagami", "nakagami_m": 2.0,
                    "uplink": {"bandwidth": 2.1e5, "deadline": math.inf},
                    "downlink": {"bandwidth": 1e5, "deadline": math.inf}}},
    "shannon-awgn-exact-ties": {
        "run": {"duration": 10.0, "seed": 2}, "sensing": {"ks": 5},
        "network": {"fading": "awgn", "rate_model": "shannon", "blocklength": 100,
                    # 200 bits per frame exactly, T_f = 2^-10 * 0.8 s and 2^-6 s: packets end
                    # exactly on frame ends and on deadlines (15 uplink frames, 2 downlink)
                    "uplink": {"snr": 3.0, "bandwidth": 128e3, "deadline": 0.01171875},
                    "downlink": {"snr": 3.0, "bandwidth": 6400.0, "deadline": 0.03125}}},
}


@pytest.fixture(scope="module")
def simpy_cases():
    return {k: (make(v),) + simpy_run(make(v)) for k, v in CASES.items()}


@pytest.mark.parametrize("case", list(CASES))
def test_same_packets_as_simpy(simpy_cases, case):
    sc, summary, rec = simpy_cases[case]
    assert_same_packets(sc, rec)
    assert strip(run_vector(sc)) == strip(summary)


def test_cases_exercise_drops_and_both_deadline_kinds(simpy_cases):
    drops = {k: (s["links"]["uplink"]["dropped"], s["links"]["downlink"]["dropped"])
             for k, (_, s, _) in simpy_cases.items()}
    assert drops["sync-ks17-110k-heavy-drops"][0] > 1000
    assert drops["poisson-ks1-rayleigh"][1] > 1000
    assert drops["staggered-ks12-awgn-errors"][1] > 0
    assert drops["shannon-awgn-exact-ties"][0] > 0


def test_summary_has_the_simpy_keys(simpy_cases):
    sc, summary, _ = simpy_cases["sync-ks10-110k"]
    v = run_vector(sc)
    assert list(v) == list(summary)
    assert list(v["links"]["uplink"]) == list(summary["links"]["uplink"])
    assert v["wall_seconds"] > 0


def test_tiny_windows_and_clusters_change_nothing(simpy_cases, monkeypatch):
    """Windows of a few packets, clusters split at every gap: carried state, merges, cuts."""
    init = FrameQueue.__init__

    def tiny(self, *a, **k):
        k.update(gap=2, margin=1, window_packets=5, window_span=20)
        init(self, *a, **k)

    monkeypatch.setattr(FrameQueue, "__init__", tiny)
    for case in ("sync-ks17-110k-heavy-drops", "poisson-ks1-rayleigh",
                 "shannon-awgn-exact-ties"):
        sc, _, rec = simpy_cases[case]
        assert_same_packets(sc, rec)


def test_chunking_changes_nothing(simpy_cases):
    sc, summary, _ = simpy_cases["poisson-ks1-rayleigh"]
    assert strip(run_vector(sc, chunk_packets=97)) == strip(summary)
    sc, summary, _ = simpy_cases["staggered-ks6"]
    assert strip(run_vector(sc, chunk_packets=5)) == strip(summary)


def test_packets_left_queued_at_the_end():
    # an overloaded uplink without deadline: a backlog remains when the run stops
    sc = make({"run": {"duration": 3.0, "seed": 4}, "sensing": {"ks": 12},
               "network": {"uplink": {"bandwidth": 5e4, "deadline": math.inf},
                           "downlink": {"bandwidth": 2e4, "deadline": math.inf}}})
    summary, rec = simpy_run(sc)
    assert summary["links"]["uplink"]["queued"] > 100
    assert_same_packets(sc, rec)
    assert strip(run_vector(sc)) == strip(summary)


# -- verification servers --------------------------------------------------------------------------


def test_exponential_tandem_agrees_to_rounding():
    sc = make({"run": {"duration": 5000.0, "seed": 8}, "plant": {"dt": 1.0},
               "sensing": {"ks": 1, "arrivals": "poisson", "period": 1.0},
               "network": {"uplink": {"service": "exponential", "mu": 1.1, "deadline": 3.0},
                           "downlink": {"service": "exponential", "mu": 1.3,
                                        "deadline": math.inf}}})
    summary, rec = simpy_run(sc)
    assert summary["links"]["uplink"]["dropped"] > 200
    assert_same_packets(sc, rec, tol=1e-9)
    v = strip(run_vector(sc))
    ref = strip(summary)
    for link in ("uplink", "downlink"):
        for k in ("arrived", "delivered", "dropped", "queued"):
            assert v["links"][link][k] == ref["links"][link][k]
        for k in ("delay_mean", "delay_p50", "delay_p99", "delay_max"):
            assert v["links"][link][k] == pytest.approx(ref["links"][link][k], rel=1e-9)
    assert v["rounds"] == ref["rounds"] and v["rounds_lost"] == ref["rounds_lost"]
    assert v["cycle_time_mean"] == pytest.approx(ref["cycle_time_mean"], rel=1e-9)


def test_deterministic_servers_exact_with_dense_drops():
    sc = make({"run": {"duration": 50.0, "seed": 3}, "sensing": {"ks": 10},
               "network": {"uplink": {"service": "deterministic", "rate": 1.8e5,
                                      "deadline": 0.03},
                           "downlink": {"service": "deterministic", "rate": 5e3,
                                        "deadline": 0.045}}})
    summary, rec = simpy_run(sc)
    assert summary["links"]["uplink"]["dropped"] > 1000
    assert_same_packets(sc, rec)
    assert strip(run_vector(sc)) == strip(summary)


def test_ideal_network():
    sc = make({"run": {"duration": 2.0}, "sensing": {"ks": 3}, "network": {"ideal": True}})
    summary, rec = simpy_run(sc)
    assert_same_packets(sc, rec)
    assert strip(run_vector(sc)) == strip(summary)


def test_closed_loop_is_refused():
    sc = scenario.from_dict({"run": {"duration": 1.0}})
    with pytest.raises(ValueError, match="run.mode"):
        run_vector(sc)


# -- building blocks -------------------------------------------------------------------------------


@pytest.mark.parametrize("kw", [
    {"fading": "rayleigh"}, {"fading": "nakagami", "nakagami_m": 0.7},
    {"fading": "awgn"}, {"fading": "rayleigh", "rate_model": "shannon"},
    {"fading": "awgn", "rate_model": "paper"}])
def test_frame_bits_are_the_service_bits(kw):
    seeds = {"fading_seed": np.random.SeedSequence(5), "error_seed": np.random.SeedSequence(6)}
    svc = FrameService(20.0, 200, 0.05, block_size=256, **kw, **seeds)
    fb = FrameBits(svc, 1e5)
    ref = svc.bits(0, 256 * 12, 1e5)
    rng = np.random.default_rng(1)
    for _ in range(5):
        fr = np.sort(rng.choice(ref.size, 300, replace=False))
        assert np.array_equal(fb.at(fr), ref[fr])
    assert np.array_equal(fb.at(np.arange(ref.size)), ref)


def test_clamp_scan_is_the_sequential_recursion():
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 17, 1000):
        alpha = rng.normal(size=n).cumsum()
        beta = alpha + rng.exponential(2.0, n) - 1.0  # sometimes below alpha
        beta[rng.random(n) < 0.3] = np.inf
        x0 = float(rng.normal())
        x, want = x0, []
        for a, b in zip(alpha, beta, strict=True):
            x = min(max(x, a), b)
            want.append(x)
        assert np.array_equal(clamp_scan(alpha, beta, x0), np.array(want))


def test_clamp_scan_in_place_and_guessed_search_are_exact():
    rng = np.random.default_rng(3)
    alpha = rng.normal(size=500).cumsum()
    beta = alpha + rng.exponential(2.0, 500) - 1.0
    want = clamp_scan(alpha, beta, 0.5)
    assert np.array_equal(clamp_scan(alpha.copy(), beta.copy(), 0.5, overwrite=True), want)
    # _search is numpy's searchsorted whatever its guesses (good, bad, ties, NaN, -inf)
    c = np.concatenate(([0.0], np.cumsum(rng.choice([0.0, 1.0, 2.5], 2000))))
    x = np.sort(rng.uniform(-1.0, c[-1] + 1.0, 3000))
    x[::5] = c[rng.integers(0, c.size, x[::5].size)]  # ties with frame boundaries
    x[7], x[11] = np.nan, -np.inf
    good = np.minimum(np.searchsorted(c, x, "left"), c.size - 1)
    for guess in (good, np.minimum(good + rng.integers(-2, 3, x.size), c.size - 1).clip(0),
                  rng.integers(0, c.size, x.size)):
        got = lindley._search(c, x, guess.copy())
        assert np.array_equal(got, np.searchsorted(c, x, "left"))


def test_frame_grid_is_the_links_grid():
    env = simpy.Environment()
    svc = FrameService(20.0, 200, 1e-3, fading="awgn", error_seed=1)
    w = 200 / 0.0029  # T_f not a round number
    link = FrameLink(env, "l", frames=svc, bandwidth=w, deadline=0.013)
    tf = link.frame_duration
    rng = np.random.default_rng(3)
    t = np.concatenate(([0.0, tf, 2 * tf, 7 * tf], np.sort(rng.uniform(0.0, 50.0, 2000))))
    ka = first_frames(t, tf)
    assert [link._first_start_at_or_after(float(x)) for x in t] == ka.tolist()
    kd = drop_frames(t + 0.013, ka, tf, 10**9)
    for x, k in zip(t.tolist(), kd.tolist(), strict=True):
        p = Packet(1.0)
        p.deadline, p._ka = x + 0.013, link._first_start_at_or_after(x)
        assert link._drop_time(p) == k * tf
    t_end = 20.0
    k = last_boundary(t_end, tf)
    assert k * tf <= t_end < (k + 1) * tf


def test_frame_queue_against_frame_link_with_tiny_windows(frame_queue_kind):
    svc = FrameService(10.0, 100, 0.1, fading="rayleigh", fading_seed=3, error_seed=4,
                       block_size=64)
    w, d = 1e4, 0.06
    rng = np.random.default_rng(5)
    times = np.sort(np.concatenate((rng.uniform(0, 30, 1500), np.repeat(rng.uniform(0, 30, 40),
                                                                        8))))
    sizes = rng.integers(100, 1500, times.size).astype(float)
    env = simpy.Environment()
    got: dict[int, tuple[float, bool]] = {}
    link = FrameLink(env, "l", frames=svc, bandwidth=w, deadline=d,
                     on_depart=lambda p, t, dr: got.__setitem__(p.seq, (t, dr)))

    put: list[float] = []

    def src():
        for t, b in zip(times.tolist(), sizes.tolist(), strict=True):
            yield env.timeout(t - env.now)
            put.append(link.put(Packet(b)).t_enqueue)

    t_end = 24.99537  # not a frame boundary: SimPy's run(until=...) is exclusive there
    env.process(src())
    env.run(until=t_end)
    times = np.array(put)
    sizes = sizes[:times.size]
    q = FrameQueue(svc, w, d, t_end=t_end, gap=3, margin=2,
                   window_packets=11, window_span=40)
    assert (q.kernel is not None) == (frame_queue_kind == "compiled")
    half = times.size // 2
    out = [q.run(times[:half], sizes[:half]), q.run(times[half:], sizes[half:])]
    t_out = np.concatenate([o[0] for o in out])
    dropped = np.concatenate([o[1] for o in out])
    assert len(got) > 1000 and sum(dr for _, dr in got.values()) > 100
    for seq in range(times.size):
        if seq in got:
            assert (t_out[seq], bool(dropped[seq])) == got[seq], seq
        else:
            assert math.isnan(t_out[seq])
    assert lindley.BIT_TOL == 1e-6


# -- the deadline domain: d >= 0 or inf in every link of both engines ------------------------------


def _simpy_outcomes(make_link, times, sizes, t_end):
    """Put ``sizes`` at ``times`` on a SimPy link; its put times and ``seq -> (t_out, dropped)``."""
    env = simpy.Environment()
    got: dict[int, tuple[float, bool]] = {}
    link = make_link(env, lambda p, t, dr: got.__setitem__(p.seq, (t, dr)))
    put: list[float] = []

    def src():
        for t, b in zip(times.tolist(), sizes.tolist(), strict=True):
            yield env.timeout(t - env.now)
            put.append(link.put(Packet(b)).t_enqueue)

    env.process(src())
    env.run(until=t_end)
    return np.array(put), got


def _zero_deadline_times(tf: float) -> np.ndarray:
    """Put times [s]: random, bursts at one instant, and exact frame starts (incl. t = 0)."""
    rng = np.random.default_rng(11)
    on_grid = np.array([0.0, tf, 5 * tf, 123 * tf, 800 * tf])
    return np.sort(np.concatenate((rng.uniform(0, 9, 600), np.repeat(rng.uniform(0, 9, 20), 5),
                                   on_grid)))


def test_zero_deadline_drops_everything_on_a_frame_link_in_both_engines():
    svc = FrameService(10.0, 100, 0.1, fading="rayleigh", fading_seed=3, error_seed=4,
                       block_size=64)
    w = 1e4
    tf = 100 / w
    times = _zero_deadline_times(tf)
    sizes = np.random.default_rng(12).integers(100, 1500, times.size).astype(float)
    t_end = 8.99537  # not a frame boundary: SimPy's run(until=...) is exclusive there
    put, got = _simpy_outcomes(
        lambda env, cb: FrameLink(env, "l", frames=svc, bandwidth=w, deadline=0.0, on_depart=cb),
        times, sizes, t_end)
    t_out, dropped = FrameQueue(svc, w, 0.0, t_end=t_end).run(put, sizes[:put.size])
    assert len(got) > 500
    for seq in range(put.size):
        if seq in got:
            assert (t_out[seq], bool(dropped[seq])) == got[seq], seq
        else:
            assert math.isnan(t_out[seq])
    done = ~np.isnan(t_out)
    assert done.sum() == len(got) and dropped[done].all()
    # dropped at the first frame start at or after the put time
    assert np.array_equal(t_out[done], first_frames(put, tf)[done] * tf)


@pytest.mark.parametrize("kind", ["exponential", "deterministic"])
def test_zero_deadline_drops_everything_on_a_server_in_both_engines(kind):
    kw = {"mu": 50.0, "seed": 9} if kind == "exponential" else {"rate": 2e4}
    times = _zero_deadline_times(0.01)
    sizes = np.random.default_rng(13).integers(100, 1500, times.size).astype(float)
    t_end = 8.99537
    put, got = _simpy_outcomes(
        lambda env, cb: ServerLink(env, "s", kind=kind, deadline=0.0, on_depart=cb, **kw),
        times, sizes, t_end)
    t_out, dropped = ServerQueue(kind, deadline=0.0, t_end=t_end, **kw).run(put,
                                                                          sizes[:put.size])
    assert len(got) == put.size > 500
    assert [(float(t), bool(d)) for t, d in zip(t_out, dropped, strict=True)] == \
        [got[seq] for seq in range(put.size)]
    assert dropped.all() and np.array_equal(t_out, put)  # each dropped on arrival


@pytest.mark.parametrize("bad", [-1e-9, -1.0, -math.inf, math.nan])
def test_every_link_has_one_deadline_domain(bad):
    svc = FrameService(10.0, 100, 0.1, fading="awgn", error_seed=4)
    server = {"kind": "exponential", "mu": 50.0, "seed": 9}
    msg = f"deadline must be >= 0 s or inf, got {float(bad)!r}"
    builders = [
        lambda d: FrameLink(simpy.Environment(), "l", frames=svc, bandwidth=1e4, deadline=d),
        lambda d: ServerLink(simpy.Environment(), "s", deadline=d, **server),
        lambda d: FrameQueue(svc, 1e4, d, t_end=1.0),
        lambda d: ServerQueue(deadline=d, t_end=1.0, **server),
    ]
    for build in builders:
        for good in (0.0, 0.02, math.inf):
            assert build(good).deadline == good
        with pytest.raises(ValueError) as err:
            build(bad)
        assert str(err.value) == msg
    link = builders[0](0.0)
    with pytest.raises(ValueError, match="deadline must be >= 0 s or inf"):
        link.set_deadline(bad)
