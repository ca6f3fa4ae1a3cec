"""The control stage of P1 ("two-stage", docs/model.md section 2): one NLP in U per cycle.

The NLP is built once per scenario with CasADi ``nlpsol`` + IPOPT; everything
that changes from cycle to cycle is data:

- parameters p = [x_hat (3), eps_c, sigma^2/n, onehot (N)], where ``onehot``
  selects the first free step d (the stability inequality is evaluated at the
  predicted state X_d and the command U_d);
- the committed commands k < d are pinned by the per-call bounds
  lbx_k = ubx_k = u_fixed_k (IPOPT treats them as parameters), so the NLP's
  structure never changes.

Decision variables w = [U_0..U_{N-1}, s] (s, the stability slack, only with
the stability constraint). Single shooting on the expected dynamics
X_{t+1} = At X_t + (1 - eps_c) Bt U_t from X_0 = x_hat, cost
J = sum_{t<N} (X_t' P X_t + R U_t^2) + X_N' S X_N, objective J + slack_penalty s,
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

from cosim.theory.stability import dare_lyapunov, lqr_gain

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

    ``u_sequence``: the N commands (entries k < d are the fixed ones);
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


def control_terms(stage: Any, u: Any, xhat: Any, eps: Any, nv: Any, onehot: Any) -> tuple:
    """CasADi expressions (J, (1-eps_c) F1 - F2 at step d) of the control stage.

    ``stage`` supplies at, bt, p, r, s, p_l, horizon and x_floor; ``u`` the N
    commands, ``xhat`` the estimate, ``eps`` the loop loss (a number or an
    expression), ``nv`` sigma^2/n and ``onehot`` the indicator of the first
    free step d. Shared by the two-stage and the joint P1.
    """
    n = stage.horizon
    at, bt = ca.DM(stage.at), ca.DM(stage.bt)
    p, s, pl = ca.DM(stage.p), ca.DM(stage.s), ca.DM(stage.p_l)
    x = xhat
    cost = 0
    xd = ca.SX.zeros(3)
    ud = 0
    for t in range(n):
        cost += ca.bilin(p, x, x) + stage.r * u[t] ** 2
        xd += onehot[t] * x
        ud += onehot[t] * u[t]
        x = ca.mtimes(at, x) + (1 - eps) * bt * u[t]
    cost += ca.bilin(s, x, x)

    # Theorem 3 at (X_d, U_d), as stability_terms(x=X_d, xhat=X_d, u=U_d).
    ax = ca.mtimes(at, xd)
    nrm2 = ca.dot(xd, xd)
    floor2 = ca.fmax(nrm2, stage.x_floor**2)
    kx = ud * nrm2 / floor2
    nxt = ax + bt * kx
    bpb = float(stage.bt[:, 0] @ stage.p_l @ stage.bt[:, 0])
    vax = ca.bilin(pl, ax, ax)
    f1 = ca.bilin(pl, nxt, nxt) + nv * bpb * ud**2 / floor2 - vax
    f2 = ca.bilin(pl, xd, xd) - vax
    return cost, (1 - eps) * f1 - f2


class ControlStage:
    """The per-cycle control NLP of P1, built once, solved many times.

    Parameters: ``at`` (3x3), ``bt`` (3x1) the discrete plant; ``p`` (3x3
    or its diagonal), ``r`` (scalar or 1x1) the stage weights; ``s`` the
    terminal weight (3x3, or ``"dare"``); ``p_l`` the Lyapunov matrix of
    Theorem 3 (``None`` or ``"dare"``: the DARE solution for (At, Bt, P, R));
    ``horizon`` N; ``stability_constraint``; ``slack_penalty`` (units of J);
    ``x_floor`` (state units, > 0) the floor of |X| in the minimum-norm gain;
    ``warm_start`` (False: every solve starts cold from the LQR guess);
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
    ) -> None:
        at = np.asarray(at, dtype=float).reshape(3, 3)
        bt = np.asarray(bt, dtype=float).reshape(3, 1)
        p = _as_matrix(p, 3, "P")
        r = float(np.asarray(r, dtype=float).reshape(-1)[0])
        if not r > 0:
            raise ValueError("R must be > 0")
        horizon = int(horizon)
        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        if not x_floor > 0:
            raise ValueError("x_floor must be > 0")
        if not slack_penalty >= 0:
            raise ValueError("slack_penalty must be >= 0")
        dare = dare_lyapunov(at, bt, p, r)
        s = dare if isinstance(s, str) and s == "dare" else _as_matrix(s, 3, "S")
        if p_l is None or (isinstance(p_l, str) and p_l == "dare"):
            p_l = dare
        else:
            p_l = _as_matrix(p_l, 3, "P_L")

        self.at, self.bt, self.p, self.r, self.s, self.p_l = at, bt, p, r, s, p_l
        self.horizon = n = horizon
        self.stability_constraint = bool(stability_constraint)
        self.slack_penalty = float(slack_penalty)
        self.x_floor = float(x_floor)
        self.warm_start = bool(warm_start)
        #: infinite-horizon LQR gain (U = -K X) of the guess and the fallback
        self.k_lqr = lqr_gain(at, bt, dare, r).reshape(3)

        self._build(ipopt_options or {})

        # Prediction matrices: X_k = At^k x0 + (1 - eps_c) sum_{j<k} At^(k-1-j) Bt U_j.
        phi = np.empty((n + 1, 3, 3))
        gam = np.zeros((n + 1, 3, n))
        phi[0] = np.eye(3)
        for k in range(1, n + 1):
            phi[k] = at @ phi[k - 1]
            gam[k] = at @ gam[k - 1]
            gam[k, :, k - 1] = bt[:, 0]
        self._phi, self._gam = phi, gam
        self._phi2 = phi.reshape(3 * (n + 1), 3)
        self._gam2 = gam.reshape(3 * (n + 1), n)
        self._b = bt[:, 0].copy()

        # Preallocated call data.
        nw = self._nw
        self._p = np.zeros(5 + n)
        self._lbx = np.full(nw, -np.inf)
        self._ubx = np.full(nw, np.inf)
        if self.stability_constraint:
            self._lbx[n] = 0.0
        self._x0 = np.zeros(nw)
        self._lam_x0 = np.zeros(nw)
        self._lam_g0 = np.zeros(self._ng)
        self._lbg = np.full(self._ng, -np.inf)
        self._ubg = np.zeros(self._ng)
        self.reset()

    # ------------------------------------------------------------------ build
    def _build(self, extra: dict[str, Any]) -> None:
        n = self.horizon
        u = ca.SX.sym("U", n)
        xhat = ca.SX.sym("xhat", 3)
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
        """Predicted states X_0..X_N (N+1, 3) of the expected dynamics."""
        x = self._phi2 @ x0 + (1.0 - eps_c) * (self._gam2 @ u)
        return x.reshape(self.horizon + 1, 3)

    def _guess(self, xhat: np.ndarray, eps_c: float, d: int, u_fixed: np.ndarray,
               shift: int) -> np.ndarray:
        """Previous sequence shifted by ``shift``, fixed entries, tail -K X predicted."""
        n = self.horizon
        u = np.zeros(n)
        keep = 0
        prev = self._prev_u
        if prev is not None and 0 <= shift < n:
            keep = n - shift
            u[:keep] = prev[shift:]
        u[:d] = u_fixed[:d]
        x0 = xhat
        if not np.all(np.isfinite(x0)):
            px = self._prev_x
            if px is not None and 0 <= shift <= n and np.all(np.isfinite(px[shift])):
                x0 = px[shift]
            else:
                x0 = np.zeros(3)
        k0 = max(keep, d)
        if k0 < n:
            be = (1.0 - eps_c) * self._b
            x = self._phi[k0] @ x0 + (1.0 - eps_c) * (self._gam[k0] @ u)
            k = self.k_lqr
            for t in range(k0, n):
                ut = -float(k @ x)
                u[t] = ut
                x = self.at @ x + be * ut
        return u

    # ------------------------------------------------------------------ solve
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

        ``xhat``: the fused estimate (3,); ``eps_c``: loop loss of the network
        stage; ``noise_var``: sigma^2/n; ``d``: the number of committed
        commands (entries k < d equal ``u_fixed[k]``; ``u_fixed`` may be
        None for zeros, or any sequence of length >= d); ``shift``: plant
        steps since the previous solve (aligns its warm start and fallback).
        """
        t0 = time.perf_counter()
        n = self.horizon
        xh = np.asarray(xhat, dtype=float).reshape(3)
        d = max(0, int(d))
        uf = np.zeros(n)
        if u_fixed is not None and d > 0:
            src = np.asarray(u_fixed, dtype=float).reshape(-1)
            m = min(d, n)
            if src.size < m:
                raise ValueError(f"u_fixed needs at least d = {d} entries, got {src.size}")
            uf[:m] = src[:m]
        eps_c = float(eps_c)
        noise_var = float(noise_var)

        guess = self._guess(xh, eps_c, min(d, n), uf, int(shift))
        par = self._p
        par[:3] = xh
        par[3] = eps_c
        par[4] = noise_var
        par[5:] = 0.0
        if d < n:
            par[5 + d] = 1.0
        stab = self.stability_constraint

        finite = bool(np.all(np.isfinite(xh)) and math.isfinite(eps_c)
                      and math.isfinite(noise_var) and np.all(np.isfinite(uf[:d])))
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
            lbx[:n] = -np.inf
            ubx[:n] = np.inf
            lbx[:d] = uf[:d]
            ubx[:d] = uf[:d]
            x0[:n] = guess
            warm = self._warm is not None and self._prev_duals and self._prev_u is not None
            args: dict[str, Any] = {"x0": x0, "p": par, "lbx": lbx, "ubx": ubx}
            if stab:
                x0[n] = max(self._prev_s, 0.0) if warm else 0.0
                args["lbg"] = self._lbg
                args["ubg"] = self._ubg
            if warm:
                lam_x0 = self._lam_x0
                lam_x0[:] = 0.0
                if stab:
                    lam_x0[n] = self._prev_lam_s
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
                w = sol["x"].full().ravel()
            except RuntimeError as exc:  # pragma: no cover - CasADi-level failure
                ret, w = f"exception: {exc}", np.full(self._nw, np.nan)
            status = _STATUS.get(ret, "solver_fallback")
            if status != "solver_fallback" and not np.all(np.isfinite(w)):
                status = "solver_fallback"
            if status == "solver_fallback":
                u_sol = guess
                lam_s = lam_g = s_val = 0.0
            else:
                u_sol = w[:n]
                u_sol[:d] = uf[:d]  # exact, whatever IPOPT's fixed-variable handling
                if stab:
                    s_val = float(w[n])
                    lam_s = float(sol["lam_x"].full()[n, 0])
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
            u_sequence=u_sol.copy(),
            J=j_val,
            slack=slack,
            status=status,
            iterations=iterations,
            wall_solve_ms=(time.perf_counter() - t0) * 1e3,
            x_pred=x_pred,
            return_status=ret,
        )
