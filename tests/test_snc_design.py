"""The network stage designed with the SNC bound (``network.bound = "snc"``).

Held to the SNC bounds of :mod:`cosim.theory.snc` computed directly (not
through the design's code), to brute-force searches over the design space,
and to the simulation: on the calibrated Fig. 3(a) sweep the SNC design
meets its own eps_u, eps_d, eps_c where the paper's design does not.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cosim import budget, scenario
from cosim.errors import ScenarioError
from cosim.montecarlo.sweep import validate
from cosim.snc_model import snc_link
from cosim.spec import loop_spec
from cosim.theory import knee, max_loops, network_stage
from cosim.theory.snc import Arrivals, frame_service, log_delay_bound

ROOT = Path(__file__).resolve().parents[1]
CAL = ROOT / "scenarios" / "paper-fig3a-ks-calibrated.toml"
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"
JITTER_Q = 1 / 64  # the design's rounding of the downlink's release jitter [T_s]


def _net(path: Path, *over: str):
    return budget.network_model(scenario.load(str(path), ["network.bound=snc", *over]))


def _eps_direct(net, w_u: float, d_u: np.ndarray) -> np.ndarray:
    """eps_c = min(1, eps_u + eps_d) at W_u [Hz] and each D_u [s] (D_d = D_0 - D_u), from the
    SNC bounds directly:
    the batch's last packet on the uplink; one command per round on the downlink, released
    at most max(D_u, T_f,u) after the round's start (rounded up as the design does)."""
    w_d = net.bandwidth_total - w_u
    svc_u, svc_d = frame_service(net.uplink, w_u), frame_service(net.downlink, w_d)
    arr_u = Arrivals("batch", net.beta, float(net.ks), net.period)
    lu = log_delay_bound(arr_u, svc_u, d_u, position=net.ks)
    out = np.empty(d_u.size)
    q = JITTER_Q * net.period
    for i, du in enumerate(d_u):
        jit = math.ceil(max(du, svc_u.frame_time) / q) * q
        arr_d = Arrivals("periodic-jitter", net.horizon * net.gamma, 1.0, net.period, jit)
        ld = float(log_delay_bound(arr_d, svc_d, net.cycle_deadline - du))
        out[i] = min(1.0, math.exp(lu[i]) + math.exp(ld))  # the union bound (no independence)
    return out


def _grid_min_eps_c(net, n_w: int = 12, n_d: int = 40) -> float:
    """Brute force: the least eps_c over a W_u x D_u grid meeting C_i(theta_i) >= lambda_i.

    W_u spans [W_u,min, W_0 - W_d,min] (the rate constraints' own limits); every grid
    row that meets the rate constraints is searched (at least 3 must)."""
    best, rows = 1.0, 0
    w0 = net.bandwidth_total
    lo = net.uplink.min_bandwidth(net.lambda_u)
    hi = w0 - net.downlink.min_bandwidth(net.lambda_d(w0))
    d_u = np.linspace(0, net.cycle_deadline, n_d + 2)[1:-1]
    for w_u in np.linspace(lo, hi, n_w + 2)[1:-1]:
        c_u = net.uplink.design_capacity(w_u)
        c_d = net.downlink.design_capacity(w0 - w_u)
        if c_u < net.lambda_u or c_d < net.lambda_d(w_u):
            continue
        rows += 1
        best = min(best, float(_eps_direct(net, float(w_u), d_u).min()))
    assert rows >= 3
    return best


def test_the_design_eps_are_the_snc_bounds_and_the_constraints_hold():
    net = _net(CAL, "sensing.ks=10")
    a = network_stage(net)
    assert a.feasible
    eps_c = _eps_direct(net, a.W_u, np.array([a.D_u_max]))[0]
    assert a.eps_c == pytest.approx(eps_c, rel=1e-9)
    # the union bound, valid without independence of the links' losses (docs/model.md 2.12)
    assert a.eps_c == pytest.approx(min(1.0, a.eps_u + a.eps_d), rel=1e-12)
    assert a.eps_c - (1 - (1 - a.eps_u) * (1 - a.eps_d)) <= a.eps_u * a.eps_d * (1 + 1e-9)
    assert a.W_u + a.W_d <= net.bandwidth_total * (1 + 1e-12)
    assert a.D_u_max + a.D_d_max <= net.cycle_deadline * (1 + 1e-12)
    assert a.C_u >= a.lambda_u and a.C_d >= a.lambda_d
    # the optimum is no worse than a brute-force grid over the design space
    assert a.eps_c <= _grid_min_eps_c(net) * (1 + 1e-9)


def test_snc_knee_equals_a_brute_force_search():
    net = _net(CAL)
    k = knee(net)
    assert 1 <= k < 17  # the paper's design accepts 17 here
    # every k_s up to the knee is feasible, none above (network stage, one by one)
    feas = {ks: network_stage(net.with_ks(ks)).feasible for ks in range(k - 2, k + 3)}
    assert feas == {ks: ks <= k for ks in feas}
    # at the knee the design's point meets eps_max by the SNC bounds themselves; one sensor
    # more, no point of a W_u x D_u grid does
    at = network_stage(net.with_ks(k))
    assert _eps_direct(net.with_ks(k), at.W_u, np.array([at.D_u_max]))[0] <= net.eps_max
    assert _grid_min_eps_c(net.with_ks(k + 1)) > net.eps_max


def test_snc_max_loops_equals_a_brute_force_search():
    net = _net(TABLE1)
    m = max_loops(net)
    assert m >= 1
    w0 = net.bandwidth_total
    for n in (m - 1, m, m + 1):
        assert network_stage(replace(net, bandwidth_total=w0 / n)).feasible == (n <= m)
    one = replace(net, bandwidth_total=w0 / m)
    a = network_stage(one)
    assert _eps_direct(one, a.W_u, np.array([a.D_u_max]))[0] <= net.eps_max
    assert _grid_min_eps_c(replace(net, bandwidth_total=w0 / (m + 1))) > net.eps_max


@pytest.mark.parametrize("over", [
    [], ["sensing.phase=staggered"],
    ["run.mode=open-loop", "sensing.arrivals=poisson", "sensing.ks=1"],
    ["control.compute_delay=0.002"],
])
def test_design_arrivals_are_the_snc_models(over):
    """The design's arrivals are cosim.snc_model's at the same allocation: the uplink's
    exactly, the downlink's with its jitter rounded up by less than T_s / 64."""
    sc = scenario.load(str(TABLE1), ["network.bound=snc", *over])
    spec = loop_spec(sc)
    net, a = spec.net_model, spec.alloc
    bound = net.bound
    up = bound.link(net, "uplink", a.W_u)
    assert up == snc_link(spec, "uplink")
    resolve = max(a.D_u_max, net.uplink.frame_time(a.W_u))
    arr_d, svc_d = bound.link(net, "downlink", a.W_d, resolve)
    ref_d, ref_svc = snc_link(spec, "downlink")
    assert svc_d == ref_svc
    assert replace(arr_d, jitter=ref_d.jitter) == ref_d
    assert ref_d.jitter <= arr_d.jitter < ref_d.jitter + JITTER_Q * net.period


def test_scenario_key_and_its_contract():
    sc = scenario.load(str(TABLE1))
    assert sc["network"]["bound"] == "effective-capacity"
    assert "bound" not in sc.canonical()["network"]  # the default hashes as before the key
    assert scenario.load(str(TABLE1), ["network.bound=snc"]).digest() != sc.digest()
    assert budget.network_model(sc).bound is None
    for over, key in ((["network.bound=paper"], "network.bound"),
                      (["network.bound=snc", "control.p1=joint"], "network.bound"),
                      (["network.bound=snc", "control.compute_delay=measured"],
                       "network.bound"),
                      (["network.bound=snc", "control.compute_delay=0.001", "edge.cores=1"],
                       "network.bound")):
        with pytest.raises(ScenarioError, match=f"^{key}: "):
            scenario.load(str(TABLE1), over)
    r = subprocess.run([sys.executable, "-m", "cosim", "bounds", str(TABLE1), "--set",
                        "network.bound=sncc"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("cosim: error: network.bound: ")


def test_cosim_bounds_json_keeps_its_keys_and_adds_both_bounds():
    base = budget.bounds_report(scenario.load(str(CAL), ["sensing.ks=10"]))
    rep = budget.bounds_report(scenario.load(str(CAL), ["sensing.ks=10", "network.bound=snc"]))
    assert set(base) == set(rep) and base["bound"] == "effective-capacity"
    sn = rep["snc"]
    assert rep["bound"] == sn["bound"] == "snc"
    net = _net(CAL, "sensing.ks=10")
    for name, eps in (("uplink", rep["eps_u"]), ("downlink", rep["eps_d"])):
        row = sn["links"][name]
        # designed with the SNC: the round loss at D_max is the design's eps_i
        assert row["snc"]["round_loss_at_D_max"] == pytest.approx(eps, rel=1e-9)
        theta = getattr(net, name).theta
        cap = rep["C_u"] if name == "uplink" else rep["C_d"]
        ec = row["effective_capacity"]
        assert ec["at_D_max"] == pytest.approx(math.exp(-theta * cap * row["D_max"]))
        assert ec["delay_at_1e-3"] == pytest.approx(math.log(1e3) / (theta * cap))
        assert row["snc"]["delay_at_1e-3"] < row["snc"]["delay_at_1e-6"]
    assert sn["loop"]["snc"]["eps_c"] == pytest.approx(rep["eps_c"], rel=1e-9)
    assert rep["eps_c"] == pytest.approx(min(1.0, rep["eps_u"] + rep["eps_d"]), rel=1e-12)
    # the paper's path keeps its product form
    assert base["eps_c"] == pytest.approx(1 - (1 - base["eps_u"]) * (1 - base["eps_d"]),
                                          rel=1e-12)
    ec_u = sn["links"]["uplink"]["effective_capacity"]["at_D_max"]
    ec_d = sn["links"]["downlink"]["effective_capacity"]["at_D_max"]
    assert sn["loop"]["effective_capacity"]["eps_c"] == pytest.approx(
        1 - (1 - ec_u) * (1 - ec_d), rel=1e-9)


def test_union_loop_loss_is_min_one_and_the_sum():
    from cosim.theory import log_loop_loss, log_loop_loss_union

    rng = np.random.default_rng(3)
    l_u, l_d = rng.uniform(0, 30, 200), rng.uniform(0, 30, 200)
    l_u[:3], l_d[:3] = [0.0, np.inf, 1e-3], [np.inf, np.inf, 1e-3]
    eu, ed = np.exp(-l_u), np.exp(-l_d)
    union = np.exp(log_loop_loss_union(l_u, l_d))
    prod = np.exp(log_loop_loss(l_u, l_d))
    assert np.allclose(union, np.minimum(1.0, eu + ed), rtol=1e-12, atol=0)
    assert np.all(union >= prod * (1 - 1e-12))
    assert np.all(union - prod <= eu * ed * (1 + 1e-9) + 1e-12 * union)  # rounding of -
    assert union[1] == 0.0 and union[2] == 1.0  # no loss on either link; capped at 1
    # far out: no underflow of the logarithm
    assert log_loop_loss_union(2000.0, 1500.0) == pytest.approx(-1500.0, abs=1e-9)


def _network_verdicts(res: dict) -> list[tuple[int, str, str]]:
    return [(p["overrides"]["sensing.ks"], v["bound"], v["verdict"]) for p in res["points"]
            for v in p["verdicts"] if v["bound"] in ("eps_u", "eps_d", "eps_c")]


def test_the_snc_design_meets_its_targets_on_the_calibrated_sweep(tmp_path):
    """Fig. 3(a) at 110 kHz, open loop on the vector engine (the same packets as the closed
    loop's network), k_s around the knee: no eps verdict of the SNC design is violated where
    it accepts k_s; the paper's design is, at k_s = 16."""
    over = ["run.mode=open-loop", "run.duration=20", "sweep.values=[12, 14, 16]"]
    k = knee(_net(CAL))
    assert k == 16
    res = validate(scenario.load(str(CAL), over + ["network.bound=snc"]), 2,
                   store=str(tmp_path / "snc.sqlite"), engine="vector", seeding="common")
    assert all(p["predicted"]["feasible"] for p in res["points"])
    verdicts = _network_verdicts(res)
    assert len(verdicts) == 9
    assert [v for v in verdicts if v[2] == "violated"] == []
    paper = validate(scenario.load(str(CAL), over), 2, store=str(tmp_path / "ec.sqlite"),
                     engine="vector", seeding="common")
    assert (16, "eps_u", "violated") in _network_verdicts(paper)


def test_cosim_bounds_text_prints_both_bounds():
    r = subprocess.run([sys.executable, "-m", "cosim", "bounds", str(CAL), "--set",
                        "sensing.ks=10"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "exp(-theta C d)" in r.stdout and "SNC" in r.stdout
    assert "delay at 1e-6" in r.stdout
    js = json.loads(subprocess.run([sys.executable, "-m", "cosim", "bounds", str(CAL),
                                    "--json"], capture_output=True, text=True,
                                   cwd=ROOT).stdout)
    assert js["snc"]["links"]["uplink"]["effective_capacity"]["at_D_max"] == pytest.approx(
        js["eps_u"], rel=1e-9)
