"""SNC bounds (cosim.theory.snc) against exact queueing theory and hand-worked cases."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.special import gammaincc

from cosim import scenario
from cosim.engine import run
from cosim.snc_model import snc_link, snc_loop
from cosim.spec import loop_spec
from cosim.theory import LinkModel
from cosim.theory.snc import (
    Arrivals,
    decay_exponent,
    delay_bound,
    delay_quantile,
    exponential_service,
    frame_service,
    log_cycle_bound,
    log_delay_bound,
    log_loss_bound,
)

ROOT = Path(__file__).resolve().parents[1]


def test_mm1_bound_is_above_the_exact_sojourn_ccdf_and_tight():
    """M/M/1 at load 0.8: exact sojourn CCDF e^{-(mu - lambda) t}."""
    lam, mu = 80.0, 100.0
    arr = Arrivals("poisson", 1000.0, lam * 0.01, 0.01)  # 0.8 packets per 10 ms
    svc = exponential_service(mu)
    assert decay_exponent(arr, svc) == pytest.approx(mu - lam)
    t = np.linspace(0.0, 1.0, 50)
    exact = np.exp(-(mu - lam) * t)
    b = delay_bound(arr, svc, t)
    assert np.all(b >= exact * (1 - 1e-12))
    assert b[0] == 1.0
    for eps in (1e-3, 1e-6):
        d_exact = math.log(1 / eps) / (mu - lam)
        ratio = delay_quantile(arr, svc, eps) / d_exact
        assert 1.0 <= ratio <= 1.5
    # far in the tail the bound is mu/lambda times the exact CCDF (Kingman's 1/rho)
    assert b[-1] / exact[-1] == pytest.approx(mu / lam, rel=1e-6)


def test_batch_exponential_server_walk_root_and_gamma_head():
    """D^X/M/1: theta* solves k ln(mu/(mu-theta)) = theta T; the batch's last packet
    needs all k services at least: Pr{T > t} >= Pr{Gamma(k, mu) > t}, and the bound is above."""
    k, per, mu = 4, 0.1, 60.0
    arr = Arrivals("batch", 100.0, k, per)
    svc = exponential_service(mu)
    ts = decay_exponent(arr, svc)
    assert k * math.log(mu / (mu - ts)) == pytest.approx(ts * per, rel=1e-10)
    t = np.linspace(0.0, 0.5, 30)
    last = delay_bound(arr, svc, t, position=k)
    assert np.all(last >= gammaincc(k, mu * t) - 1e-15)
    # the per-packet average is below the last packet's bound, above the first's
    avg = delay_bound(arr, svc, t)
    first = delay_bound(arr, svc, t, position=1)
    assert np.all(avg <= last + 1e-15) and np.all(avg >= first - 1e-15)


def _awgn_shannon(snr: float = 3.0) -> LinkModel:
    return LinkModel(snr=snr, blocklength=100, error_prob=1e-3, theta=1e-3, fading="awgn",
                     rate_model="shannon")


def test_deterministic_frames_hand_worked():
    """AWGN with Shannon rate: every frame serves c = n log2(1 + snr) = 200 bits exactly.

    10 packets of 100 bits every 10 ms, frames of 0.1 ms (100 per period): the
    batch clears in 5 frames, so packet i departs by the end of frame
    ceil(i 100 / 200) after its first frame; a packet arrives at most a frame
    before its first frame starts. The bound must be ~0 once K = floor(d/T_f) - 1
    frames hold the bits, and 1 where fewer could not.
    """
    link = _awgn_shannon()
    svc = frame_service(link, 1e6)  # T_f = 100 / 1e6 = 0.1 ms
    assert svc.frame_time == pytest.approx(1e-4)
    assert float(-svc.log_mgf(1.0)[0]) == pytest.approx(200.0)
    arr = Arrivals("batch", 100.0, 10, 0.01)
    assert math.isinf(decay_exponent(arr, svc))
    for i in (1, 3, 9):  # odd: the bits do not fill their last frame exactly
        frames = math.ceil(i * 100 / 200)
        d_ok = (frames + 1 + 0.5) * svc.frame_time  # K = frames
        assert delay_bound(arr, svc, d_ok, position=i) < 1e-100
        d_short = (frames + 0.5) * svc.frame_time  # K = frames - 1: not enough bits
        assert delay_bound(arr, svc, d_short, position=i) == 1.0


def test_bounds_are_monotone_and_loss_is_delay_at_the_deadline():
    link = LinkModel(snr=20.0, blocklength=200, error_prob=1e-3, theta=1e-3)
    svc = frame_service(link, 891.4e3)
    for arr in (Arrivals("batch", 1000.0, 10, 0.05), Arrivals("staggered", 1000.0, 10, 0.05),
                Arrivals("poisson", 1000.0, 10, 0.05),
                Arrivals("periodic-jitter", 200.0, 1, 0.05, jitter=0.09)):
        d = np.linspace(0.0, 0.02, 200)
        lb = log_delay_bound(arr, svc, d)
        assert np.all(lb <= 0.0) and lb[0] == 0.0
        assert np.all(np.diff(lb) <= 1e-12)
        assert log_loss_bound(arr, svc, 0.01) == pytest.approx(log_delay_bound(arr, svc, 0.01))
        q = delay_quantile(arr, svc, 1e-3)
        assert delay_bound(arr, svc, q) <= 1e-3 < delay_bound(arr, svc, q * (1 - 1e-6) - 1e-9)


def test_unstable_link_has_no_bound():
    link = LinkModel(snr=20.0, blocklength=200, error_prob=1e-3, theta=1e-3)
    svc = frame_service(link, 100e3)  # ~ 0.5 Mbit/s mean against 1 Mbit/s
    arr = Arrivals("batch", 1000.0, 50, 0.05)
    assert decay_exponent(arr, svc) == 0.0
    assert log_delay_bound(arr, svc, 10.0) == 0.0
    assert math.isinf(delay_quantile(arr, svc, 1e-3))


def test_frame_service_does_not_depend_on_bandwidth_but_its_duration():
    link = LinkModel(snr=20.0, blocklength=200, error_prob=1e-3, theta=1e-3)
    a, b = frame_service(link, 500e3), frame_service(link, 1e6)
    assert a.frame_time == pytest.approx(2 * b.frame_time)
    th = np.array([1e-4, 1e-3, 1e-2])
    np.testing.assert_allclose(a.log_mgf(th), b.log_mgf(th))


def _table1_uplink(**over):
    ov = {"run.mode": "open-loop", "network.uplink.bandwidth": 891.4e3,
          "network.uplink.deadline": math.inf, **over}
    return loop_spec(scenario.load(ROOT / "scenarios" / "paper-table1.toml", ov))


@pytest.mark.parametrize("path, over", [
    ("paper-table1.toml", {"run.mode": "open-loop", "network.uplink.bandwidth": 891.4e3,
                           "network.uplink.deadline": math.inf, "run.duration": 400.0}),
    ("validate-uplink-tail.toml", {"network.uplink.eps": None, "network.uplink.deadline": math.inf,
                                   "run.duration": 400.0}),
])
def test_tightness_against_the_simulated_quantile(path, over):
    """SNC delay at 1e-3 within 1.2x of the simulated 0.999 quantile (no deadline)."""
    spec = loop_spec(scenario.load(ROOT / "scenarios" / path, over))
    arr, svc = snc_link(spec, "uplink")
    res = run(spec, "vector")
    d = np.sort(res.delays["uplink"])
    assert res.counts["uplink"].dropped == 0 and d.size > 50_000
    q999 = d[math.ceil(0.999 * d.size) - 1]
    b3 = delay_quantile(arr, svc, 1e-3)
    assert q999 <= b3 <= 1.2 * q999
    # the bound is above the empirical CCDF everywhere on a grid
    grid = np.linspace(0.0, d[-1], 60)
    emp = 1.0 - np.searchsorted(d, grid, side="right") / d.size
    assert np.all(delay_bound(arr, svc, grid) >= emp)


def test_snc_loop_of_table1_and_cycle_bound():
    spec = loop_spec(scenario.load(ROOT / "scenarios" / "paper-table1.toml"))
    lp = snc_loop(spec)
    assert lp.arr_u.kind == "batch" and lp.arr_u.packets == 10
    assert lp.arr_d.kind == "periodic-jitter" and lp.arr_d.packet_bits == 200.0
    assert lp.arr_d.jitter == pytest.approx(max(spec.uplink.deadline, lp.svc_u.frame_time))
    assert lp.svc_u.frame_time == pytest.approx(200 / spec.uplink.bandwidth)
    d = np.array([0.002, 0.005, 0.01, 0.05])
    lc = log_cycle_bound(lp.arr_u, lp.svc_u, lp.arr_d, lp.svc_d, d,
                         deadline_u=lp.deadline_u, deadline_d=lp.deadline_d)
    assert np.all(np.diff(lc) <= 1e-12)
    # the cycle takes at least the uplink's last packet's time: the bound is above its bound
    lu = log_delay_bound(lp.arr_u, lp.svc_u, d, position=10)
    assert np.all(lc >= lu - 1e-12)


def test_adapter_jitter_compute_delay_and_unsupported_links():
    from cosim.montecarlo.snc_checks import snc_predictions
    from cosim.snc_model import SncUnsupported

    t1 = ROOT / "scenarios" / "paper-table1.toml"
    base = loop_spec(scenario.load(t1))
    slow = loop_spec(scenario.load(t1, {"control.compute_delay": 0.004}))
    a0, a1 = snc_link(base, "downlink")[0], snc_link(slow, "downlink")[0]
    assert a1.jitter - a0.jitter == pytest.approx(0.008)  # wait for the solver + the solve
    # staggered: the last sensor's offset (k_s - 1) T_s / k_s is in the jitter
    st = loop_spec(scenario.load(t1, {"sensing.phase": "staggered"}))
    assert snc_link(st, "downlink")[0].jitter - a0.jitter == pytest.approx(0.045)
    assert snc_link(st, "uplink")[0].kind == "staggered"
    # closed loop, c = 0: a round is stale only after a period of uplink sojourn
    assert snc_loop(base).cycle_cap_u == pytest.approx(base.period, rel=1e-6)
    for over in ({"network.ideal": True}, {"run.mode": "open-loop",
                                           "network.uplink.service": "deterministic",
                                           "network.uplink.rate": 1e6}):
        with pytest.raises(SncUnsupported):
            snc_loop(loop_spec(scenario.load(t1, over)))
    joint = loop_spec(scenario.load(t1, {"control.p1": "joint"}))
    links, cycle = snc_predictions(joint, {}, [])
    assert not cycle["available"] and not links["uplink"]["available"]
    links, cycle = snc_predictions(slow, {n: {"check_d": []} for n in ("uplink", "downlink")},
                                   [0.15])
    assert links["uplink"]["available"] and not cycle["available"]  # stale rounds at c > 0


def test_log_bounds_near_one_are_exactly_one():
    """A bound within 1e-12 of 1 (in ln) is 1 exactly: a share measured at 1 never trips it
    (docs/model.md 8.4); further out the bound is untouched."""
    from cosim.theory.snc import LOG_ONE, snap_one

    x = np.array([-1e-16, -2.2e-16, -1e-13, LOG_ONE, -1e-11, -0.5, 0.0])
    assert snap_one(x).tolist() == [0.0, 0.0, 0.0, LOG_ONE, -1e-11, -0.5, 0.0]
    # Poisson packets: the phase average came out at 1 - 1e-16 at small d before the rounding
    svc = frame_service(LinkModel(20.0, 200, 1e-3, 1e-3), 891.4e3)
    d = np.linspace(0.0, 0.02, 2001)
    for arr in (Arrivals("poisson", 1000.0, 1.0, 0.05), Arrivals("batch", 1000.0, 10.0, 0.05)):
        lg = log_delay_bound(arr, svc, d)
        assert np.all((lg == 0.0) | (lg <= LOG_ONE))
        assert np.any(lg == 0.0) and np.any(lg < -10)
        assert np.all(np.diff(lg) <= 0)
