"""The AGV model and the stability-communication-sensing inequality (Theorem 3).

State X = [position m, velocity m/s, acceleration m/s^2], command U (m/s^2
demand); time step T_d in s. ``F1`` and ``F2`` are in the units of the
Lyapunov function X' P_L X (J in the cost's units).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm, solve_discrete_are


def agv_continuous(varsigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the AGV; ``varsigma`` [s] is the engine constant."""
    if not varsigma > 0:
        raise ValueError("varsigma must be > 0 s")
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / varsigma]])
    b = np.array([[0.0], [0.0], [-1.0 / varsigma]])
    return a, b


def agv_discrete(
    varsigma: float, dt: float, discretization: str = "euler"
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (At, Bt) with step ``dt`` [s]: Euler (eq. 20) or zero-order hold."""
    if not dt > 0:
        raise ValueError("dt must be > 0 s")
    a, b = agv_continuous(varsigma)
    if discretization == "euler":
        return np.eye(3) + dt * a, dt * b
    if discretization == "zoh":
        m = np.zeros((4, 4))
        m[:3, :3] = a * dt
        m[:3, 3:] = b * dt
        e = expm(m)
        return e[:3, :3], e[:3, 3:]
    raise ValueError(f"discretization must be 'euler' or 'zoh', got {discretization!r}")


def dare_lyapunov(at: np.ndarray, bt: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """P_L: the solution of the discrete algebraic Riccati equation for (At, Bt, P, R)."""
    x = solve_discrete_are(at, bt, p, np.atleast_2d(r))
    return 0.5 * (x + x.T)


def lqr_gain(at: np.ndarray, bt: np.ndarray, p_l: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Infinite-horizon LQR gain K (U = -K X) for the Riccati solution ``p_l``."""
    r = np.atleast_2d(r)
    return np.linalg.solve(r + bt.T @ p_l @ bt, bt.T @ p_l @ at)


def stability_terms(
    x: np.ndarray,
    xhat: np.ndarray,
    u: float,
    at: np.ndarray,
    bt: np.ndarray,
    p_l: np.ndarray,
    noise_var: float,
    x_floor: float = 1.0,
) -> tuple[float, float]:
    """(F1, F2) of Theorem 3 for command ``u`` applied at state ``x``.

    ``noise_var`` = sigma^2/n [m^2 and so on per component], the estimator's
    error variance. ``u`` is written as U = K X_hat with the minimum-norm gain
    K = U X_hat' / max(|X_hat|^2, x_floor^2), so the noise term is
    (sigma^2/n) (Bt' P_L Bt) U^2 / max(|X_hat|^2, x_floor^2).
    Then F1 = (At X + Bt K X)' P_L (At X + Bt K X) + noise - (At X)' P_L (At X)
    and F2 = X' P_L X - (At X)' P_L (At X); at X = X_hat with |X_hat| >= x_floor,
    K X = U.
    """
    x = np.asarray(x, dtype=float).reshape(3)
    xh = np.asarray(xhat, dtype=float).reshape(3)
    b = np.asarray(bt, dtype=float).reshape(3)
    ax = at @ x
    norm2 = max(float(xh @ xh), x_floor * x_floor)
    kx = u * float(xh @ x) / norm2
    nxt = ax + b * kx
    bpb = float(b @ p_l @ b)
    noise = noise_var * bpb * u * u / norm2
    f1 = float(nxt @ p_l @ nxt) + noise - float(ax @ p_l @ ax)
    f2 = float(x @ p_l @ x) - float(ax @ p_l @ ax)
    return f1, f2
