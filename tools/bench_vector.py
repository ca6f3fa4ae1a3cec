"""Benchmark (not a test): the vector engine against the SimPy engine, and a rare-event run.

Runs, in one process, the same open-loop scenario (the paper's Table I
scenario in open-loop mode, rayleigh fading, fbl rates) with

1. the SimPy engine (:class:`cosim.engine.loop.Loop`, ``log=None``) for
   ``--simpy-duration`` simulated seconds, and
2. the vector engine (:func:`cosim.engine.vector.run_vector`) for
   ``--vector-duration`` simulated seconds (longer, so that its wall time is
   measurable),

and prints packets per wall-clock second of each (packets of both links over
the simulation's own ``wall_seconds``, best of ``--repeat``) and the ratio.
By default both links have the network stage's allocation (W_u, W_d), as the
Table I scenario runs in open loop: a lightly loaded uplink (about 7 % of its mean
rate) and a wide, nearly idle downlink. With ``--load`` the uplink carries that
share of its mean service rate instead: ``W_u = k_s beta / T_s / (load E[S] / n)``;
``--downlink-bandwidth`` fixes W_d. Both engines draw only the frames that serve bits (random-access
counter-based draws, :mod:`cosim.network.counter`), so a wide, nearly idle
downlink costs neither of them its idle frames. Where the install built the
compiled frame queue (:mod:`cosim.network.frame_kernel`) the vector engine runs
it, and a third row times the vector engine with the numpy queue instead. ``--ks 1 --period 0.005
--load 0.85 --downlink-bandwidth 6e4`` is the heavy uplink case. Then, unless
``--rare-packets 0``, one long run of at least that many packets prints the
uplink and downlink delay CCDFs (delivered packets) down to 1e-6 and its wall
time.

    PYTHONPATH=. python tools/bench_vector.py              # Table I: ks = 10, T_s = 50 ms
    PYTHONPATH=. python tools/bench_vector.py --load 0.85  # the same, a busy uplink
    PYTHONPATH=. python tools/bench_vector.py --ks 1 --period 0.005 --load 0.85 \
        --downlink-bandwidth 6e4                           # a heavy uplink
    PYTHONPATH=. python tools/bench_vector.py --rare-packets 0 --split  # where the time goes
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from cosim import scenario
from cosim.engine.loop import Loop
from cosim.engine.vector import _queue
from cosim.engine.vector import run_vector as _run_vector
from cosim.network import frame_kernel, lindley
from cosim.network.service import FrameService
from cosim.spec import loop_spec


def build(args: argparse.Namespace, duration: float) -> scenario.Scenario:
    """The benchmark scenario for ``duration`` simulated seconds."""
    base = scenario.load("scenarios/paper-table1.toml")
    net, up = base["network"], base["network"]["uplink"]
    svc = FrameService(float(up["snr"]), int(net["blocklength"]), float(up["decoding_error"]),
                       fading=net["fading"], fading_seed=1, error_seed=2)
    mean_rate = svc.mean_bits() / float(net["blocklength"])  # bit/s per Hz
    lam = args.ks * float(base["sensing"]["packet_bits"]) / args.period  # bit/s
    w_u = lam / (args.load * mean_rate) if args.load is not None else None
    sets = ['run.mode="open-loop"', f"run.duration={duration}", f"run.seed={args.seed}",
            f"sensing.ks={args.ks}", f"sensing.period={args.period}",
            f"plant.dt={args.period}", f'sensing.phase="{args.phase}"']
    if args.deadline is not None:
        sets.append(f"network.uplink.deadline={args.deadline}")
    if args.load is not None:
        sets.append(f"network.uplink.bandwidth={w_u}")
    if args.downlink_bandwidth is not None:
        sets.append(f"network.downlink.bandwidth={args.downlink_bandwidth}")
    return scenario.load("scenarios/paper-table1.toml", sets)


def packets(summary: dict) -> int:
    return int(summary["packets"]["uplink"] + summary["packets"]["downlink"])


def split(spec, repeat: int) -> None:
    """Print where the compiled queue's time goes in ``spec``'s vector run (best of ``repeat``)."""
    spent = {"queue": 0.0, "frames": 0}
    queue = frame_kernel.FrameKernel.queue

    def timed(self, *a):
        t0 = time.perf_counter()
        out = queue(self, *a)
        spent["queue"] += time.perf_counter() - t0
        spent["frames"] += out[5]
        return out

    best = None
    frame_kernel.FrameKernel.queue = timed
    try:
        for _ in range(repeat):
            spent.update(queue=0.0, frames=0)
            res = _run_vector(spec)
            row = (res.wall_seconds, spent["queue"], spent["frames"])
            best = row if best is None or row < best else best
    finally:
        frame_kernel.FrameKernel.queue = queue
    n = packets(res.summary())
    wall, q, fr = best
    print(f"split: {wall / n * 1e9:.0f} ns per packet, {q / n * 1e9:.0f} of them in the compiled "
          f"queue ({fr / n:.2f} frames computed per packet), {(wall - q) / n * 1e9:.0f} around it")
    kernel = _queue(spec.uplink, 1.0).kernel
    costs = []
    for m in (1, 16, 256):  # runs of m consecutive frames, far apart (fresh Philox blocks)
        fr = (np.arange(2**20 // m)[:, None] * 1000 + np.arange(m)[None, :]).ravel()
        t = min(_cpu(kernel.bits, fr) for _ in range(repeat))
        costs.append(f"{t / fr.size * 1e9:.1f} ns at {m}")
    print("  uplink frame bits per frame, in batches of m frames: " + ", ".join(costs))


def _cpu(fn, *a) -> float:
    t0 = time.process_time()
    fn(*a)
    return time.process_time() - t0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ks", type=int, default=10, help="sensors per round")
    ap.add_argument("--period", type=float, default=0.05, help="T_s (= T_d) [s]")
    ap.add_argument("--phase", default="synchronous", choices=("synchronous", "staggered"))
    ap.add_argument("--load", type=float, default=None,
                    help="uplink load, of its mean rate (default: the network stage's W_u, "
                         "as Table I's open loop runs; 0.85: a busy uplink)")
    ap.add_argument("--deadline", default=None,
                    help="uplink deadline [s] (TOML value, inf: none; default: the network "
                         "stage's D_u,max)")
    ap.add_argument("--downlink-bandwidth", type=float, default=None,
                    help="fixed downlink bandwidth [Hz] (default: the network stage's W_d)")
    ap.add_argument("--simpy-duration", type=float, default=100.0, help="[s] simulated")
    ap.add_argument("--vector-duration", type=float, default=2000.0, help="[s] simulated")
    ap.add_argument("--repeat", type=int, default=3, help="runs per engine (best is reported)")
    ap.add_argument("--rare-packets", type=float, default=1e7,
                    help="packets of the rare-event run (0: skip it)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--split", action="store_true",
                    help="also: where the compiled queue's time goes (ns per packet in the "
                         "queue and around it, frames computed per packet, ns per frame in "
                         "batches of 1, 16 and 256)")
    args = ap.parse_args(argv)

    sc_s = build(args, args.simpy_duration)
    sc_v = build(args, args.vector_duration)
    best_s = best_v = best_n = 0.0
    compiled = _queue(loop_spec(sc_v).uplink, 1.0).kernel is not None  # built and checked
    for _ in range(args.repeat):
        s = Loop(loop_spec(sc_s)).run().summary()
        best_s = max(best_s, packets(s) / s["wall_seconds"])
        v = _run_vector(loop_spec(sc_v)).summary()
        best_v = max(best_v, packets(v) / v["wall_seconds"])
        if compiled:  # the same with the numpy frame queue
            kernel, lindley.frame_kernel = lindley.frame_kernel, lambda *a: None
            try:
                n = _run_vector(loop_spec(sc_v)).summary()
            finally:
                lindley.frame_kernel = kernel
            best_n = max(best_n, packets(n) / n["wall_seconds"])
    w_u, w_d = v["predicted"]["W_u"], v["predicted"]["W_d"]
    print(f"scenario: open-loop, ks={args.ks} {args.phase}, T_s={args.period:g} s, "
          f"uplink {'at the network stage' if args.load is None else f'load {args.load:g}'} "
          f"(W_u={w_u / 1e3:.1f} kHz, deadline "
          f"{format(v['predicted']['D_u_max'], '.4g') if args.deadline is None else args.deadline}"
          " s), "
          f"W_d={w_d / 1e3:.1f} kHz")
    print(f"uplink drop rate {v['links']['uplink']['drop_rate']:.4g}, "
          f"mean delay {v['links']['uplink']['delay_mean'] * 1e3:.3f} ms")
    print(f"{'engine':8s} {'sim s':>8s} {'packets':>10s} {'packets/s':>12s}")
    print(f"{'simpy':8s} {args.simpy_duration:8g} {packets(s):10d} {best_s:12.0f}")
    if compiled:
        print(f"{'numpy':8s} {args.vector_duration:8g} {packets(n):10d} {best_n:12.0f}"
              "   (the vector engine with the numpy frame queue)")
    kind = "compiled" if compiled else "numpy: _cosim_frames not built, or its bits not numpy's"
    print(f"{'vector':8s} {args.vector_duration:8g} {packets(v):10d} {best_v:12.0f}"
          f"   (frame queue: {kind})")
    if compiled:
        print(f"ratio compiled queue/numpy queue: {best_v / best_n:.2f}x")
    print(f"ratio vector/simpy: {best_v / best_s:.1f}x (best of {args.repeat})")

    if args.split and compiled:
        split(loop_spec(sc_v), args.repeat)

    if args.rare_packets > 0:
        per_second = packets(v) / args.vector_duration
        duration = math.ceil(args.rare_packets / per_second * 1.01)
        sc_r = build(args, float(duration))
        delays: dict[str, np.ndarray] = {}
        t0 = time.perf_counter()
        res = _run_vector(loop_spec(sc_r))
        r = res.summary()
        delays.update(res.delays)
        wall = time.perf_counter() - t0
        print(f"\nrare-event run: {duration} s simulated, {packets(r)} packets, "
              f"wall {wall:.2f} s ({r['wall_seconds']:.2f} s simulating, "
              f"{packets(r) / r['wall_seconds']:.0f} packets/s)")
        print(f"{'P(D > d)':>10s} " + " ".join(f"{name + ' d [ms]':>16s}" for name in delays))
        ordered = [np.sort(d) for d in delays.values()]
        for k in range(1, 7):
            q = 10.0 ** -k
            row = []
            for ds in ordered:
                i = int(math.ceil(ds.size * (1.0 - q)))
                row.append(f"{ds[min(i, ds.size - 1)] * 1e3:16.4f}" if ds.size * q >= 1
                           else f"{'n/a':>16s}")
            print(f"{q:10.0e} " + " ".join(row))


if __name__ == "__main__":
    main()
