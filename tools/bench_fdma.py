"""Benchmark (not a test): wall time of the joint FDMA network stage, ``fdma_stage``.

Cases: 1, 4, 16 and 50 identical Table I loops at W_0 = 1.5 MHz (solved once
and given W_0 / M each), and 4 distinct loops (k_s = 5, 10, 20 and a loop with
D_0 = 50 ms) through the joint max-min search. Prints the best of
``--repeat`` runs and the first (cold) run, in ms, with feasibility and t =
-ln max_i eps_c,i.

    PYTHONPATH=. python tools/bench_fdma.py --repeat 3
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from cosim import budget, scenario
from cosim.theory import fdma_stage, max_loops

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    net = budget.network_model(scenario.load(str(ROOT / "scenarios" / "paper-table1.toml"), []))
    w0 = net.bandwidth_total
    cases = {f"{m} identical": [net] * m for m in (1, 4, 16, 50)}
    cases["4 distinct"] = [net.with_ks(5), net, net.with_ks(20),
                           dataclasses.replace(net, cycle_deadline=0.05)]
    print(f"W_0 = {w0:.4g} Hz, max_loops(Table I) = {max_loops(net)}")
    print(f"{'case':<14} {'first ms':>9} {'best ms':>9}  feasible  t")
    for name, models in cases.items():
        times = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            r = fdma_stage(models, w0)
            times.append(time.perf_counter() - t0)
        print(f"{name:<14} {1e3 * times[0]:9.1f} {1e3 * min(times):9.1f}  {r.feasible!s:<8}"
              f"  {r.t:.6g}" + ("" if r.feasible else f" ({r.reason})"))


if __name__ == "__main__":
    main()
