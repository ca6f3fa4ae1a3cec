"""Tests of cosim.theory.allocation: the network stage of P1 (docs/model.md sections 2 and 5).

The network stage is solved a second time here, independently, with CasADi +
IPOPT in the formulation of docs/model.md ("Network stage, how to solve it"), and
checked by a brute-force grid; knees and reasons are checked against the
values of docs/model.md section 5 and against hand computations.
"""

from __future__ import annotations

import math

import casadi
import numpy as np
import pytest

from cosim.theory import (
    LinkModel,
    NetworkModel,
    effective_capacity,
    fallback_allocation,
    knee,
    network_stage,
)

# Table I
SNR_U, SNR_D = 20.0, 30.0
E_U, E_D = 1e-3, 2e-3
TH_U, TH_D = 1e-3, 2e-3
N_BL = 200
KS, BETA, GAMMA, HORIZON, T_S = 10, 1000.0, 20.0, 10, 0.05
W0, D0 = 1.5e6, 0.15


def make_net(ks=KS, w0=W0, d0=D0, rate_model="fbl", eps_max=0.1, departure_model="chang",
             frame_aware=False):
    """A fresh network (fresh LinkModel objects, so no state is shared between tests)."""
    up = LinkModel(SNR_U, N_BL, E_U, TH_U, rate_model=rate_model)
    dn = LinkModel(SNR_D, N_BL, E_D, TH_D, rate_model=rate_model)
    return NetworkModel(up, dn, ks, BETA, GAMMA, HORIZON, T_S, w0, d0, eps_max=eps_max,
                        departure_model=departure_model, frame_aware=frame_aware)


def c_per_hz(theta, snr, e):
    return float(effective_capacity(theta, 1.0, snr, N_BL, e))


C_U = c_per_hz(TH_U, SNR_U, E_U)
C_D = c_per_hz(TH_D, SNR_D, E_D)


def log_eps_c(l_u, l_d):
    """ln(e^-l_u + e^-l_d - e^-(l_u+l_d)), without underflow (numpy, broadcasting)."""
    l_u, l_d = np.asarray(l_u, float), np.asarray(l_d, float)
    s = np.logaddexp(-l_u, -l_d)
    return s + np.log1p(-np.exp(-l_u - l_d - s))


# --------------------------------------------------------------------------------------------
# A second implementation: CasADi + IPOPT
# --------------------------------------------------------------------------------------------


def ipopt_network_stage(ks, w0, d0, eps_max=0.1, frame_aware=False):
    """max t s.t. e^(t-l_u) + e^(t-l_d) - e^(t-l_u-l_d) <= 1, t >= ln(1/eps_max),
    c_i W_i >= lambda_i, l_u/(theta_u c_u W_u) + l_d/(theta_d c_d W_d) <= D_0,
    W_u + W_d <= W_0; W in MHz. Returns (log10 eps_c, W_u [Hz], D_u [s])."""
    lam_u = BETA * ks / T_S
    lam_d = HORIZON * GAMMA / T_S  # chang at these values: c theta_d << theta*_u
    mhz = 1e6
    wu, wd, lu, ld, t = (casadi.SX.sym(s) for s in ("wu", "wd", "lu", "ld", "t"))
    d_u = lu / (TH_U * C_U * mhz * wu)
    d_d = ld / (TH_D * C_D * mhz * wd)
    g = [casadi.exp(t - lu) + casadi.exp(t - ld) - casadi.exp(t - lu - ld),
         C_U * mhz * wu / lam_u, C_D * mhz * wd / lam_d,
         (d_u + d_d) / d0, (wu + wd) * mhz / w0]
    lbg = [-casadi.inf, 1.0, 1.0, -casadi.inf, -casadi.inf]
    ubg = [1.0, casadi.inf, casadi.inf, 1.0, 1.0]
    if frame_aware:
        g += [(d_u - (N_BL + ks * BETA / C_U) / (mhz * wu)) / d0, (d_d - N_BL / (mhz * wd)) / d0]
        lbg += [0.0, 0.0]
        ubg += [casadi.inf, casadi.inf]
    nlp = {"x": casadi.vertcat(wu, wd, lu, ld, t), "f": -t, "g": casadi.vertcat(*g)}
    solver = casadi.nlpsol("stage", "ipopt", nlp, {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.tol": 1e-12, "ipopt.max_iter": 3000})
    wu_min, wd_min = lam_u / C_U / mhz, lam_d / C_D / mhz
    slack = w0 / mhz - wu_min - wd_min
    assert slack > 0
    wu0 = wu_min + 0.5 * slack
    wd0 = w0 / mhz - wu0
    lu0 = TH_U * C_U * mhz * wu0 * d0 * 0.5
    ld0 = TH_D * C_D * mhz * wd0 * d0 * 0.5
    t_min = math.log(1 / eps_max)
    t0 = max(t_min, -float(log_eps_c(lu0, ld0)) - 1.0)  # inside the eps_c constraint
    sol = solver(x0=[wu0, wd0, lu0, ld0, t0], lbx=[1e-9, 1e-9, 0.0, 0.0, t_min],
                 ubx=[w0 / mhz] * 2 + [casadi.inf] * 3, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"], solver.stats()["return_status"]
    x = np.asarray(sol["x"]).ravel()
    l10 = float(log_eps_c(x[2], x[3])) / math.log(10)
    return l10, x[0] * mhz, x[2] / (TH_U * C_U * mhz * x[0])


# --------------------------------------------------------------------------------------------
# Table I
# --------------------------------------------------------------------------------------------


def test_table1_allocation():
    a = network_stage(make_net())
    assert a.feasible and a.reason == ""
    assert a.lambda_u == pytest.approx(200e3, rel=1e-12)
    assert a.lambda_d == pytest.approx(4e3, rel=1e-12)
    assert a.D_c_max <= D0 * (1 + 1e-12)
    assert a.D_c_max == pytest.approx(a.D_u_max + a.D_d_max, rel=1e-12)
    assert -112 < a.log10_eps_c < -109
    assert 250 < a.l_u < 260 and 250 < a.l_d < 260
    assert a.W_u + a.W_d <= W0 * (1 + 1e-12)
    # the fields agree with one another by Theorem 1
    assert a.C_u / a.W_u == pytest.approx(C_U, rel=1e-9)
    assert a.C_d / a.W_d == pytest.approx(C_D, rel=1e-9)
    assert a.C_u >= a.lambda_u and a.C_d >= a.lambda_d
    assert a.D_u_max == pytest.approx(a.l_u / (TH_U * a.C_u), rel=1e-9)
    assert a.D_d_max == pytest.approx(a.l_d / (TH_D * a.C_d), rel=1e-9)
    assert a.log10_eps_c == pytest.approx(float(log_eps_c(a.l_u, a.l_d)) / math.log(10),
                                          rel=1e-12)
    assert a.eps_c == pytest.approx(a.eps_u + a.eps_d - a.eps_u * a.eps_d, rel=1e-9)
    assert a.eps_u == pytest.approx(math.exp(-a.l_u), rel=1e-9)


@pytest.mark.parametrize("case", [
    dict(ks=KS, w0=W0, d0=D0),
    dict(ks=17, w0=110e3, d0=D0),
    dict(ks=KS, w0=W0, d0=5e-3),
    dict(ks=40, w0=4e5, d0=0.03),
])
def test_network_stage_matches_ipopt(case):
    a = network_stage(make_net(**case))
    assert a.feasible
    l10, w_u, d_u = ipopt_network_stage(**case)
    assert a.log10_eps_c == pytest.approx(l10, rel=1e-3)
    # and cosim is no worse than IPOPT beyond round-off
    assert a.log10_eps_c <= l10 + 1e-6 * abs(l10)


@pytest.mark.parametrize("case", [
    dict(ks=KS, w0=W0, d0=5e-3),
    dict(ks=17, w0=110e3, d0=D0),
])
def test_frame_aware_network_stage_matches_ipopt(case):
    a = network_stage(make_net(frame_aware=True, **case))
    assert a.feasible
    l10, _, _ = ipopt_network_stage(frame_aware=True, **case)
    assert a.log10_eps_c == pytest.approx(l10, rel=1e-3)


@pytest.mark.parametrize("case", [
    dict(ks=KS, w0=W0, d0=D0),
    dict(ks=17, w0=110e3, d0=D0),
    dict(ks=KS, w0=W0, d0=5e-3),
])
def test_no_grid_point_beats_network_stage(case):
    a = network_stage(make_net(**case))
    ks, w0, d0 = case["ks"], case["w0"], case["d0"]
    lam_u, lam_d = BETA * ks / T_S, HORIZON * GAMMA / T_S
    w_u = np.linspace(lam_u / C_U, w0 - lam_d / C_D, 301)[:, None]
    d_u = np.linspace(0.0, d0, 301)[None, 1:-1]
    l_u = TH_U * C_U * w_u * d_u
    l_d = TH_D * C_D * (w0 - w_u) * (d0 - d_u)
    grid = log_eps_c(l_u, l_d) / math.log(10)
    best = float(grid.min())
    assert best >= a.log10_eps_c - 1e-9 * abs(a.log10_eps_c)
    # the grid is fine enough to come close: the comparison is not vacuous
    assert best == pytest.approx(a.log10_eps_c, rel=2e-2)


# --------------------------------------------------------------------------------------------
# Knee and infeasibility
# --------------------------------------------------------------------------------------------


def test_knee_table1():
    assert network_stage(make_net(ks=240)).feasible
    assert not network_stage(make_net(ks=241)).feasible
    assert knee(make_net()) == 240


def test_knee_paper_rate_model():
    k = knee(make_net(rate_model="paper"))
    assert k == 329
    assert network_stage(make_net(ks=329, rate_model="paper")).feasible
    assert not network_stage(make_net(ks=330, rate_model="paper")).feasible


@pytest.mark.parametrize("w0,expected", [(110e3, 17), (108e3, 16), (114.6e3, 18)])
def test_knee_small_bandwidth(w0, expected):
    net = make_net(w0=w0)
    k = knee(net)
    assert k == expected
    assert network_stage(make_net(ks=k, w0=w0)).feasible
    assert not network_stage(make_net(ks=k + 1, w0=w0)).feasible


def test_infeasible_reason_bandwidth():
    w_sum = (BETA * KS / T_S) / C_U + (HORIZON * GAMMA / T_S) / C_D
    for w0 in [50e3, (BETA * KS / T_S) / C_U * 0.999, w_sum * 0.999,
               (BETA * KS / T_S) / C_U + 0.5 * (HORIZON * GAMMA / T_S) / C_D]:
        assert w_sum > w0
        a = network_stage(make_net(w0=w0))
        assert not a.feasible
        assert a.reason == "bandwidth"


def test_infeasible_reason_eps_max():
    # bandwidth fits (lambda_u/c_u + lambda_d/c_d < W_0) but eps_c cannot reach eps_max
    lam_u, lam_d = BETA * 17 / T_S, HORIZON * GAMMA / T_S
    assert lam_u / C_U + lam_d / C_D < 108e3
    a = network_stage(make_net(ks=17, w0=108e3))
    assert not a.feasible and a.reason == "eps_max"
    assert a.eps_c > 0.1
    w_sum = (BETA * KS / T_S) / C_U + lam_d / C_D
    b = network_stage(make_net(w0=w_sum * 1.001))
    assert not b.feasible and b.reason == "eps_max"
    # the same point is feasible once eps_max is relaxed enough
    loose = network_stage(make_net(ks=17, w0=108e3, eps_max=0.5))
    assert loose.feasible and loose.eps_c <= 0.5


# --------------------------------------------------------------------------------------------
# Departure models
# --------------------------------------------------------------------------------------------


def test_departure_model_paper():
    a_paper = network_stage(make_net(departure_model="paper"))
    a_chang = network_stage(make_net())
    assert a_paper.feasible
    c = HORIZON * GAMMA / (BETA * KS)
    lam_u = BETA * KS / T_S
    c_neg = float(effective_capacity(TH_U - TH_D, a_paper.W_u, SNR_U, N_BL, E_U))
    want = c * ((TH_D - TH_U) * c_neg + lam_u * TH_U) / TH_D
    assert a_paper.lambda_d == pytest.approx(want, rel=1e-9)
    assert a_chang.lambda_d == pytest.approx(HORIZON * GAMMA / T_S, rel=1e-12)
    assert abs(a_paper.lambda_d / a_chang.lambda_d - 1) > 0.5
    assert a_paper.C_d >= a_paper.lambda_d


# --------------------------------------------------------------------------------------------
# Frame-aware constraints
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", [
    dict(ks=KS, w0=W0, d0=D0),
    dict(ks=KS, w0=W0, d0=5e-3),
    dict(ks=KS, w0=W0, d0=4e-3),
    dict(ks=17, w0=110e3, d0=D0),
])
def test_frame_aware_solution_respects_frames(case):
    a = network_stage(make_net(frame_aware=True, **case))
    assert a.feasible
    assert a.D_d_max >= N_BL / a.W_d * (1 - 1e-9)
    assert a.D_u_max >= (N_BL / a.W_u + case["ks"] * BETA / a.C_u) * (1 - 1e-9)
    assert a.D_c_max <= case["d0"] * (1 + 1e-12)
    plain = network_stage(make_net(**case))
    assert a.log10_eps_c >= plain.log10_eps_c - 1e-9 * abs(plain.log10_eps_c)


def test_frame_aware_infeasible_where_frames_cannot_fit():
    d0 = 2e-3
    # the smallest total of uplink clearance + frame and downlink frame over W_u + W_d = W_0
    a_up = N_BL + KS * BETA / C_U  # [s Hz]
    need = (math.sqrt(a_up) + math.sqrt(N_BL)) ** 2 / W0
    assert need > d0
    a = network_stage(make_net(d0=d0, frame_aware=True))
    assert not a.feasible
    assert network_stage(make_net(d0=d0)).feasible  # the paper's constraints ignore frames
    # at D_0 above that minimum (and with eps_max relaxed) the frames fit
    b = network_stage(make_net(d0=need * 1.05, frame_aware=True, eps_max=0.99))
    assert b.feasible


# --------------------------------------------------------------------------------------------
# Fallback
# --------------------------------------------------------------------------------------------


def test_fallback_allocation():
    net = make_net(w0=50e3)
    assert not network_stage(net).feasible
    k = knee(net)
    assert 1 <= k < KS
    ref = network_stage(make_net(ks=k, w0=50e3))
    assert ref.feasible
    assert not network_stage(make_net(ks=k + 1, w0=50e3)).feasible
    fb = fallback_allocation(net)
    assert fb.W_d == pytest.approx(ref.W_d, rel=1e-12)
    assert fb.W_u == pytest.approx(50e3 - ref.W_d, rel=1e-12)
    assert fb.D_d_max == pytest.approx(ref.D_d_max, rel=1e-12)
    assert fb.D_u_max + fb.D_d_max == pytest.approx(D0, rel=1e-12)
    assert fb.eps_c == pytest.approx(ref.eps_c, rel=1e-12)
    assert fb.lambda_u == pytest.approx(BETA * KS / T_S, rel=1e-12)
    assert fb.C_u == pytest.approx(C_U * fb.W_u, rel=1e-9)


# --------------------------------------------------------------------------------------------
# LinkModel
# --------------------------------------------------------------------------------------------


def test_link_model_capacity_and_min_bandwidth():
    up = LinkModel(SNR_U, N_BL, E_U, TH_U)
    assert up.capacity(TH_U, 1e6) == pytest.approx(1e6 * C_U, rel=1e-12)
    assert up.min_bandwidth(2e5) == pytest.approx(2e5 / C_U, rel=1e-12)
    paper = LinkModel(SNR_U, N_BL, E_U, TH_U, rate_model="paper")
    w = paper.min_bandwidth(2e5)
    assert paper.capacity(TH_U, w) == pytest.approx(2e5, rel=1e-9)


def test_link_model_replace_does_not_share_cache():
    import dataclasses

    up = LinkModel(SNR_U, N_BL, E_U, TH_U)
    up.capacity(TH_U, 1.0)
    other = dataclasses.replace(up, snr=100.0)
    want = float(effective_capacity(TH_U, 1.0, 100.0, N_BL, E_U))
    assert other.capacity(TH_U, 1.0) == pytest.approx(want, rel=1e-12)


def test_decay_rate_at_the_minimum_bandwidth_is_the_design_theta():
    """At W_u = lambda_u / c_u(theta_u), C_u(theta_u) = lambda_u: theta* is theta_u itself
    (the bracket ends exactly on the root)."""
    up = LinkModel(20.0, 200, 1e-3, 1e-3)
    lam = 280e3
    w = up.min_bandwidth(lam)
    assert up.decay_rate(lam, w) == pytest.approx(1e-3, rel=1e-9)


@pytest.mark.parametrize("sets, broken", [
    ([], []),  # the network-stage optimum keeps every limit
    (['run.mode="open-loop"', "network.uplink.bandwidth=2e6",
      "network.downlink.bandwidth=2e6"], ["W_0"]),  # 4 MHz in a 1.5 MHz band
    (['run.mode="open-loop"', "network.uplink.deadline=5"], ["D_0"]),  # D_c > 0.15 s
    (['run.mode="open-loop"', "network.uplink.bandwidth=5e4"], ["capacity"]),
    (['run.mode="open-loop"', "network.uplink.eps=0.5"], ["eps_max"]),
])
def test_bounds_name_the_limits_a_fixed_allocation_breaks(sets, broken):
    """`cosim bounds`'s `feasible` is the network stage's; `allocation_violates` holds the
    allocation in force to W_0, D_0, eps_max and lambda_i, computed here by hand."""
    from pathlib import Path

    from cosim import bounds, scenario

    table1 = Path(__file__).resolve().parents[1] / "scenarios" / "paper-table1.toml"
    rep = bounds(scenario.load(table1, sets))
    assert rep["feasible"]
    assert rep["allocation_violates"] == broken
    assert ("W_0" in broken) == (rep["W_u"] + rep["W_d"] > rep["W_0"])
    assert ("D_0" in broken) == (rep["D_c_max"] > rep["D_0"])
    assert ("capacity" in broken) == (rep["C_u"] < rep["lambda_u"] or rep["C_d"] < rep["lambda_d"])
    assert ("eps_max" in broken) == (rep["eps_c"] > 0.1)


@pytest.mark.parametrize("sets", [
    [],
    ['run.mode="open-loop"', "network.uplink.bandwidth=4e5", "network.uplink.eps=0.5"],
    ['run.mode="open-loop"', "network.uplink.bandwidth=1.2e5", "network.downlink.eps=1e-3"],
    ['run.mode="open-loop"', "network.uplink.eps=1e-30", "network.downlink.eps=1e-30"],
    ['run.mode="open-loop"', 'network.sharing="shared"', "network.uplink.bandwidth=1e4"],
    ['network.sharing="shared"'],
])
def test_bounds_of_several_loops_name_the_limits_their_allocations_break(sets):
    """The same limits for several loops, by hand from the rows: W_0 for the bandwidths
    summed (FDMA) or the one allocation (shared), D_0, eps_max and capacity per loop (FDMA)
    or against the merged traffic (shared)."""
    from pathlib import Path

    from cosim import bounds, scenario

    factory = Path(__file__).resolve().parents[1] / "scenarios" / "factory.toml"
    rep = bounds(scenario.load(factory, sets))
    rows = rep["loops"]
    if rep["sharing"] == "shared":
        r = rows[0]
        by_hand = ["W_0"] * (r["W_u"] + r["W_d"] > rep["W_0"] * (1 + 1e-9)) \
            + ["D_0"] * (r["D_u_max"] + r["D_d_max"] > rep["D_0"] * (1 + 1e-9)) \
            + ["eps_max"] * (r["eps_c"] > 0.1) \
            + ["capacity"] * (r["C_u"] < rep["lambda_u"] * (1 - 1e-9)
                              or r["C_d"] < rep["lambda_d"] * (1 - 1e-9))
        assert rep["allocation_violates"] == by_hand
        assert all("allocation_violates" not in r for r in rows)
    else:
        for r in rows:
            assert r["allocation_violates"] == (
                ["D_0"] * (r["D_u_max"] + r["D_d_max"] > rep["D_0"] * (1 + 1e-9))
                + ["eps_max"] * (r["eps_c"] > 0.1)
                + ["capacity"] * (r["C_u"] < r["lambda_u"] * (1 - 1e-9)
                                  or r["C_d"] < r["lambda_d"] * (1 - 1e-9))), r["name"]
        used = sum(r["W_u"] + r["W_d"] for r in rows)
        assert ("W_0" in rep["allocation_violates"]) == (used > rep["W_0"] * (1 + 1e-9))
        assert set(rep["allocation_violates"]) - {"W_0"} == {
            v for r in rows for v in r["allocation_violates"]}
    if sets and sets[0] == 'run.mode="open-loop"':
        assert rep["allocation_violates"]  # each case breaks something
    else:  # the network stage's own allocations break nothing
        assert rep["allocation_violates"] == []
