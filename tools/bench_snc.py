"""Benchmark (not a test): the network stage with ``network.bound = "snc"`` against
the paper's ``"effective-capacity"``, per shipped scenario, in one process.

For each scenario under ``scenarios/`` (at its own k_s; a sweep's base point;
several loops: the joint stage of all of them, :func:`cosim.budget.multi_loop_allocations`)
it times the network stage with both bounds, ``--repeat`` times each from
cold caches (:func:`cosim.theory.snc_design.cache_clear`; the effective-capacity
stage keeps its per-theta cache warm, as in a run), and prints the median wall
time [s] of each, their ratio and the bar: under 1 s per scenario with the SNC
bound. ``--knee`` also times ``knee`` and ``max_loops`` (what ``cosim bounds``
adds).

    PYTHONPATH=. python tools/bench_snc.py [--repeat 3] [--knee] [SCENARIO ...]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the cosim of this checkout

from cosim import budget, scenario  # noqa: E402
from cosim.theory import (  # noqa: E402
    knee,
    max_loops,
    network_stage,
    snc_design,  # noqa: E402
)

BAR = 1.0  # s per scenario, network stage with the SNC bound


def stage(sc: scenario.Scenario) -> object:
    """The network stage of a scenario (one loop, or the joint stage of several)."""
    loops = sc.loop_scenarios()
    if len(loops) > 1:
        return budget.multi_loop_allocations([lsc for _, lsc in loops])
    return network_stage(budget.network_model(loops[0][1]))


def timed(fn, repeat: int) -> float:
    """Median wall time [s] of ``fn()`` over ``repeat`` calls, each from cold SNC caches."""
    out = []
    for _ in range(repeat):
        snc_design.cache_clear()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="*", help="scenario files (default: scenarios/*.toml)")
    ap.add_argument("--repeat", type=int, default=3, help="timings per case (median)")
    ap.add_argument("--knee", action="store_true", help="also time knee and max_loops")
    args = ap.parse_args(argv)
    paths = [Path(p) for p in args.scenarios] or sorted((ROOT / "scenarios").glob("*.toml"))
    print(f"{'scenario':<34} {'EC stage':>10} {'SNC stage':>10} {'ratio':>7}  "
          f"{'log10 eps_c EC / SNC':>22}" + ("  knee EC/SNC (s)  max_loops EC/SNC (s)"
                                             if args.knee else ""))
    worst = 0.0
    for path in paths:
        base = scenario.load(str(path))
        ec = base.with_overrides({"network.bound": "effective-capacity"})
        sn = base.with_overrides({"network.bound": "snc"})
        t_ec, t_sn = timed(lambda s=ec: stage(s), args.repeat), timed(lambda s=sn: stage(s),
                                                                      args.repeat)
        worst = max(worst, t_sn)
        res = [stage(s) for s in (ec, sn)]
        lg = [r.log10_eps_c if hasattr(r, "log10_eps_c") else max(a.log10_eps_c for a, _ in r)
              for r in res]
        line = (f"{path.name:<34} {t_ec:>9.4f}s {t_sn:>9.3f}s {t_sn / t_ec:>7.0f}  "
                f"{lg[0]:>10.2f} / {lg[1]:>9.2f}")
        if args.knee and base.n_loops == 1:
            nets = [budget.network_model(s.loop_scenarios()[0][1]) for s in (ec, sn)]
            kn = []
            for net in nets:
                snc_design.cache_clear()
                t0 = time.perf_counter()
                k = knee(net)
                t1 = time.perf_counter()
                m = max_loops(net)
                kn.append((k, t1 - t0, m, time.perf_counter() - t1))
            line += (f"  {kn[0][0]}/{kn[1][0]} ({kn[0][1]:.2f}/{kn[1][1]:.2f})"
                     f"  {kn[0][2]}/{kn[1][2]} ({kn[0][3]:.2f}/{kn[1][3]:.2f})")
        print(line, flush=True)
    print(f"slowest SNC network stage: {worst:.3f} s (bar {BAR:g} s per scenario): "
          + ("met" if worst < BAR else "NOT met"))
    return 0 if worst < BAR else 1


if __name__ == "__main__":
    sys.exit(main())
