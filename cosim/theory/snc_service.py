"""The service of a link in the SNC bounds: i.i.d. fading FBL frames, or Exp(mu) per packet.

Units: bits, seconds, Hz; theta in 1/bit. docs/model.md section "SNC bounds".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cosim.theory.allocation import LinkModel
from cosim.theory.capacity import _log_mgf_per_frame, mean_frame_bits
from cosim.theory.fbl import paper_rate


@dataclass(frozen=True)
class Service:
    """The service of one link.

    ``kind`` "frames": i.i.d. frames of ``frame_time`` s [n/W] serving the bits
    of the fading FBL law (``snr`` linear, ``blocklength`` n, ``error_prob``,
    ``fading``, ``nakagami_m``, ``rate_model``; "paper": a constant
    ``frame_bits`` [bit]). ``kind`` "exponential": one server, service time
    Exp(``mu``) per packet [mu in packets/s], whatever its bits (the
    verification ServerLink).
    """

    kind: str
    frame_time: float = 0.0
    snr: float = 0.0
    blocklength: float = 1.0
    error_prob: float = 0.5
    fading: str = "awgn"
    nakagami_m: float = 1.0
    rate_model: str = "fbl"
    frame_bits: float = math.nan
    mu: float = math.nan

    def log_mgf(self, theta) -> np.ndarray:
        """kappa(theta) = ln E[exp(-theta S)] of one frame's bits S (theta >= 0, 1/bit)."""
        th = np.atleast_1d(np.asarray(theta, dtype=float))
        if self.kind != "frames":
            raise ValueError("log_mgf is the frame service's")
        if self.rate_model == "paper":
            return -th * self.frame_bits
        return _log_mgf_per_frame(th, self.snr, self.blocklength, self.error_prob, self.fading,
                                  self.nakagami_m, self.rate_model)

    def mean_bits(self) -> float:
        """E[S] [bit per frame]."""
        if self.rate_model == "paper":
            return self.frame_bits
        return mean_frame_bits(self.snr, self.blocklength, self.error_prob, self.fading,
                               self.nakagami_m, self.rate_model)


def frame_service(link: LinkModel, bandwidth: float) -> Service:
    """The frame service of ``link`` at ``bandwidth`` W [Hz]: T_f = n / W s.

    The frames' bits do not depend on W (except for ``rate_model = "paper"``),
    so services of one link share their cached kappa.
    """
    w = float(bandwidth)
    if not (w > 0 and math.isfinite(w)):
        raise ValueError("bandwidth must be > 0 Hz")
    n = float(link.blocklength)
    m = float(link.nakagami_m) if link.fading == "nakagami" else 1.0
    bits = math.nan
    if link.rate_model == "paper":
        bits = float(paper_rate(w, link.snr, n, link.error_prob)) * n / w
    return Service("frames", n / w, float(link.snr), n, float(link.error_prob), link.fading, m,
                   link.rate_model, bits)


def exponential_service(mu: float) -> Service:
    """The verification server: Exp(``mu``) service per packet [mu in packets/s]."""
    mu = float(mu)
    if not (mu > 0 and math.isfinite(mu)):
        raise ValueError("mu must be > 0 packets/s")
    return Service("exponential", mu=mu)
