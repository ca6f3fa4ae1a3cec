"""Fusion of a round's samples at the edge (sensing model, eq. 2-3).

``"ml"``: the mean of the n received samples, error variance sigma^2/n per
component. ``"kalman"``: a Kalman filter on the plant model between rounds,
the fused mean as its measurement (covariance sigma^2/n I).
States in [m, m/s, m/s^2] for the AGV, n components of an LTI plant in its
units; variances in the square of those units.
"""

from __future__ import annotations

import numpy as np


class MeanEstimator:
    """Maximum-likelihood fusion: X_hat = mean of the samples."""

    def __init__(self, sigma: float) -> None:
        self.sigma2 = float(sigma) ** 2

    def update(self, samples: list[np.ndarray], m: int, commands) -> tuple[np.ndarray, float]:
        """(X_hat, error variance per component) from the round sensed at step ``m``."""
        n = len(samples)
        xhat = np.mean(samples, axis=0) if n > 1 else np.array(samples[0], dtype=float)
        return xhat, self.sigma2 / n


class KalmanEstimator:
    """Kalman filter with the Euler/zoh model; ``commands(m)`` gives the U_m it assumes
    (a number for one input, m numbers for m).

    Process noise ``q`` [state units^2 per step] on every component keeps the
    filter from trusting the model blindly (the device may apply U = 0 when
    a command is lost).
    """

    def __init__(self, sigma: float, at: np.ndarray, bt: np.ndarray, x0_var: float = 1e4,
                 q: float = 1e-3) -> None:
        self.sigma2 = float(sigma) ** 2
        self.n = n = at.shape[0]
        self.single = bt.size == n
        self.at, self.b = at, bt.reshape(n) if self.single else bt
        self.x: np.ndarray | None = None
        self.p = np.eye(n) * x0_var
        self.q = np.eye(n) * q
        self.m = 0

    def update(self, samples: list[np.ndarray], m: int, commands) -> tuple[np.ndarray, float]:
        """Predict from the last update to step ``m``, then fuse the round's mean."""
        n = len(samples)
        z = np.mean(samples, axis=0)
        r = self.sigma2 / n
        if self.x is None:
            self.x, self.m = z.copy(), m
            self.p = np.eye(self.n) * r
            return self.x.copy(), r
        for k in range(self.m, m):
            if self.single:
                self.x = self.at @ self.x + self.b * commands(k)
            else:
                self.x = self.at @ self.x + self.b @ commands(k)
            self.p = self.at @ self.p @ self.at.T + self.q
        self.m = m
        s = self.p + np.eye(self.n) * r
        gain = self.p @ np.linalg.inv(s)
        self.x = self.x + gain @ (z - self.x)
        self.p = (np.eye(self.n) - gain) @ self.p
        return self.x.copy(), float(np.trace(self.p) / self.n)
