"""The knees of docs/model.md section 5 derived by hand, independently of cosim.theory.

The knee k_s* is the largest k_s whose network stage is feasible (section 2.10).
With lambda_u = k_s beta / T_s, lambda_d = N gamma / T_s and per-Hz design
capacities c_i = C(theta_i, 1 Hz), bandwidth alone allows

    lambda_u / c_u + lambda_d / c_d <= W_0,   i.e.   k_s <= (W_0 - lambda_d / c_d) c_u T_s / beta,

240.8 at Table I. (lambda_d = N gamma / T_s because c theta_d <= theta_u: the
constraint C_u(theta_u) >= lambda_u then gives C_u(c theta_d) >= lambda_u, so
theta*_u >= c theta_d and Chang's L is lambda_u, section 2.5.) Where the
bandwidth bound is not binding, eps_c <= eps_max is: the best eps_c at k_s is
found here by our own search over (W_u, D_u), with D_i = -ln(eps_i) / (theta_i c_i W_i).

c_u and c_d come from our own quadrature of the effective capacity (eq. 8
corrected: Rayleigh fading, the FBL normal approximation, decoding errors),
with scipy's adaptive quad over the gain, not cosim's Gauss-Legendre rule.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from cosim.theory import LinkModel, NetworkModel, knee

# Table I
SNR_U, SNR_D, E_U, E_D, TH_U, TH_D, N_BL = 20.0, 30.0, 1e-3, 2e-3, 1e-3, 2e-3, 200
BETA, GAMMA, HORIZON, T_S, W0, D0, EPS_MAX = 1000.0, 20.0, 10, 0.05, 1.5e6, 0.15, 0.1
LAM_D = HORIZON * GAMMA / T_S  # 4 kbit/s


def c_fbl(theta: float, snr: float, e: float, n: int = N_BL) -> float:
    """-(1/(theta n)) ln E[e + (1 - e) exp(-theta n r(snr g))], g ~ Exp(1) [bit/s/Hz]."""
    q = stats.norm.isf(e)
    log2e = 1 / math.log(2)

    def r(g: float) -> float:  # bit per channel use, before clipping at 0
        s = snr * g
        return math.log2(1 + s) - math.sqrt((1 - 1 / (1 + s) ** 2) * log2e**2 / n) * q

    g0 = optimize.brentq(r, 1e-12, 10.0)  # below g0 the clipped rate is 0: exp(0) - 1 = 0
    inner, _ = integrate.quad(lambda g: math.exp(-g) * math.expm1(-theta * n * r(g)),
                              g0, math.inf, epsabs=0, epsrel=1e-12, limit=200)
    return -math.log1p((1 - e) * inner) / (theta * n)


C_U = c_fbl(TH_U, SNR_U, E_U)
C_D = c_fbl(TH_D, SNR_D, E_D)


def make_net(ks: int = 10, w0: float = W0, rate_model: str = "fbl") -> NetworkModel:
    up = LinkModel(SNR_U, N_BL, E_U, TH_U, rate_model=rate_model)
    dn = LinkModel(SNR_D, N_BL, E_D, TH_D, rate_model=rate_model)
    return NetworkModel(up, dn, ks, BETA, GAMMA, HORIZON, T_S, w0, D0, eps_max=EPS_MAX)


def bandwidth_knee(w0: float, c_u: float = C_U, c_d: float = C_D) -> float:
    """The real k_s at which lambda_u / c_u + lambda_d / c_d = W_0."""
    return (w0 - LAM_D / c_d) * c_u * T_S / BETA


def best_eps_c(ks: int, w0: float) -> float:
    """min over (W_u, D_u) of eps_c = 1 - (1 - e^-a_u D_u)(1 - e^-a_d (D_0 - D_u)),
    a_i = theta_i c_i W_i, subject to c_u W_u >= lambda_u and c_d W_d >= lambda_d; 1 if none."""
    w_lo, w_hi = ks * BETA / T_S / C_U, w0 - LAM_D / C_D
    if w_hi <= w_lo:
        return 1.0

    def at(w_u: float) -> float:
        a_u, a_d = TH_U * C_U * w_u, TH_D * C_D * (w0 - w_u)

        def neg_log_ok(d_u: float) -> float:  # -ln(1 - eps_c)
            return -(math.log1p(-math.exp(-a_u * d_u)) + math.log1p(-math.exp(-a_d * (D0 - d_u))))

        res = optimize.minimize_scalar(neg_log_ok, bounds=(1e-12, D0 - 1e-12), method="bounded",
                                       options={"xatol": 1e-13})
        return -math.expm1(-res.fun)

    grid = np.linspace(w_lo, w_hi, 401)
    vals = [at(w) for w in grid]
    i = int(np.argmin(vals))
    res = optimize.minimize_scalar(at, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, 400)]),
                                   method="bounded", options={"xatol": 1e-6})
    return float(min(res.fun, vals[i]))


def test_design_capacities_by_own_quadrature():
    # docs/model.md section 2.3: c_u(theta_u) = 3.2129, c_d(theta_d) = 3.4515 bit/s/Hz
    assert C_U == pytest.approx(3.2129, abs=5e-5) and C_D == pytest.approx(3.4515, abs=5e-5)
    net = make_net()
    assert net.uplink.capacity(TH_U, 1.0) == pytest.approx(C_U, rel=1e-9)
    assert net.downlink.capacity(TH_D, 1.0) == pytest.approx(C_D, rel=1e-9)


def test_knee_table1_is_the_bandwidth_bound():
    net = make_net()
    assert net.scale * TH_D <= TH_U  # so lambda_d = N gamma / T_s (module docstring)
    k_real = bandwidth_knee(W0)
    assert k_real == pytest.approx(240.8, abs=0.05)
    k = math.floor(k_real)
    assert k == 240  # docs/model.md section 5
    assert best_eps_c(k, W0) <= EPS_MAX  # the loss cap does not bind before the bandwidth
    assert knee(net) == k


def test_knee_paper_rate_model_is_the_bandwidth_bound():
    # the literal eq. (6): R = W log2(1 + SNR) - sqrt(V / L) Qinv(e), V = 1 - 1/(1 + SNR)^2,
    # the same for every theta (so theta*_u = +inf and lambda_d = N gamma / T_s)
    def offset(snr, e):
        return math.sqrt((1 - 1 / (1 + snr) ** 2) / N_BL) * stats.norm.isf(e)

    w_d = (LAM_D + offset(SNR_D, E_D)) / math.log2(1 + SNR_D)
    k_real = ((W0 - w_d) * math.log2(1 + SNR_U) - offset(SNR_U, E_U)) * T_S / BETA
    assert k_real == pytest.approx(329.2, abs=0.05)
    k = math.floor(k_real)
    assert k == 329  # docs/model.md sections 5 and 6.1
    assert knee(make_net(rate_model="paper")) == k


@pytest.mark.parametrize("w0,docs", [(110e3, 17), (108e3, 16), (114.6e3, 18)])
def test_knee_small_bandwidth_by_own_search(w0, docs):
    """At about 110 kHz the loss cap binds: the knee is the largest k_s with min eps_c <= 0.1."""
    k_band = math.floor(bandwidth_knee(w0))
    best = {k: best_eps_c(k, w0) for k in range(k_band - 2, k_band + 2)}
    ours = max(k for k, e in best.items() if e <= EPS_MAX)
    assert min(best) < ours < max(best)  # the window above holds the boundary
    # keep clear of the cap, so that the derivation's numerical error cannot decide it
    assert best[ours] < 0.98 * EPS_MAX and best[ours + 1] > 1.02 * EPS_MAX, best
    assert ours == docs  # docs/model.md section 5
    assert knee(make_net(w0=w0)) == ours
