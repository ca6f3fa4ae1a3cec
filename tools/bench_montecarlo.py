"""Benchmark of ``cosim validate``: worker scaling and Dask against the local pool.

Runs the same sweep (default: the calibrated Fig. 3(a) sweep, 8 points)
three times into fresh stores, so that nothing is reused:

1. local process pool, 1 worker;
2. local process pool, K workers (default 2);
3. Dask ``LocalCluster`` with K workers (started and stopped by cosim).

and prints the wall times (s), in total (including pool or cluster start-up
and the analysis) and without the start-up, the speed-up t(1) / t(K) (goal
>= 1.7 at K = 2) and the ratio t(dask) / t(local) (goal within 15 %, i.e.
<= 1.15). With ``--repeat R`` each configuration runs R times and the
fastest run counts (other load on the machine only ever slows a run down).
It also prints, from /proc/stat, the CPU seconds the whole machine was busy
during each run, against the CPU seconds available (cores x wall): busy
time beyond what K workers can use is other load, with which a second
worker competes and a first does not. It checks that all stores hold the
same results. Usage::

    python tools/bench_montecarlo.py [--reps 8] [--duration 20] [--workers 2] [--repeat 1]
        [--scenario scenarios/paper-fig3a-ks-calibrated.toml] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _records(path: Path) -> dict:
    con = sqlite3.connect(path)
    out = {}
    for p, r, rec in con.execute("SELECT point, rep, record FROM replication"):
        d = json.loads(rec)
        out[(p, r)] = {k: v for k, v in d.items() if not k.startswith("wall_")}
    con.close()
    return out


def _busy_seconds() -> float:
    """CPU seconds the whole machine has been busy since boot (Linux /proc/stat; else NaN)."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            f = [int(x) for x in fh.readline().split()[1:]]
    except OSError:
        return float("nan")
    idle = f[3] + (f[4] if len(f) > 4 else 0)
    return (sum(f[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table; returns 0 if the stores agree."""
    from cosim import scenario
    from cosim.montecarlo.sweep import validate

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" /
                                              "paper-fig3a-ks-calibrated.toml"))
    ap.add_argument("--reps", type=int, default=8, help="replications per point")
    ap.add_argument("--duration", type=float, default=20.0, help="run.duration (s)")
    ap.add_argument("--workers", type=int, default=2, help="K (default 2)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per configuration (best counts)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    sc = scenario.load(args.scenario, [f"run.duration={args.duration}", *args.overrides])
    n_points = len(sc.sweep_points())
    print(f"sweep: {args.scenario}, {n_points} points x {args.reps} replications, "
          f"{args.duration:g} s simulated each; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f} at start")
    k = args.workers
    ncpu = os.cpu_count() or 1
    runs = [("local", 1), ("local", k), ("dask", k)]
    times: dict[tuple[str, int], float] = {}
    sweeps: dict[tuple[str, int], float] = {}
    stores: list[Path] = []
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(args.repeat):
            for kind, w in runs:
                store = Path(tmp) / f"{kind}-{w}-{rnd}.sqlite"
                busy0 = _busy_seconds()
                t0 = time.perf_counter()
                res = validate(sc, args.reps, executor=kind, workers=w, store=str(store),
                               progress=False)
                total = time.perf_counter() - t0
                busy = _busy_seconds() - busy0
                sweep = total - res["wall_startup_seconds"]
                stores.append(store)
                assert res["replications"] == n_points * args.reps and res["failed"] == 0
                print(f"  {kind:<5} x{w}: {total:7.2f} s wall, {sweep:7.2f} s without the "
                      f"{res['wall_startup_seconds']:.2f} s start-up; machine CPU busy "
                      f"{busy:6.1f} s of {ncpu * total:6.1f} s")
                key = (kind, w)
                times[key] = min(times.get(key, float("inf")), total)
                sweeps[key] = min(sweeps.get(key, float("inf")), sweep)
        ref = _records(stores[0])
        same = all(_records(s) == ref for s in stores[1:])
    print(f"speed-up local 1 -> {k} workers: {times[('local', 1)] / times[('local', k)]:.2f}x "
          f"total, {sweeps[('local', 1)] / sweeps[('local', k)]:.2f}x without start-up "
          "(goal >= 1.7)")
    print(f"dask / local at {k} workers:     {times[('dask', k)] / times[('local', k)]:.3f} "
          f"total, {sweeps[('dask', k)] / sweeps[('local', k)]:.3f} without start-up "
          "(goal <= 1.15)")
    print(f"stores identical (except wall_*): {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
