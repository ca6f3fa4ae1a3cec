"""The control stage of P1 ("two-stage", docs/model.md section 2): one NLP in U per cycle.

The NLP is built once per scenario with CasADi ``nlpsol`` + IPOPT; everything
that changes from cycle to cycle is data:

- parameters p = [x_hat (n), eps_c, sigma^2/n, onehot (N)], where ``onehot``
  selects the first free step d (the stability inequality is evaluated at the
  predicted state X_d and the command U_d);
- the committed commands k < d are pinned by the per-call bounds
  lbx_k = ubx_k = u_fixed_k (IPOPT treats them as parameters), so the NLP's
  structure never changes.

Decision variables w = [U_0..U_{N-1}, s] (each U_t has m entries; s, the
stability slack, only with the stability constraint), the free U_t within the
box u_min <= U_t <= u_max (IPOPT bounds). Single shooting on the expected dynamics
X_{t+1} = At X_t + (1 - eps_c) Bt U_t from X_0 = x_hat, cost
J = sum_{t<N} (X_t' P X_t + U_t' R U_t) + X_N' S X_N, objective J + slack_penalty s,
and the one constraint (1 - eps_c) F1(X_d, U_d) - F2(X_d) - s <= 0, s >= 0,
with F1, F2 of Theorem 3 and the minimum-norm-gain noise term, exactly as
:func:`cosim.theory.stability.stability_terms` evaluates them with
x = x_hat = X_d.

Warm start (primal and dual) from the previous solution shifted by the
number of plant steps since it, padded with the LQR command -K X on the
predicted state. When IPOPT fails, the returned sequence is that same
shifted-and-padded sequence (status ``"solver_fallback"``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cosim.control.interrupts import holding_signals, raise_if_interrupted
from cosim.control.terms import control_terms
from cosim.theory.stability import dare_lyapunov, lqr_gain

__all__ = ["ControlResult", "ControlStage", "control_terms"]

#: IPOPT return statuses that count as a solution.
_STATUS = {"Solve_Succeeded": "optimal", "Solved_To_Acceptable_Level": "acceptable"}
#: IPOPT options of every solve (silent); the warm solver adds _WARM_OPTIONS.
_BASE_OPTIONS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-8,
}
_WARM_OPTIONS: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "mu_init": 1e-4,
}


@dataclass(slots=True)
class ControlResult:
    """One solve of the control stage.

    ``u_sequence``: the N commands, shape (N,) for one input and (N, m) for m
    (entries k < d are the fixed ones);
    ``J``: the cost of ``u_sequence`` without the slack penalty; ``slack``:
    max(0, (1 - eps_c) F1 - F2) at the predicted state of step d (0.0 when
    the stability constraint is off or no command is free); ``status``:
    "optimal", "acceptable" or "solver_fallback"; ``iterations``: IPOPT's
    iteration count; ``wall_solve_ms``: wall time of the whole ``solve``
    call; ``x_pred``: the predicted states X_0..X_N under ``u_sequence``;
    ``return_status``: IPOPT's own status string.
    """

    u_sequence: np.ndarray
    J: float
    slack: float
    status: str
    iterations: int
    wall_solve_ms: float
    x_pred: np.ndarray
    return_status: str


def _as_matrix(m: Any, n: int, name: str) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.ndim == 1 and a.size == n:
        a = np.diag(a)
    a = a.reshape(n, n)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return 0.5 * (a + a.T)


class ControlStage:
    """The per-cycle control NLP of P1, built once, solved many times.

    Parameters: ``at`` (n x n), ``bt`` (n x m) the discrete plant; ``p`` (n x n
    or its diagonal), ``r`` (scalar or 1x1 for one input, m x m for m) the stage
    weights; ``s`` the terminal weight (n x n, or ``"dare"``); ``p_l`` the Lyapunov matrix of
    Theorem 3 (``None`` or ``"dare"``: the DARE solution for (At, Bt, P, R));
    ``horizon`` N; ``stability_constraint``; ``slack_penalty`` (units of J);
    ``x_floor`` (state units, > 0) the floor of |X| in the minimum-norm gain;
    ``warm_start`` (False: every solve starts cold from the LQR guess);
    ``u_min``, ``u_max``: command limits (a number or m; default none);
    ``ipopt_options``: extra IPOPT options (for instance ``{"max_iter": 0}``).
    """

    def __init__(
        self,
        at: Any,
        bt: Any,
        p: Any,
        r: Any,
        s: Any = "dare",
        p_l: Any = None,
        horizon: int = 10,
        stability_constraint: bool = True,
        slack_penalty: float = 1.0,
        x_floor: float = 1.0,
        warm_start: bool = True,
        ipopt_options: dict[str, Any] | None = None,
        u_min: Any = -math.inf,
        u_max: Any = math.inf,
    ) -> None:
        at = np.asarray(at, dtype=float)
        nx = at.shape[0]
        at = at.reshape(nx, nx)
        bt = np.asarray(bt, dtype=float).reshape(nx, -1)
        mu = bt.shape[1]
        p = _as_matrix(p, nx, "P")
        if mu == 1:
            r = float(np.asarray(r, dtype=float).reshape(-1)[0])
            if not r > 0:
                raise ValueError("R must be > 0")
        else:
            r = _as_matrix(r, mu, "R")
            if not np.min(np.linalg.eigvalsh(r)) > 0:
                raise ValueError("R must be positive definite")
        horizon = int(horizon)
        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        if not x_floor > 0:
            raise ValueError("x_floor must be > 0")
        if not slack_penalty >= 0:
            raise ValueError("slack_penalty must be >= 0")
        dare = dare_lyapunov(at, bt, p, r)
        s = dare if isinstance(s, str) and s == "dare" else _as_matrix(s, nx, "S")
        if p_l is None or (isinstance(p_l, str) and p_l == "dare"):
            p_l = dare
        else:
            p_l = _as_matrix(p_l, nx, "P_L")

        self.at, self.bt, self.p, self.r, self.s, self.p_l = at, bt, p, r, s, p_l
        self.inputs = mu
        self.horizon = n = horizon
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=float), (mu,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (mu,)).copy()
        if np.any(self.u_min > self.u_max):
            raise ValueError("u_min must be <= u_max")
        #: True when some limit is finite (then guesses are clipped to the box)
        self.bounded = bool(np.any(np.isfinite(self.u_min)) or np.any(np.isfinite(self.u_max)))
        nu = n * mu
        self.stability_constraint = bool(stability_constraint)
        self.slack_penalty = float(slack_penalty)
        self.x_floor = float(x_floor)
        self.warm_start = bool(warm_start)
        #: infinite-horizon LQR gain (U = -K X) of the guess and the fallback
        k_lqr = lqr_gain(at, bt, dare, r)
        self.k_lqr = k_lqr.reshape(nx) if mu == 1 else k_lqr

        self._build(ipopt_options or {})

        # Prediction matrices: X_k = At^k x0 + (1 - eps_c) sum_{j<k} At^(k-1-j) Bt U_j.
        phi = np.empty((n + 1, nx, nx))
        gam = np.zeros((n + 1, nx, nu))
        phi[0] = np.eye(nx)
        for k in range(1, n + 1):
            phi[k] = at @ phi[k - 1]
            gam[k] = at @ gam[k - 1]
            if mu == 1:
                gam[k, :, k - 1] = bt[:, 0]
            else:
                gam[k, :, (k - 1) * mu:k * mu] = bt
        self._phi, self._gam = phi, gam
        self._phi2 = phi.reshape(nx * (n + 1), nx)
        self._gam2 = gam.reshape(nx * (n + 1), nu)
        self._b = bt[:, 0].copy() if mu == 1 else bt.copy()
        self._lo = np.tile(self.u_min, n)
        self._hi = np.tile(self.u_max, n)

        # Preallocated call data.
        nw = self._nw
        self._p = np.zeros(nx + 2 + n)
        self._lbx = np.full(nw, -np.inf)
        self._ubx = np.full(nw, np.inf)
        if self.stability_constraint:
            self._lbx[nu] = 0.0
        self._x0 = np.zeros(nw)
        self._lam_x0 = np.zeros(nw)
        self._lam_g0 = np.zeros(self._ng)
        self._lbg = np.full(self._ng, -np.inf)
        self._ubg = np.zeros(self._ng)
        self.reset()

    # ------------------------------------------------------------------ build
    def _build(self, extra: dict[str, Any]) -> None:
        n = self.horizon
        nu = n * self.inputs
        u = ca.SX.sym("U", nu)
        xhat = ca.SX.sym("xhat", self.at.shape[0])
        eps = ca.SX.sym("eps_c")
        nv = ca.SX.sym("noise_var")
        onehot = ca.SX.sym("onehot", n)
        par = ca.vertcat(xhat, eps, nv, onehot)

        cost, gap = control_terms(self, u, xhat, eps, nv, onehot)

        if self.stability_constraint:
            sl = ca.SX.sym("s")
            w = ca.vertcat(u, sl)
            nlp = {"x": w, "p": par, "f": cost + self.slack_penalty * sl, "g": gap - sl}
        else:
            w = u
            nlp = {"x": w, "p": par, "f": cost}
        self._nw = int(w.numel())
        self._ng = 1 if self.stability_constraint else 0

        opts_ipopt = {**_BASE_OPTIONS, **extra}
        common = {"expand": True, "print_time": False, "record_time": True,
                  "error_on_fail": False}
        self._cold = ca.nlpsol("p1", "ipopt", nlp, {**common, "ipopt": opts_ipopt})
        if self.warm_start:
            warm = {**_BASE_OPTIONS, **_WARM_OPTIONS, **extra}
            self._warm = ca.nlpsol("p1_warm", "ipopt", nlp, {**common, "ipopt": warm})
        else:
            self._warm = None
        # J and (1 - eps_c) F1 - F2 of any sequence (fallback and reporting).
        self._eval = ca.Function("p1_eval", [u, par], [cost, gap]).expand()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the previous solution (the next solve starts cold)."""
        self._prev_u: np.ndarray | None = None
        self._prev_x: np.ndarray | None = None
        self._prev_s = 0.0
        self._prev_lam_s = 0.0
        self._prev_lam_g = 0.0
        self._prev_duals = False

    def predict(self, x0: np.ndarray, u: np.ndarray, eps_c: float) -> np.ndarray:
        """Predicted states X_0..X_N (N+1, n) of the expected dynamics (``u``: N m values)."""
        x = self._phi2 @ x0 + (1.0 - eps_c) * (self._gam2 @ np.reshape(u, -1))
        return x.reshape(self.horizon + 1, self.at.shape[0])

    def _guess(self, xhat: np.ndarray, eps_c: float, d: int, u_fixed: np.ndarray,
               shift: int) -> np.ndarray:
        """Previous sequence shifted by ``shift``, fixed entries, tail -K X predicted.

        Flat (N m,); the free entries are clipped to the command limits.
        """
        n, mu = self.horizon, self.inputs
        u = np.zeros(n * mu)
        keep = 0
        prev = self._prev_u
        if prev is not None and 0 <= shift < n:
            keep = n - shift
            u[:keep * mu] = prev[shift * mu:]
        u[:d * mu] = u_fixed[:d * mu]
        x0 = xhat
        if not np.all(np.isfinite(x0)):
            px = self._prev_x
            if px is not None and 0 <= shift <= n and np.all(np.isfinite(px[shift])):
                x0 = px[shift]
            else:
                x0 = np.zeros(self.at.shape[0])
        k0 = max(keep, d)
        if k0 < n:
            be = (1.0 - eps_c) * self._b
            x = self._phi[k0] @ x0 + (1.0 - eps_c) * (self._gam[k0] @ u)
            k = self.k_lqr
            for t in range(k0, n):
                if mu == 1:
                    ut = -float(k @ x)
                    if self.bounded:
                        ut = float(min(max(ut, self.u_min[0]), self.u_max[0]))
                    u[t] = ut
                    x = self.at @ x + be * ut
                else:
                    uv = np.clip(-(k @ x), self.u_min, self.u_max)
                    u[t * mu:(t + 1) * mu] = uv
                    x = self.at @ x + be @ uv
        if self.bounded:
            u[d * mu:] = np.clip(u[d * mu:], self._lo[d * mu:], self._hi[d * mu:])
        return u

    # ------------------------------------------------------------------ solve
    def _arguments(self, xhat: Any, eps_c: float, noise_var: float, d: int,
                   u_fixed: Any) -> tuple[np.ndarray, float, float, int, np.ndarray]:
        """The solve's arguments as arrays: x_hat (n), eps_c, noise, d >= 0 and the committed
        commands as the first d m entries of a vector of N m (zeros after)."""
        n, mi = self.horizon, self.inputs
        xh = np.asarray(xhat, dtype=float).reshape(self.at.shape[0])
        d = max(0, int(d))
        uf = np.zeros(n * mi)
        if u_fixed is not None and d > 0:
            src = np.asarray(u_fixed, dtype=float).reshape(-1)
            k = min(d, n) * mi
            if src.size < k:
                raise ValueError(f"u_fixed needs at least d = {d} entries, got {src.size}")
            uf[:k] = src[:k]
        return xh, float(eps_c), float(noise_var), d, uf

    @holding_signals
    def solve(
        self,
        xhat: Any,
        eps_c: float = 0.0,
        noise_var: float = 0.0,
        d: int = 0,
        u_fixed: Any = None,
        shift: int = 1,
    ) -> ControlResult:
        """Solve the control stage for this cycle.

        ``xhat``: the fused estimate (n,); ``eps_c``: loop loss of the network
        stage; ``noise_var``: sigma^2/n; ``d``: the number of committed
        commands (entries k < d equal ``u_fixed[k]``; ``u_fixed`` may be
        None for zeros, or any sequence of at least d commands of m values);
        ``shift``: plant
        steps since the previous solve (aligns its warm start and fallback).
        """
        t0 = time.perf_counter()
        n, mu = self.horizon, self.inputs
        nx, nu = self.at.shape[0], n * mu
        xh, eps_c, noise_var, d, uf = self._arguments(xhat, eps_c, noise_var, d, u_fixed)

        guess = self._guess(xh, eps_c, min(d, n), uf, int(shift))
        par = self._p
        par[:nx] = xh
        par[nx] = eps_c
        par[nx + 1] = noise_var
        par[nx + 2:] = 0.0
        if d < n:
            par[nx + 2 + d] = 1.0
        stab = self.stability_constraint

        finite = bool(np.all(np.isfinite(xh)) and math.isfinite(eps_c)
                      and math.isfinite(noise_var) and np.all(np.isfinite(uf[:d * mu])))
        iterations = 0
        ev: tuple[float, float] | None = None
        if d >= n:
            # Every command is committed: nothing to optimise, no slack to impose.
            u_sol = uf.copy()
            status, ret = "optimal", "all_fixed"
            lam_s = lam_g = s_val = 0.0
            stab = False
        elif not finite:
            u_sol, status, ret = guess, "solver_fallback", "non_finite_input"
            lam_s = lam_g = s_val = 0.0
        else:
            lbx, ubx, x0 = self._lbx, self._ubx, self._x0
            lbx[:nu] = self._lo  # the box on the free commands; the committed ones pinned
            ubx[:nu] = self._hi
            lbx[:d * mu] = uf[:d * mu]
            ubx[:d * mu] = uf[:d * mu]
            x0[:nu] = guess
            warm = self._warm is not None and self._prev_duals and self._prev_u is not None
            args: dict[str, Any] = {"x0": x0, "p": par, "lbx": lbx, "ubx": ubx}
            if stab:
                x0[nu] = max(self._prev_s, 0.0) if warm else 0.0
                args["lbg"] = self._lbg
                args["ubg"] = self._ubg
            if warm:
                lam_x0 = self._lam_x0
                lam_x0[:] = 0.0
                if stab:
                    lam_x0[nu] = self._prev_lam_s
                    self._lam_g0[0] = self._prev_lam_g
                    args["lam_g0"] = self._lam_g0
                args["lam_x0"] = lam_x0
                solver = self._warm
            else:
                solver = self._cold
            try:
                sol = solver(**args)
                st = solver.stats()
                ret = str(st.get("return_status", "unknown"))
                iterations = int(st.get("iter_count", 0))
                raise_if_interrupted(ret, sol)  # a signal handler ran inside IPOPT
                w = sol["x"].full().ravel()
            except RuntimeError as exc:  # pragma: no cover - CasADi-level failure
                if "KeyboardInterrupt" in str(exc):
                    raise KeyboardInterrupt from None
                ret, w = f"exception: {exc}", np.full(self._nw, np.nan)
            status = _STATUS.get(ret, "solver_fallback")
            if status != "solver_fallback" and not np.all(np.isfinite(w)):
                status = "solver_fallback"
            if status == "solver_fallback":
                u_sol = guess
                lam_s = lam_g = s_val = 0.0
            else:
                u_sol = w[:nu]
                if self.bounded:  # IPOPT may relax a bound by ~1e-8
                    np.clip(u_sol, self._lo, self._hi, out=u_sol)
                u_sol[:d * mu] = uf[:d * mu]  # exact, whatever IPOPT's fixed-variable handling
                if stab:
                    s_val = float(w[nu])
                    lam_s = float(sol["lam_x"].full()[nu, 0])
                    lam_g = float(sol["lam_g"].full()[0, 0])
                    # objective = J + penalty s; constraint value = (1-eps_c) F1 - F2 - s
                    ev = (float(sol["f"]) - self.slack_penalty * s_val,
                          float(sol["g"]) + s_val)
                else:
                    lam_s = lam_g = s_val = 0.0
                    ev = (float(sol["f"]), 0.0)

        if ev is None:
            jv, gv = self._eval(u_sol, par)
            ev = (float(jv), float(gv))
        j_val = ev[0]
        slack = max(0.0, ev[1]) if stab else 0.0
        x_pred = self.predict(xh, u_sol, eps_c)

        self._prev_u = u_sol
        self._prev_x = x_pred
        self._prev_s = s_val
        self._prev_lam_s = lam_s
        self._prev_lam_g = lam_g
        self._prev_duals = status != "solver_fallback"
        return ControlResult(
            u_sequence=u_sol.copy() if mu == 1 else u_sol.reshape(n, mu).copy(),
            J=j_val,
            slack=slack,
            status=status,
            iterations=iterations,
            wall_solve_ms=(time.perf_counter() - t0) * 1e3,
            x_pred=x_pred,
            return_status=ret,
        )
