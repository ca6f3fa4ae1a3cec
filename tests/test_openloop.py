"""Open-loop runs of the whole loop against queueing theory, and their MCAP logs."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader
from scipy import stats

import cosim
from cosim import scenario
from cosim.engine.loop import Loop
from cosim.log import LogReader
from cosim.runner import run_scenario
from cosim.spec import loop_spec
from cosim.theory import LinkModel, effective_capacity

OPEN = {"run": {"mode": "open-loop"}}


def make(raw: dict, *overrides: str) -> scenario.Scenario:
    merged = json.loads(json.dumps(raw))
    merged.setdefault("run", {})["mode"] = "open-loop"
    return scenario.from_dict(merged, overrides)


def packets(path, topic):
    return [m for _, _, m in LogReader(path).messages(topic)]


# Successive sojourns of an M/M/1 queue are correlated (at load 1/2 over some ten
# packets), and KS needs independent samples: unthinned, the test below rejected
# at 1 % for 11 of 31 seeds. Every THIN-th packet (40 s apart) is nearly independent:
# over 100 seeds (vector engine) the thinned tests reject at 5 % for 3-5 of them.
THIN = 20
TANDEM = (0.5, 1.0, 1.5)  # lambda, mu_u, mu_d [packet/s]


def tandem_scenario(seed: int, duration: float = 60000.0) -> scenario.Scenario:
    lam, mu1, mu2 = TANDEM
    return make({
        "run": {"duration": duration, "seed": seed},
        "plant": {"dt": 2.0},
        "sensing": {"ks": 1, "arrivals": "poisson", "period": 1 / lam},
        "network": {"uplink": {"service": "exponential", "mu": mu1, "deadline": math.inf},
                    "downlink": {"service": "exponential", "mu": mu2, "deadline": math.inf}},
    })


def tandem_pvalues(s1: np.ndarray, s2: np.ndarray) -> tuple[float, float, float]:
    """KS p-values of the thinned sojourns at each node (Exp(mu - lambda)) and end to end
    (hypoexponential(mu_u - lambda, mu_d - lambda))."""
    lam, mu1, mu2 = TANDEM
    a, b = mu1 - lam, mu2 - lam

    def cdf(x):
        return 1 - (b * np.exp(-a * x) - a * np.exp(-b * x)) / (b - a)

    return (stats.kstest(s1[::THIN], "expon", args=(0, 1 / a)).pvalue,
            stats.kstest(s2[::THIN], "expon", args=(0, 1 / b)).pvalue,
            stats.kstest((s1 + s2)[::THIN], cdf).pvalue)


def test_tandem_mm1_end_to_end_is_hypoexponential(tmp_path):
    lam, mu1, mu2 = TANDEM
    sc = tandem_scenario(7)
    out = tmp_path / "mm1.mcap"
    summary = run_scenario(sc, out=out)
    up = {m["round"]: m["delay"] for m in packets(out, "/net/uplink/packet")}
    dn = {m["round"]: m["delay"] for m in packets(out, "/net/downlink/packet")}
    rounds = sorted(set(up) & set(dn))[200:]  # drop the warm-up
    s1 = np.array([up[r] for r in rounds])
    s2 = np.array([dn[r] for r in rounds])
    # each node: sojourn ~ Exp(mu - lam); end to end: hypoexponential (thinned samples)
    assert min(tandem_pvalues(s1, s2)) > 0.01
    assert s1.mean() == pytest.approx(1 / (mu1 - lam), rel=0.05)
    # Reich: the sojourns of one customer at the two nodes are independent (|r| <= 0.038
    # over 60 seeds of this length)
    assert abs(stats.pearsonr(s1, s2)[0]) < 0.05
    # the loop's cycle time is the end-to-end delay (release at once on delivery)
    cycles = {m["round"]: m["cycle_time"] for m in packets(out, "/loop/cycle")}
    for r in rounds[:500]:
        assert cycles[r] == pytest.approx(up[r] + dn[r], abs=1e-9)
    assert summary["links"]["uplink"]["dropped"] == 0


def test_tandem_mm1_ks_false_rejections_over_seeds():
    """The thinned KS tests reject a correct tandem at about their level: over 24 seeds
    (vector engine, the same 60000 s), each test's rejections at alpha = 5 % stay within
    the 99.9 % quantile of Binomial(24, alpha), and so does their total over the three."""
    seeds, alpha = range(100, 124), 0.05
    rejections = np.zeros(3, dtype=int)
    for seed in seeds:
        run = cosim.simulate(tandem_scenario(seed), engine="vector")
        s1, s2 = (np.asarray(run.delays[k]) for k in ("uplink", "downlink"))
        n = min(s1.size, s2.size)  # FIFO, no drops: delivery order is round order
        rejections += np.array(tandem_pvalues(s1[200:n], s2[200:n])) < alpha
    limit = stats.binom.ppf(0.999, len(seeds), alpha)
    assert np.all(rejections <= limit), (rejections, limit)
    assert rejections.sum() <= stats.binom.ppf(0.999, 3 * len(seeds), alpha), rejections


def test_deterministic_service_by_hand(tmp_path):
    # 3 sensors, 1000-bit packets at 10 kbit/s: a batch at t_j leaves at +0.1, +0.2, +0.3 s;
    # the 10 x 20-bit command at 2 kbit/s leaves 0.1 s after the batch is complete.
    sc = make({
        "run": {"duration": 5.0},
        "plant": {"dt": 0.5},
        "sensing": {"ks": 3, "period": 1.0, "sigma": 0.0},
        "network": {"uplink": {"service": "deterministic", "rate": 1e4, "deadline": math.inf},
                    "downlink": {"service": "deterministic", "rate": 2e3,
                                 "deadline": math.inf}},
    })
    out = tmp_path / "det.mcap"
    run_scenario(sc, out=out)
    up = packets(out, "/net/uplink/packet")
    for m in up:
        j = m["round"]
        assert m["t_enqueue"] == pytest.approx(j * 1.0)
        assert m["delay"] == pytest.approx(0.1 * (m["sensor"] + 1), abs=1e-12)
    cycles = packets(out, "/loop/cycle")
    assert len(cycles) == 5
    for c in cycles:
        assert c["cycle_time"] == pytest.approx(0.4, abs=1e-12)
        assert c["lost"] is False


def test_fading_queue_tail_decays_at_theta_star():
    """A constant-rate-like source (one A-bit packet per frame) makes the bit queue at frame
    starts a Lindley recursion, so Pr{Q > q} ~ exp(-theta* q) with C(theta*) = lambda
    (Cramer-Lundberg). Counting whole packets, the tail is geometric with ratio
    exp(-theta* A); its maximum-likelihood estimate over the top 10 % is compared."""
    w, n = 1e5, 200
    t_f = n / w
    link = LinkModel(20.0, n, 1e-3, 1e-3)
    mean_rate = float(effective_capacity(0.0, w, 20.0, n, 1e-3))
    lam = 0.8 * mean_rate
    bits = lam * t_f
    theta_star = link.decay_rate(lam, w)
    duration = 300.0
    sc = make({
        "run": {"duration": duration, "seed": 1},
        "plant": {"dt": t_f},
        "sensing": {"ks": 1, "period": t_f, "packet_bits": bits},
        "network": {"uplink": {"bandwidth": w, "deadline": math.inf},
                    "downlink": {"bandwidth": 1e6, "deadline": math.inf}},
    })
    loop = Loop(loop_spec(sc))
    trace: list[tuple[float, float]] = []
    deliver = loop.uplink.on_depart

    def record(p, t, dropped):
        trace.append((p.t_enqueue, t))
        deliver(p, t, dropped)

    loop.uplink.on_depart = record
    loop.run()
    t_enq, t_dep = np.array(trace).T
    times = np.arange(1000, int(duration / t_f) - 10) * t_f  # frame starts after warm-up
    in_system = (np.searchsorted(np.sort(t_enq), times + 1e-12, side="right")
                 - np.searchsorted(np.sort(t_dep), times + 1e-12, side="right"))
    k0 = int(np.quantile(in_system, 0.9))
    excess = in_system[in_system >= k0] - k0
    ratio = excess.mean() / (1 + excess.mean())
    assert -math.log(ratio) / bits == pytest.approx(theta_star, rel=0.15)

    # Theorem 1's tail exp(-theta C(theta) d) at the design theta (< theta*). Delays are
    # whole frames (d is taken between frame multiples). At small d it is VIOLATED: at
    # d = 1.5 frames half the packets (those queued behind another) take 2 frames, 0.50
    # measured against 0.38 predicted; from 2.5 frames on it holds, loosely (theta < theta*).
    delays = t_dep - t_enq
    theta = 1e-3
    cap = link.capacity(theta, w)
    assert theta < theta_star
    assert (delays > 1.5 * t_f).mean() > 1.2 * math.exp(-theta * cap * 1.5 * t_f)
    for k in range(2, 7):
        d = (k + 0.5) * t_f
        assert (delays > d).mean() <= math.exp(-theta * cap * d)
    # at the true decay rate the approximation exp(-theta* lambda d) is of the right order
    d = 2.5 * t_f
    assert 0.1 < (delays > d).mean() / math.exp(-theta_star * lam * d) < 10


def test_deadlines_and_conservation_under_heavy_load(tmp_path):
    sc = make({
        "run": {"duration": 20.0, "seed": 11},
        "sensing": {"ks": 16},
        "network": {"bandwidth_total": 110e3},
    })
    out = tmp_path / "heavy.mcap"
    s = run_scenario(sc, out=out)
    up = s["links"]["uplink"]
    assert up["dropped"] > 0
    assert up["arrived"] == up["delivered"] + up["dropped"] + up["queued"]
    dn = s["links"]["downlink"]
    assert dn["arrived"] == dn["delivered"] + dn["dropped"] + dn["queued"]
    for m in packets(out, "/net/uplink/packet") + packets(out, "/net/downlink/packet"):
        if not m["dropped"]:
            assert m["t_depart"] <= m["deadline"] + 1e-12
        else:
            assert m["t_depart"] <= m["deadline"] + 1e-12  # dropped at a frame start before it
    # every sample message has its packet message once it left
    samples = packets(out, "/sensing/sample")
    assert len(samples) == up["arrived"]


def test_log_reads_back_with_the_official_reader_and_matches_the_summary(tmp_path):
    sc = make({"run": {"duration": 5.0}, "network": {"bandwidth_total": 110e3},
               "sensing": {"ks": 15}})
    out = tmp_path / "run.mcap"
    s = run_scenario(sc, out=out)
    counts: dict[str, int] = defaultdict(int)
    delays: dict[str, list[float]] = defaultdict(list)
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        validators = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            v = validators.setdefault(channel.topic,
                                      Draft202012Validator(json.loads(schema.data)))
            msg = json.loads(message.data)
            v.validate(msg)
            assert message.log_time == round(msg["t"] * 1e9)
            counts[channel.topic] += 1
            if channel.topic.startswith("/net/") and not msg["dropped"]:
                delays[channel.topic].append(msg["delay"])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["scenario"]["scenario"])["network"]["bandwidth_total"] == 110e3
    for link in ("uplink", "downlink"):
        d = np.array(delays[f"/net/{link}/packet"])
        assert len(d) == s["links"][link]["delivered"]
        assert np.median(d) == pytest.approx(s["links"][link]["delay_p50"])
    assert counts["/loop/cycle"] == s["rounds"]


def test_same_seed_same_log_other_seed_differs(tmp_path):
    sc = make({"run": {"duration": 2.0}, "network": {"bandwidth_total": 110e3},
               "sensing": {"ks": 14}})

    def messages(seed):
        out = tmp_path / f"s{seed}-{np.random.default_rng().integers(1e9)}.mcap"
        run_scenario(sc, seed=seed, out=out)
        return [(t, ts, {k: v for k, v in m.items() if not k.startswith("wall_")})
                for t, ts, m in LogReader(out).messages()]

    a, b, c = messages(5), messages(5), messages(6)
    assert a == b
    assert a != c


def test_staggered_sensors_sample_spread_over_the_period(tmp_path):
    sc = make({"run": {"duration": 1.0}, "sensing": {"ks": 4, "phase": "staggered"}})
    out = tmp_path / "stag.mcap"
    run_scenario(sc, out=out)
    for m in packets(out, "/sensing/sample"):
        assert m["t"] == pytest.approx(m["round"] * 0.05 + m["sensor"] * 0.05 / 4)


def test_changing_one_sensor_count_keeps_other_streams(tmp_path):
    """Sensor 0's noise does not depend on how many sensors there are."""
    def first_samples(ks):
        out = tmp_path / f"ks{ks}.mcap"
        run_scenario(make({"run": {"duration": 0.5}, "sensing": {"ks": ks}}), out=out)
        return [m["y"] for m in packets(out, "/sensing/sample") if m["sensor"] == 0]

    assert first_samples(2) == first_samples(5)
