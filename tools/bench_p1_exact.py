"""Benchmark of the P1 control stage: the exact solver against IPOPT on the same problems.

The problems are the ones the closed loop at Table I poses (scenarios/paper-table1.toml,
20 s, 400 solves): the default run is simulated once with ``ControlStage.solve``
recording its arguments (x_hat, eps_c, sigma^2/n, d, the committed commands and
the shift). Then both solvers, each built once, solve the recorded sequence in
order (so both warm-start as in the loop), ``--repeat`` times; each solve is
timed with ``perf_counter`` around the ``solve`` call. Printed: median and p99
per solve [ms] of each, the ratio IPOPT / exact of the medians, and the largest
differences of the commands, J (relative) and slack.

    PYTHONPATH=. python tools/bench_p1_exact.py [--duration 20] [--repeat 3] [--bounds U]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from cosim import api
from cosim.control.exact import ExactControlStage
from cosim.control.p1 import ControlStage
from cosim.spec import loop_specs


def record(duration: float) -> list[tuple]:
    """The arguments of every control-stage solve of the Table I closed loop."""
    calls: list[tuple] = []
    orig = ControlStage.solve

    def spy(self, xhat, eps_c=0.0, noise_var=0.0, d=0, u_fixed=None, shift=1):
        uf = None if u_fixed is None else np.array(u_fixed, dtype=float)
        calls.append((np.array(xhat, dtype=float), float(eps_c), float(noise_var), int(d),
                      uf, int(shift)))
        return orig(self, xhat, eps_c, noise_var, d, u_fixed, shift=shift)

    ControlStage.solve = spy
    try:
        api.simulate(api.load_scenario("scenarios/paper-table1.toml",  # recorded via IPOPT
                                       [f"run.duration={duration}", "control.solver=ipopt"]))
    finally:
        ControlStage.solve = orig
    return calls


def stages(bound: float | None) -> tuple[ControlStage, ExactControlStage]:
    spec = loop_specs(api.load_scenario("scenarios/paper-table1.toml"))[0]
    ctl = spec.control
    kw = dict(s=ctl.S, horizon=spec.horizon, stability_constraint=ctl.stability_constraint,
              slack_penalty=ctl.slack_penalty, x_floor=ctl.x_floor)
    if bound is not None:
        kw.update(u_min=-bound, u_max=bound)
    return (ControlStage(spec.at, spec.bt, ctl.P, ctl.R, **kw),
            ExactControlStage(spec.at, spec.bt, ctl.P, ctl.R, **kw))


def timed(stage: ControlStage, calls: list[tuple]) -> tuple[np.ndarray, list]:
    stage.reset()
    times, results = [], []
    for xh, eps, nv, d, uf, shift in calls:
        t0 = time.perf_counter()
        res = stage.solve(xh, eps, nv, d, uf, shift=shift)
        times.append(time.perf_counter() - t0)
        results.append(res)
    return np.asarray(times) * 1e3, results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s (Table I: 20)")
    ap.add_argument("--repeat", type=int, default=3, help="passes over the problems")
    ap.add_argument("--bounds", type=float, default=None,
                    help="also impose |U| <= BOUNDS (m/s^2) in both solvers")
    args = ap.parse_args(argv)
    calls = record(args.duration)
    ipopt, exact = stages(args.bounds)
    t_i, t_e = [], []
    for _ in range(args.repeat):
        ti, ri = timed(ipopt, calls)
        te, re_ = timed(exact, calls)
        t_i.append(ti)
        t_e.append(te)
    ti, te = np.concatenate(t_i), np.concatenate(t_e)
    du = max(float(np.max(np.abs(np.asarray(a.u_sequence) - np.asarray(b.u_sequence))))
             for a, b in zip(ri, re_, strict=True))
    dj = max(abs(a.J - b.J) / max(abs(a.J), 1e-300) for a, b in zip(ri, re_, strict=True))
    ds = max(abs(a.slack - b.slack) for a, b in zip(ri, re_, strict=True))
    print(f"P1 control stage, Table I, {len(calls)} problems x {args.repeat}"
          f"{'' if args.bounds is None else f', |U| <= {args.bounds:g}'}"
          f" ({platform.python_implementation()} {platform.python_version()})")
    for name, t in (("ipopt", ti), ("exact", te)):
        print(f"  {name:6s} median {np.median(t):8.4f} ms   p99 {np.percentile(t, 99):8.4f} ms")
    print(f"  ratio ipopt/exact: median {np.median(ti) / np.median(te):6.1f}x, "
          f"p99 {np.percentile(ti, 99) / np.percentile(te, 99):6.1f}x")
    print(f"  largest difference: commands {du:.2e}, J {dj:.2e} relative, slack {ds:.2e}")


if __name__ == "__main__":
    main()
