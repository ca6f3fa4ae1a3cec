"""Theorem 2 with the true decay rate theta*_u, where it binds (docs/model.md sections 2.4-2.5).

Chang's departure effective bandwidth L(theta) depends on the uplink queue's
decay rate theta_q only when theta > theta_q; the corrected model takes theta_q
= theta*_u, the root of C_u(theta) = lambda_u, and the paper's Theorem 2 the
design exponent theta_u. The points below are chosen where the two differ by a
factor of 1.5 to 5 and the evaluation theta lies above theta*_u, so the choice of
theta_q changes the result by 1 % or more, 1e5 times the tolerance.

The reference is independent of cosim.theory: Rayleigh fading with the Shannon
rate has the closed form E[(1 + rho g)^-a] = (1/rho) e^(1/rho) E_a(1/rho),
a = theta n / ln 2 (valid for theta < 0 too), evaluated with mpmath; theta*_u is
its root by our own Brent search, and Chang's formula is written out here.
"""

from __future__ import annotations

import mpmath
import pytest
from scipy.optimize import brentq

from cosim import scenario
from cosim.montecarlo.model import point_model
from cosim.theory import LinkModel, NetworkModel

SNR_U, SNR_D, N_BL = 20.0, 30.0, 200


def c_ref(theta: float, snr: float = SNR_U, n: int = N_BL) -> float:
    """Closed-form effective capacity per Hz [bit/s/Hz], Rayleigh fading, Shannon rate."""
    with mpmath.workdps(40):
        a = mpmath.mpf(theta) * n / mpmath.log(2)
        z = 1 / mpmath.mpf(snr)
        ex = z * mpmath.exp(z) * mpmath.expint(a, z)
        return float(-1 / (mpmath.mpf(theta) * n) * mpmath.log(ex))


def theta_star_ref(lam: float, w: float) -> float:
    """theta* [1/bit] with W c(theta*) = lam [bit/s], by Brent on the closed form."""
    return brentq(lambda th: w * c_ref(th) - lam, 1e-9, 1.0, xtol=1e-16, rtol=1e-13)


def chang_ref(lam: float, theta_q: float, theta: float, w: float) -> float:
    """Chang's L(theta) [bit/s] of the departures of a queue fed at lam, decay rate theta_q."""
    if theta <= theta_q:
        return lam
    return ((theta - theta_q) * w * c_ref(theta_q - theta) + lam * theta_q) / theta


def bandwidth_for(lam: float, theta_star: float) -> float:
    """The uplink bandwidth [Hz] at which lam [bit/s] has decay rate theta_star."""
    return lam / c_ref(theta_star)


# one sensor, 500-bit command packets: scale c = N gamma / (beta k_s) = 0.5, and
# theta_d = 4e-3 puts the downlink's evaluation point c theta_d = 2e-3 above theta_u
BETA, GAMMA, HORIZON, T_S, TH_U, TH_D = 1000.0, 50.0, 10, 0.05, 1e-3, 4e-3


def make_net(departure_model: str) -> NetworkModel:
    up = LinkModel(SNR_U, N_BL, 1e-3, TH_U, rate_model="shannon")
    dn = LinkModel(SNR_D, N_BL, 2e-3, TH_D, rate_model="shannon")
    return NetworkModel(up, dn, 1, BETA, GAMMA, HORIZON, T_S, 1e6, 0.15,
                        departure_model=departure_model)


@pytest.mark.parametrize("theta_star", [2e-4, 5e-4, 1.5e-3])
def test_lambda_d_uses_the_true_decay_rate(theta_star):
    net = make_net("chang")
    lam, c = net.lambda_u, net.scale
    assert c == 0.5 and lam == 2e4
    w_u = bandwidth_for(lam, theta_star)
    ts = theta_star_ref(lam, w_u)
    assert ts == pytest.approx(theta_star, rel=1e-9)
    assert float(net.uplink.decay_rate(lam, w_u)) == pytest.approx(ts, rel=1e-7)
    want = c * chang_ref(lam, ts, c * TH_D, w_u)
    with_design = c * chang_ref(lam, TH_U, c * TH_D, w_u)
    assert abs(want / with_design - 1) > 0.01  # the point binds: theta_q matters here
    assert net.lambda_d(w_u) == pytest.approx(want, rel=1e-7)


def test_lambda_d_paper_model_uses_theta_u_unscaled():
    net = make_net("paper")
    lam, c = net.lambda_u, net.scale
    w_u = bandwidth_for(lam, 5e-4)
    want = c * chang_ref(lam, TH_U, TH_D, w_u)
    assert abs(want / (c * chang_ref(lam, theta_star_ref(lam, w_u), TH_D, w_u)) - 1) > 0.01
    assert net.lambda_d(w_u) == pytest.approx(want, rel=1e-7)


def test_monte_carlo_departure_prediction_uses_the_true_decay_rate():
    """The L_u(theta) that `cosim validate` judges the departures against (departure_eb)."""
    lam = 1000.0 * 10 / 0.05  # Table I: beta k_s / T_s = 200 kbit/s
    ts_want = 5e-3  # five times theta_u = 1e-3
    w_u = bandwidth_for(lam, ts_want)
    sc = scenario.from_dict({
        "run": {"mode": "open-loop", "duration": 2.0},
        "network": {"rate_model": "shannon",
                    "uplink": {"bandwidth": w_u, "eps": 1e-3},
                    "downlink": {"bandwidth": 60e3, "eps": 1e-3}},
    })
    model = point_model(sc)
    ts = theta_star_ref(lam, w_u)
    assert model["links"]["uplink"]["theta_star"] == pytest.approx(ts, rel=1e-7)
    thetas = {th["label"]: th for th in model["departure"]["thetas"]}
    assert set(thetas) == {"c*theta_d", "theta*_u", "2*theta*_u"}
    assert thetas["theta*_u"]["theta"] == pytest.approx(ts, rel=1e-7)
    bound = 0
    for th in thetas.values():
        want = chang_ref(lam, ts, th["theta"], w_u)
        assert th["L_u"] == pytest.approx(want, rel=1e-7), th
        bound += abs(chang_ref(lam, TH_U, th["theta"], w_u) / want - 1) > 0.05
    assert bound == 2  # theta*_u and 2 theta*_u lie above theta_u: there theta_q matters
    # at theta = theta*_u the departures have the arrivals' rate; above it they are burstier
    assert thetas["theta*_u"]["L_u"] == pytest.approx(lam, rel=1e-12)
    assert thetas["2*theta*_u"]["L_u"] > lam
