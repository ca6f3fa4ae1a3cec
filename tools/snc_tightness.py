"""Figures of the SNC bounds (not a test): bound against simulation and exact theory.

Prints, for the Table I uplink (W_u = 891.4 kHz) and the tail scenario's
Poisson uplink (70 kHz), the SNC delays at 1e-3 and 1e-6 beside the simulated
0.999 and 0.999999 quantiles (vector engine, no deadline, ``--duration`` s,
seed 1) and Theorem 1's; for the verification M/M/1 at load 0.8, the SNC
delays against the exact ones. docs/model.md section 8.5.

    PYTHONPATH=. python tools/snc_tightness.py [--duration 2000]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from cosim import scenario
from cosim.engine import run
from cosim.snc_model import snc_link
from cosim.spec import loop_spec
from cosim.theory.snc import Arrivals, delay_bound, delay_quantile, exponential_service

ROOT = Path(__file__).resolve().parents[1] / "scenarios"
CASES = {
    "Table I uplink": ("paper-table1.toml", {"run.mode": "open-loop",
                                             "network.uplink.bandwidth": 891.4e3,
                                             "network.uplink.deadline": math.inf}),
    "tail uplink (Poisson)": ("validate-uplink-tail.toml", {"network.uplink.eps": None,
                                                            "network.uplink.deadline": math.inf}),
}


def _quantile(d: np.ndarray, q: float) -> float:
    return float(d[math.ceil(q * d.size) - 1]) if d.size >= 1 / (1 - q) else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2000.0, help="simulated s per case")
    args = ap.parse_args()
    for label, (path, over) in CASES.items():
        spec = loop_spec(scenario.load(ROOT / path, {**over, "run.duration": args.duration}))
        arr, svc = snc_link(spec, "uplink")
        res = run(spec, "vector")
        d = np.sort(res.delays["uplink"])
        a = spec.net_model.uplink.theta * spec.alloc.C_u
        print(f"{label}: W_u = {spec.uplink.bandwidth:.6g} Hz, T_f = {svc.frame_time * 1e3:.4g} ms,"
              f" {d.size} packets")
        print(f"  Pr(D > 0.8 ms): simulated {np.mean(d > 0.8e-3):.3g}, "
              f"SNC {delay_bound(arr, svc, 0.8e-3):.3g}, Theorem 1 {math.exp(-a * 0.8e-3):.3g}")
        for eps in (1e-3, 1e-6):
            sim = _quantile(d, 1 - eps)
            snc = delay_quantile(arr, svc, eps)
            print(f"  at {eps:g}: simulated {sim * 1e3:.4g} ms, SNC {snc * 1e3:.4g} ms "
                  f"(x{snc / sim:.3f}), Theorem 1 {-math.log(eps) / a * 1e3:.4g} ms")
    lam, mu = 80.0, 100.0
    arr, svc = Arrivals("poisson", 1000.0, lam * 0.01, 0.01), exponential_service(mu)
    print(f"M/M/1 (lambda = {lam:g}, mu = {mu:g} /s, load {lam / mu:g}):")
    for eps in (1e-3, 1e-6):
        exact = math.log(1 / eps) / (mu - lam)
        snc = delay_quantile(arr, svc, eps)
        print(f"  at {eps:g}: exact {exact * 1e3:.4g} ms, SNC {snc * 1e3:.4g} ms "
              f"(x{snc / exact:.4f})")


if __name__ == "__main__":
    main()
