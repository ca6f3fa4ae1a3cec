"""The SNC bounds hold in simulation: snc_delay, snc_loss and snc_cycle are never violated.

Eight open-loop scenarios on the vector engine (fast, the same records as the
SimPy engine) cover synchronous, staggered and Poisson arrivals; Rayleigh,
Nakagami m = 2 and AWGN; light and near-saturated loads; an uplink deadline
shorter than one batch's clearance; the verification server. Each is judged by
the validation's own code (point model, replication record, snc verdicts).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cosim import scenario
from cosim.jsonsafe import clean
from cosim.montecarlo.model import point_model
from cosim.montecarlo.snc_checks import snc_verdicts
from cosim.montecarlo.worker import run_replication
from cosim.theory import mean_frame_bits

ROOT = Path(__file__).resolve().parents[1] / "scenarios"
TABLE1 = ROOT / "paper-table1.toml"
TAIL = ROOT / "validate-uplink-tail.toml"
OPEN = {"run.mode": "open-loop", "run.duration": 150.0}


def _w_for_load(load: float, fading: str = "rayleigh", m: float = 1.0) -> float:
    """Uplink bandwidth [Hz] at which 200 kbit/s is ``load`` of the mean service rate."""
    return 200e3 / load * 200 / mean_frame_bits(20.0, 200, 1e-3, fading, m)


CASES = {
    "synchronous-rayleigh": (TABLE1, OPEN),
    "staggered-nakagami2": (TABLE1, {**OPEN, "sensing.phase": "staggered",
                                     "network.fading": "nakagami", "network.nakagami_m": 2.0}),
    "poisson-awgn-loaded": (TAIL, {"run.duration": 600.0, "network.fading": "awgn",
                                   "network.uplink.bandwidth": _w_for_load(0.9, "awgn")}),
    "synchronous-near-saturated": (TABLE1, {**OPEN,
                                            "network.uplink.bandwidth": _w_for_load(0.95)}),
    "staggered-nakagami2-saturated": (TABLE1, {
        **OPEN, "sensing.phase": "staggered", "network.fading": "nakagami",
        "network.nakagami_m": 2.0, "network.uplink.bandwidth": _w_for_load(0.97, "nakagami", 2.0)}),
    "light": (TABLE1, {**OPEN, "network.uplink.bandwidth": 3e6}),
    # a batch of 10 kbit needs ~4.5 ms at 891 kHz: half the packets miss 2 ms
    "deadline-shorter-than-batch": (TABLE1, {**OPEN, "network.uplink.deadline": 0.002}),
    "mm1-verification": (TAIL, {"run.duration": 600.0, "network.uplink.service": "exponential",
                                "network.uplink.mu": 250.0}),
}


def _judge(path: Path, over: dict) -> tuple[dict, dict, dict, list[dict]]:
    sc = scenario.load(path, over)
    model = json.loads(json.dumps(clean(point_model(sc))))  # as the store keeps it
    record, arrays = run_replication(sc, model, 0, 0, 7, "vector")
    arrs = {k: np.asarray([math.nan if v is None else v for v in a], dtype=float)
            for k, a in arrays.items()}
    return model, record, arrs, snc_verdicts(model, [record], [arrs])


@pytest.mark.parametrize("case", sorted(CASES))
def test_no_snc_verdict_is_violated(case):
    path, over = CASES[case]
    model, record, arrs, verdicts = _judge(path, over)
    kinds = {v["bound"] for v in verdicts}
    assert kinds == {"snc_delay", "snc_loss", "snc_cycle"}
    bad = [v for v in verdicts if v["verdict"] == "violated"]
    assert not bad, bad
    assert any(v["verdict"] == "holds" for v in verdicts)
    # the loss bound bounds the drop rate itself, not only its interval
    for v in verdicts:
        if v["bound"] == "snc_loss":
            assert v["measured"] <= v["predicted"] * (1 + 1e-12)
    # the cycle bound lies above the measured cycle-time CCDF (lost rounds late) everywhere
    lp = model["snc_cycle"]
    assert lp["available"]
    ct = arrs["cycle_time"]
    ok = np.sort(ct[np.isfinite(ct)])
    grid = np.linspace(0.0, 0.3, 61)
    from cosim.snc_model import snc_loop
    from cosim.spec import loop_spec
    from cosim.theory import snc_log_cycle_bound

    sl = snc_loop(loop_spec(scenario.load(path, over)))
    bound = np.exp(snc_log_cycle_bound(sl.arr_u, sl.svc_u, sl.arr_d, sl.svc_d, grid,
                                       deadline_u=sl.deadline_u, deadline_d=sl.deadline_d))
    emp = 1.0 - np.searchsorted(ok, grid, side="right") / ct.size
    assert np.all(emp <= bound + 3.0 * np.sqrt(np.maximum(bound, 1e-12) / ct.size))


def test_short_deadline_loss_bound_is_informative():
    """Half the batch misses 2 ms; the loss bound is below 1 and above the drop rate."""
    _, record, _, verdicts = _judge(*CASES["deadline-shorter-than-batch"])
    loss = next(v for v in verdicts if v["bound"] == "snc_loss" and v["link"] == "uplink")
    assert 0.3 < loss["measured"] < loss["predicted"] < 0.9
    assert loss["verdict"] == "holds"


SHIPPED = sorted(p.name for p in ROOT.glob("*.toml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_have_no_violated_snc_verdict(name):
    """Every shipped scenario, every sweep point (factory.toml: its first, 7 loops), short
    runs, one replication: no SNC verdict is violated (all points of all scenarios, longer:
    the report's command)."""
    from cosim.montecarlo.analysis import analyse_point
    from cosim.montecarlo.codec import pack_arrays
    from cosim.montecarlo.sweep import prepare

    sc = scenario.load(ROOT / name)
    dur = 40.0 if sc["run"]["mode"] == "open-loop" else (0.5 if name == "factory.toml" else 2.0)
    sc = scenario.load(ROOT / name, {"run.duration": dur})
    engine = "vector" if sc["run"]["mode"] == "open-loop" else "simpy"
    seen = 0
    points = prepare(sc)[:1] if name == "factory.toml" else prepare(sc)  # 7 loops; 19 at the end
    for i, (_, psc) in enumerate(points):
        model = json.loads(json.dumps(clean(point_model(psc))))
        record, arrays = run_replication(psc, model, i, 0, 11 + i, engine)
        res = analyse_point(model, [(record, pack_arrays(arrays))])
        snc = [v for v in res["verdicts"] if v["bound"].startswith("snc")]
        seen += len(snc)
        assert not [v for v in snc if v["verdict"] == "violated"]
    assert seen > 0
