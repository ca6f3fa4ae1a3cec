"""The downlink bounds of many release jitters at once (:mod:`cosim.theory.snc_many`).

A speed-up of the deadline split that must not change a figure. Held to the
exact bound of :mod:`cosim.theory.snc` (one call per jitter, the second
implementation): its terms are the same as ``frame_terms``', its values within
TOLERANCE, and a level of the split picks the same deadline with the same
eps_u, eps_d and eps_c as the exact level, on random links, jitters and deadlines.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim import budget, scenario
from cosim.theory import snc_design
from cosim.theory.snc import Arrivals, frame_service
from cosim.theory.snc_arrivals import frame_terms, walk_periods
from cosim.theory.snc_many import TOLERANCE, jitter_terms, log_jitter_bounds


def test_jitter_terms_are_frame_terms() -> None:
    rng = np.random.default_rng(3)
    for _ in range(3000):
        per = float(rng.uniform(1e-3, 0.2))
        tf = per / float(rng.uniform(0.05, 60.0))
        jit = float(rng.choice([0.0, rng.uniform(0, 5 * per), per * int(rng.integers(1, 5))]))
        arr = Arrivals("periodic-jitter", float(rng.uniform(10, 1e4)), 1.0, per, jit)
        t = frame_terms(arr, tf)
        h, f = jitter_terms(arr, tf, walk_periods(per / tf))
        want = sorted(zip(t.f, t.h, strict=True))
        assert sorted(zip(f.tolist(), h.tolist(), strict=True)) == want


def _links():
    """(net, svc_d) for the Table I AGV downlink at a few bandwidths, and a Nakagami one."""
    out = []
    for over in ([], ["network.fading=nakagami", "network.nakagami_m=2"]):
        sc = scenario.load("scenarios/paper-table1.toml", ["network.bound=snc", *over])
        net = budget.network_model(sc)
        for w_d in (30e3, 67e3, 150e3, 400e3):
            out.append((net, frame_service(net.downlink, w_d)))
    assert {s.fading for _, s in out} == {"rayleigh", "nakagami"}
    return out


@pytest.mark.parametrize("case", range(8))
def test_values_within_tolerance_of_the_exact_bound(case: int) -> None:
    net, svc = _links()[case]
    rng = np.random.default_rng(case)
    per = net.period
    jit = np.ceil(rng.uniform(0, 3 * per, 40) / (per / 64)) * (per / 64)
    d = np.concatenate(([0.0], rng.uniform(0, net.cycle_deadline * 2, 39)))
    arrs = [Arrivals("periodic-jitter", net.horizon * net.gamma, 1.0, per, float(j))
            for j in jit]
    fast = log_jitter_bounds(arrs, svc, d)
    assert fast is not None
    exact = np.array([snc_design.log_round_loss(a, svc, float(x))
                      for a, x in zip(arrs, d, strict=True)])
    assert exact[0] == fast[0] == 0.0  # D = 0: everything lost
    assert np.all(np.abs(fast - exact) <= TOLERANCE * np.maximum(1.0, np.abs(exact)))
    assert np.any(exact < -1.0)  # not only trivial bounds


def test_declines_what_it_does_not_cover() -> None:
    net, svc = _links()[0]
    arr = Arrivals("periodic-jitter", 1000.0, 1.0, net.period, 0.01)
    assert log_jitter_bounds([arr], svc, np.array([math.inf])) is None
    poi = Arrivals("poisson", 1000.0, 1.0, net.period, 0.01)
    assert log_jitter_bounds([poi], svc, np.array([0.05])) is None


@pytest.mark.parametrize("seed", range(6))
def test_a_level_of_the_split_is_the_exact_one(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    path = ("scenarios/paper-table1.toml", "scenarios/factory.toml")[seed % 2]
    sc = scenario.load(path, ["network.bound=snc"])
    net = budget.network_model(sc.loop_scenarios()[0][1])
    bound, tr, d0 = net.bound, snc_design._traffic(net), net.cycle_deadline
    for _ in range(25):
        w_u = float(rng.uniform(0.2, 0.8)) * net.bandwidth_total
        w_d = net.bandwidth_total - w_u
        svc_u, svc_d = frame_service(net.uplink, w_u), frame_service(net.downlink, w_d)
        a = float(rng.uniform(0, d0 / 2))
        b = float(rng.choice([d0, a + rng.uniform(0, d0 - a)]))
        xs = np.linspace(a, b, snc_design.SPLIT_GRID)
        arr_u = snc_design.uplink_arrivals(bound, tr)
        lu = snc_design.log_round_losses(arr_u, svc_u, xs)
        k, g, ld = snc_design._level_best(bound, tr, svc_u.frame_time, svc_d, xs, d0, lu)
        ld0 = snc_design._downlink_losses(bound, tr, svc_u.frame_time, svc_d, xs, d0)
        g0 = snc_design.log_loop_loss_union(-lu, -ld0)
        k0 = int(np.argmin(g0))
        assert (k, g[k], ld[k]) == (k0, g0[k0], ld0[k0])
