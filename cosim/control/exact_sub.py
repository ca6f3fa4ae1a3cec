"""The subproblem of the exact control stage: elimination and the scalar step.

For a set of free entries of U (the others committed or at a limit), the
cached matrices that give the free commands after step d as affine functions
of the free part u of U_d, the reduced LQ problem in u in coordinates y = T^-1 u
with T' Hr T = I and T' G0 T = diag(D), and the one-dimensional / multiplier
step of docs/model.md section 2.10 ("Exact control stage"). Units: those of
the control stage (J, input units).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Sub", "build_sub", "multiplier_step"]


@dataclass(slots=True)
class Sub:
    """One subproblem's precomputed matrices (free set F, the rest C fixed).

    The linear term of the free entries is K p with p = [x_hat; U[C]];
    ``ui`` / ``wi``: flat indices of the free entries in U_d / after it;
    ``uc``: the positions (0..m-1) in U_d of the free ones, ``ufix`` the others;
    y = -(A p) solves case 1, u = T y, w = Ew u + Fw p.
    """

    ci: np.ndarray
    ui: np.ndarray
    wi: np.ndarray
    uc: np.ndarray
    ufix: np.ndarray
    a_map: np.ndarray | None  # (k, len p)
    t: np.ndarray | None  # (k, k)
    dg: np.ndarray | None  # (k,) generalized eigenvalues of (G0_uu, Hr)
    ew: np.ndarray | None  # (nw, k)
    fw: np.ndarray  # (nw, len p)
    fi: np.ndarray  # ui then wi (the free entries, ascending)
    zy: np.ndarray | None  # (len fi, k): free entries = zy y + zp p
    zp: np.ndarray  # (len fi, len p)
    tt: np.ndarray | None  # T'


def build_sub(h: np.ndarray, lx: np.ndarray, g0: np.ndarray, free: np.ndarray, d: int,
              inputs: int) -> Sub:
    """The structure of the free entries ``free`` (bool, N m) for J = U'HU + 2 (lx x)'U,
    G0 = Bt' P_L Bt (m x m), first free step ``d``, ``inputs`` = m."""
    mu = inputs
    ci = np.flatnonzero(~free)
    blk = np.zeros(free.size, dtype=bool)
    blk[d * mu:(d + 1) * mu] = True
    ui = np.flatnonzero(free & blk)
    wi = np.flatnonzero(free & ~blk)
    uc = ui - d * mu
    ufix = np.setdiff1d(np.arange(mu), uc)
    k_u = np.hstack([lx[ui], h[np.ix_(ui, ci)]])
    k_w = np.hstack([lx[wi], h[np.ix_(wi, ci)]])
    ew = None
    if wi.size:
        hww = h[np.ix_(wi, wi)]
        fw = -np.linalg.solve(hww, k_w)
        if ui.size:
            ew = -np.linalg.solve(hww, h[np.ix_(wi, ui)])
    else:
        fw = np.zeros((0, lx.shape[1] + ci.size))
    a_map = t = dg = None
    if ui.size:
        hr = h[np.ix_(ui, ui)]
        kr = k_u
        if ew is not None:
            huw = h[np.ix_(ui, wi)]
            hr = hr + huw @ ew
            kr = kr + huw @ fw
        hr = 0.5 * (hr + hr.T)
        linv = np.linalg.inv(np.linalg.cholesky(hr))
        gm = linv @ g0[np.ix_(uc, uc)] @ linv.T
        dg, v = np.linalg.eigh(0.5 * (gm + gm.T))
        dg = np.maximum(dg, 0.0)
        t = linv.T @ v
        a_map = t.T @ kr
    npar = lx.shape[1] + ci.size
    zy = None if t is None else np.vstack([t, ew @ t] if ew is not None else [t])
    zp = np.vstack([np.zeros((ui.size, npar)), fw])
    return Sub(ci=ci, ui=ui, wi=wi, uc=uc, ufix=ufix, a_map=a_map, t=t, dg=dg, ew=ew,
               fw=fw, fi=np.concatenate([ui, wi]), zy=zy, zp=zp,
               tt=None if t is None else t.T.copy())


def multiplier_step(a: np.ndarray, b: np.ndarray, cd: np.ndarray, g0: float,
                    rho: float, stab: bool) -> tuple[np.ndarray, float, int]:
    """(y, mu, case) minimising y'y + 2a'y + rho max(0, g), g = sum cd y^2 + 2b'y + g0."""
    y = -a
    if not stab:
        return y, 0.0, 1
    if float(cd @ (y * y) + 2.0 * (b @ y)) + g0 <= 0.0:
        return y, 0.0, 1
    y = -(a + rho * b) / (1.0 + rho * cd)
    if float(cd @ (y * y) + 2.0 * (b @ y)) + g0 >= 0.0:
        return y, rho, 2
    if a.size == 1:  # a root of the quadratic, the one nearest the LQ minimiser
        a0, b0, c0 = float(a[0]), float(b[0]), float(cd[0])
        if c0 == 0.0:
            yr = -g0 / (2.0 * b0)
        else:
            disc = max(b0 * b0 - c0 * g0, 0.0)
            qq = -(b0 + math.copysign(math.sqrt(disc), b0))
            r1 = qq / c0
            r2 = g0 / qq if qq != 0.0 else r1
            yr = r1 if abs(r1 + a0) <= abs(r2 + a0) else r2
        den = b0 + c0 * yr
        mu = -(a0 + yr) / den if den != 0.0 else rho
        return np.array([yr]), min(max(mu, 0.0), rho), 3
    # m > 1: g(y(mu)) decreases in mu; safeguarded Newton on [0, rho]
    av, bv, cv = a.tolist(), b.tolist(), cd.tolist()
    lo, hi, mu = 0.0, rho, 0.5 * rho
    yv = [0.0] * len(av)
    for _ in range(100):
        gv = g0
        dgv = 0.0
        for i in range(len(av)):
            den = 1.0 + mu * cv[i]
            yi = -(av[i] + mu * bv[i]) / den
            yv[i] = yi
            e = cv[i] * yi + bv[i]
            gv += cv[i] * yi * yi + 2.0 * bv[i] * yi
            dgv -= 2.0 * e * e / den
        if gv > 0.0:
            lo = mu
        else:
            hi = mu
        if abs(gv) <= 1e-15 * (abs(g0) + 1e-300) or hi - lo <= 1e-16 * rho:
            break
        nxt = mu - gv / dgv if dgv < 0.0 else 0.5 * (lo + hi)
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        mu = nxt
    return np.array(yv), mu, 3
