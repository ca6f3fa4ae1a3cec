"""Benchmark of the P1 control stage: built-once nlpsol vs. casadi.Opti rebuilt every cycle.

A receding-horizon loop on the nominal AGV (Table I: varsigma = 0.125 s,
T_d = T_s = 0.05 s, N = 10, P = diag(1, 1, 0.1), R = 0.01, S = P_L = DARE)
from X_ini = [100, 0, 0], fused estimates of n = 10 samples with sigma = 1.5
(fixed seed), eps_c = 1e-111, the stability constraint on, d = 0 (ideal
network), one solve per sensing period. ``ControlStage.solve`` is timed on
every cycle; on the first ``--opti-cycles`` cycles the same NLP is also built
and solved with ``casadi.Opti`` (outside the timed ``solve``), and the two
solutions are compared.

    python tools/bench_p1_opti.py [--duration 20] [--opti-cycles 50] [--seed 1]

(``tools/bench_p1.py`` is the benchmark of the exact stage against IPOPT and do-mpc;
``tools/bench_loop.py`` uses this file's ``opti_solve`` and ``lqr_rollout``.)
"""

from __future__ import annotations

import argparse
import platform
import time

import casadi as ca
import numpy as np

from cosim.control.p1 import ControlStage
from cosim.theory.stability import agv_discrete, dare_lyapunov

GOALS = {"median_ms": 3.0, "p99_ms": 20.0, "speedup": 5.0}


def opti_solve(at, bt, p, r, s, p_l, n, xhat, eps_c, noise_var, x_floor, penalty, guess):
    """The control-stage NLP (d = 0) built from scratch with casadi.Opti and solved."""
    opti = ca.Opti()
    u = opti.variable(n)
    sl = opti.variable()
    x = ca.DM(xhat)
    a, b = ca.DM(at), ca.DM(bt)
    cost = 0
    for t in range(n):
        cost += ca.bilin(ca.DM(p), x, x) + r * u[t] ** 2
        x = ca.mtimes(a, x) + (1 - eps_c) * b * u[t]
    cost += ca.bilin(ca.DM(s), x, x)
    x0 = ca.DM(xhat)
    ax = ca.mtimes(a, x0)
    nrm2 = float(np.dot(xhat, xhat))
    floor2 = max(nrm2, x_floor**2)
    nxt = ax + b * (u[0] * nrm2 / floor2)
    bpb = float(bt[:, 0] @ p_l @ bt[:, 0])
    pl = ca.DM(p_l)
    vax = ca.bilin(pl, ax, ax)
    f1 = ca.bilin(pl, nxt, nxt) + noise_var * bpb * u[0] ** 2 / floor2 - vax
    f2 = ca.bilin(pl, x0, x0) - vax
    opti.minimize(cost + penalty * sl)
    opti.subject_to((1 - eps_c) * f1 - f2 <= sl)
    opti.subject_to(sl >= 0)
    opti.set_initial(u, guess)
    opti.solver("ipopt", {"expand": True, "print_time": False, "error_on_fail": False},
                {"print_level": 0, "sb": "yes", "tol": 1e-8})
    sol = opti.solve()
    return np.asarray(sol.value(u), dtype=float).reshape(n), int(sol.stats()["iter_count"])


def lqr_rollout(at, bt, k, x0, eps_c, n):
    """The cold-start guess: U_t = -K X_t on the predicted states."""
    u, x = np.empty(n), np.asarray(x0, dtype=float)
    for t in range(n):
        u[t] = -float(k @ x)
        x = at @ x + (1 - eps_c) * bt[:, 0] * u[t]
    return u


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--opti-cycles", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    varsigma, dt, n, sigma, n_samples = 0.125, 0.05, 10, 1.5, 10
    p, r = np.diag([1.0, 1.0, 0.1]), 0.01
    at, bt = agv_discrete(varsigma, dt)
    s = dare_lyapunov(at, bt, p, r)
    eps_c, noise_var = 1e-111, sigma**2 / n_samples

    t_build = time.perf_counter()
    stage = ControlStage(at, bt, p, r, s, p_l=s, horizon=n, stability_constraint=True)
    build_ms = (time.perf_counter() - t_build) * 1e3

    rng = np.random.default_rng(args.seed)
    cycles = int(round(args.duration / dt))
    x = np.array([100.0, 0.0, 0.0])
    t_solve, its, t_opti, its_opti, du = [], [], [], [], []
    statuses: dict[str, int] = {}
    for j in range(cycles):
        xhat = x + rng.normal(0.0, sigma, (n_samples, 3)).mean(axis=0)
        if j < args.opti_cycles:
            guess = lqr_rollout(at, bt, stage.k_lqr, xhat, eps_c, n)
        t0 = time.perf_counter()
        res = stage.solve(xhat, eps_c=eps_c, noise_var=noise_var, d=0, shift=1)
        t_solve.append((time.perf_counter() - t0) * 1e3)
        its.append(res.iterations)
        statuses[res.status] = statuses.get(res.status, 0) + 1
        if j < args.opti_cycles:
            t0 = time.perf_counter()
            u_o, it_o = opti_solve(at, bt, p, r, s, s, n, xhat, eps_c, noise_var,
                                   stage.x_floor, stage.slack_penalty, guess)
            t_opti.append((time.perf_counter() - t0) * 1e3)
            its_opti.append(it_o)
            du.append(float(np.max(np.abs(u_o - res.u_sequence))
                            / max(1.0, np.max(np.abs(u_o)))))
        x = at @ x + bt[:, 0] * res.u_sequence[0]

    ts, to = np.array(t_solve), np.array(t_opti)
    med, p99 = float(np.median(ts)), float(np.percentile(ts, 99))
    med_o, p99_o = float(np.median(to)), float(np.percentile(to, 99))
    speedup = med_o / med
    print(f"P1 control stage, {cycles} cycles of T_s = {dt} s from X_ini = [100, 0, 0] "
          f"(sigma = {sigma}, n = {n_samples}, eps_c = {eps_c:g}, N = {n}, seed {args.seed}); "
          f"python {platform.python_version()}, casadi {ca.__version__}")
    print(f"build once: {build_ms:.1f} ms; statuses: {statuses}; final state: "
          f"{np.array2string(x, precision=4)}")
    print()
    print(f"{'method':<28}{'cycles':>8}{'median ms':>12}{'p99 ms':>10}{'max ms':>10}"
          f"{'mean iter':>11}")
    print(f"{'nlpsol built once (warm)':<28}{len(ts):>8}{med:>12.3f}{p99:>10.3f}"
          f"{ts.max():>10.3f}{np.mean(its):>11.2f}")
    print(f"{'Opti rebuilt every cycle':<28}{len(to):>8}{med_o:>12.3f}{p99_o:>10.3f}"
          f"{to.max():>10.3f}{np.mean(its_opti):>11.2f}")
    print()
    print(f"speed ratio (median Opti / median nlpsol): {speedup:.1f}x; "
          f"max relative |u difference| over the compared cycles: {max(du):.2e}")
    checks = [("median <= 3 ms", med <= GOALS["median_ms"]),
              ("p99 <= 20 ms", p99 <= GOALS["p99_ms"]),
              (">= 5x faster than Opti-rebuild", speedup >= GOALS["speedup"])]
    for name, ok in checks:
        print(f"  goal {name:<34} {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
