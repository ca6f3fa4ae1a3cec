"""The SNC verdicts' intervals are honest under correlation between rounds (docs/model.md 8.6).

Near saturation one busy period spans many rounds: the per-round interval then
claims a precision the run does not have. The reproduction is the reviewer's:
Table I open loop at T_s = 10 ms, decoding error 0.1 and W_u = 316.8 kHz (load
0.97), one replication of 150 s; its late packets at the 1e-3 point all fall in
one busy period of ~90 rounds, and the per-round interval alone called the bound
violated (measured 3.5e-3 against 8.65e-4), while eight seeds of 3000 s stay
below half the bound.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
from scipy import stats as st

from cosim import scenario
from cosim.jsonsafe import clean
from cosim.montecarlo.model import point_model
from cosim.montecarlo.snc_checks import clustered, honest_share, snc_verdicts
from cosim.montecarlo.stats import t_interval
from cosim.montecarlo.worker import run_replication

TABLE1 = Path(__file__).resolve().parents[1] / "scenarios" / "paper-table1.toml"
SATURATED = {"run.mode": "open-loop", "sensing.period": 0.01, "plant.dt": 0.01,
             "run.duration": 150.0, "network.uplink.deadline": math.inf,
             "network.uplink.decoding_error": 0.1, "network.uplink.bandwidth": 316820.18}


def _run(seed: int) -> tuple[dict, dict, dict]:
    sc = scenario.load(TABLE1, SATURATED)
    model = json.loads(json.dumps(clean(point_model(sc))))
    record, arrays = run_replication(sc, model, 0, 0, seed, "vector")
    arrs = {k: np.asarray([math.nan if v is None else v for v in a], dtype=float)
            for k, a in arrays.items()}
    return model, record, arrs


def test_t_interval_is_students():
    x = np.array([0.3, 1.1, 0.7, 2.0, 0.4])
    lo, hi = t_interval(x)
    ref = st.t.interval(0.95, x.size - 1, loc=x.mean(), scale=st.sem(x))
    assert math.isclose(lo, ref[0], rel_tol=1e-12) and math.isclose(hi, ref[1], rel_tol=1e-12)
    assert all(math.isnan(v) for v in t_interval([1.0]))


def test_honest_share_is_the_widest():
    est, lo, hi = clustered(30, 10_000, 10)
    # batch means that agree with each other do not widen the per-round interval
    assert honest_share(30, 10_000, 10, [], [0.003] * 20) == (est, lo, hi)
    # one block holds every late packet: the batch means' interval reaches 0
    e2, lo2, hi2 = honest_share(30, 10_000, 10, [], [0.06] + [0.0] * 19)
    assert e2 == est and lo2 == 0.0 and hi2 > hi
    # replications that disagree widen it too, clipped to [0, 1]
    _, lo3, hi3 = honest_share(30, 10_000, 10, [0.0, 0.006], [])
    assert lo3 == 0.0 and hi3 > hi and hi3 <= 1.0


def test_saturated_busy_period_is_not_a_violation():
    model, record, arrs = _run(1)
    vs = snc_verdicts(model, [record], [arrs])
    p3 = next(v for v in vs if v["bound"] == "snc_delay" and v["link"] == "uplink"
              and v["point"] == "1e-3")
    # the case still shows what fooled the per-round interval
    _, lo_round, _ = clustered(p3["measured"] * record["links"]["uplink"]["delivered"],
                               record["links"]["uplink"]["delivered"], model["ks"])
    assert p3["measured"] > p3["predicted"] and lo_round > p3["predicted"]
    assert p3["ci_low"] <= p3["predicted"] < p3["ci_high"]
    assert not [v for v in vs if v["verdict"] == "violated"]


def test_a_real_violation_is_still_found():
    """Halve the bound where Pr{D > d} is large and steady: the widest interval is still
    well above it (the fix does not make every verdict inconclusive)."""
    model, record, arrs = _run(2)
    bad = copy.deepcopy(model)
    pts = bad["links"]["uplink"]["snc"]["points"]
    d = np.asarray(arrs["delay_uplink"])
    for p in pts:
        p["bound"] = 0.5 * float(np.mean(d > p["at"]))
    vs = [v for v in snc_verdicts(bad, [record, record], [arrs, arrs])
          if v["bound"] == "snc_delay" and v["link"] == "uplink" and v["measured"] > 0.05]
    assert vs and all(v["verdict"] == "violated" for v in vs)


def test_cli_names_snc_points_in_ms():
    from cosim.cli.validate import _at

    assert _at({"bound": "snc_delay", "at": 0.00493606, "point": "1e-3"}) == "d=4.94 ms (1e-3)"
    assert _at({"bound": "snc_cycle", "at": 0.15, "point": "check"}) == "d=150 ms (check)"
    assert _at({"bound": "snc_loss", "at": 0.0593397}) == "D=59.3 ms"
    assert _at({"bound": "snc_loss", "at": None}) == ""
