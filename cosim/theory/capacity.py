"""Effective capacity of a block-fading finite-blocklength link.

For a frame of ``n`` channel uses at bandwidth ``W`` (duration ``T_f = n/W``
s) that serves ``n r(rho g)`` bits unless a decoding error (probability
``e``) loses it::

    C(theta) = -1/(theta T_f) ln E_g[e + (1-e) exp(-theta n r(rho g))]   [bit/s]

(Wu-Negi 2003, finite-blocklength form Gursoy 2013). ``theta`` is in 1/bit
and may be negative (then C is the effective bandwidth of the service
process); ``theta -> 0`` gives the mean service rate ``W (1-e) E[r]``.

The expectation over the power gain ``g`` is computed by composite
Gauss-Legendre quadrature in ``x = ln g`` on the support where the rate is
positive (below the gain at which the clipped rate reaches 0 the frame
serves nothing and contributes exactly 0 to ``E[expm1(...)]``). The integrand
is smooth there, so a few hundred nodes give ~1e-12 relative accuracy; the
nodes depend only on (snr, n, e, fading, m) and are cached, so evaluating C
for many theta is a dot product.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.optimize import brentq, minimize_scalar
from scipy.special import gammainc, gammaln

from cosim.names import FADINGS, RATE_MODELS
from cosim.theory._checks import (
    as_float,
    check_bandwidth,
    check_blocklength,
    check_probability,
    check_snr,
)
from cosim.theory.fbl import dispersion, fbl_rate, paper_rate, qinv

_PANELS = 24
_NODES = 24
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_NODES)
#: theta < 0: a last node within e^-_TAIL of the largest term means the peak is beyond it
_TAIL = 40.0
#: theta < 0 beyond the nodes: panels around the peak, out to where it falls by e^-800
_PEAK_PANELS = 32
_PEAK_EXPONENT = 800.0


def _zero_rate_snr(blocklength: float, error_prob: float) -> float:
    """SNR (linear) below which the normal-approximation rate is clipped to 0."""
    q = float(qinv(error_prob))
    if q <= 0.0:  # e >= 1/2: the back-off is a bonus, the rate is positive for snr > 0
        return 0.0

    def gap(s: float) -> float:
        return np.log2(1.0 + s) - np.sqrt(float(dispersion(s)) / blocklength) * q

    hi = 1.0
    while gap(hi) <= 0.0:
        hi *= 2.0
        if hi > 1e12:
            return np.inf
    lo = hi / 2.0
    while gap(lo) > 0.0 and lo > 1e-300:
        lo /= 2.0
    return brentq(gap, lo, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps)


def _log_density(g: np.ndarray, fading: str, m: float) -> np.ndarray:
    """Log of the gain density (E[g] = 1): Exp(1) or Gamma(m, 1/m)."""
    if fading == "rayleigh":
        return -g
    return m * np.log(m) + (m - 1.0) * np.log(g) - m * g - gammaln(m)


def _panel_nodes(edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of the ``_NODES``-point Gauss-Legendre rule on each panel
    ``[edges[i], edges[i + 1]]``, panel after panel."""
    half = 0.5 * np.diff(edges)
    mid = 0.5 * (edges[:-1] + edges[1:])
    return ((mid[:, None] + half[:, None] * _GL_X[None, :]).ravel(),
            (half[:, None] * _GL_W[None, :]).ravel())


@lru_cache(maxsize=256)
def _fading_nodes(
    snr: float, blocklength: float, error_prob: float, fading: str, m: float, rate_model: str
) -> tuple[np.ndarray, np.ndarray, float]:
    """Quadrature nodes for E_g[h(n r(snr g))] over the support where r > 0.

    Returns ``(bits, weights, p_zero)``: ``bits`` = n r(snr g_k) served by a
    frame at node k, ``weights`` = density * Jacobian * GL weight, and
    ``p_zero`` = Pr{r = 0} (the probability mass of gains below the zero-rate
    gain), so that ``E[f(S)] ~ p_zero f(0) + sum w_k f(bits_k)``.
    """
    if rate_model == "fbl":
        s0 = _zero_rate_snr(blocklength, error_prob)
    else:
        s0 = 0.0
    mm = 1.0 if fading == "rayleigh" else m
    # lower end: the zero-rate gain, or a gain so small that the mass below is negligible
    g_floor = 1e-300 ** (1.0 / max(mm, 1e-3))
    g_floor = max(g_floor, 1e-30)
    g_lo = max(s0 / snr, g_floor) if snr > 0 else np.inf
    # upper end: far into the tail, also for theta < 0 where the integrand grows like g^k
    g_hi = (80.0 + 4.0 * mm + 40.0 * np.log1p(np.log2(1.0 + snr))) / mm
    if not g_lo < g_hi:
        return np.zeros(0), np.zeros(0), 1.0
    x, wx = _panel_nodes(np.linspace(np.log(g_lo), np.log(g_hi), _PANELS + 1))
    g = np.exp(x)
    weights = wx * np.exp(_log_density(g, fading, mm) + x)
    if rate_model == "fbl":
        bits = blocklength * fbl_rate(snr * g, blocklength, error_prob)
    else:
        bits = blocklength * np.log2(1.0 + snr * g)
    p_zero = float(gammainc(mm, mm * g_lo)) if rate_model == "fbl" else 0.0
    return bits, weights, p_zero


def _check_model(fading: str, nakagami_m, rate_model: str) -> float:
    if fading not in FADINGS:
        raise ValueError(f"fading must be one of {', '.join(FADINGS)}, got {fading!r}")
    if rate_model not in RATE_MODELS:
        raise ValueError(f"rate_model must be one of {', '.join(RATE_MODELS)}, got {rate_model!r}")
    m = float(as_float(nakagami_m, "nakagami_m"))
    if not (m > 0 and np.isfinite(m)):
        raise ValueError("nakagami_m must be > 0")
    return m


def _log_mgf_per_frame(
    theta: np.ndarray, snr: float, n: float, e: float, fading: str, m: float, rate_model: str
) -> np.ndarray:
    """``ln E[exp(-theta S)]`` of the bits S served by one frame (vector over theta).

    Near theta = 0 the mean of ``e + (1-e) exp(-theta S)`` is close to 1 and is
    formed as ``log1p((1-e) E[expm1(-theta S)])`` (no cancellation); where it
    falls below 1/2, or exp(-theta S) overflows (theta < 0, -theta S > 709),
    it is formed as a log-sum-exp of the quadrature terms (no underflow, no
    loss of the small terms, no overflow). For theta < 0 the integrand peaks
    near the gain -theta n / (m ln 2); where that lies beyond the nodes (gain
    about 150), the mean is taken on panels around the peak (:func:`_peak_terms`).
    """
    err = 0.0 if rate_model == "shannon" else e
    if fading == "awgn":
        if rate_model == "fbl":
            bits = np.array([float(n * fbl_rate(snr, n, e))])
        else:
            bits = np.array([float(n * np.log2(1.0 + snr))])
        w, p0 = np.ones(1), 0.0
    else:
        bits, w, p0 = _fading_nodes(snr, n, e, fading, m, rate_model)
    x = -np.multiply.outer(theta, bits)
    with np.errstate(over="ignore"):  # theta S < -709 (theta < 0): the log-sum-exp below
        lin = (1.0 - err) * (np.expm1(x) @ w)  # E[...] - 1; S = 0 contributes exactly 0
    with np.errstate(divide="ignore"):
        out = np.log1p(np.maximum(lin, -1.0))
    far = (lin < -0.5) | ~np.isfinite(lin)
    if np.any(far):
        with np.errstate(divide="ignore"):
            out[far] = _log_mixture(err, p0, np.log(w), x[far])
    if fading != "awgn" and bits.size:
        # theta < 0: the integrand grows like g^(-theta n / ln 2) e^(-m g); where it is not
        # negligible at the last node, its peak lies beyond the nodes: panels around the peak
        with np.errstate(divide="ignore"):
            top = np.log(w[-1]) + x[:, -1] - np.max(np.log(w)[None, :] + x, axis=1)
        for i in np.flatnonzero((theta < 0) & (top > -_TAIL)):
            log_w, psi = _peak_terms(-float(theta[i]), snr, n, e, fading, m, rate_model)
            out[i] = _log_mixture(err, p0, log_w, psi[None, :])[0]
    return out


def _log_mixture(err: float, p0: float, log_w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``ln(err + (1-err) (p0 + sum_k exp(log_w_k + x_ik)))`` per row i, as a log-sum-exp."""
    with np.errstate(divide="ignore"):
        logs = [np.full(len(x), np.log(err) if err > 0 else -np.inf)]
        if p0 > 0:
            logs.append(np.full(len(x), np.log1p(-err) + np.log(p0)))
        terms = np.log1p(-err) + log_w[None, :] + x
        logs.append(np.logaddexp.reduce(terms, axis=1))
    return np.logaddexp.reduce(np.stack(logs), axis=0)


def _peak_terms(a: float, snr: float, n: float, e: float, fading: str, m: float,
                rate_model: str) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of ``E[exp(a S)]`` (a = -theta > 0 [1/bit]) on the gains where
    ``f(g) exp(a S(g))`` is within e^-800 of its peak: (ln weights, ``psi`` = ln f + a S
    at the nodes), ``_PEAK_PANELS`` Gauss-Legendre panels in g of 2.5 peak widths each.

    The peak is near g = a n / (m ln 2) (where m g balances the growth of
    a n log2(g)); it is found on a log grid and refined, and its width is
    ``1/sqrt(-psi'')`` of ``psi = ln f + a S`` there.
    """
    s0 = _zero_rate_snr(n, e) if rate_model == "fbl" else 0.0
    mm = 1.0 if fading == "rayleigh" else m
    g_lo = max(s0 / snr, 1e-30)

    def psi(g: np.ndarray) -> np.ndarray:
        r = fbl_rate(snr * g, n, e) if rate_model == "fbl" else np.log2(1.0 + snr * g)
        return _log_density(g, fading, mm) + a * n * np.maximum(r, 0.0)

    guess = a * n / (mm * np.log(2.0)) + 1.0
    grid = np.geomspace(g_lo, 100.0 * guess + 1e3, 4001)
    k = int(np.argmax(psi(grid)))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    peak = float(minimize_scalar(lambda g: -float(psi(np.array([g]))[0]), bounds=(lo, hi),
                                 method="bounded", options={"xatol": 1e-12 * hi}).x)
    h = 1e-4 * peak
    curv = float(np.diff(psi(np.array([peak - h, peak, peak + h])), 2)[0]) / h**2
    width = 1.0 / np.sqrt(max(-curv, 1e-300))
    reach = np.sqrt(2.0 * _PEAK_EXPONENT) * width
    g, w = _panel_nodes(np.linspace(max(g_lo, peak - reach), peak + reach, _PEAK_PANELS + 1))
    return np.log(w), psi(g)


def mean_frame_bits(
    snr: float, blocklength: float, error_prob: float,
    fading: str = "rayleigh", nakagami_m: float = 1.0, rate_model: str = "fbl",
) -> float:
    """Mean bits served per frame, ``(1-e) n E[r(rho g)]`` [bit]."""
    m = _check_model(fading, nakagami_m, rate_model)
    err = 0.0 if rate_model == "shannon" else float(error_prob)
    if fading == "awgn":
        r = fbl_rate(snr, blocklength, error_prob) if rate_model == "fbl" else np.log2(1 + snr)
        return float((1.0 - err) * blocklength * r)
    bits, w, _ = _fading_nodes(float(snr), float(blocklength), float(error_prob),
                               fading, m, "fbl" if rate_model == "fbl" else "shannon")
    return float((1.0 - err) * (bits @ w))


def effective_capacity(
    theta,
    bandwidth,
    snr,
    blocklength,
    error_prob,
    fading: str = "rayleigh",
    nakagami_m: float = 1.0,
    rate_model: str = "fbl",
) -> np.ndarray:
    """Effective capacity C(theta) [bit/s] of a block-fading link.

    Parameters (numpy-broadcast): ``theta`` QoS exponent [1/bit], may be < 0
    (effective bandwidth of the service) or 0 (the mean service rate);
    ``bandwidth`` W [Hz]; ``snr`` mean linear SNR rho; ``blocklength`` n
    [channel uses per frame]; ``error_prob`` decoding error e in (0, 1).
    ``fading``: "rayleigh" (g ~ Exp(1)), "awgn" (g = 1) or "nakagami"
    (g ~ Gamma(m, 1/m)); ``rate_model``: "fbl" (normal approximation,
    decoding errors lose the frame), "shannon" (log2(1+snr g), no errors) or
    "paper" (the paper's literal eq. 6, deterministic, fading ignored: C = R).
    """
    m = _check_model(fading, nakagami_m, rate_model)
    theta = as_float(theta, "theta")
    if np.any(~np.isfinite(theta)):
        raise ValueError("theta must be finite (1/bit)")
    w = check_bandwidth(bandwidth)
    snr = check_snr(snr)
    n = check_blocklength(blocklength)
    e = check_probability(error_prob, "error_prob")
    if rate_model == "paper":
        rate = paper_rate(w, snr, n, e)
        return np.broadcast_to(rate, np.broadcast_shapes(theta.shape, rate.shape)).copy()
    theta_b, w_b, snr_b, n_b, e_b = np.broadcast_arrays(theta, w, snr, n, e)
    out = np.empty(theta_b.shape)
    keys = np.stack([snr_b.ravel(), n_b.ravel(), e_b.ravel()], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    th = theta_b.ravel()
    flat = out.ravel()
    wf = w_b.ravel()
    for i, (s, nn, ee) in enumerate(uniq):
        sel = inverse.ravel() == i
        t = th[sel]
        zero = t == 0.0
        t_safe = np.where(zero, 1.0, t)
        lm = _log_mgf_per_frame(t_safe, float(s), float(nn), float(ee), fading, m, rate_model)
        per_frame = -lm / t_safe  # bit per frame
        if np.any(zero):
            per_frame = np.where(
                zero,
                mean_frame_bits(float(s), float(nn), float(ee), fading, m, rate_model),
                per_frame,
            )
        flat[sel] = per_frame * wf[sel] / nn  # frames per second = W / n
    return flat.reshape(theta_b.shape)


def capacity_per_hz(theta, snr, blocklength, error_prob, fading="rayleigh",
                    nakagami_m=1.0, rate_model="fbl") -> np.ndarray:
    """``c(theta) = C(theta)/W`` [bit/s/Hz]; for "paper" evaluated at W -> inf."""
    if rate_model == "paper":
        return np.log2(1.0 + check_snr(snr)) + 0.0 * as_float(theta, "theta")
    return effective_capacity(theta, 1.0, snr, blocklength, error_prob, fading,
                              nakagami_m, rate_model)

