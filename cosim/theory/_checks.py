"""Argument checks shared by the theory functions (ValueError naming the argument)."""

from __future__ import annotations

import numpy as np


def as_float(x, name: str) -> np.ndarray:
    """``x`` as a float array; ValueError naming ``name`` if it is not numeric."""
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {x!r}") from exc


def _finite_at_least(x, name: str, low: float, message: str) -> np.ndarray:
    """``x`` as a float array, every entry finite and >= ``low``; else ValueError(message)."""
    a = as_float(x, name)
    if np.any(~np.isfinite(a)) or np.any(a < low):
        raise ValueError(message)
    return a


def check_snr(snr) -> np.ndarray:
    """Linear SNR, finite and >= 0."""
    return _finite_at_least(snr, "snr", 0.0, "snr must be a finite linear SNR >= 0")


def check_blocklength(n) -> np.ndarray:
    """Blocklength in channel uses, >= 1."""
    return _finite_at_least(n, "blocklength", 1.0, "blocklength must be >= 1 channel use")


def check_probability(p, name: str) -> np.ndarray:
    """A probability strictly inside (0, 1)."""
    a = as_float(p, name)
    if np.any(~((a > 0) & (a < 1))):
        raise ValueError(f"{name} must be a probability in (0, 1)")
    return a


def check_bandwidth(w) -> np.ndarray:
    """Bandwidth in Hz, finite and >= 0."""
    return _finite_at_least(w, "bandwidth", 0.0, "bandwidth must be a finite bandwidth >= 0 Hz")


def check_nonzero_theta(theta) -> np.ndarray:
    """A QoS exponent in 1/bit where theta = 0 is undefined."""
    a = as_float(theta, "theta")
    if np.any(a == 0) or np.any(~np.isfinite(a)):
        raise ValueError("theta must be finite and nonzero (1/bit)")
    return a
