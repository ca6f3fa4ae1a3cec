"""Benchmark of whole runs: the closed loop, P1 in the loop, and what MCAP logging costs.

Three measurements in one process (the machine is shared; compare ratios):

1. the default closed-loop run (scenarios/paper-table1.toml, 20 s) with MCAP
   logging on: wall time per simulated second (goal <= 0.1), and P1's
   per-cycle wall time (median goal <= 3 ms, p99 <= 20 ms) from the solver's
   own timing;
2. the same NLPs (the logged X_hat and sigma^2/n of the first ``--opti``
   cycles) rebuilt with ``casadi.Opti`` every cycle and solved, against the
   built-once ``nlpsol`` (goal >= 5x);
3. what logging costs, as ``cosim run`` pays it (:func:`cosim.runner.simulate_scenario`
   with the signal guard, from the scenario to the closed, renamed log, against
   the same run without a log, best of ``--repeat`` interleaved, ``--log-duration``
   simulated seconds), divided by the messages logged: the closed loop at Table I
   (issue bar <= 4 us per message, goal <= 2) and an open-loop heavy run
   (110 kHz, k_s = 16), also per packet.

    python tools/bench_loop.py [--duration 20] [--opti 50] [--repeat 3] [--log-only]
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import tempfile
import time
from pathlib import Path

import numpy as np

from cosim import scenario
from cosim.engine.cell import Cell
from cosim.engine.loop import Loop
from cosim.log import LogReader, LogWriter
from cosim.runner import simulate_scenario
from cosim.spec import loop_spec, loop_specs

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"


def _bench_p1():
    spec = importlib.util.spec_from_file_location("bench_p1_opti",
                                                  ROOT / "tools" / "bench_p1_opti.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def timed_run(sc, out: Path | None, seed: int = 1) -> tuple[Loop, float, int]:
    """(loop, wall seconds of the simulation, messages logged)."""
    writer = None
    if out is not None:
        writer = LogWriter(str(out), scenario=sc.data, seed=seed, cosim_version="bench")
    loop = Loop(loop_spec(sc, seed), log=writer)
    t0 = time.perf_counter()
    loop.run()
    wall = time.perf_counter() - t0
    n = 0
    if writer is not None:
        writer.close()
        n = sum(1 for _ in LogReader(str(out)).messages())
    return loop, wall, n


def user_run(sc, out: Path | None) -> tuple[float, float, int, int]:
    """(wall and CPU seconds of ``cosim run``'s path, messages logged, packets) for one run."""
    gc.collect()
    t0, c0 = time.perf_counter(), time.process_time()
    res = simulate_scenario(sc, out=out, handle_signals=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = 0 if out is None else sum(1 for _ in LogReader(str(out)).messages())
    return wall, cpu, n, sum(res.summary()["packets"].values())


def full_path_run(sc, seed: int = 1) -> tuple[float, float]:
    """(wall and CPU seconds) of the loop without a log on the path a logged run takes.

    An open-loop run without a log takes the lean path (docs/model.md section
    3.9); ``lean=False`` keeps the per-step clock and the general links, so
    that "log on" minus this is what writing the messages costs.
    """
    gc.collect()
    loop = Loop(loop_spec(sc, seed), lean=False)
    t0, c0 = time.perf_counter(), time.process_time()
    loop.run()
    return time.perf_counter() - t0, time.process_time() - c0


def log_cost(label: str, sc, tmp: Path, repeat: int) -> None:
    """Print the wall with and without the log and the cost per message (and packet).

    The cost per message is "log on" minus the same path without a log
    (:func:`full_path_run`); for an open loop, the saving of the lean path that
    ``cosim run --no-log`` takes is printed apart. The CPU time (this process,
    all its threads) is printed beside the wall time: on a loaded machine it is
    the steadier figure; the wall includes the fsyncs.
    """
    off = np.full(2, np.inf)
    full = np.full(2, np.inf)
    on = np.full(2, np.inf)
    n_msg = pk = 0
    for _ in range(repeat):
        w, c, _, pk = user_run(sc, None)
        off = np.minimum(off, (w, c))
        full = np.minimum(full, full_path_run(sc))
        w, c, n_msg, _ = user_run(sc, tmp / "user.mcap")
        on = np.minimum(on, (w, c))
    us = 1e6 * (on - full) / n_msg
    per_pk = f", {1e6 * (on[0] - full[0]) / pk:.1f} us per packet" if pk else ""
    print(f"{label}: wall no log {full[0]:.3f} s, log {on[0]:.3f} s ({n_msg} messages): "
          f"logging costs {us[0]:.2f} us per message{per_pk} "
          f"({(on[0] / full[0] - 1) * 100:.0f} % of the run); CPU {us[1]:.2f} us per message "
          "(bar <= 4, goal <= 2)")
    if off[1] < 0.95 * full[1]:
        print(f"  `cosim run --no-log` takes the lean path: wall {off[0]:.3f} s, "
              f"CPU {full[1] / off[1]:.2f}x less than the same run on the logged path")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    ap.add_argument("--opti", type=int, default=50, help="cycles rebuilt with casadi.Opti")
    ap.add_argument("--loops", type=int, nargs="+", default=[1, 4, 16],
                    help="numbers of identical AGVs sharing W_0 to time (FDMA)")
    ap.add_argument("--repeat", type=int, default=5, help="best of this many (log cost)")
    ap.add_argument("--log-duration", type=float, default=100.0,
                    help="simulated s of the runs timing the cost of logging")
    ap.add_argument("--log-only", action="store_true", help="only the cost of logging")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cosim-bench-"))
    sc = scenario.load(TABLE1, [f"run.duration={args.duration}"])
    heavy = scenario.load(TABLE1, [f"run.duration={args.duration}", "run.mode=open-loop",
                                   "network.bandwidth_total=110e3", "sensing.ks=16"])
    ld = [f"run.duration={args.log_duration}"]
    log_cost(f"closed loop, Table I, {args.log_duration:g} s (as cosim run)",
             scenario.load(TABLE1, ld), tmp, args.repeat)
    log_cost(f"open loop 110 kHz, k_s = 16, {args.log_duration:g} s (as cosim run)",
             scenario.load(TABLE1, [*ld, "run.mode=open-loop", "network.bandwidth_total=110e3",
                                    "sensing.ks=16"]), tmp, args.repeat)
    if args.log_only:
        return

    loop, wall, n_msg = timed_run(sc, tmp / "closed.mcap")
    solves = np.array([s[4] for s in loop.controller.solves])
    per_sim_s = wall / args.duration
    print(f"closed loop, {args.duration:g} s simulated, logging on ({n_msg} messages): "
          f"{wall:.3f} s wall = {per_sim_s:.4f} wall-s per simulated s (goal <= 0.1)")
    med, p99 = np.median(solves), np.quantile(solves, 0.99)
    print(f"P1 in the loop: {len(solves)} solves, median {med:.2f} ms (goal <= 3), "
          f"p99 {p99:.2f} ms (goal <= 20), max {solves.max():.2f} ms")

    bp = _bench_p1()
    stage = loop.controller.stage
    msgs = [m for _, _, m in LogReader(str(tmp / "closed.mcap")).messages("/control/p1")
            if m["xhat"] is not None][: args.opti]
    sigma2 = float(sc["sensing"]["sigma"]) ** 2
    eps_c = float(loop.controller.eps_c)
    opti_ms, built_ms = [], []
    stage.reset()
    for m in msgs:
        xhat = np.array(m["xhat"])
        nv = sigma2 / m["n_samples"]
        res = stage.solve(xhat, eps_c, nv, 0, None)
        built_ms.append(res.wall_solve_ms)
        guess = bp.lqr_rollout(stage.at, stage.bt, stage.k_lqr, xhat, eps_c, stage.horizon)
        t0 = time.perf_counter()
        bp.opti_solve(stage.at, stage.bt, stage.p, stage.r, stage.s, stage.p_l, stage.horizon,
                      xhat, eps_c, nv, stage.x_floor, stage.slack_penalty, guess)
        opti_ms.append(1e3 * (time.perf_counter() - t0))
    ratio = np.median(opti_ms) / np.median(built_ms)
    print(f"same {len(msgs)} NLPs: {type(stage).__name__} (the loop's control stage) median "
          f"{np.median(built_ms):.2f} ms, "
          f"casadi.Opti rebuilt every cycle median {np.median(opti_ms):.2f} ms: "
          f"{ratio:.1f}x faster (goal >= 5)")

    best_off = best_on = np.inf
    for _ in range(3):
        lp, w_off, _ = timed_run(heavy, None)
        best_off = min(best_off, w_off)
        lp_on, w_on, n_on = timed_run(heavy, tmp / "open.mcap")
        best_on = min(best_on, w_on)
    pk = lp.uplink.arrived + lp.downlink.arrived
    print(f"open loop 110 kHz, k_s = 16: {pk} packets, {n_on} messages; "
          f"no log {best_off:.3f} s ({pk / best_off:,.0f} packets/s), "
          f"log {best_on:.3f} s ({pk / best_on:,.0f} packets/s)")
    print(f"MCAP logging costs {1e6 * (best_on - best_off) / n_on:.1f} us per message, "
          f"{1e6 * (best_on - best_off) / pk:.1f} us per packet "
          f"({(best_on / best_off - 1) * 100:.0f} % of the run)")

    # several AGVs on one band (FDMA), no log: cost should grow about linearly in the loops
    walls = {}
    for m in args.loops:
        sc_m = scenario.from_dict({"run": {"duration": args.duration},
                                   "loops": [{"name": "agv", "count": m}]}) if m > 1 else sc
        cell = Cell(loop_specs(sc_m))
        t0 = time.perf_counter()
        cell.run()
        walls[m] = time.perf_counter() - t0
        print(f"{m:3d} AGV(s), {args.duration:g} s simulated, no log: {walls[m]:.3f} s wall = "
              f"{walls[m] / args.duration:.4f} wall-s per simulated s; "
              f"{walls[m] / walls[args.loops[0]]:.1f}x the first (goal <= 20x at 16)")


if __name__ == "__main__":
    main()
