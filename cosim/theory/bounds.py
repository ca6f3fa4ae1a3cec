"""Delay and loss bounds of the two queues in tandem (Theorems 1 and 2).

Units: theta in 1/bit, capacities and rates in bit/s, delays in s.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import brentq

from cosim.theory._checks import as_float, check_nonzero_theta


def delay_bound(theta, capacity, eps) -> np.ndarray:
    """Theorem 1: ``D_max = -ln(eps) / (theta C)`` [s] at violation probability ``eps``."""
    theta = check_nonzero_theta(theta)
    c = as_float(capacity, "capacity")
    if np.any(~(c > 0)):
        raise ValueError("capacity must be > 0 bit/s")
    eps = as_float(eps, "eps")
    if np.any(~((eps > 0) & (eps <= 1))):
        raise ValueError("eps must be a probability in (0, 1]")
    return -np.log(eps) / (theta * c)


def delay_bound_from_log(theta, capacity, neg_log_eps) -> np.ndarray:
    """``D_max`` from ``l = -ln eps`` [s]; usable where eps underflows (l > 745)."""
    theta = check_nonzero_theta(theta)
    return as_float(neg_log_eps, "neg_log_eps") / (theta * as_float(capacity, "capacity"))


def violation_probability(theta, capacity, delay) -> np.ndarray:
    """``Pr{D > d} ~ exp(-theta C d)`` (the effective-capacity approximation)."""
    theta = check_nonzero_theta(theta)
    c = as_float(capacity, "capacity")
    d = as_float(delay, "delay")
    if np.any(d < 0):
        raise ValueError("delay must be >= 0 s")
    return np.minimum(np.exp(-theta * c * d), 1.0)


def loop_loss(eps_u, eps_d) -> np.ndarray:
    """Theorem 1: ``eps_c = 1 - (1-eps_u)(1-eps_d)``, computed without cancellation."""
    eu = as_float(eps_u, "eps_u")
    ed = as_float(eps_d, "eps_d")
    for name, v in (("eps_u", eu), ("eps_d", ed)):
        if np.any(~((v >= 0) & (v <= 1))):
            raise ValueError(f"{name} must be a probability in [0, 1]")
    with np.errstate(divide="ignore"):  # eps = 1 gives log1p(-1) = -inf: eps_c = 1
        return -np.expm1(np.log1p(-eu) + np.log1p(-ed))


def log_loop_loss(l_u, l_d) -> np.ndarray:
    """``ln eps_c`` from ``l_i = -ln eps_i`` (stable for any l_i >= 0, no underflow)."""
    a = -as_float(l_u, "l_u")
    b = -as_float(l_d, "l_d")
    s = np.logaddexp(a, b)
    # eps_c = e^a + e^b - e^(a+b) = e^s (1 - e^(a+b-s)); both l infinite: eps_c = 0
    with np.errstate(invalid="ignore"):
        corr = np.where(np.isneginf(s), 0.0, np.log1p(-np.exp(a + b - s)))
    return s + corr


def log_loop_loss_union(l_u, l_d) -> np.ndarray:
    """``ln min(1, eps_u + eps_d)`` from ``l_i = -ln eps_i``: the union bound on eps_c.

    Pr{a round loses its samples or its command} <= eps_u + eps_d holds whatever
    the dependence between the two links' losses (the product form of
    :func:`log_loop_loss` needs them independent); it exceeds the product form by
    at most eps_u eps_d. The SNC design's eps_c (docs/model.md section 2.12).
    """
    a = -as_float(l_u, "l_u")
    b = -as_float(l_d, "l_d")
    lg = np.minimum(0.0, np.logaddexp(a, b))
    return np.where(lg > -1e-12, 0.0, lg)  # 1 - 2e-16 is 1 (as cosim.theory.snc.snap_one)


def decay_rate(arrival_rate, capacity_at: Callable[[float], float]) -> np.ndarray:
    """theta* [1/bit] solving ``C(theta*) = lambda`` for a constant-rate source.

    ``capacity_at(theta)`` gives C in bit/s. Returns NaN where lambda is not
    below the mean service rate (the queue is unstable: no positive root).
    Broadcasts over ``arrival_rate`` [bit/s].
    """
    lam = as_float(arrival_rate, "arrival_rate")
    if np.any(~(lam > 0)):
        raise ValueError("arrival_rate must be > 0 bit/s")

    def one(x: float) -> float:
        c0 = float(capacity_at(0.0))
        if not x < c0:
            return np.nan
        # C decreases in theta from the mean rate to 0; bracket in log theta
        lo = 1e-15
        while float(capacity_at(lo)) <= x:
            lo /= 1e3
            if lo < 1e-300:
                return np.nan
        hi = max(lo * 10.0, 1e-9)
        while float(capacity_at(hi)) > x:
            lo = hi
            hi *= 10.0
            if hi > 1e6:
                return np.nan
        f = lambda th: float(capacity_at(th)) - x  # noqa: E731
        if f(hi) == 0.0:
            return hi
        return float(brentq(f, lo, hi, xtol=1e-300, rtol=1e-13))

    return np.vectorize(one, otypes=[float])(lam)


def uplink_departure_rate(lambda_u, theta_q, theta, capacity_at: Callable[[float], float]):
    """Chang's departure effective bandwidth L(theta) [bit/s] of a queue.

    The queue has constant arrivals ``lambda_u`` [bit/s], decay rate
    ``theta_q`` [1/bit] and service effective capacity ``capacity_at(x)``
    [bit/s] (any real x)::

        L(theta) = lambda_u                                             theta <= theta_q
        L(theta) = [(theta - theta_q) C(theta_q - theta) + lambda_u theta_q] / theta   otherwise
    """
    lam = as_float(lambda_u, "lambda_u")
    tq = as_float(theta_q, "theta_q")
    th = as_float(theta, "theta")
    if np.any(th <= 0):
        raise ValueError("theta must be > 0 (1/bit)")

    def one(lam1: float, tq1: float, th1: float) -> float:
        if not np.isfinite(tq1) or th1 <= tq1:
            return lam1
        return ((th1 - tq1) * float(capacity_at(tq1 - th1)) + lam1 * tq1) / th1

    return np.vectorize(one, otypes=[float])(lam, tq, th)


def downlink_arrival_rate(
    lambda_u: float,
    scale: float,
    theta: float,
    theta_q: float,
    capacity_u_at: Callable[[float], float],
) -> float:
    """lambda_d = scale * L(theta) [bit/s], ``scale = N gamma / (beta k_s)``.

    A stream scaled by c has effective bandwidth ``c L(c theta_d)``, so
    ``departure_model = "chang"`` passes ``theta = c theta_d`` and
    ``theta_q = theta*_u``; ``"paper"`` (Theorem 2 as printed) passes
    ``theta = theta_d`` and ``theta_q = theta_u``. ``theta_q`` NaN (no decay
    rate exists) gives ``scale * lambda_u``.
    """
    if not np.isfinite(theta_q):
        return scale * lambda_u
    return scale * float(uplink_departure_rate(lambda_u, theta_q, theta, capacity_u_at))
