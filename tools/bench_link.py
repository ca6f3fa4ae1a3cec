"""Benchmark (not a test): packets per wall-clock second of a FrameLink vs a textbook SimPy M/M/1.

Runs, in one process,

1. a heavily loaded open-loop fading link (Poisson arrivals of 1000-bit
   packets at ``--load`` of the mean service rate; rayleigh, fbl, snr = 20,
   n = 200, e = 1e-3) at T_f = 2 ms (W = 100 kHz) and T_f = 0.13 ms
   (W = 200 / 0.13 ms, about 1.54 MHz; the arrival rate scales with W);
2. a textbook SimPy M/M/1 (``simpy.Resource``, a source process and one
   process per customer) at the same load,

and prints packets/s (best of ``--repeat``) and the ratios. Goal: link / M/M/1
>= 1 at both frame lengths, and short frames >= 0.8 of long frames.

    PYTHONPATH=. python tools/bench_link.py --packets 200000 --repeat 3
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import simpy

from cosim.network.link import FrameLink
from cosim.network.packet import Packet
from cosim.network.service import FrameService

N, SNR, ERR, BITS = 200, 20.0, 1e-3, 1000


def run_link(packets: int, bandwidth: float, load: float, seed: int, deadline: float) -> float:
    """Wall seconds of env.run() for ``packets`` Poisson arrivals into one FrameLink."""
    ss = np.random.SeedSequence(seed)
    s_fade, s_err, s_arr = ss.spawn(3)
    svc = FrameService(SNR, N, ERR, fading="rayleigh", rate_model="fbl", fading_seed=s_fade,
                       error_seed=s_err)
    lam = load * svc.mean_bits() * bandwidth / N / BITS  # packets/s
    gaps = np.random.default_rng(s_arr).exponential(1.0 / lam, packets).tolist()
    env = simpy.Environment()
    acc = [0, 0.0]

    def on_depart(p: Packet, t: float, dropped: bool) -> None:
        acc[0] += 1
        acc[1] += t - p.t_enqueue

    link = FrameLink(env, "u", frames=svc, bandwidth=bandwidth, deadline=deadline,
                     on_depart=on_depart)

    def source():
        put = link.put
        timeout = env.timeout
        for g in gaps:
            yield timeout(g)
            put(Packet(BITS))

    env.process(source())
    t0 = time.perf_counter()
    env.run()
    wall = time.perf_counter() - t0
    assert acc[0] == packets, (acc[0], packets)
    return wall


def run_mm1(packets: int, load: float, seed: int) -> float:
    """Wall seconds of env.run() for a textbook SimPy M/M/1 (mu = 1) with ``packets`` customers."""
    rng = np.random.default_rng(seed)
    gaps = rng.exponential(1.0 / load, packets).tolist()
    services = rng.exponential(1.0, packets).tolist()
    env = simpy.Environment()
    res = simpy.Resource(env, capacity=1)
    acc = [0, 0.0]

    def customer(s: float):
        t_in = env.now
        with res.request() as req:
            yield req
            yield env.timeout(s)
        acc[0] += 1
        acc[1] += env.now - t_in

    def source():
        for g, s in zip(gaps, services, strict=True):
            yield env.timeout(g)
            env.process(customer(s))

    env.process(source())
    t0 = time.perf_counter()
    env.run()
    wall = time.perf_counter() - t0
    assert acc[0] == packets
    return wall


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--packets", type=int, default=200_000, help="packets per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per case (best is reported)")
    ap.add_argument("--load", type=float, default=0.85, help="arrival rate / mean service rate")
    ap.add_argument("--deadline-frames", type=float, default=math.inf,
                    help="relative deadline in frames (default: none)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)

    cases = [("link T_f=2ms (W=100kHz)", N / 2e-3), ("link T_f=0.13ms (W=1.54MHz)", N / 0.13e-3)]
    best: dict[str, float] = {}
    for label, w in cases:
        d = args.deadline_frames * N / w
        walls = [run_link(args.packets, w, args.load, args.seed + r, d) for r in range(args.repeat)]
        best[label] = min(walls)
    walls = [run_mm1(args.packets, args.load, args.seed + r) for r in range(args.repeat)]
    best["SimPy M/M/1 (Resource)"] = min(walls)

    rate = {k: args.packets / v for k, v in best.items()}
    mm1 = rate["SimPy M/M/1 (Resource)"]
    print(f"packets={args.packets} repeat={args.repeat} load={args.load} "
          f"deadline_frames={args.deadline_frames}")
    print(f"{'case':32s} {'wall s':>8s} {'packets/s':>12s} {'vs M/M/1':>9s}")
    for k, v in best.items():
        print(f"{k:32s} {v:8.3f} {rate[k]:12.0f} {rate[k] / mm1:9.2f}")
    long_, short = (rate[c[0]] for c in cases)
    print(f"short/long frame ratio: {short / long_:.2f}")


if __name__ == "__main__":
    main()
