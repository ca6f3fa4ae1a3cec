"""`cosim validate` of a tandem M/M/1 against its closed form (docs/model.md sections 3.9, 4.5).

Open loop, one Poisson sensor (rate lambda = 1/T_s) and exponential service on
both links (`service = "exponential"`, rates mu_u and mu_d, no deadline). The
uplink is an M/M/1 queue, whose sojourn time is Exp(mu_u - lambda); by Burke's
theorem its departures are Poisson(lambda) again, and with k_s = 1 each one
releases one downlink packet at once, so the downlink is an M/M/1 queue too:

    Pr{D_u > d} = exp(-(mu_u - lambda) d),   Pr{D_d > d} = exp(-(mu_d - lambda) d).

The validation's per-replication counts (`delivered_gt`, delays above each
grid point), its pooled `delay_violation` measurements and its verdicts are
held to these closed forms; one replication's counts are recomputed from the
raw per-packet delays of the same replication run through the engine directly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

import cosim
from cosim import scenario
from cosim.montecarlo.model import point_model
from cosim.montecarlo.store import Store
from cosim.montecarlo.sweep import validate

LAM = 100.0  # packet/s (T_s = 10 ms)
MU = {"uplink": 200.0, "downlink": 300.0}  # packet/s: loads 0.5 and 1/3
REPS = 10
DURATION = 50.0  # s per replication: about 5000 packets per link
# Fixed fading bandwidths only place the model's check points d: theta_u C_u is
# about 70 1/s (< mu_u - lambda = 100: the design tail lies above the truth, the
# bound holds) and theta_d C_d about 400 1/s (> mu_d - lambda = 200: violated).
RAW = {
    "run": {"mode": "open-loop", "duration": DURATION, "seed": 3},
    "plant": {"dt": 1 / LAM},
    "sensing": {"ks": 1, "arrivals": "poisson", "period": 1 / LAM},
    "network": {
        "uplink": {"service": "exponential", "mu": MU["uplink"], "bandwidth": 22e3,
                   "deadline": math.inf},
        "downlink": {"service": "exponential", "mu": MU["downlink"], "bandwidth": 58e3,
                     "deadline": math.inf},
    },
}
# |t| of the replication mean against the closed form, at any grid point: the
# 30 seeds 0..29 give at most 4.9 over about 100 points per link (median 1.8).
T_MAX = 6.5


def tail(link: str, d):
    """The M/M/1 sojourn tail Pr{D > d}, d in s."""
    return np.exp(-(MU[link] - LAM) * np.asarray(d, dtype=float))


@pytest.fixture(scope="module")
def mm1(tmp_path_factory):
    sc = scenario.from_dict(RAW)
    path = tmp_path_factory.mktemp("mm1") / "store.sqlite"
    out = validate(sc, REPS, executor="local", workers=1, store=str(path), engine="vector",
                   progress=False)
    with Store(path) as st:
        rows = st.records(out["scenario_hash"], 0, REPS, with_arrays=False)
    return sc, out, [r for r, _ in rows], point_model(sc)


@pytest.mark.parametrize("link", ["uplink", "downlink"])
def test_replication_counts_follow_the_mm1_tail(mm1, link):
    _, out, recs, model = mm1
    assert len(recs) == REPS and out["failed"] == 0
    grid = np.asarray(model["links"][link]["grid"])
    gt = np.array([r["links"][link]["delivered_gt"] for r in recs], dtype=float)
    n = np.array([r["links"][link]["delivered"] for r in recs], dtype=float)
    assert all(r["links"][link]["dropped"] == 0 for r in recs)
    p0 = tail(link, grid)
    # batch means over replications: an honest interval for correlated sojourns
    use = (grid > 0) & (p0 * n.sum() >= 100)
    assert use.sum() >= 30
    p = gt[:, use] / n[:, None]
    se = p.std(axis=0, ddof=1) / math.sqrt(REPS)
    t = (p.mean(axis=0) - p0[use]) / se
    assert np.max(np.abs(t)) < T_MAX, (grid[use][np.argmax(np.abs(t))], np.max(np.abs(t)))
    # and no delay exceeds d = 0 spuriously or goes missing
    assert np.array_equal(gt[:, 0], n)


def test_delay_violation_measurements_and_verdicts(mm1):
    _, out, _, _ = mm1
    point = out["points"][0]
    decided = {"uplink": 0, "downlink": 0}
    for v in point["verdicts"]:
        if v["bound"] != "delay_violation":
            continue
        link, d, pred = v["link"], v["at"], v["predicted"]
        n = point["measured"]["links"][link]["delivered"]
        p0 = float(tail(link, d))
        if p0 * n >= 100:  # the pooled estimate, within 25 % of the closed form
            assert v["measured"] == pytest.approx(p0, rel=0.25), v
        # the verdict the closed form implies, where the interval is narrow enough to decide
        if p0 <= pred / 2 and pred * n >= 50:
            assert v["verdict"] == "holds", (v, p0)
            decided[link] += 1
        elif p0 >= 2 * pred and p0 * n >= 100:
            assert v["verdict"] == "violated", (v, p0)
            decided[link] += 1
    assert decided["uplink"] >= 2 and decided["downlink"] >= 3, decided


def test_counts_recomputed_from_raw_delays(mm1):
    sc, _, recs, model = mm1
    rec = recs[1]
    run = cosim.simulate(sc, seed=rec["seed"], engine="vector")
    for link in ("uplink", "downlink"):
        delays = np.asarray(run.delays[link])
        grid = model["links"][link]["grid"]
        mine = [int(sum(1 for x in delays if x > d)) for d in grid]
        assert rec["links"][link]["delivered"] == delays.size
        assert rec["links"][link]["delivered_gt"] == mine
        assert rec["links"][link]["delay_max"] == pytest.approx(float(delays.max()), abs=0)


def test_end_to_end_is_hypoexponential(mm1):
    """Reich: the two sojourns of one packet are independent, so the cycle time (the
    command's delivery - the sample's arrival) is hypoexponential(mu_u - lam, mu_d - lam)."""
    sc, _, recs, _ = mm1
    run = cosim.simulate(sc, seed=recs[0]["seed"], engine="vector")
    ct = np.asarray(run.cycle_times)
    ct = ct[np.isfinite(ct)][200::10]  # thinned: successive cycle times are correlated
    a, b = MU["uplink"] - LAM, MU["downlink"] - LAM

    def cdf(x):
        return 1 - (b * np.exp(-a * x) - a * np.exp(-b * x)) / (b - a)

    assert stats.kstest(ct, cdf).pvalue > 1e-3
