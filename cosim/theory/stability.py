"""The plant models and the stability-communication-sensing inequality (Theorem 3).

The AGV: state X = [position m, velocity m/s, acceleration m/s^2], command U
(m/s^2 demand). Any linear plant ("lti", docs/model.md section 2.7): n states
and m inputs in the user's units. Time step T_d in s. ``F1`` and ``F2`` are in
the units of the Lyapunov function X' P_L X (J in the cost's units).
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
    return lti_discrete(a, b, dt, discretization)


def lti_discrete(
    a: np.ndarray, b: np.ndarray, dt: float, method: str = "zoh"
) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (At, Bt) of dX/dt = A X + B U with step ``dt`` [s].

    ``"euler"``: At = I + dt A, Bt = dt B. ``"zoh"`` (zero-order hold):
    expm of the block matrix [[A dt, B dt], [0, 0]] gives [[At, Bt], [0, I]].
    """
    if not dt > 0:
        raise ValueError("dt must be > 0 s")
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    b = np.asarray(b, dtype=float).reshape(n, -1)
    if method == "euler":
        return np.eye(n) + dt * a, dt * b
    if method == "zoh":
        m = np.zeros((n + b.shape[1], n + b.shape[1]))
        m[:n, :n] = a * dt
        m[:n, n:] = b * dt
        e = expm(m)
        return e[:n, :n], e[:n, n:]
    raise ValueError(f"discretization must be 'euler' or 'zoh', got {method!r}")


def dare_lyapunov(at: np.ndarray, bt: np.ndarray, p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """P_L: the solution of the discrete algebraic Riccati equation for (At, Bt, P, R)."""
    x = solve_discrete_are(at, bt, p, np.atleast_2d(r))
    return 0.5 * (x + x.T)


def dare_exists(at: np.ndarray, bt: np.ndarray, p: np.ndarray, r: np.ndarray) -> bool:
    """True when the DARE of (At, Bt, P, R) has a finite stabilising solution.

    False when the pair is not stabilisable (or the solver fails): then P_L and
    the terminal weight "dare" do not exist.
    """
    try:
        x = dare_lyapunov(at, bt, p, r)
    except (ValueError, np.linalg.LinAlgError):
        return False
    if not np.all(np.isfinite(x)):
        return False
    b = np.asarray(bt, dtype=float).reshape(np.shape(at)[0], -1)
    k = lqr_gain(at, b, x, r)
    return bool(np.max(np.abs(np.linalg.eigvals(at - b @ k))) < 1.0)


def lqr_gain(at: np.ndarray, bt: np.ndarray, p_l: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Infinite-horizon LQR gain K (U = -K X) for the Riccati solution ``p_l``."""
    r = np.atleast_2d(r)
    return np.linalg.solve(r + bt.T @ p_l @ bt, bt.T @ p_l @ at)


def stability_terms(
    x: np.ndarray,
    xhat: np.ndarray,
    u: float | np.ndarray,
    at: np.ndarray,
    bt: np.ndarray,
    p_l: np.ndarray,
    noise_var: float,
    x_floor: float = 1.0,
) -> tuple[float, float]:
    """(F1, F2) of Theorem 3 for command ``u`` applied at state ``x``.

    ``u``: a number (one input) or m numbers; ``bt`` is n x m. ``noise_var`` =
    sigma^2/n [state units^2 per component], the estimator's error variance.
    ``u`` is written as U = K X_hat with the minimum-norm gain
    K = U X_hat' / max(|X_hat|^2, x_floor^2), so the noise term is
    (sigma^2/n) U' (Bt' P_L Bt) U / max(|X_hat|^2, x_floor^2) (the trace term
    (sigma^2/n) tr(K' Bt' P_L Bt K) = (sigma^2/n) U' Bt' P_L Bt U |X_hat|^2 /
    max(|X_hat|^2, x_floor^2)^2 exactly when |X_hat| >= x_floor, larger below).
    Then F1 = (At X + Bt K X)' P_L (At X + Bt K X) + noise - (At X)' P_L (At X)
    and F2 = X' P_L X - (At X)' P_L (At X); at X = X_hat with |X_hat| >= x_floor,
    K X = U.
    """
    n = np.shape(at)[0]
    x = np.asarray(x, dtype=float).reshape(n)
    xh = np.asarray(xhat, dtype=float).reshape(n)
    bm = np.asarray(bt, dtype=float).reshape(n, -1)
    ax = at @ x
    norm2 = max(float(xh @ xh), x_floor * x_floor)
    if bm.shape[1] == 1 and np.ndim(u) == 0:
        b = bm[:, 0]
        kx = u * float(xh @ x) / norm2
        nxt = ax + b * kx
        bpb = float(b @ p_l @ b)
        noise = noise_var * bpb * u * u / norm2
    else:
        uv = np.asarray(u, dtype=float).reshape(bm.shape[1])
        nxt = ax + bm @ (uv * (float(xh @ x) / norm2))
        noise = noise_var * float(uv @ (bm.T @ p_l @ bm) @ uv) / norm2
    f1 = float(nxt @ p_l @ nxt) + noise - float(ax @ p_l @ ax)
    f2 = float(x @ p_l @ x) - float(ax @ p_l @ ax)
    return f1, f2
