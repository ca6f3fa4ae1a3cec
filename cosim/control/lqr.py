"""Finite-horizon LQR by backward Riccati recursion: the independent reference of P1.

For X_{t+1} = At X_t + Bt_eff U_t (Bt_eff = (1 - eps_c) Bt under the expected
dynamics of P1) and J = sum_{t<N} (X_t' P X_t + U_t' R U_t) + X_N' S X_N, the
optimal sequence is U_t = -K_t X_t with the gains of the backward recursion
P_N = S, K_t = (R + B' P_{t+1} B)^-1 B' P_{t+1} A,
P_t = P + A' P_{t+1} (A - B K_t); the optimal cost is X_0' P_0 X_0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class FiniteHorizonLQR:
    """The open-loop optimal solution of one finite-horizon LQR problem."""

    u: np.ndarray  # (N,) optimal commands U_0..U_{N-1}; (N, m) for m > 1 inputs
    x: np.ndarray  # (N+1, n) states X_0..X_N under u
    gains: np.ndarray  # (N, m, n) time-varying gains K_t (U_t = -K_t X_t)
    cost: float  # optimal J = X_0' P_0 X_0


def riccati_gains(
    at: np.ndarray, bt: np.ndarray, p: np.ndarray, r: np.ndarray, s: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Backward Riccati recursion: (K_0..K_{N-1}, P_0) for the horizon N."""
    if horizon < 1:
        raise ValueError("horizon must be >= 1")
    a = np.asarray(at, dtype=float)
    b = np.asarray(bt, dtype=float).reshape(a.shape[0], -1)
    q = np.asarray(p, dtype=float)
    rr = np.atleast_2d(np.asarray(r, dtype=float))
    pk = np.asarray(s, dtype=float)
    gains = np.empty((horizon, b.shape[1], a.shape[0]))
    for t in range(horizon - 1, -1, -1):
        k = np.linalg.solve(rr + b.T @ pk @ b, b.T @ pk @ a)
        pk = q + a.T @ pk @ (a - b @ k)
        pk = 0.5 * (pk + pk.T)
        gains[t] = k
    return gains, pk


def finite_horizon_lqr(
    at: np.ndarray,
    bt: np.ndarray,
    p: np.ndarray,
    r: np.ndarray,
    s: np.ndarray,
    horizon: int,
    x0: np.ndarray,
    eps_c: float = 0.0,
) -> FiniteHorizonLQR:
    """Optimal open-loop U_0..U_{N-1} from ``x0`` for the dynamics with Bt_eff = (1-eps_c) Bt."""
    a = np.asarray(at, dtype=float)
    b = (1.0 - eps_c) * np.asarray(bt, dtype=float).reshape(a.shape[0], -1)
    gains, p0 = riccati_gains(a, b, p, r, s, horizon)
    x = np.empty((horizon + 1, a.shape[0]))
    u = np.empty((horizon, b.shape[1]))
    x[0] = np.asarray(x0, dtype=float).reshape(-1)
    for t in range(horizon):
        u[t] = -gains[t] @ x[t]
        x[t + 1] = a @ x[t] + b @ u[t]
    uu = u[:, 0] if b.shape[1] == 1 else u
    return FiniteHorizonLQR(u=uu, x=x, gains=gains, cost=float(x[0] @ p0 @ x[0]))
