"""Benchmark (not a test): machine instructions per packet of the open-loop ``cosim run``
against a textbook SimPy M/M/1, counted by valgrind's callgrind.

On a shared machine wall and CPU times swing by up to 2x between minutes;
instruction counts do not (the same binary, inputs and environment give the same
count). Each case is run twice under ``valgrind --tool=callgrind``, with ``n1``
and ``n2`` uplink packets (customers), and the slope ``(I(n2) - I(n1)) / (n2 -
n1)`` removes start-up and imports. The cosim case is ``tools/bench_link.py``'s
(one Poisson sensor on the open-loop Table I scenario, no log, both links'
packets counted); the M/M/1 is its ``run_mm1`` at the same load. Prints
instructions per packet (cosim) and per customer (M/M/1) and their ratio: the
time ratio that ``bench_link.py`` measures, free of the machine's noise (as far
as instructions stand for time). Takes a few minutes (valgrind runs about 50x
slower); the four runs go two at a time.

    PYTHONPATH=. python tools/bench_instructions.py --load 0.85 --frame 2e-3
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(kind: str, load: float, frame: float, n: int) -> None:
    """The measured work: one open-loop ``cosim run`` or one M/M/1 of ``n`` packets."""
    sys.path[:0] = [str(ROOT / "tools"), str(ROOT)]
    import time

    import bench_link

    if kind == "cosim":
        print(bench_link.run_cosim(bench_link.build(load, frame, n, 1), time.perf_counter)[1])
    else:
        bench_link.run_mm1(n, load, 1, time.perf_counter)
        print(n)


def count(kind: str, load: float, frame: float, n: int, tmp: str) -> tuple[int, int]:
    """(instructions, packets) of one run under callgrind."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
    out = Path(tmp) / f"cg.{kind}.{n}"
    p = subprocess.run(
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
         __file__, "--child", kind, "--load", str(load), "--frame", str(frame), "--n1", str(n)],
        capture_output=True, text=True, env=env, check=True)
    m = re.search(r"refs:\s+([\d,]+)", p.stderr)
    if m is None:
        raise RuntimeError(f"no instruction count in valgrind's output: {p.stderr[-300:]}")
    return int(m.group(1).replace(",", "")), int(p.stdout.split()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--load", type=float, default=0.85,
                    help="uplink load at T_f = 2 ms (as bench_link.py)")
    ap.add_argument("--frame", type=float, default=2e-3, help="frame duration T_f [s]")
    ap.add_argument("--n1", type=int, default=2000, help="uplink packets of the short runs")
    ap.add_argument("--n2", type=int, default=10000, help="uplink packets of the long runs")
    ap.add_argument("--child", choices=("cosim", "mm1"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.load, args.frame, args.n1)
        return
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(2) as pool:
        jobs = {(k, n): pool.submit(count, k, args.load, args.frame, n, tmp)
                for k in ("cosim", "mm1") for n in (args.n1, args.n2)}
        res = {key: f.result() for key, f in jobs.items()}
    per = {}
    for k in ("cosim", "mm1"):
        (i1, p1), (i2, p2) = res[k, args.n1], res[k, args.n2]
        per[k] = (i2 - i1) / (p2 - p1)
    print(f"load {args.load:g}, T_f = {args.frame * 1e3:g} ms, slope between {args.n1} and "
          f"{args.n2} uplink packets (callgrind)")
    print(f"cosim run   {per['cosim']:10.0f} instructions per packet (both links)")
    print(f"SimPy M/M/1 {per['mm1']:10.0f} instructions per customer")
    print(f"ratio: cosim carries {per['mm1'] / per['cosim']:.2f}x the M/M/1's packets per "
          "instruction (bench_link's 'vs M/M/1', counted)")


if __name__ == "__main__":
    main()
