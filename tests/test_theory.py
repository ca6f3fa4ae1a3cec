"""Tests of cosim.theory against independent truth (docs/model.md sections 2 and 4).

Every reference value here is computed in this file from the formulas of
docs/model.md section 2, written out again with math, scipy.stats.norm.isf,
scipy.integrate.quad, mpmath and scipy.signal; nothing is compared with the
code under test except where a property (monotonicity, linearity, shapes)
is the point.
"""

from __future__ import annotations

import itertools
import math
import warnings

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, signal, stats

from cosim.theory import (
    agv_discrete,
    dare_lyapunov,
    decay_rate,
    delay_bound,
    dispersion,
    effective_capacity,
    fbl_rate,
    loop_loss,
    lqr_gain,
    stability_terms,
    uplink_departure_rate,
    violation_probability,
)

LOG2E = 1.0 / math.log(2.0)
HYP = settings(max_examples=40, deadline=None, derandomize=True, database=None)

# --------------------------------------------------------------------------------------------
# Independent reference implementation (scalar, plain math / scipy)
# --------------------------------------------------------------------------------------------


def ref_dispersion(s: float) -> float:
    return (1.0 - 1.0 / (1.0 + s) ** 2) * LOG2E**2


def ref_rate_unclipped(s: float, n: float, e: float) -> float:
    return math.log2(1.0 + s) - math.sqrt(ref_dispersion(s) / n) * stats.norm.isf(e)


def ref_rate(s: float, n: float, e: float) -> float:
    return max(ref_rate_unclipped(s, n, e), 0.0)


def ref_zero_rate_snr(n: float, e: float) -> float:
    """The SNR at which the normal-approximation rate crosses 0 (e < 1/2)."""
    return optimize.brentq(lambda s: ref_rate_unclipped(s, n, e), 1e-12, 1e4,
                           xtol=1e-300, rtol=1e-15)


def gain_dist(fading: str, m: float):
    if fading == "rayleigh":
        return stats.expon()
    return stats.gamma(a=m, scale=1.0 / m)


def ref_expect(func, snr, n, e, fading, m, rate_model):
    """E_g[func(S)], S = n r(snr g) the bits a frame serves when decoded, by quad.

    The range is split at the zero-rate gain (below it S = 0: the mass there
    is the gain CDF) and at every decade up to 100, then [100, inf).
    """
    d = gain_dist(fading, m)
    if rate_model == "fbl":
        g_start = ref_zero_rate_snr(n, e) / snr

        def rate(g):
            return ref_rate(snr * g, n, e)
    else:  # shannon: below 1e-14 the frame serves < 1e-11 bits: S = 0 there
        g_start = 1e-14

        def rate(g):
            return math.log2(1.0 + snr * g)

    total = d.cdf(g_start) * func(0.0)
    pts = [g_start] + [10.0**k for k in range(-12, 3) if 10.0**k > g_start * 1.0001]

    def h(g):
        return func(n * rate(g)) * d.pdf(g)

    rough = []  # pieces where quad could not reach epsrel: they must be negligible
    for a, b in [*itertools.pairwise(pts), (pts[-1], np.inf)]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", integrate.IntegrationWarning)
            piece = integrate.quad(h, a, b, epsabs=0, epsrel=1e-13, limit=200)[0]
        if caught:
            rough.append(piece)
        total += piece
    # roundoff at epsrel 1e-13 (the tiny pieces near g_start): never more than 1e-12 of E
    assert all(abs(piece) <= 1e-12 * abs(total) for piece in rough), (rough, total)
    return total


def ref_capacity(theta, w, snr, n, e, fading="rayleigh", m=1.0, rate_model="fbl"):
    """Gursoy's C(theta) = -W/(theta n) ln E[e + (1-e) exp(-theta S)] [bit/s], by quad."""
    err = 0.0 if rate_model == "shannon" else e
    if theta == 0:
        return w / n * (1.0 - err) * ref_expect(lambda s: s, snr, n, e, fading, m, rate_model)
    mgf = ref_expect(lambda s: math.exp(-theta * s), snr, n, e, fading, m, rate_model)
    return -w / (theta * n) * math.log(err + (1.0 - err) * mgf)


def ref_rayleigh_shannon(theta, w, snr, n):
    """Closed form: E[(1+rho X)^-a] = (1/rho) e^(1/rho) E_a(1/rho), a = theta n / ln 2."""
    with mpmath.workdps(50):
        a = mpmath.mpf(theta) * n / mpmath.log(2)
        z = 1 / mpmath.mpf(snr)
        ex = z * mpmath.exp(z) * mpmath.expint(a, z)
        return float(-w / (mpmath.mpf(theta) * n) * mpmath.log(ex))


def ref_awgn(theta, w, snr, n, e, rate_model="fbl"):
    if rate_model == "fbl":
        s = n * ref_rate(snr, n, e)
        err = e
    else:
        s = n * math.log2(1.0 + snr)
        err = 0.0
    with mpmath.workdps(50):
        err = mpmath.mpf(err)
        val = err + (1 - err) * mpmath.exp(-mpmath.mpf(theta) * s)
        return float(-w / (mpmath.mpf(theta) * n) * mpmath.log(val))


def rel(a, b):
    """Relative difference; 0 when both are 0."""
    a, b = float(a), float(b)
    if a == b:
        return 0.0
    return abs(a / b - 1.0)


# --------------------------------------------------------------------------------------------
# fbl_rate, dispersion
# --------------------------------------------------------------------------------------------

RATE_POINTS = [(20.0, 200, 1e-3), (30.0, 200, 2e-3), (1.0, 50, 0.1), (100.0, 1000, 1e-6),
               (5.0, 128, 0.7), (0.5, 2000, 1e-2)]


@pytest.mark.parametrize("snr,n,e", RATE_POINTS)
def test_fbl_rate_and_dispersion_by_hand(snr, n, e):
    v = (1.0 - 1.0 / (1.0 + snr) ** 2) * (1.0 / math.log(2.0)) ** 2
    r = math.log2(1.0 + snr) - math.sqrt(v / n) * stats.norm.isf(e)
    assert r > 0
    assert float(dispersion(snr)) == pytest.approx(v, rel=1e-13)
    assert float(fbl_rate(snr, n, e)) == pytest.approx(r, rel=1e-12)


def test_fbl_rate_table1_values():
    # log2(21) = 4.392317..., V(20) = (1 - 1/441) (log2 e)^2, Qinv(1e-3) = 3.090232...
    assert float(fbl_rate(20.0, 200, 1e-3)) == pytest.approx(
        4.392317422778761 - math.sqrt((1 - 1 / 441) / 200) * 3.090232306167813 * LOG2E,
        rel=1e-12)


def test_fbl_rate_clipped_at_zero():
    assert float(fbl_rate(1e-3, 10, 1e-5)) == 0.0
    assert float(fbl_rate(0.0, 200, 1e-3)) == 0.0
    assert ref_rate_unclipped(0.01, 100, 1e-3) < 0
    assert float(fbl_rate(0.01, 100, 1e-3)) == 0.0
    # just above the zero-rate SNR the rate is positive and tiny
    s0 = ref_zero_rate_snr(200, 1e-3)
    assert float(fbl_rate(s0 * 0.999, 200, 1e-3)) == 0.0
    assert 0 < float(fbl_rate(s0 * 1.01, 200, 1e-3)) < 1e-2


def test_fbl_rate_broadcasting():
    snr = np.array([[1.0], [10.0], [100.0]])  # (3, 1)
    n = np.array([50.0, 100.0, 200.0, 1000.0])  # (4,)
    e = 1e-3
    out = fbl_rate(snr, n, e)
    assert out.shape == (3, 4)
    for i, j in itertools.product(range(3), range(4)):
        assert out[i, j] == pytest.approx(ref_rate(snr[i, 0], n[j], e), rel=1e-12)
    e3 = np.array([1e-6, 1e-3, 0.1]).reshape(3, 1, 1)
    assert fbl_rate(snr, n, e3).shape == (3, 3, 4)
    assert dispersion(snr).shape == (3, 1)


@pytest.mark.parametrize("kwargs,name", [
    (dict(snr=-1.0, blocklength=200, error_prob=1e-3), "snr"),
    (dict(snr=[1.0, -0.5], blocklength=200, error_prob=1e-3), "snr"),
    (dict(snr=10.0, blocklength=0.5, error_prob=1e-3), "blocklength"),
    (dict(snr=10.0, blocklength=0, error_prob=1e-3), "blocklength"),
    (dict(snr=10.0, blocklength=200, error_prob=0.0), "error_prob"),
    (dict(snr=10.0, blocklength=200, error_prob=1.0), "error_prob"),
    (dict(snr=10.0, blocklength=200, error_prob=-0.1), "error_prob"),
    (dict(snr=10.0, blocklength=200, error_prob=1.5), "error_prob"),
])
def test_fbl_rate_value_errors_name_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        fbl_rate(**kwargs)
    args = dict(theta=1e-3, bandwidth=1e6, **kwargs)
    with pytest.raises(ValueError, match=name):
        effective_capacity(**args)


def test_dispersion_rejects_negative_snr():
    with pytest.raises(ValueError, match="snr"):
        dispersion(-1e-9)


def test_effective_capacity_value_errors():
    with pytest.raises(ValueError, match="fading"):
        effective_capacity(1e-3, 1e6, 20, 200, 1e-3, fading="rician")
    with pytest.raises(ValueError, match="rate_model"):
        effective_capacity(1e-3, 1e6, 20, 200, 1e-3, rate_model="dmt")
    with pytest.raises(ValueError, match="bandwidth"):
        effective_capacity(1e-3, -1.0, 20, 200, 1e-3)
    with pytest.raises(ValueError, match="nakagami_m"):
        effective_capacity(1e-3, 1e6, 20, 200, 1e-3, fading="nakagami", nakagami_m=0.0)


# --------------------------------------------------------------------------------------------
# effective_capacity
# --------------------------------------------------------------------------------------------


def test_effective_capacity_rayleigh_shannon_closed_form():
    worst = 0.0
    for theta, snr, n in itertools.product([1e-4, 1e-3, 1e-2, 0.05], [1.0, 10.0, 100.0],
                                           [50, 200, 1000]):
        c = effective_capacity(theta, 1e6, snr, n, 1e-3, rate_model="shannon")
        worst = max(worst, rel(c, ref_rayleigh_shannon(theta, 1e6, snr, n)))
    assert worst < 1e-6


@pytest.mark.parametrize("theta", [-1e-3, -1e-4, -1e-5])
def test_effective_capacity_rayleigh_shannon_closed_form_negative_theta(theta):
    for snr, n in itertools.product([1.0, 100.0], [50, 1000]):
        c = effective_capacity(theta, 2e5, snr, n, 1e-3, rate_model="shannon")
        assert rel(c, ref_rayleigh_shannon(theta, 2e5, snr, n)) < 1e-6


@pytest.mark.parametrize("theta", [-0.5, -1.0, -10.0, -1e3])
def test_effective_capacity_negative_theta_beyond_the_nodes(theta):
    # the integrand peaks near the gain -theta n / ln 2, beyond the nodes (gain ~150): it
    # overflowed to inf (a warning on stderr), or was cut off there (too small)
    for snr, n in itertools.product([1.0, 20.0], [100, 1000]):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            c = effective_capacity(theta, 2e5, snr, n, 1e-3, rate_model="shannon")
        assert rel(c, ref_rayleigh_shannon(theta, 2e5, snr, n)) < 1e-9


def _ref_fbl_rayleigh_far(theta, snr, n, e):
    """C(theta)/W for theta << 0, by mpmath quadrature around the peak of e^-g e^(-theta S)."""
    with mpmath.workdps(30):
        q = mpmath.sqrt(2) * mpmath.erfinv(1 - 2 * mpmath.mpf(e))

        def bits(g):
            s = snr * g
            v = (1 - 1 / (1 + s) ** 2) * mpmath.log(mpmath.e, 2) ** 2
            return n * max(mpmath.log(1 + s, 2) - mpmath.sqrt(v / n) * q, 0)

        a = -mpmath.mpf(theta)
        peak = a * n / mpmath.log(2)
        top = a * bits(peak) - peak
        mgf = mpmath.quad(lambda g: mpmath.exp(a * bits(g) - g - top),
                          [0, 1, *(peak * k for k in (0.5, 0.9, 1, 1.1, 1.5, 3))])
        return float(-mpmath.log(e + (1 - e) * mpmath.exp(mpmath.log(mgf) + top)) / (a * -n))


@pytest.mark.parametrize(("theta", "n"), [(-4e-5, 1e9), (-1e-6, 1e9), (-1.0, 200)])
def test_effective_capacity_fbl_far_negative_theta(theta, n):
    # cosim bounds --set network.blocklength=1000000000: Chang's C_u(theta*_u - c theta_d)
    c = effective_capacity(theta, 1.0, 20.0, n, 1e-3)
    assert rel(c, _ref_fbl_rayleigh_far(theta, 20.0, n, 1e-3)) < 1e-9


FBL_CASES = [  # (theta, snr, n, e)
    (1e-3, 20.0, 200, 1e-3),
    (2e-3, 30.0, 200, 2e-3),
    (1e-2, 100.0, 1000, 1e-6),
    (5e-5, 1.0, 50, 0.1),
    (0.05, 5.0, 100, 1e-2),
    (-1e-3, 20.0, 200, 1e-3),
    (-1e-4, 100.0, 1000, 1e-5),
    (-5e-3, 2.0, 100, 0.05),
]


@pytest.mark.parametrize("fading,m", [("rayleigh", 1.0), ("nakagami", 0.5), ("nakagami", 1.0),
                                      ("nakagami", 2.5), ("nakagami", 6.0)])
def test_effective_capacity_fbl_against_quad(fading, m):
    for theta, snr, n, e in FBL_CASES:
        c = effective_capacity(theta, 1e6, snr, n, e, fading=fading, nakagami_m=m)
        ref = ref_capacity(theta, 1e6, snr, n, e, fading, m)
        assert rel(c, ref) < 1e-6, (theta, snr, n, e, float(c), ref)


def test_nakagami_1_is_rayleigh():
    for theta, snr, n, e in FBL_CASES[:4]:
        a = effective_capacity(theta, 1e6, snr, n, e, fading="nakagami", nakagami_m=1.0)
        b = effective_capacity(theta, 1e6, snr, n, e, fading="rayleigh")
        assert rel(a, b) < 1e-9


@pytest.mark.parametrize("rate_model", ["fbl", "shannon"])
def test_effective_capacity_awgn_closed_form(rate_model):
    for theta, snr, n, e in itertools.product([-1e-3, 1e-4, 1e-3, 1e-2], [0.5, 20.0, 100.0],
                                              [50, 200, 1000], [1e-6, 1e-3, 0.2]):
        if rate_model == "shannon" and theta * n * math.log2(1 + snr) > 30:
            continue  # see test_effective_capacity_awgn_shannon_is_constant_for_every_theta
        c = effective_capacity(theta, 3e5, snr, n, e, fading="awgn", rate_model=rate_model)
        assert rel(c, ref_awgn(theta, 3e5, snr, n, e, rate_model)) < 1e-9


def test_effective_capacity_awgn_fbl_large_theta():
    # theta n r >> 1: C -> -W ln(e) / (theta n); theta n r << -709: exp overflows, not C
    for theta in [0.1, 1.0, 10.0, -1.0, -10.0]:
        c = effective_capacity(theta, 1e6, 20.0, 200, 1e-3, fading="awgn")
        assert rel(c, ref_awgn(theta, 1e6, 20.0, 200, 1e-3)) < 1e-9


def test_effective_capacity_awgn_shannon_is_constant_for_every_theta():
    # deterministic service of S = n log2(1+snr) bits per frame of n/W s: C = W log2(1+snr)
    w, snr, n = 1e6, 20.0, 200
    for theta in [1e-3, 0.01, 0.05, 0.1, 1.0]:
        c = effective_capacity(theta, w, snr, n, 1e-3, fading="awgn", rate_model="shannon")
        assert rel(c, w * math.log2(1.0 + snr)) < 1e-9, (theta, float(c))


def test_effective_capacity_nakagami_shannon_large_theta():
    # E[(1+rho g)^-a] ~ 3e-14 here; mpmath quad at 40 digits as the reference
    theta, snr, n, m = 0.05, 100.0, 200, 6.0
    with mpmath.workdps(40):
        a = mpmath.mpf(theta) * n / mpmath.log(2)
        mm = mpmath.mpf(m)

        def f(g):
            return (1 + snr * g) ** (-a) * mm**mm * g ** (mm - 1) * mpmath.exp(-mm * g) \
                / mpmath.gamma(mm)

        ex = mpmath.quad(f, [0, mpmath.mpf(1) / snr, mpmath.mpf(10) / snr, 1, 10, mpmath.inf])
        ref = float(-1e6 / (theta * n) * mpmath.log(ex))
    assert rel(ref, ref_capacity(theta, 1e6, snr, n, 1e-3, "nakagami", m, "shannon")) < 1e-8
    c = effective_capacity(theta, 1e6, snr, n, 1e-3, fading="nakagami", nakagami_m=m,
                           rate_model="shannon")
    assert rel(c, ref) < 1e-6


@pytest.mark.parametrize("fading,m,rate_model", [
    ("rayleigh", 1.0, "fbl"), ("nakagami", 0.5, "fbl"), ("nakagami", 2.5, "fbl"),
    ("rayleigh", 1.0, "shannon"), ("nakagami", 6.0, "shannon"), ("awgn", 1.0, "fbl"),
])
def test_theta_zero_is_mean_service_rate(fading, m, rate_model):
    w, snr, n, e = 7e5, 20.0, 200, 1e-3
    if fading == "awgn":
        r = ref_rate(snr, n, e) if rate_model == "fbl" else math.log2(1 + snr)
        mean = w * (1 - e) * r
    else:
        err = e if rate_model == "fbl" else 0.0
        r_mean = ref_expect(lambda s: s / n, snr, n, e, fading, m, rate_model)
        mean = w * (1 - err) * r_mean
    c0 = effective_capacity(0.0, w, snr, n, e, fading=fading, nakagami_m=m, rate_model=rate_model)
    assert rel(c0, mean) < 1e-8
    for th in (1e-10, -1e-10):
        c = effective_capacity(th, w, snr, n, e, fading=fading, nakagami_m=m,
                               rate_model=rate_model)
        assert rel(c, mean) < 1e-6
    # and a theta = 0 inside an array is the mean too
    arr = effective_capacity(np.array([-1e-3, 0.0, 1e-3]), w, snr, n, e, fading=fading,
                             nakagami_m=m, rate_model=rate_model)
    assert rel(arr[1], mean) < 1e-8
    assert arr[0] > arr[1] > arr[2]


@pytest.mark.parametrize("rate_model", ["fbl", "shannon"])
@pytest.mark.parametrize("fading", ["rayleigh", "nakagami", "awgn"])
def test_effective_capacity_linear_in_bandwidth(rate_model, fading):
    for theta in [-1e-3, 0.0, 1e-3, 2e-2]:
        kw = dict(fading=fading, nakagami_m=2.0, rate_model=rate_model)
        c1 = effective_capacity(theta, 1e5, 20.0, 200, 1e-3, **kw)
        c2 = effective_capacity(theta, 2e5, 20.0, 200, 1e-3, **kw)
        assert float(c2) == pytest.approx(2.0 * float(c1), rel=1e-12)
        assert float(c1) > 0


def test_effective_capacity_broadcasting():
    theta = np.array([-1e-3, 0.0, 1e-3, 5e-3]).reshape(4, 1)
    snr = np.array([5.0, 20.0, 30.0])
    out = effective_capacity(theta, 1e6, snr, 200, 1e-3)
    assert out.shape == (4, 3)
    for i, j in itertools.product(range(4), range(3)):
        single = effective_capacity(float(theta[i, 0]), 1e6, float(snr[j]), 200, 1e-3)
        assert out[i, j] == pytest.approx(float(single), rel=1e-13)
    w = np.array([1e5, 2e5])
    assert effective_capacity(1e-3, w.reshape(2, 1, 1), snr, [100, 200, 400], 1e-3).shape \
        == (2, 1, 3)
    assert effective_capacity(theta, 1e6, 20, 200, 1e-3, rate_model="paper").shape == (4, 1)


# hypothesis property tests ------------------------------------------------------------------

LINKS = st.tuples(
    st.floats(0.1, 300.0),  # snr
    st.integers(20, 1000),  # n
    st.floats(1e-6, 0.3),  # e
    st.sampled_from([("rayleigh", 1.0, "fbl"), ("nakagami", 0.5, "fbl"),
                     ("nakagami", 3.0, "fbl"), ("awgn", 1.0, "fbl"),
                     ("rayleigh", 1.0, "shannon")]),
)
THETA = st.floats(-0.01, 0.05)


def _ec(theta, snr, n, e, model, w=1e6):
    fading, m, rm = model
    return float(effective_capacity(theta, w, snr, n, e, fading=fading, nakagami_m=m,
                                    rate_model=rm))


@HYP
@given(LINKS, THETA, THETA)
def test_property_capacity_decreasing_in_theta(link, t1, t2):
    snr, n, e, model = link
    lo, hi = min(t1, t2), max(t1, t2)
    c_lo, c_hi = _ec(lo, snr, n, e, model), _ec(hi, snr, n, e, model)
    assert c_lo >= c_hi * (1 - 1e-9) - 1e-9
    # across 0 into negative theta
    assert _ec(-abs(t1) - 1e-6, snr, n, e, model) >= _ec(0.0, snr, n, e, model) * (1 - 1e-9)
    assert _ec(abs(t1) + 1e-6, snr, n, e, model) <= _ec(0.0, snr, n, e, model) * (1 + 1e-9)


@HYP
@given(LINKS, THETA, st.floats(1.0001, 10.0))
def test_property_capacity_increasing_in_snr(link, theta, factor):
    snr, n, e, model = link
    assert _ec(theta, snr * factor, n, e, model) >= _ec(theta, snr, n, e, model) * (1 - 1e-9)


@HYP
@given(st.floats(1e-3, 1e3), st.integers(1, 5000), st.integers(1, 5000), st.floats(1e-9, 0.49))
def test_property_fbl_rate_increasing_in_blocklength(snr, n1, n2, e):
    lo, hi = min(n1, n2), max(n1, n2)
    assert float(fbl_rate(snr, hi, e)) >= float(fbl_rate(snr, lo, e))
    if lo < hi and float(fbl_rate(snr, lo, e)) > 0:
        assert float(fbl_rate(snr, hi, e)) > float(fbl_rate(snr, lo, e))


# paper rate model and Table I -----------------------------------------------------------------


def test_paper_rate_model_is_literal_eq6_for_every_theta():
    for w, snr, n, e in [(1.5e6, 20.0, 200, 1e-3), (6e5, 30.0, 200, 2e-3), (10.0, 5.0, 50, 0.1)]:
        ref = w * math.log2(1 + snr) - math.sqrt((1 - 1 / (1 + snr) ** 2) / n) * stats.norm.isf(e)
        for theta in [-1e-3, 0.0, 1e-4, 1e-3, 0.05]:
            for fading in ["rayleigh", "awgn", "nakagami"]:
                c = effective_capacity(theta, w, snr, n, e, fading=fading, rate_model="paper")
                assert float(c) == pytest.approx(ref, rel=1e-12)


def test_table1_capacity_per_hz():
    for w in [1.0, 1e3, 1.5e6]:
        c_u = float(effective_capacity(1e-3, w, 20.0, 200, 1e-3)) / w
        c_d = float(effective_capacity(2e-3, w, 30.0, 200, 2e-3)) / w
        assert round(c_u, 2) == 3.21
        assert round(c_d, 2) == 3.45
    assert rel(effective_capacity(1e-3, 1.0, 20.0, 200, 1e-3),
               ref_capacity(1e-3, 1.0, 20.0, 200, 1e-3)) < 1e-8
    assert rel(effective_capacity(2e-3, 1.0, 30.0, 200, 2e-3),
               ref_capacity(2e-3, 1.0, 30.0, 200, 2e-3)) < 1e-8


# --------------------------------------------------------------------------------------------
# decay_rate
# --------------------------------------------------------------------------------------------


def _ref_decay_rate(lam, cap):
    """theta* with cap(theta*) = lam by my own bracketing + brentq in log theta."""
    lo, hi = -30.0, 5.0  # ln theta
    assert cap(math.exp(lo)) > lam > cap(math.exp(hi))
    u = optimize.brentq(lambda u: cap(math.exp(u)) - lam, lo, hi, xtol=1e-13, rtol=1e-14)
    return math.exp(u)


@pytest.mark.parametrize("fraction", [0.05, 0.5, 0.9, 0.99])
def test_decay_rate_rayleigh_fbl(fraction):
    w, snr, n, e = 1e6, 20.0, 200, 1e-3
    mean = ref_capacity(0.0, w, snr, n, e)
    lam = fraction * mean

    def cap_cosim(x):
        return float(effective_capacity(x, w, snr, n, e))

    th = float(decay_rate(lam, cap_cosim))
    assert th > 0
    assert rel(cap_cosim(th), lam) < 1e-9
    ref = _ref_decay_rate(lam, lambda x: ref_capacity(x, w, snr, n, e))
    assert rel(th, ref) < 1e-6


def test_decay_rate_awgn_fbl_closed_form():
    w, snr, n, e = 2e5, 10.0, 100, 1e-2
    mean = w * (1 - e) * ref_rate(snr, n, e)
    for lam in [0.1 * mean, 0.7 * mean]:
        th = float(decay_rate(lam, lambda x: effective_capacity(x, w, snr, n, e, fading="awgn")))
        ref = _ref_decay_rate(lam, lambda x: ref_awgn(x, w, snr, n, e))
        assert rel(th, ref) < 1e-6


def test_decay_rate_unstable_is_nan_and_broadcasts():
    w, snr, n, e = 1e6, 20.0, 200, 1e-3
    mean = ref_capacity(0.0, w, snr, n, e)

    def cap(x):
        return float(effective_capacity(x, w, snr, n, e))

    assert math.isnan(float(decay_rate(mean * 1.01, cap)))
    assert math.isnan(float(decay_rate(mean * 1.0000001, cap)))
    out = decay_rate(np.array([0.5 * mean, 2 * mean]), cap)
    assert out.shape == (2,)
    assert out[0] > 0 and math.isnan(out[1])
    with pytest.raises(ValueError, match="arrival_rate"):
        decay_rate(-1.0, cap)


# --------------------------------------------------------------------------------------------
# delay_bound, violation_probability, loop_loss
# --------------------------------------------------------------------------------------------


def test_delay_bound_and_violation_probability_by_hand():
    for theta, c, eps in [(1e-3, 2.86e6, 1e-111), (2e-3, 2.1e6, 1e-3), (1e-4, 5e4, 0.5)]:
        d = -math.log(eps) / (theta * c)
        assert float(delay_bound(theta, c, eps)) == pytest.approx(d, rel=1e-13)
        p = math.exp(-theta * c * d)
        assert float(violation_probability(theta, c, d)) == pytest.approx(p, rel=1e-9)
    assert float(violation_probability(1e-3, 1e6, 0.0)) == 1.0
    assert float(violation_probability(1e-3, 1e6, 0.01)) == pytest.approx(math.exp(-10.0),
                                                                          rel=1e-13)
    out = delay_bound(np.array([1e-3, 2e-3]), 1e6, np.array([[1e-3], [1e-6]]))
    assert out.shape == (2, 2)
    assert out[1, 0] == pytest.approx(math.log(1e6) / 1e3, rel=1e-13)


def test_delay_bound_theta_zero_raises():
    with pytest.raises(ValueError, match="theta"):
        delay_bound(0.0, 1e6, 1e-3)
    with pytest.raises(ValueError, match="theta"):
        violation_probability(0.0, 1e6, 0.01)
    with pytest.raises(ValueError, match="theta"):
        delay_bound(np.array([1e-3, 0.0]), 1e6, 1e-3)


def test_loop_loss():
    assert float(loop_loss(1e-20, 1e-20)) == pytest.approx(2e-20, rel=1e-12)
    assert float(loop_loss(1e-300, 3e-300)) == pytest.approx(4e-300, rel=1e-12)
    assert float(loop_loss(0.1, 0.2)) == pytest.approx(1 - 0.9 * 0.8, rel=1e-14)
    assert float(loop_loss(0.0, 0.0)) == 0.0
    assert float(loop_loss(1.0, 0.3)) == pytest.approx(1.0, rel=1e-14)
    eu, ed = 1e-3, 2e-3
    assert float(loop_loss(eu, ed)) == pytest.approx(eu + ed - eu * ed, rel=1e-14)
    with pytest.raises(ValueError, match="eps_u"):
        loop_loss(-0.1, 0.1)
    with pytest.raises(ValueError, match="eps_d"):
        loop_loss(0.1, 1.1)


# --------------------------------------------------------------------------------------------
# uplink_departure_rate (Chang)
# --------------------------------------------------------------------------------------------

UP = dict(w=9e5, snr=20.0, n=200, e=1e-3)


def _cap_u(x):
    return float(effective_capacity(x, UP["w"], UP["snr"], UP["n"], UP["e"]))


def test_departure_rate_below_theta_q_is_lambda():
    lam = 2e5
    for tq, th in [(1e-2, 1e-3), (1e-2, 1e-2), (5e-3, 1e-5)]:
        assert float(uplink_departure_rate(lam, tq, th, _cap_u)) == lam
    # no decay rate (NaN) or an infinite one: the departures are the arrivals
    assert float(uplink_departure_rate(lam, math.inf, 1.0, _cap_u)) == lam


def test_departure_rate_above_theta_q_matches_chang_with_negative_argument():
    lam = 0.6 * ref_capacity(0.0, UP["w"], UP["snr"], UP["n"], UP["e"])
    tq = _ref_decay_rate(lam, _cap_u)
    seen = []

    def cap_recording(x):
        seen.append(float(x))
        return _cap_u(x)

    for th in [1.5 * tq, 3 * tq, 10 * tq]:
        got = float(uplink_departure_rate(lam, tq, th, cap_recording))
        c_neg = ref_capacity(tq - th, UP["w"], UP["snr"], UP["n"], UP["e"])  # quad, theta < 0
        want = ((th - tq) * c_neg + lam * tq) / th
        assert rel(got, want) < 1e-7
        assert got > lam  # departures are burstier than the constant arrivals
    assert seen and all(x < 0 for x in seen)


def test_departure_rate_continuous_at_theta_q_and_above_lambda():
    lam = 1.5e6
    tq = _ref_decay_rate(lam, _cap_u)
    just_above = float(uplink_departure_rate(lam, tq, tq * (1 + 1e-9), _cap_u))
    assert rel(just_above, lam) < 1e-6
    ths = tq * np.array([1.001, 1.1, 2.0, 5.0, 20.0])
    out = uplink_departure_rate(lam, tq, ths, _cap_u)
    assert out.shape == (5,)
    assert np.all(out > lam)
    # the departure stream's effective bandwidth grows with theta
    assert np.all(np.diff(out) > 0)


def test_departure_rate_rejects_nonpositive_theta():
    with pytest.raises(ValueError, match="theta"):
        uplink_departure_rate(1e5, 1e-3, 0.0, _cap_u)


# --------------------------------------------------------------------------------------------
# stability
# --------------------------------------------------------------------------------------------

VS, TD = 0.125, 0.05
P_COST = np.diag([1.0, 1.0, 0.1])
R_COST = 0.01


def _a_b(vs):
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / vs]])
    b = np.array([[0.0], [0.0], [-1.0 / vs]])
    return a, b


@pytest.mark.parametrize("vs,td", [(0.125, 0.05), (0.5, 0.01), (2.0, 0.1)])
def test_agv_euler_exact(vs, td):
    a, b = _a_b(vs)
    at, bt = agv_discrete(vs, td)
    np.testing.assert_array_equal(at, np.eye(3) + td * a)
    np.testing.assert_array_equal(np.asarray(bt).reshape(3, 1), td * b)


@pytest.mark.parametrize("vs,td", [(0.125, 0.05), (0.5, 0.01), (2.0, 0.1)])
def test_agv_zoh_against_scipy(vs, td):
    a, b = _a_b(vs)
    ad, bd, *_ = signal.cont2discrete((a, b, np.eye(3), np.zeros((3, 1))), td, method="zoh")
    at, bt = agv_discrete(vs, td, discretization="zoh")
    np.testing.assert_allclose(at, ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(bt).reshape(3, 1), bd, rtol=1e-12, atol=1e-14)


def test_agv_bad_input():
    with pytest.raises(ValueError, match="discretization"):
        agv_discrete(VS, TD, discretization="tustin")
    with pytest.raises(ValueError, match="dt"):
        agv_discrete(VS, 0.0)
    with pytest.raises(ValueError, match="varsigma"):
        agv_discrete(-1.0, TD)


@pytest.mark.parametrize("disc", ["euler", "zoh"])
def test_dare_lyapunov_riccati_residual(disc):
    at, bt = agv_discrete(VS, TD, discretization=disc)
    bt = np.asarray(bt).reshape(3, 1)
    x = dare_lyapunov(at, bt, P_COST, R_COST)
    r = np.array([[R_COST]])
    gain_term = at.T @ x @ bt @ np.linalg.solve(r + bt.T @ x @ bt, bt.T @ x @ at)
    res = at.T @ x @ at - x - gain_term + P_COST
    assert np.linalg.norm(res) / np.linalg.norm(x) < 1e-8
    np.testing.assert_allclose(x, x.T, rtol=0, atol=1e-12 * np.linalg.norm(x))
    assert np.all(np.linalg.eigvalsh(x) > 0)
    k = lqr_gain(at, bt, x, R_COST)
    assert np.max(np.abs(np.linalg.eigvals(at - bt @ k))) < 1.0


def _hand_f1_f2(x, xhat, u, at, bt, p_l, noise_var, x_floor):
    """Theorem 3 with K = U xhat' / max(|xhat|^2, x_floor^2) and the trace term."""
    bt = bt.reshape(3, 1)
    k = u * xhat.reshape(1, 3) / max(float(xhat @ xhat), x_floor**2)
    bk = bt @ k
    nxt = at @ x + bk @ x
    f1 = nxt @ p_l @ nxt + np.trace(bk.T @ p_l @ bk) * noise_var - (at @ x) @ p_l @ (at @ x)
    f2 = x @ p_l @ x - (at @ x) @ p_l @ (at @ x)
    return float(f1), float(f2)


def test_f2_zero_at_initial_state_for_every_p_l():
    at, bt = agv_discrete(VS, TD)
    x = np.array([100.0, 0.0, 0.0])
    np.testing.assert_array_equal(at @ x, x)
    rng = np.random.default_rng(7)
    m = rng.standard_normal((3, 3))
    p_rand = m @ m.T + np.eye(3)
    for p_l in [np.diag([1.0, 1.0, 0.1]), np.diag([3.0, 0.2, 5.0]), p_rand,
                dare_lyapunov(at, bt, P_COST, R_COST)]:
        for u in [-50.0, 0.0, 2.0]:
            _, f2 = stability_terms(x, x, u, at, bt, p_l, 0.225, 1.0)
            assert f2 == 0.0


def test_diagonal_p_l_only_zero_command_and_dare_allows_braking():
    at, bt = agv_discrete(VS, TD)
    x = np.array([100.0, 0.0, 0.0])
    us = np.linspace(-200.0, 200.0, 4001)  # contains 0 exactly
    assert 0.0 in us
    p_diag = np.diag([1.0, 1.0, 0.1])
    f1_diag = np.array([stability_terms(x, x, u, at, bt, p_diag, 0.225, 1.0)[0] for u in us])
    assert f1_diag.min() >= 0.0
    assert f1_diag[np.argmin(f1_diag)] == 0.0 and us[np.argmin(f1_diag)] == 0.0
    assert np.all(f1_diag[us != 0] > 0)
    p_dare = dare_lyapunov(at, bt, P_COST, R_COST)
    f1_dare = np.array([stability_terms(x, x, u, at, bt, p_dare, 0.225, 1.0)[0] for u in us])
    assert f1_dare.min() < 0.0
    # the minimiser of the quadratic F1(U) = 2 U b'P x + U^2 b'P b (1 + noise/|x|^2)
    b = np.asarray(bt).reshape(3)
    u_star = -(b @ p_dare @ x) / ((b @ p_dare @ b) * (1 + 0.225 / (x @ x)))
    f1_star = stability_terms(x, x, u_star, at, bt, p_dare, 0.225, 1.0)[0]
    want = -(b @ p_dare @ x) ** 2 / ((b @ p_dare @ b) * (1 + 0.225 / (x @ x)))
    assert f1_star == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stability_terms_against_hand_trace(seed):
    rng = np.random.default_rng(seed)
    at, bt = agv_discrete(VS, TD)
    p_l = dare_lyapunov(at, bt, P_COST, R_COST)
    b = np.asarray(bt).reshape(3)
    for _ in range(20):
        x = rng.normal(0, 20, 3)
        xhat = x + rng.normal(0, 1.5, 3)
        u = float(rng.normal(0, 10))
        nv = float(rng.uniform(0.01, 1.0))
        x_floor = 1.0
        assert xhat @ xhat > x_floor**2
        f1, f2 = stability_terms(x, xhat, u, at, bt, p_l, nv, x_floor)
        h1, h2 = _hand_f1_f2(x, xhat, u, at, np.asarray(bt), p_l, nv, x_floor)
        scale = abs(x @ p_l @ x) + 1.0
        assert f1 == pytest.approx(h1, rel=1e-9, abs=1e-12 * scale)
        assert f2 == pytest.approx(h2, rel=1e-9, abs=1e-12 * scale)
        # the noise term alone: (sigma^2/n) (Bt' P_L Bt) U^2 / max(|xhat|^2, x_floor^2)
        noise = nv * (b @ p_l @ b) * u * u / max(xhat @ xhat, x_floor**2)
        f1_no_noise, _ = stability_terms(x, xhat, u, at, bt, p_l, 0.0, x_floor)
        assert f1 - f1_no_noise == pytest.approx(noise, rel=1e-6, abs=1e-12 * scale)


def test_stability_noise_term_below_floor():
    # |xhat| < x_floor: docs/model.md's term (sigma^2/n)(Bt'P_L Bt) U^2 / x_floor^2
    at, bt = agv_discrete(VS, TD)
    p_l = dare_lyapunov(at, bt, P_COST, R_COST)
    b = np.asarray(bt).reshape(3)
    x = np.array([0.1, -0.2, 0.05])
    xhat = np.array([0.2, 0.1, 0.0])
    u, nv, xf = 3.0, 0.5, 1.0
    f1, f2 = stability_terms(x, xhat, u, at, bt, p_l, nv, xf)
    f1_0, f2_0 = stability_terms(x, xhat, u, at, bt, p_l, 0.0, xf)
    assert f1 - f1_0 == pytest.approx(nv * (b @ p_l @ b) * u * u / xf**2, rel=1e-9)
    assert f2 == f2_0
    # the deterministic part uses K X = U (xhat . x) / x_floor^2
    kx = u * (xhat @ x) / xf**2
    nxt = at @ x + b * kx
    assert f1_0 == pytest.approx(nxt @ p_l @ nxt - (at @ x) @ p_l @ (at @ x), rel=1e-9)
    # near X = 0 the noise keeps F1 > F2 (docs/model.md): the inequality cannot hold
    assert f1 > f2
