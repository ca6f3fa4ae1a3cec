"""The CasADi expressions of the control stage: the cost J and Theorem 3's gap at step d.

Shared by the two-stage and the joint P1 (docs/model.md section 2.10). One
input keeps the scalar form U_t^2 R of the paper; m inputs use U_t' R U_t and
the noise term (sigma^2/n) U_d' Bt' P_L Bt U_d / max(|X_d|^2, x_floor^2).
"""

from __future__ import annotations

from typing import Any

import casadi as ca


def control_terms(stage: Any, u: Any, xhat: Any, eps: Any, nv: Any, onehot: Any) -> tuple:
    """CasADi expressions (J, (1-eps_c) F1 - F2 at step d) of the control stage.

    ``stage`` supplies at, bt, p, r, s, p_l, horizon and x_floor; ``u`` the N
    commands, ``xhat`` the estimate, ``eps`` the loop loss (a number or an
    expression), ``nv`` sigma^2/n and ``onehot`` the indicator of the first
    free step d. Shared by the two-stage and the joint P1.
    """
    n = stage.horizon
    m = stage.inputs
    at, bt = ca.DM(stage.at), ca.DM(stage.bt)
    p, s, pl = ca.DM(stage.p), ca.DM(stage.s), ca.DM(stage.p_l)
    x = xhat
    cost = 0
    xd = ca.SX.zeros(stage.at.shape[0])
    if m > 1:
        return _control_terms_m(stage, u, xhat, eps, nv, onehot)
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


def _control_terms_m(stage: Any, u: Any, xhat: Any, eps: Any, nv: Any, onehot: Any) -> tuple:
    """:func:`control_terms` for m > 1 inputs: ``u`` = [U_0 (m), ..., U_{N-1} (m)]."""
    n, m = stage.horizon, stage.inputs
    at, bt, r = ca.DM(stage.at), ca.DM(stage.bt), ca.DM(stage.r)
    p, s, pl = ca.DM(stage.p), ca.DM(stage.s), ca.DM(stage.p_l)
    x = xhat
    cost = 0
    xd = ca.SX.zeros(stage.at.shape[0])
    ud = ca.SX.zeros(m)
    for t in range(n):
        ut = u[t * m:(t + 1) * m]
        cost += ca.bilin(p, x, x) + ca.bilin(r, ut, ut)
        xd += onehot[t] * x
        ud += onehot[t] * ut
        x = ca.mtimes(at, x) + (1 - eps) * ca.mtimes(bt, ut)
    cost += ca.bilin(s, x, x)
    ax = ca.mtimes(at, xd)
    nrm2 = ca.dot(xd, xd)
    floor2 = ca.fmax(nrm2, stage.x_floor**2)
    nxt = ax + ca.mtimes(bt, ud * nrm2 / floor2)
    bpb = ca.DM(stage.bt.T @ stage.p_l @ stage.bt)
    vax = ca.bilin(pl, ax, ax)
    f1 = ca.bilin(pl, nxt, nxt) + nv * ca.bilin(bpb, ud, ud) / floor2 - vax
    f2 = ca.bilin(pl, xd, xd) - vax
    return cost, (1 - eps) * f1 - f2
