"""Benchmark (not a test): issue 11's P1 figures in one command.

1. The exact control stage against the IPOPT stage on the 400 problems the
   Table I closed loop poses (:mod:`bench_p1_exact`: median and p99 per solve
   [ms], their ratio, the largest differences of commands, J and slack).
2. The exact stage and the IPOPT stage against do-mpc's ``MPC.make_step`` on the
   same LQ problem, an ideal network and N = 10 (:mod:`bench_dompc`). do-mpc is a
   bench-only dependency (``pip install do-mpc``, or ``pip install ".[bench]"``);
   without it this part says so in one line and the exit status is 2.

Both run in this process, one after the other, each timing its own baseline.
Units: ms per solve; ratios are baseline time over exact time.

    PYTHONPATH=. python tools/bench_p1.py [--duration 20] [--repeat 3] [--cycles 400]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the two scripts beside this one

import bench_dompc  # noqa: E402
import bench_p1_exact  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0,
                    help="simulated s of the Table I run whose problems are solved")
    ap.add_argument("--repeat", type=int, default=3, help="passes over those problems")
    ap.add_argument("--cycles", type=int, default=400,
                    help="receding-horizon cycles of the do-mpc comparison")
    args = ap.parse_args(argv)
    bench_p1_exact.main(["--duration", str(args.duration), "--repeat", str(args.repeat)])
    print()
    return bench_dompc.main(["--cycles", str(args.cycles)])


if __name__ == "__main__":
    sys.exit(main())
