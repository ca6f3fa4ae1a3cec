"""Tests of cosim.theory.fdma: several loops on one band under FDMA (docs/model.md section 2).

M identical loops must get the single-loop network stage at W_0 / M; max_loops
is checked against a brute-force loop over M; loops that differ are checked
for max-min optimality (the worst loop cannot gain from any small transfer of
bandwidth), and every allocation against its own constraints, recomputed here
from the LinkModel methods.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from cosim import budget, scenario
from cosim.theory import (
    NetworkModel,
    fallback_allocation,
    fdma_stage,
    max_loops,
    network_stage,
)

ROOT = Path(__file__).resolve().parents[1]
LN10 = math.log(10)
FIELDS = ("W_u", "W_d", "l_u", "l_d", "log10_eps_c", "D_u_max", "D_d_max")


def load_model(name: str) -> NetworkModel:
    return budget.network_model(scenario.load(str(ROOT / "scenarios" / name), []))


TABLE1 = load_model("paper-table1.toml")
CALIBRATED = load_model("paper-fig3a-ks-calibrated.toml")  # W_0 = 110 kHz


def at(net: NetworkModel, w: float, **kw) -> NetworkModel:
    return dataclasses.replace(net, bandwidth_total=w, **kw)


def t_of(a) -> float:
    """-ln eps_c of an allocation."""
    return -a.log10_eps_c * LN10


def same(a, b, rel=1e-6):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x == pytest.approx(y, rel=rel, abs=0.0), f
    assert a.feasible == b.feasible


def brute_max_loops(net: NetworkModel, w0: float) -> int:
    """The largest M with the single-loop stage at W_0 / M feasible, by trying M = 1, 2, ..."""
    m = 0
    while network_stage(at(net, w0 / (m + 1))).feasible:
        m += 1
    # and none further up is feasible again (monotone), a few steps past the edge
    assert not any(network_stage(at(net, w0 / k)).feasible for k in range(m + 1, m + 4))
    return m


def check_constraints(net: NetworkModel, a, rel=1e-9):
    """The loop's own constraints at its allocation, recomputed from the LinkModels."""
    up, dn = net.uplink, net.downlink
    c_u, c_d = up.design_capacity(a.W_u), dn.design_capacity(a.W_d)
    assert c_u == pytest.approx(a.C_u, rel=1e-12)
    assert c_d == pytest.approx(a.C_d, rel=1e-12)
    assert c_u >= net.lambda_u * (1 - rel)
    assert c_d >= net.lambda_d(a.W_u) * (1 - rel)
    d_u = a.l_u / (up.theta * c_u)  # Theorem 1: eps_i = exp(-theta_i C_i D_i)
    d_d = a.l_d / (dn.theta * c_d)
    assert d_u == pytest.approx(a.D_u_max, rel=1e-9)
    assert d_d == pytest.approx(a.D_d_max, rel=1e-9)
    assert d_u + d_d <= net.cycle_deadline * (1 + rel)
    s = float(np.logaddexp(-a.l_u, -a.l_d))  # ln(e^-l_u + e^-l_d - e^-(l_u + l_d))
    ln_eps_c = s + math.log1p(-math.exp(-a.l_u - a.l_d - s))
    assert ln_eps_c / LN10 == pytest.approx(a.log10_eps_c, rel=1e-9)
    assert a.log10_eps_c * LN10 <= math.log(net.eps_max) * (1 - rel)


# --------------------------------------------------------------------------------------------
# M identical loops: the single-loop stage at W_0 / M
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("net", [TABLE1, CALIBRATED], ids=["table1", "110kHz"])
def test_identical_loops_get_the_single_loop_stage(net):
    w0 = net.bandwidth_total
    k = max_loops(net)
    for m in sorted({1, 2, 3, 5, 8, 13, 20, 33, 50, max(k, 1), k + 1}):
        r = fdma_stage([net] * m, w0)
        ref = network_stage(at(net, w0 / m))
        assert len(r.allocations) == m
        assert r.feasible == ref.feasible == (m <= k)
        if ref.feasible:
            assert r.statuses == ["optimal"] * m and r.reason == ""
            assert r.t == pytest.approx(t_of(ref), rel=1e-12)
            for a in r.allocations:
                same(a, ref)
            assert sum(a.W_u + a.W_d for a in r.allocations) == pytest.approx(w0, rel=1e-12)
        else:
            assert r.statuses == ["infeasible_fallback"] * m
            assert r.reason == ref.reason and math.isnan(r.t)
            fb = fallback_allocation(at(net, w0 / m))
            for a in r.allocations:
                same(a, fb)
                assert a.reason == "infeasible_fallback"
        assert len({id(a) for a in r.allocations}) == m  # no shared mutable objects


def test_identical_loops_through_the_joint_search():
    """Loops that differ only in a slack eps_max are distinct models, so they go through the
    joint search; the result must still be the single-loop stage at W_0 / M."""
    loose = dataclasses.replace(TABLE1, eps_max=0.2)
    w0 = TABLE1.bandwidth_total
    for m in (2, 4, 9):
        models = [TABLE1 if i % 2 else loose for i in range(m)]
        r = fdma_stage(models, w0)
        ref = network_stage(at(TABLE1, w0 / m))
        assert r.feasible and ref.feasible
        for a in r.allocations:
            same(a, ref)


def test_own_bandwidth_total_is_ignored():
    r = fdma_stage([at(TABLE1, 1.0), at(TABLE1, 7e9)], 8e5)
    ref = network_stage(at(TABLE1, 4e5))
    for a in r.allocations:
        same(a, ref)


# --------------------------------------------------------------------------------------------
# max_loops
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("net,w0", [
    (TABLE1, None), (CALIBRATED, None), (TABLE1.with_ks(5), None), (TABLE1.with_ks(20), None),
    (TABLE1, 4e5), (CALIBRATED.with_ks(2), None), (TABLE1, 5e4),
])
def test_max_loops_matches_brute_force(net, w0):
    w = net.bandwidth_total if w0 is None else w0
    assert max_loops(net, w0) == brute_max_loops(net, w)


def test_max_loops_none_fit():
    net = at(TABLE1, 1e4)
    assert not network_stage(net).feasible
    assert max_loops(net) == 0


# --------------------------------------------------------------------------------------------
# Loops that differ
# --------------------------------------------------------------------------------------------


def check_max_min(models, w0, r):
    """Bandwidths sum to W_0, each loop meets its own constraints, and moving a little
    bandwidth between any two loops does not raise the worst -ln eps_c."""
    assert r.feasible and r.statuses == ["optimal"] * len(models)
    assert sum(a.W_u + a.W_d for a in r.allocations) == pytest.approx(w0, rel=1e-12)
    ts = [t_of(a) for a in r.allocations]
    assert r.t == pytest.approx(min(ts), rel=1e-12)
    for net, a in zip(models, r.allocations, strict=True):
        check_constraints(net, a)
        # each loop's allocation is its own single-loop optimum at its share
        same(a, network_stage(at(net, a.W_u + a.W_d)), rel=1e-9)
    for i in range(len(models)):
        for j in range(len(models)):
            if i == j:
                continue
            wi = r.allocations[i].W_u + r.allocations[i].W_d
            wj = r.allocations[j].W_u + r.allocations[j].W_d
            for frac in (1e-3, 1e-6):
                d = frac * min(wi, wj)
                ti = network_stage(at(models[i], wi + d))  # its eps_max counts
                tj = network_stage(at(models[j], wj - d))
                new = [t_of(ti) if ti.feasible else -math.inf,
                       t_of(tj) if tj.feasible else -math.inf]
                others = [ts[k] for k in range(len(models)) if k not in (i, j)]
                assert min(new + others) <= r.t * (1 + 1e-9)
    return ts


@pytest.mark.parametrize("w0", [2e5, 3e5, 1.5e6])
def test_two_loops_ks5_ks20(w0):
    models = [TABLE1.with_ks(5), TABLE1.with_ks(20)]
    r = fdma_stage(models, w0)
    ts = check_max_min(models, w0, r)
    # both loops bind here: the optimum equalises -ln eps_c
    assert ts[0] == pytest.approx(ts[1], rel=1e-9)


def test_loops_with_different_deadlines_equalise():
    models = [dataclasses.replace(TABLE1, cycle_deadline=0.05), TABLE1, TABLE1.with_ks(30)]
    r = fdma_stage(models, 6e5)
    ts = check_max_min(models, 6e5, r)
    assert max(ts) == pytest.approx(min(ts), rel=1e-9)
    # the shorter deadline needs the larger share
    w = [a.W_u + a.W_d for a in r.allocations]
    assert w[0] > w[1]


def test_strict_loop_is_held_at_its_eps_max():
    """A loop with a strict eps_max gets the least bandwidth that meets it; the others share
    the rest and are worse, so the strict loop is the better one, not the binding one."""
    strict = dataclasses.replace(TABLE1, eps_max=1e-25)
    models = [strict, TABLE1, TABLE1]
    r = fdma_stage(models, 6e5)
    ts = check_max_min(models, 6e5, r)
    assert ts[0] == pytest.approx(math.log(1e25), rel=1e-9)
    assert ts[1] == pytest.approx(ts[2], rel=1e-9)
    assert ts[1] < ts[0]
    assert r.allocations[1].W_u == pytest.approx(r.allocations[2].W_u, rel=1e-9)


def test_infeasible_loops_get_proportional_fallbacks():
    models = [TABLE1.with_ks(5), TABLE1.with_ks(20), TABLE1.with_ks(20)]
    w0 = 1.5e5
    r = fdma_stage(models, w0)
    assert not r.feasible and r.reason == "bandwidth" and math.isnan(r.t)
    assert r.statuses == ["infeasible_fallback"] * 3

    def need(net):
        w_u = net.uplink.min_bandwidth(net.lambda_u)
        return w_u + net.downlink.min_bandwidth(net.lambda_d(w_u))

    assert sum(need(m) for m in models) > w0
    total = sum(need(m) for m in models)
    for net, a in zip(models, r.allocations, strict=True):
        share = w0 * need(net) / total
        assert a.W_u + a.W_d == pytest.approx(share, rel=1e-12)
        same(a, fallback_allocation(at(net, share)), rel=1e-12)
        assert a.reason == "infeasible_fallback"
    assert sum(a.W_u + a.W_d for a in r.allocations) == pytest.approx(w0, rel=1e-12)


def test_infeasible_by_eps_max():
    # the minimum bandwidths fit (2 x ~70 kHz < 250 kHz) but eps_c <= 1e-60 cannot be met
    models = [dataclasses.replace(TABLE1, eps_max=1e-60), TABLE1]
    r = fdma_stage(models, 2.5e5)
    assert not r.feasible and r.reason == "eps_max"
    assert r.statuses == ["infeasible_fallback"] * 2


def test_optimal_t_never_falls_as_w0_grows():
    models = [TABLE1.with_ks(5), TABLE1.with_ks(20), dataclasses.replace(TABLE1,
                                                                        cycle_deadline=0.08)]
    last = -math.inf
    for w0 in (1.5e5, 2.2e5, 2.6e5, 4e5, 7e5, 1.2e6):
        r = fdma_stage(models, w0)
        t = r.t if r.feasible else -math.inf
        assert t >= last - 1e-12 * abs(last) if math.isfinite(last) else True
        last = t
    assert last > 0


def test_bad_input():
    with pytest.raises(ValueError):
        fdma_stage([], 1e6)
    with pytest.raises(ValueError):
        fdma_stage([TABLE1], 0.0)
    with pytest.raises(ValueError):
        fdma_stage([TABLE1], math.nan)


def test_frame_aware_loops():
    fa = dataclasses.replace(TABLE1, frame_aware=True, cycle_deadline=0.02)
    models = [fa, fa.with_ks(20)]
    r = fdma_stage(models, 1.5e6)
    ts = check_max_min(models, 1.5e6, r)
    assert ts[0] == pytest.approx(ts[1], rel=1e-9)
    n = TABLE1.uplink.blocklength
    for net, a in zip(models, r.allocations, strict=True):
        assert a.D_d_max >= n / a.W_d * (1 - 1e-9)
        assert a.D_u_max >= (n / a.W_u + net.ks * net.beta / a.C_u) * (1 - 1e-9)
    assert max_loops(fa, 1.5e6) == brute_max_loops(fa, 1.5e6)
    # at D_0 = 5 ms one frame-aware loop needs about 1 MHz: two do not fit in 1.5 MHz
    short = dataclasses.replace(fa, cycle_deadline=5e-3)
    r = fdma_stage([short, short.with_ks(20)], 1.5e6)
    assert not r.feasible and r.reason == "frames"
    assert r.statuses == ["infeasible_fallback"] * 2
