"""Finite-blocklength service rates (normal approximation).

Rates are in bit per channel use; a frame of ``n`` channel uses at bandwidth
``W`` Hz lasts ``n / W`` seconds, so a per-channel-use rate ``r`` is a
per-second rate ``W r`` bit/s.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtri

from cosim.theory._checks import check_blocklength, check_probability, check_snr

LOG2E = 1.0 / np.log(2.0)


def qinv(p: np.ndarray | float) -> np.ndarray:
    """Inverse of the Gaussian tail function Q (so ``Q(qinv(p)) = p``), dimensionless."""
    return -ndtri(np.asarray(p, dtype=float))


def shannon_rate(snr: np.ndarray | float) -> np.ndarray:
    """Shannon capacity ``log2(1 + snr)`` of a complex AWGN channel [bit per channel use].

    ``snr`` is linear (not dB).
    """
    snr = check_snr(snr)
    return np.log2(1.0 + snr)


def dispersion(snr: np.ndarray | float) -> np.ndarray:
    """Channel dispersion ``V = (1 - 1/(1+snr)^2) (log2 e)^2`` [bit^2 per channel use].

    ``snr`` is linear. This is the complex AWGN dispersion of Polyanskiy, Poor
    and Verdu (2010) expressed in bits.
    """
    snr = check_snr(snr)
    return (1.0 - 1.0 / (1.0 + snr) ** 2) * LOG2E**2


def fbl_rate(
    snr: np.ndarray | float,
    blocklength: np.ndarray | float,
    error_prob: np.ndarray | float,
) -> np.ndarray:
    """Normal-approximation achievable rate [bit per channel use], clipped at 0.

    ``r = log2(1+snr) - sqrt(V(snr)/n) Qinv(e)`` with ``n`` the blocklength
    (channel uses per frame) and ``e`` the decoding error probability in (0, 1).
    Broadcasts over all arguments.
    """
    snr = check_snr(snr)
    n = check_blocklength(blocklength)
    e = check_probability(error_prob, "error_prob")
    r = np.log2(1.0 + snr) - np.sqrt(dispersion(snr) / n) * qinv(e)
    return np.maximum(r, 0.0)


def paper_rate(
    bandwidth: np.ndarray | float,
    snr: np.ndarray | float,
    blocklength: np.ndarray | float,
    error_prob: np.ndarray | float,
) -> np.ndarray:
    """The paper's eq. (6)-(7) as printed [reported as bit/s], clipped at 0.

    ``R = W log2(1+snr) - sqrt(V/L) Qinv(e)`` with ``V = 1 - 1/(1+snr)^2``.
    It subtracts a per-channel-use term from a per-second term and is
    dimensionally wrong; the correct per-second rate is ``W * fbl_rate``. It is
    kept only to reproduce the paper's numbers (``rate_model = "paper"``).
    """
    w = np.asarray(bandwidth, dtype=float)
    if np.any(~(w >= 0)):
        raise ValueError("bandwidth must be >= 0 Hz")
    snr = check_snr(snr)
    n = check_blocklength(blocklength)
    e = check_probability(error_prob, "error_prob")
    v = 1.0 - 1.0 / (1.0 + snr) ** 2
    return np.maximum(w * np.log2(1.0 + snr) - np.sqrt(v / n) * qinv(e), 0.0)
