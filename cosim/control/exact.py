"""The control stage of P1 solved exactly, without IPOPT (docs/model.md section 2.10).

Same problem, interface and result as :class:`cosim.control.p1.ControlStage`
(``control.solver = "exact"``). With U = [U_0..U_{N-1}] (N m values) the cost
is the quadratic J(U) = U' H U + 2 (L x_hat)' U + const, H and L depending on
eps_c and the weights only. The first free step d follows the committed
commands, so X_d = At^d x_hat + (1 - eps_c) sum_{j<d} At^(d-1-j) Bt U_j is a
constant of the problem, and so is the minimum-norm gain's factor
alpha = |X_d|^2 / max(|X_d|^2, x_floor^2). Theorem 3's gap at step d is then
the convex quadratic in U_d alone

    g(U_d) = (1 - eps_c) [c0 U_d' G0 U_d + 2 alpha (Bt' P_L At X_d)' U_d] - F2(X_d),
    c0 = alpha^2 + (sigma^2/n) / max(|X_d|^2, x_floor^2),  G0 = Bt' P_L Bt,

and the problem is min J(U) + rho max(0, g(U_d)) over the free commands within
the box (rho = ``slack_penalty``), a strictly convex problem with one minimiser.

For a set of free entries (the others committed or at a limit) the optimal
other free commands are affine in the free part u of U_d; eliminating them
leaves J_red(u) = u' Hr u + 2 qr' u. In the coordinates y = T^-1 u with
T' Hr T = I and T' G0 T = diag(D) (precomputed; everything that does not depend
on x_hat is cached per (d, eps_c, free set)):

1. y = -a, the unconstrained LQ minimiser: the answer if g <= 0 there;
2. else the minimiser of J_red + rho g: the answer if g >= 0 there (the slack
   is g);
3. else the optimum lies on g = 0 with a multiplier mu in (0, rho): a root of
   the quadratic for one free entry, otherwise the root of the monotone
   decreasing g(y(mu)), y_i(mu) = -(a_i + mu b_i) / (1 + mu c D_i), by
   safeguarded Newton.

With command limits the free set is found by a primal active-set method
(convex objective, exact subproblems), started from the guess of
:class:`~cosim.control.p1.ControlStage` (the previous sequence shifted, the tail
the clipped LQR command) with the previous cycle's active set, shifted, as
the first working set. ``iterations`` counts subproblem solves.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from cosim.control.exact_sub import Sub, build_sub, multiplier_step
from cosim.control.p1 import ControlResult, ControlStage

__all__ = ["ExactControlStage"]

#: cached subproblem structures per stage (least recently used dropped beyond)
_CACHE_SIZE = 512
#: relative tolerance of the bound feasibility / multiplier sign tests
_TOL = 1e-11
#: primal-dual active-set steps before the (finite) primal active-set method takes over
_PDAS_STEPS = 8


class ExactControlStage(ControlStage):
    """:class:`~cosim.control.p1.ControlStage`'s problem, solved exactly in numpy.

    The same parameters (``ipopt_options`` is accepted and ignored) and the same
    :meth:`solve`; ``status`` is "optimal" (or "solver_fallback" on non-finite
    input, as the IPOPT stage), ``return_status`` "exact", "all_fixed" or
    "non_finite_input" (``"exact_max_iter"``, status "acceptable", if the
    active-set method ever stops on its iteration cap).
    """

    # -- build: no NLP; the quadratic data per eps_c are built on demand ------------------
    def _build(self, extra: dict[str, Any]) -> None:
        nu = self.horizon * self.inputs
        self._nw = nu + (1 if self.stability_constraint else 0)
        self._ng = 1 if self.stability_constraint else 0
        self._quad: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._subs: OrderedDict[tuple, Sub] = OrderedDict()
        bt = np.asarray(self.bt, dtype=float)
        self._g0 = bt.T @ self.p_l @ bt  # (m, m) Bt' P_L Bt
        self._bpa = bt.T @ self.p_l @ self.at  # (m, n) Bt' P_L At
        lo, hi = np.tile(self.u_min, self.horizon), np.tile(self.u_max, self.horizon)
        self._scale = 1.0 + np.maximum(np.abs(np.where(np.isfinite(lo), lo, 0.0)),
                                       np.abs(np.where(np.isfinite(hi), hi, 0.0)))
        self._q2 = self.p_l - self.at.T @ self.p_l @ self.at  # F2(X) = X' q2 X
        nx = self.at.shape[0]
        wbig = np.zeros((nx * (self.horizon + 1),) * 2)
        for t in range(self.horizon + 1):
            wbig[t * nx:(t + 1) * nx, t * nx:(t + 1) * nx] = self.p if t < self.horizon else self.s
        self._wbig = wbig
        rbig = np.zeros((nu, nu))
        for t in range(self.horizon):
            rbig[t * self.inputs:(t + 1) * self.inputs, t * self.inputs:(t + 1) * self.inputs] = \
                self.r
        self._rbig = rbig

    def reset(self) -> None:
        """Forget the previous solution and active set."""
        super().reset()
        self._prev_act: np.ndarray | None = None  # (N m,) -1 lower, +1 upper, 0 free

    def _quadratic(self, eps_c: float) -> tuple[np.ndarray, np.ndarray]:
        """(H, L): J = U' H U + 2 (L x_hat)' U + const at this eps_c (cached)."""
        q = self._quad.get(eps_c)
        if q is None:
            n, nx = self.horizon, self.at.shape[0]
            w = np.zeros((n + 1, nx, nx))
            w[:n] = self.p
            w[n] = self.s
            be = 1.0 - eps_c
            gw = np.einsum("tiu,tij->tuj", self._gam, w)  # Gam_t' W_t
            h = be * be * np.einsum("tuj,tjv->uv", gw, self._gam)
            lx = be * np.einsum("tuj,tjk->uk", gw, self._phi)
            if self.inputs == 1:
                h[np.diag_indices_from(h)] += self.r
            else:
                for t in range(n):
                    sl = slice(t * self.inputs, (t + 1) * self.inputs)
                    h[sl, sl] += self.r
            q = (0.5 * (h + h.T), lx)
            if len(self._quad) > 64:
                self._quad.clear()
            self._quad[eps_c] = q
        return q

    def _sub(self, eps_c: float, d: int, free: np.ndarray) -> Sub:
        """The subproblem structure of the free entries ``free`` (bool, N m) (cached)."""
        key = (eps_c, d, free.tobytes())
        sub = self._subs.get(key)
        if sub is not None:
            self._subs.move_to_end(key)
            return sub
        sub = build_sub(*self._quadratic(eps_c), self._g0, free, d, self.inputs)
        self._subs[key] = sub
        if len(self._subs) > _CACHE_SIZE:
            self._subs.popitem(last=False)
        return sub

    # -- one subproblem -----------------------------------------------------------------------
    def _subsolve(self, eps_c: float, d: int, free: np.ndarray, u: np.ndarray,
                  xh: np.ndarray, gq: tuple[float, np.ndarray, float]) -> tuple[np.ndarray, float,
                                                                                int]:
        """The minimiser over the entries ``free`` with the others as in ``u``:
        (U, mu, case); ``gq`` = (c, gl, g0) of g(U_d) = c U_d'G0 U_d + 2 gl'U_d + g0."""
        sub = self._sub(eps_c, d, free)
        p = np.concatenate([xh, u[sub.ci]])
        out = u.copy()
        c, gl, g0 = gq
        mu = 0.0
        case = 1
        if sub.ui.size:
            mi = self.inputs
            ud = u[d * mi:(d + 1) * mi]
            glr = gl[sub.uc]
            g0r = g0
            if sub.ufix.size:
                uf = ud[sub.ufix]
                g0m = self._g0[np.ix_(sub.ufix, sub.ufix)]
                glr = glr + c * (self._g0[np.ix_(sub.uc, sub.ufix)] @ uf)
                g0r = g0 + c * float(uf @ g0m @ uf) + 2.0 * float(gl[sub.ufix] @ uf)
            a = sub.a_map @ p
            b = sub.tt @ glr
            y, mu, case = multiplier_step(a, b, c * sub.dg, g0r, self.slack_penalty,
                                           self.stability_constraint)
            out[sub.fi] = sub.zy @ y + sub.zp @ p
        else:
            if sub.wi.size:
                out[sub.wi] = sub.fw @ p
            if self.stability_constraint:
                mi = self.inputs
                ud = u[d * mi:(d + 1) * mi]
                gv = c * float(ud @ self._g0 @ ud) + 2.0 * float(gl @ ud) + g0
                mu, case = (self.slack_penalty, 2) if gv > 0.0 else (0.0, 1)
        return out, mu, case

    # -- the gap's coefficients at step d ---------------------------------------------------
    def _gap_coeffs(self, xh: np.ndarray, u: np.ndarray, eps_c: float, d: int,
                    noise_var: float) -> tuple[float, np.ndarray, float]:
        """(c, gl, g0) with g(U_d) = c U_d' G0 U_d + 2 gl' U_d + g0 (Theorem 3 at X_d)."""
        be = 1.0 - eps_c
        xd = self._phi[d] @ xh
        if d:
            xd = xd + be * (self._gam[d] @ u)
        nrm2 = float(xd @ xd)
        floor2 = max(nrm2, self.x_floor * self.x_floor)
        alpha = nrm2 / floor2
        c = be * (alpha * alpha + noise_var / floor2)
        gl = (be * alpha) * (self._bpa @ xd)
        return c, gl, -float(xd @ (self._q2 @ xd))

    def _cost(self, xh: np.ndarray, u: np.ndarray, eps_c: float) -> tuple[float, np.ndarray]:
        """(J, X_0..X_N) of the sequence ``u`` (flat)."""
        xf = self._phi2 @ xh + (1.0 - eps_c) * (self._gam2 @ u)
        j = float(xf @ (self._wbig @ xf)) + float(u @ (self._rbig @ u))
        return j, xf.reshape(self.horizon + 1, -1)

    # -- the active-set method ------------------------------------------------------------------
    def _active_set(self, xh: np.ndarray, eps_c: float, d: int, uf: np.ndarray,
                    guess: np.ndarray, shift: int,
                    gq: tuple[float, np.ndarray, float]) -> tuple[np.ndarray, float, int, int,
                                                                  bool]:
        """(U, mu, case, subproblems, converged) of the box-constrained problem."""
        nu, mi = self.horizon * self.inputs, self.inputs
        lo, hi = self._lo, self._hi
        act = np.zeros(nu, dtype=np.int8)
        prev = self._prev_act
        if prev is not None and 0 <= shift < self.horizon:
            act[:nu - shift * mi] = prev[shift * mi:]
        z = guess.copy()
        z[:d * mi] = uf[:d * mi]
        # the tail beyond the previous sequence: the clipped guess's entries at a limit
        tail = max(d, self.horizon - shift if prev is not None else 0) * mi
        act[tail:][z[tail:] <= lo[tail:]] = -1
        act[tail:][z[tail:] >= hi[tail:]] = 1
        act[:d * mi] = 0
        act[(act == -1) & ~np.isfinite(lo)] = 0
        act[(act == 1) & ~np.isfinite(hi)] = 0
        z = np.where(act < 0, lo, np.where(act > 0, hi, z))
        z[:d * mi] = uf[:d * mi]
        fixed = np.zeros(nu, dtype=bool)
        fixed[:d * mi] = True
        h, lx = self._quadratic(eps_c)
        scale = self._scale
        tol_x = _TOL * scale

        def gradient(zz: np.ndarray, mu: float) -> np.ndarray:
            """The Lagrangian's gradient without the limits' multipliers."""
            g = 2.0 * (h @ zz + lx @ xh)
            if mu != 0.0:
                c, gl, _ = gq
                ud = zz[d * mi:(d + 1) * mi]
                g[d * mi:(d + 1) * mi] += mu * 2.0 * (c * (self._g0 @ ud) + gl)
            return g

        # Phase 1, primal-dual active set (fast from a good warm start, not always
        # convergent): hold the limits the subproblem crosses and release the held ones
        # of the wrong multiplier sign, all at once; stop at a fixed point (a KKT point).
        it = 0
        for _ in range(_PDAS_STEPS):
            it += 1
            free = ~fixed & (act == 0)
            zs, mu, case = self._subsolve(eps_c, d, free, z, xh, gq)
            g = gradient(zs, mu)
            gtol = _TOL * (1.0 + float(np.max(np.abs(g))))
            new = act.copy()
            new[(act < 0) & (g < -gtol)] = 0
            new[(act > 0) & (g > gtol)] = 0
            new[free & (zs < lo - tol_x)] = -1
            new[free & (zs > hi + tol_x)] = 1
            if np.array_equal(new, act):
                zs[free] = np.clip(zs[free], lo[free], hi[free])
                return zs, mu, case, it, True
            act = new
            z = np.where(act < 0, lo, np.where(act > 0, hi, z))
        # Phase 2, primal active set from a feasible point (finite, monotone)
        z = np.clip(np.where(act < 0, lo, np.where(act > 0, hi, guess)), lo, hi)
        z[:d * mi] = uf[:d * mi]
        mu = 0.0
        case = 1
        for _ in range(4 * nu + 20):
            it += 1
            free = ~fixed & (act == 0)
            zs, mu, case = self._subsolve(eps_c, d, free, z, xh, gq)
            dz = zs - z
            viol_lo = free & (zs < lo - _TOL * scale)
            viol_hi = free & (zs > hi + _TOL * scale)
            if viol_lo.any() or viol_hi.any():
                # step to the first limit met on the way to zs, and hold it
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_lo = np.where(viol_lo, (lo - z) / dz, np.inf)
                    t_hi = np.where(viol_hi, (hi - z) / dz, np.inf)
                j_lo, j_hi = int(np.argmin(t_lo)), int(np.argmin(t_hi))
                if t_lo[j_lo] <= t_hi[j_hi]:
                    t, j, side = t_lo[j_lo], j_lo, -1
                else:
                    t, j, side = t_hi[j_hi], j_hi, 1
                t = min(max(float(t), 0.0), 1.0)
                z = z + t * dz
                act[j] = side
                z[j] = lo[j] if side < 0 else hi[j]
                z[free] = np.clip(z[free], lo[free], hi[free])
                continue
            z = zs
            z[free] = np.clip(z[free], lo[free], hi[free])
            if not act.any():
                return z, mu, case, it, True
            # multipliers of the held limits: the Lagrangian's gradient
            grad = gradient(z, mu)
            gtol = _TOL * (1.0 + float(np.max(np.abs(grad))))
            wrong = np.where(act < 0, -grad, np.where(act > 0, grad, 0.0))
            j = int(np.argmax(wrong))
            if wrong[j] <= gtol:
                return z, mu, case, it, True
            act[j] = 0
        return z, mu, case, it, False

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
        """Solve the control stage for this cycle, exactly (arguments as
        :meth:`cosim.control.p1.ControlStage.solve`)."""
        t0 = time.perf_counter()
        n, mi = self.horizon, self.inputs
        nu = n * mi
        xh, eps_c, noise_var, d, uf = self._arguments(xhat, eps_c, noise_var, d, u_fixed)
        stab = self.stability_constraint
        # a sum is finite only when every term is (inf - inf is nan)
        finite = (math.isfinite(float(xh.sum())) and math.isfinite(eps_c)
                  and math.isfinite(noise_var) and math.isfinite(float(uf.sum())))
        iterations = 0
        act = None
        case = 1
        gq = None
        if d >= n:
            u_sol, status, ret = uf.copy(), "optimal", "all_fixed"
            stab = False
        elif not finite:
            u_sol = self._guess(xh, eps_c, min(d, n), uf, int(shift))
            status, ret = "solver_fallback", "non_finite_input"
        else:
            gq = self._gap_coeffs(xh, uf, eps_c, d, noise_var)
            if self.bounded:
                guess = self._guess(xh, eps_c, d, uf, int(shift))
                u_sol, _, case, iterations, ok = self._active_set(
                    xh, eps_c, d, uf, guess, int(shift), gq)
                act = np.zeros(nu, dtype=np.int8)
                act[d * mi:][u_sol[d * mi:] <= self._lo[d * mi:]] = -1
                act[d * mi:][u_sol[d * mi:] >= self._hi[d * mi:]] = 1
            else:
                free = np.zeros(nu, dtype=bool)
                free[d * mi:] = True
                u_sol, _, case = self._subsolve(eps_c, d, free, uf, xh, gq)
                iterations, ok = 1, True
            status, ret = ("optimal", "exact") if ok else ("acceptable", "exact_max_iter")
            if not np.all(np.isfinite(u_sol)):
                u_sol = self._guess(xh, eps_c, d, uf, int(shift))
                status, ret, act = "solver_fallback", "non_finite_solution", None

        j_val, x_pred = self._cost(xh, u_sol, eps_c)
        slack = 0.0
        if stab and d < n:
            # X_d depends on the committed commands only: the same coefficients
            c, gl, g0 = gq or self._gap_coeffs(xh, u_sol, eps_c, d, noise_var)
            ud = u_sol[d * mi:(d + 1) * mi]
            gap = c * float(ud @ self._g0 @ ud) + 2.0 * float(gl @ ud) + g0
            # on the boundary (case 3) by construction; else max(0, g) as the IPOPT stage
            slack = 0.0 if case == 3 and status != "solver_fallback" else max(0.0, gap)
        self._prev_u = u_sol
        self._prev_x = x_pred
        self._prev_duals = status != "solver_fallback"
        self._prev_act = act
        #: which case of the scalar/multiplier step decided the last solve (1, 2 or 3)
        self.last_case = case
        return ControlResult(
            u_sequence=u_sol.copy() if mi == 1 else u_sol.reshape(n, mi).copy(),
            J=j_val,
            slack=slack,
            status=status,
            iterations=iterations,
            wall_solve_ms=(time.perf_counter() - t0) * 1e3,
            x_pred=x_pred,
            return_status=ret,
        )
