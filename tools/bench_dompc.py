"""Benchmark (not a test): P1's control stage against do-mpc's ``make_step`` on one LQ problem.

The problem both solve, every cycle of a receding-horizon loop (an ideal
network, so no command is committed and eps_c = 0): the Table I AGV
(varsigma = 0.125 s, T_d = 0.05 s), N = 10, P = diag(1, 1, 0.1), R = 0.01,
S = P_L (the DARE solution), the stability constraint off, from X_ini =
[100, 0, 0]; the plant is stepped with the first command. Timed per cycle:
cosim's exact stage, cosim's IPOPT stage (CasADi nlpsol built once,
warm-started) and do-mpc 5's ``MPC.make_step`` (CasADi + IPOPT, its own
collocation-free discrete model), in one process; the commands are compared.
do-mpc is a bench-only dependency: ``pip install do-mpc`` (or ``pip install ".[bench]"``);
without it the script says so in one line and exits with status 2.

    python tools/bench_dompc.py [--cycles 400]
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import warnings

import numpy as np

from cosim.control.exact import ExactControlStage
from cosim.control.p1 import ControlStage
from cosim.theory.stability import agv_discrete, dare_lyapunov

P = np.diag([1.0, 1.0, 0.1])
R = 0.01
N = 10
DT = 0.05


def dompc_controller(at: np.ndarray, bt: np.ndarray, p_l: np.ndarray):
    """do-mpc's MPC for x+ = At x + Bt u with the same cost (silent IPOPT)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (3, 1))
    u = model.set_variable("_u", "u", (1, 1))
    model.set_rhs("x", at @ x + bt @ u)
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = DT
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0,
                                "ipopt.tol": 1e-8}
    lterm = x.T @ P @ x + R * u**2
    mterm = x.T @ p_l @ x
    mpc.set_objective(lterm=lterm, mterm=mterm)
    mpc.set_rterm(u=0.0)
    mpc.setup()
    return mpc


def main(argv: list[str] | None = None) -> int:
    """Print the comparison; 2 (one line on stderr) if do-mpc is not installed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=400, help="receding-horizon cycles")
    args = ap.parse_args(argv)
    if importlib.util.find_spec("do_mpc") is None:
        print("bench_dompc: do-mpc is not installed (a bench-only dependency: "
              "pip install do-mpc, or pip install \".[bench]\")", file=sys.stderr)
        return 2
    # do-mpc 5 calls numpy functions on casadi values: casadi 3.7's FutureWarning, not ours
    warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
    at, bt = agv_discrete(0.125, DT)
    p_l = dare_lyapunov(at, bt, P, np.atleast_2d(R))
    kw = {"s": "dare", "horizon": N, "stability_constraint": False}
    stages = {"exact": ExactControlStage(at, bt, P, R, **kw),
              "ipopt": ControlStage(at, bt, P, R, **kw)}
    mpc = dompc_controller(at, bt, p_l)
    x = np.array([100.0, 0.0, 0.0])
    mpc.x0 = x.reshape(3, 1)
    mpc.set_initial_guess()
    times: dict[str, list[float]] = {"exact": [], "ipopt": [], "do-mpc": []}
    du = 0.0
    for _ in range(args.cycles):
        first = {}
        for name, stage in stages.items():
            t0 = time.perf_counter()
            res = stage.solve(x, 0.0, 0.0, 0, None)
            times[name].append(time.perf_counter() - t0)
            first[name] = float(res.u_sequence[0])
        t0 = time.perf_counter()
        u0 = float(np.asarray(mpc.make_step(x.reshape(3, 1))).ravel()[0])
        times["do-mpc"].append(time.perf_counter() - t0)
        du = max(du, abs(u0 - first["exact"]), abs(first["ipopt"] - first["exact"]))
        x = at @ x + bt[:, 0] * first["exact"]
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    p99 = {k: 1e3 * float(np.percentile(v, 99)) for k, v in times.items()}
    print(f"LQ control stage, Table I AGV, N = {N}, {args.cycles} cycles (ideal network)")
    for k in times:
        print(f"  {k:7s} median {med[k]:8.4f} ms   p99 {p99[k]:8.4f} ms")
    print(f"  do-mpc make_step / exact: median {med['do-mpc'] / med['exact']:.0f}x, "
          f"p99 {p99['do-mpc'] / p99['exact']:.0f}x (bar >= 20x, goal >= 50x)")
    print(f"  do-mpc make_step / IPOPT stage: median {med['do-mpc'] / med['ipopt']:.1f}x")
    print(f"  largest difference of the first command: {du:.2e} m/s^2")
    return 0


if __name__ == "__main__":
    sys.exit(main())
