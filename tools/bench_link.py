"""Benchmark (not a test): the full open-loop ``cosim run`` path against a textbook SimPy M/M/1.

Runs, in one process, for each load in ``--loads`` (default light 0.2 and
heavy 0.85) and each frame duration T_f = 2 ms and 0.13 ms:

1. the open-loop Table I scenario through :func:`cosim.runner.run_scenario`
   (what ``cosim run --json`` does, no log): one Poisson sensor (``k_s = 1``,
   ``sensing.arrivals = "poisson"``, 1000-bit packets) on an uplink of fixed
   bandwidth ``W = n / T_f`` (n = 200, rayleigh, fbl, snr = 20, e = 1e-3),
   the downlink at the same T_f carrying the 200-bit command packets; the
   plant steps at T_d = T_s. The arrival rate is the same at both frame
   durations: ``load`` of the uplink's mean service rate at T_f = 2 ms
   (W = 100 kHz); at T_f = 0.13 ms (W = 1.54 MHz) the same packets meet
   about 15 times as many frames, nearly all idle;
2. a textbook SimPy M/M/1 (``simpy.Resource``, a source process and one
   process per customer) at the same load,

and prints packets per wall-clock second (both links' packets over the run's
wall time, best of ``--repeat``; with ``--cpu``, per CPU second of the process,
``time.process_time()``, steadier than wall time on a shared machine since the
run is single-threaded: set ``OPENBLAS_NUM_THREADS=1`` so that idle BLAS threads
add nothing), the ratio to the M/M/1's customers per
second, the cost per packet [us] and, per load, the ratio "T_f 0.13 ms ÷
T_f 2 ms" of packets per second (cost per packet at T_f = 2 ms over cost per
packet at T_f = 0.13 ms: 1 when idle frames cost nothing). Each case simulates about ``--packets``
uplink packets, after an untimed warm-up of every case (so that the first timed case does not
pay the imports and first calls).

    PYTHONPATH=. python tools/bench_link.py --packets 20000 --repeat 5
    OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python tools/bench_link.py --repeat 5 --cpu
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import simpy

from cosim import scenario
from cosim.network.service import FrameService
from cosim.runner import run_scenario

N, SNR, ERR, BITS = 200, 20.0, 1e-3, 1000
FRAMES = (("T_f=2ms", 2e-3), ("T_f=0.13ms", 0.13e-3))
T_REF = 2e-3  # s: the frame duration at which `load` is the uplink's load


def build(load: float, tf: float, packets: int, seed: int) -> scenario.Scenario:
    """Open-loop Table I, one Poisson sensor, uplink and downlink at W = n / tf [Hz].

    ``load`` is the uplink's load at T_f = 2 ms; about ``packets`` uplink packets.
    """
    svc = FrameService(SNR, N, ERR, fading="rayleigh", rate_model="fbl", fading_seed=1,
                       error_seed=2)
    w = N / tf
    lam = load * svc.mean_bits() / T_REF / BITS  # packets/s: `load` at T_f = 2 ms
    period = 1.0 / lam
    sets = ['run.mode="open-loop"', f"run.duration={packets * period}", f"run.seed={seed}",
            "sensing.ks=1", 'sensing.arrivals="poisson"', f"sensing.period={period}",
            f"plant.dt={period}", f"network.blocklength={N}",
            f"network.uplink.snr={SNR}", f"network.uplink.decoding_error={ERR}",
            f"network.uplink.bandwidth={w}", f"network.downlink.bandwidth={w}"]
    return scenario.load("scenarios/paper-table1.toml", sets)


def run_cosim(sc: scenario.Scenario, clock: Callable[[], float]) -> tuple[float, int]:
    """Seconds (wall, or CPU with ``--cpu``) of one ``cosim run`` (no log) and the packets
    of both links."""
    t0 = clock()
    summary = run_scenario(sc)
    wall = clock() - t0
    return wall, int(summary["packets"]["uplink"] + summary["packets"]["downlink"])


def run_mm1(packets: int, load: float, seed: int, clock: Callable[[], float]) -> float:
    """Seconds (wall, or CPU with ``--cpu``) of env.run() for a textbook SimPy M/M/1 (mu = 1)
    with ``packets`` customers."""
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
    t0 = clock()
    env.run()
    wall = clock() - t0
    assert acc[0] == packets
    return wall


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--packets", type=int, default=20_000, help="uplink packets per run")
    ap.add_argument("--repeat", type=int, default=5, help="runs per case (best is reported)")
    ap.add_argument("--loads", type=float, nargs="+", default=[0.2, 0.85],
                    help="uplink arrival rate / mean service rate")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--lookahead", type=int, default=4096,
                    help="FrameService.lookahead: frames drawn past each search window "
                         "(0: only the frames that serve bits; results do not depend on it)")
    ap.add_argument("--cpu", action="store_true",
                    help="time with time.process_time() (CPU seconds) instead of perf_counter")
    args = ap.parse_args(argv)
    FrameService.lookahead = args.lookahead
    clock = time.process_time if args.cpu else time.perf_counter
    unit = "cpu s" if args.cpu else "wall s"

    print(f"packets={args.packets} repeat={args.repeat} (best of) n={N} snr={SNR} e={ERR} "
          f"lookahead={args.lookahead} timing={'cpu' if args.cpu else 'wall'}")
    print(f"{'case':30s} {unit:>8s} {'packets':>8s} {'packets/s':>11s} {'us/pkt':>8s} "
          f"{'vs M/M/1':>9s}")
    # warm-up, untimed: imports, caches and first-call costs would land on the first case
    for _, tf in FRAMES:
        run_cosim(build(args.loads[0], tf, min(args.packets, 2000), args.seed), clock)
    run_mm1(min(args.packets, 2000), args.loads[0], args.seed, clock)
    for load in args.loads:
        mm1 = min(run_mm1(args.packets, load, args.seed + r, clock) for r in range(args.repeat))
        mm1_rate = args.packets / mm1
        cost: dict[str, float] = {}
        rows = []
        for label, tf in FRAMES:
            sc = build(load, tf, args.packets, args.seed)
            runs = [run_cosim(sc, clock) for _ in range(args.repeat)]
            wall, pk = min(runs)
            cost[label] = wall / pk
            rows.append((f"cosim run {label}", wall, pk))
        rows.append(("SimPy M/M/1", mm1, args.packets))
        print(f"-- load {load:g} (uplink load at T_f=2ms; M/M/1 at the same load)")
        for name, wall, pk in rows:
            rate = pk / wall
            print(f"{name:30s} {wall:8.3f} {pk:8d} {rate:11.0f} {1e6 * wall / pk:8.2f} "
                  f"{rate / mm1_rate:9.2f}")
        long_, short = (cost[c[0]] for c in FRAMES)
        print(f"load={load:g}: packets/s T_f=0.13ms / T_f=2ms = {long_ / short:.3f} "
              f"(cost per packet at 2 ms over that at 0.13 ms; 1 = idle frames cost nothing)")


if __name__ == "__main__":
    main()
