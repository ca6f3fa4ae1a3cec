"""P1 as the paper writes it (``control.p1 = "joint"``): one NLP over U, W and l.

Decision variables: the N commands, W_u and W_d (scaled by W_0), l_i =
-ln eps_i in [0, ``l_max``] and the stability slack. Constraints: C_u >=
lambda_u, C_d >= lambda_d, D_u + D_d <= D_0 with D_i = l_i/(theta_i C_i),
W_u + W_d <= W_0, eps_c <= eps_max, and Theorem 3 at the first free step;
expected dynamics with (1 - eps_c). It exists for comparison with the
two-stage default and shows the paper's degeneracy: with eps_c ~ 1e-111
attainable the cost is flat in W (the allocation is whatever the start
leaves), and where F1 > 0 more loss relaxes the stability inequality.
Units: Hz, s, bit/s, 1/bit; J in the cost's units.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cosim.control.interrupts import holding_signals, raise_if_interrupted
from cosim.control.p1 import _BASE_OPTIONS, _STATUS, ControlResult, ControlStage, control_terms
from cosim.theory import Allocation, NetworkModel


@dataclass
class JointResult(ControlResult):
    """One solve of the joint P1: a :class:`ControlResult` and the allocation chosen with it."""

    W_u: float
    W_d: float
    eps_u: float
    eps_d: float
    eps_c: float
    D_u_max: float
    D_d_max: float
    C_u: float
    C_d: float


class JointStage:
    """The single NLP of P1, built once; ``control`` supplies plant and weights."""

    def __init__(self, control: ControlStage, net: NetworkModel, start: Allocation,
                 l_max: float = 50.0) -> None:
        self.control = control
        self.net = net
        n = self.n = control.horizon
        up, dn = net.uplink, net.downlink
        w0 = net.bandwidth_total
        self.lambda_u = net.lambda_u
        self.lambda_d = net.lambda_d(start.W_u)
        # C_i(W) = a_i W - b_i (b_i > 0 only for the paper's literal rate)
        self.a = [up.capacity(up.theta, 1.0) - up.capacity(up.theta, 0.0),
                  dn.capacity(dn.theta, 1.0) - dn.capacity(dn.theta, 0.0)]
        self.b = [-up.capacity(up.theta, 0.0), -dn.capacity(dn.theta, 0.0)]
        u = ca.SX.sym("U", n)
        w = ca.SX.sym("w", 2)  # W_u / W_0, W_d / W_0
        lv = ca.SX.sym("l", 2)
        sl = ca.SX.sym("s")
        xhat = ca.SX.sym("xhat", 3)
        nv = ca.SX.sym("noise_var")
        onehot = ca.SX.sym("onehot", n)
        c_u = self.a[0] * w[0] * w0 - self.b[0]
        c_d = self.a[1] * w[1] * w0 - self.b[1]
        eps_c = 1 - (1 - ca.exp(-lv[0])) * (1 - ca.exp(-lv[1]))
        cost, gap = control_terms(control, u, xhat, eps_c, nv, onehot)
        stab = control.stability_constraint
        g = [c_u / self.lambda_u - 1, c_d / self.lambda_d - 1,
             (lv[0] / (up.theta * c_u) + lv[1] / (dn.theta * c_d)) / net.cycle_deadline - 1,
             w[0] + w[1] - 1, eps_c / net.eps_max - 1]
        if stab:
            g.append(gap - sl)
        x = ca.vertcat(u, w, lv, sl)
        f = cost + (control.slack_penalty * sl if stab else 0)
        nlp = {"x": x, "p": ca.vertcat(xhat, nv, onehot), "f": f, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("p1_joint", "ipopt", nlp, {
            "expand": True, "print_time": False, "record_time": True, "error_on_fail": False,
            "ipopt": dict(_BASE_OPTIONS)})
        self.eval = ca.Function("joint_eval", [x, nlp["p"]], [cost, gap, eps_c, c_u, c_d])
        self.ng = len(g)
        self.lbg = np.concatenate([np.zeros(2), np.full(3, -np.inf),
                                   np.full(self.ng - 5, -np.inf)])
        self.ubg = np.concatenate([np.full(2, np.inf), np.zeros(self.ng - 2)])
        self.lbx = np.concatenate([np.full(n, -np.inf), [0.0, 0.0], [0.0, 0.0], [0.0]])
        self.ubx = np.concatenate([np.full(n, np.inf), [1.0, 1.0], [l_max, l_max],
                                   [np.inf if stab else 0.0]])
        l_u, l_d = min(start.l_u, l_max), min(start.l_d, l_max)
        self.prev = np.concatenate([np.zeros(n), [start.W_u / w0, start.W_d / w0],
                                    [l_u, l_d], [0.0]])

    @holding_signals
    def solve(self, xhat: Any, noise_var: float, d: int, u_fixed: Any) -> JointResult:
        """Solve for this cycle from the estimate; entries k < d fixed to ``u_fixed``."""
        t0 = time.perf_counter()
        n = self.n
        w0 = self.net.bandwidth_total
        xh = np.asarray(xhat, dtype=float).reshape(3)
        onehot = np.zeros(n)
        if d < n:
            onehot[d] = 1.0
        par = np.concatenate([xh, [noise_var], onehot])
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        x0 = self.prev.copy()
        x0[:n] = np.concatenate([self.prev[1:n], [0.0]])
        uf = np.zeros(n)
        if d > 0 and u_fixed is not None:
            uf[:d] = np.asarray(u_fixed, dtype=float)[:d]
            lbx[:d] = ubx[:d] = x0[:d] = uf[:d]
        sol = self.solver(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        st = self.solver.stats()
        raise_if_interrupted(str(st.get("return_status")), sol)
        status = _STATUS.get(str(st.get("return_status")), "solver_fallback")
        x = sol["x"].full().ravel()
        if status == "solver_fallback" or not np.all(np.isfinite(x)):
            status = "solver_fallback"
            x = x0
        else:
            self.prev = x
        cost, gap, eps_c, c_u, c_d = (float(v) for v in self.eval(x, par))
        l_u, l_d = float(x[n + 2]), float(x[n + 3])
        u = x[:n].copy()
        return JointResult(
            u_sequence=u, J=cost, slack=max(0.0, gap),
            status=status, iterations=int(st.get("iter_count", 0)),
            wall_solve_ms=1e3 * (time.perf_counter() - t0),
            x_pred=self.control.predict(xh, u, eps_c),
            return_status=str(st.get("return_status")),
            W_u=float(x[n]) * w0, W_d=float(x[n + 1]) * w0,
            eps_u=math.exp(-l_u), eps_d=math.exp(-l_d), eps_c=eps_c,
            D_u_max=l_u / (self.net.uplink.theta * c_u),
            D_d_max=l_d / (self.net.downlink.theta * c_d), C_u=c_u, C_d=c_d)
