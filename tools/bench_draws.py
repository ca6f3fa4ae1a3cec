"""Benchmark (not a test): what one frame's bits cost, drawn in a run or at random access.

The SimPy link draws frame bits in contiguous windows (numpy's own Philox,
:meth:`cosim.network.service.FrameService.cumulative_bits`), idle frames
included; the alternative is to draw only the frames that serve bits, at
random access (:meth:`~cosim.network.service.FrameService.bits_at`: the
Philox4x64-10 of :mod:`cosim.network.counter` at chosen counters, compiled
where the install built ``_cosim_philox``, else written in numpy
uint64 arithmetic, or numpy's Philox run by run). This script times, in one
process (CPU time, best of ``--repeat``), at the link of ``tools/bench_link.py``
(n = 200, snr = 20, rayleigh, fbl, e = 1e-3):

1. the cost per frame of one contiguous window of ``--window`` frames (the baseline),
2. the cost per frame of ``--arrivals`` scattered runs of w frames each (w = 1, 2, 4, 8),
   about ``--gap`` frames apart (a Poisson stream of packets),
3. one window of 64 frames per call (a per-packet draw),

and prints each as a ratio to the baseline, and, per w, the cost of one
packet's draws at random access against that of the ``--gap`` frames a
contiguous window spends on it (below 1: random access is cheaper), with the
compiled evaluator and with the numpy one (the ratio of the two). The
default gap, 110 frames, is that of ``tools/bench_link.py`` at light load
(0.2) and T_f = 0.13 ms; there the idle frames cost about 40 % of a packet.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python tools/bench_draws.py
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from cosim.network import counter
from cosim.network.service import FrameService


def best(f: Callable[[], object], repeat: int) -> float:
    """Least CPU seconds of ``repeat`` calls of ``f``."""
    t = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        f()
        t = min(t, time.process_time() - t0)
    return t


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=int, default=4096, help="frames of the contiguous window")
    ap.add_argument("--arrivals", type=int, default=4096, help="scattered runs per draw")
    ap.add_argument("--gap", type=float, default=110.0, help="mean frames between runs")
    ap.add_argument("--repeat", type=int, default=20, help="timings per case (best is kept)")
    args = ap.parse_args(argv)

    svc = FrameService(20.0, 200, 1e-3, fading="rayleigh", rate_model="fbl", fading_seed=1,
                       error_seed=2)
    k0 = 10**6
    base = best(lambda: svc.cumulative_bits(k0, k0 + args.window), args.repeat) / args.window
    print(f"contiguous window of {args.window} frames: {base * 1e9:.1f} ns per frame (1.00x)")
    small = best(lambda: svc.cumulative_bits(k0, k0 + 64), args.repeat * 10)
    print(f"one window of 64 frames per call: {small * 1e6:.1f} us per call "
          f"({small / base:.0f} frames' worth of the window)")
    rng = np.random.default_rng(0)
    starts = k0 + np.cumsum(rng.geometric(1.0 / args.gap, args.arrivals)).astype(np.int64)
    print(f"{args.arrivals} scattered runs of w frames, {args.gap:g} frames apart on average:")
    compiled = counter._c_words
    if compiled is None:
        print("  (_cosim_philox is not built: the numpy evaluator only)")
    for w in (1, 2, 4, 8):
        frames = (starts[:, None] + np.arange(w)).ravel()
        per = {}
        for name, words in (("compiled", compiled), ("numpy", None)):
            if name == "compiled" and words is None:
                continue
            counter._c_words = words
            per[name] = best(lambda fr=frames: np.cumsum(svc.bits_at(fr)),
                             args.repeat) / frames.size
        counter._c_words = compiled
        line = "; ".join(f"{name} {t * 1e9:6.1f} ns per frame ({t / base:5.1f}x), a packet's "
                         f"w frames {w * t / (args.gap * base):.2f} of its {args.gap:g} window "
                         f"frames" for name, t in per.items())
        ratio = (f"; numpy / compiled {per['numpy'] / per['compiled']:.1f}x"
                 if "compiled" in per else "")
        print(f"  w = {w}: {line}{ratio}")


if __name__ == "__main__":
    main()
