"""The closed loop against independent truth: LQR by Riccati, the model, the estimator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from cosim import scenario
from cosim.control.lqr import finite_horizon_lqr
from cosim.engine.loop import Loop
from cosim.log import LogReader
from cosim.round import Round
from cosim.runner import run_scenario
from cosim.spec import loop_spec
from cosim.theory import agv_discrete, dare_lyapunov

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"
TOPICS = ("/plant/state", "/sensing/sample", "/net/uplink/packet", "/net/downlink/packet",
          "/control/p1", "/loop/cycle")


def messages(path, topic):
    return [m for _, _, m in LogReader(path).messages(topic)]


@pytest.fixture(scope="module")
def table1_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("t1") / "table1.mcap"
    summary = run_scenario(scenario.load(TABLE1), out=out)
    return summary, out


def test_ideal_network_commands_equal_finite_horizon_lqr(tmp_path):
    sc = scenario.load(TABLE1, ["network.ideal=true", "sensing.sigma=0",
                                "control.stability_constraint=false", "run.duration=3"])
    out = tmp_path / "ideal.mcap"
    run_scenario(sc, out=out)
    at, bt = agv_discrete(0.125, 0.05)
    p = np.diag([1.0, 1.0, 0.1])
    s = dare_lyapunov(at, bt, p, 0.01)
    p1 = messages(out, "/control/p1")
    assert len(p1) == 61
    for m in p1:
        assert m["eps_c"] == 0.0
        ref = finite_horizon_lqr(at, bt, p, 0.01, s, 10, np.array(m["xhat"])).u
        np.testing.assert_allclose(m["u_sequence"], ref, rtol=1e-6, atol=1e-8)


def test_perfect_sensing_no_loss_plant_follows_the_prediction(tmp_path):
    sc = scenario.load(TABLE1, ["network.ideal=true", "sensing.sigma=0", "run.duration=3"])
    out = tmp_path / "pred.mcap"
    run_scenario(sc, out=out)
    at, bt = agv_discrete(0.125, 0.05)
    states = messages(out, "/plant/state")
    p1 = {m["round"]: m for m in messages(out, "/control/p1")}
    for m, st in enumerate(states[:-1]):
        # the fused estimate is the true state, and the first command is applied at once
        np.testing.assert_allclose(p1[m]["xhat"], st["x"], atol=1e-12)
        assert st["u"] == pytest.approx(p1[m]["u_sequence"][0], abs=1e-12)
        pred = at @ np.array(st["x"]) + bt[:, 0] * st["u"]
        np.testing.assert_allclose(states[m + 1]["x"], pred, rtol=1e-12, atol=1e-12)


def test_estimator_error_variance_is_sigma2_over_ks(tmp_path):
    ks, sigma = 5, 1.5
    sc = scenario.load(TABLE1, ["network.ideal=true", f"sensing.ks={ks}",
                                f"sensing.sigma={sigma}", "run.duration=20"])
    out = tmp_path / "est.mcap"
    run_scenario(sc, out=out)
    x = {round(m["t"] / 0.05): m["x"] for m in messages(out, "/plant/state")}
    err = np.array([np.array(m["xhat"]) - x[m["round"]] for m in messages(out, "/control/p1")])
    dof = err.size
    var = sigma**2 / ks
    chi2 = float((err**2).sum() / var)
    # chi-square with dof degrees of freedom, two-sided 99.9 %
    assert stats.chi2.ppf(0.0005, dof) < chi2 < stats.chi2.ppf(0.9995, dof)


def _round(j: int, m: int, t_delivered: float, n: int = 10) -> Round:
    r = Round(j, j * 0.05, m, 1)
    r.u_sequence = [100.0 * j + k for k in range(n)]
    r.t_delivered = t_delivered
    return r


@pytest.mark.parametrize(
    ("actuator", "t_delivered", "step", "expected"),
    [
        ("fresh-only", 0.057, 2, 2.0),   # cycle time 57 ms > T_d: index 2 at step 2
        ("fresh-only", 0.057, 1, 0.0),   # not yet delivered at step 1: eta = 0
        ("fresh-only", 0.057, 3, 0.0),   # covers only r = 1 step: U = 0 afterwards
        ("fresh-only", 0.050, 1, 1.0),   # a delivery at a step's instant counts for it
        ("buffer", 0.057, 3, 3.0),       # the buffer keeps using the sequence
        ("buffer", 0.057, 10, 0.0),      # past the horizon: U = 0
    ],
)
def test_actuator_picks_the_command_of_the_cycle_time(actuator, t_delivered, step, expected):
    sc = scenario.load(TABLE1, [f"control.actuator={actuator}", "run.mode=open-loop"])
    loop = Loop(loop_spec(sc))
    loop.delivered_rounds = [_round(0, 0, t_delivered)]
    # steps before the delivery see nothing (the loop only lists delivered rounds)
    if step * 0.05 < t_delivered - 1e-12:
        loop.delivered_rounds = []
    assert loop._actuate(step) == expected


def test_actuator_newest_round_wins():
    sc = scenario.load(TABLE1, ["control.actuator=buffer", "run.mode=open-loop"])
    loop = Loop(loop_spec(sc))
    loop.delivered_rounds = [_round(0, 0, 0.01), _round(1, 1, 0.06)]
    assert loop._actuate(2) == 101.0


def _fresh_only_reference(states, downlink, p1, dt=0.05, horizon=10):
    """A second implementation of the paper's eta model: each delivered round covers the
    single step at or after its delivery (T_s = T_d); uncovered steps apply U = 0."""
    seqs = {m["round"]: m["u_sequence"] for m in p1 if m["u_sequence"] is not None}
    cover: dict[int, int] = {}
    for pkt in downlink:
        if pkt["dropped"]:
            continue
        m0 = math.ceil(pkt["t_depart"] / dt - 1e-9)
        j = pkt["round"]
        if cover.get(m0, -1) < j:
            cover[m0] = j
    out = []
    for m in range(len(states)):
        j = cover.get(m)
        out.append(0.0 if j is None or m - j >= horizon else seqs[j][m - j])
    return out


def test_fresh_only_losses_apply_zero_command(tmp_path):
    sc = scenario.load(TABLE1, ["network.bandwidth_total=110e3", "sensing.ks=17",
                                "run.duration=6"])
    out = tmp_path / "lossy.mcap"
    run_scenario(sc, out=out)
    states = messages(out, "/plant/state")
    ref = _fresh_only_reference(states, messages(out, "/net/downlink/packet"),
                                messages(out, "/control/p1"))
    got = [s["u"] for s in states]
    assert got == pytest.approx(ref, abs=1e-12)
    assert sum(1 for u in got if u == 0.0) > 0  # some steps had no command (eta = 0)


def test_default_scenario_converges_and_logs_every_topic(table1_run):
    summary, out = table1_run
    states = messages(out, "/plant/state")
    late = [abs(s["x"][0]) for s in states if s["t"] >= 10.0]
    assert max(late) < 3.0
    assert abs(summary["final_state"][0]) < 1.0
    topics = {t for t, _, _ in LogReader(out).messages()}
    assert set(TOPICS) <= topics
    assert summary["p1_status"].get("optimal", 0) + summary["p1_status"].get("acceptable", 0) \
        >= 395


def test_past_the_knee_runs_with_fallback_and_more_losses():
    good = run_scenario(scenario.load(TABLE1, ["run.duration=5"]))
    bad = run_scenario(scenario.load(TABLE1, ["network.bandwidth_total=50e3",
                                              "run.duration=5"]))
    assert set(bad["p1_status"]) <= {"infeasible_fallback", "skipped"}
    assert bad["p1_status"]["infeasible_fallback"] > 90
    assert bad["links"]["uplink"]["drop_rate"] > 0.2 > good["links"]["uplink"]["drop_rate"]
    assert bad["cycle_time_p50"] > 5 * good["cycle_time_p50"]


def test_joint_p1_is_feasible_but_degenerate(tmp_path):
    """The paper's single NLP: every cycle's allocation satisfies the network constraints,
    but eps_c is far above the two-stage optimum (J is flat in W and l)."""
    out = tmp_path / "joint.mcap"
    s = run_scenario(scenario.load(TABLE1, ["control.p1=joint", "run.duration=2"]), out=out)
    assert set(s["p1_status"]) <= {"optimal", "acceptable"}
    p1 = [m for m in messages(out, "/control/p1") if m["u_sequence"] is not None]
    for m in p1:
        assert m["W_u"] + m["W_d"] <= 1.5e6 * (1 + 1e-6)
        assert m["D_u_max"] + m["D_d_max"] <= 0.15 * (1 + 1e-6)
        assert m["eps_c"] <= 0.1
        assert m["W_u"] * 3.2129 >= 200e3 * (1 - 1e-6)
    two_stage_eps = s["predicted"]["eps_c"]
    assert min(m["eps_c"] for m in p1) > 1e50 * two_stage_eps


def test_constant_compute_delay_adds_to_the_cycle_time():
    """Over an ideal network the cycle time is exactly the simulated solve time."""
    s = run_scenario(scenario.load(TABLE1, ["network.ideal=true", "control.compute_delay=0.02",
                                            "run.duration=2"]))
    assert s["cycle_time_p50"] == pytest.approx(0.02, abs=1e-12)
    assert s["cycle_time_max"] == pytest.approx(0.02, abs=1e-12)


def test_kalman_estimator_beats_the_sample_mean(tmp_path):
    """Using the model between rounds, the Kalman estimate's error is below sigma^2/k_s."""
    errs = {}
    for est in ("ml", "kalman"):
        out = tmp_path / f"{est}.mcap"
        run_scenario(scenario.load(TABLE1, ["network.ideal=true", "sensing.ks=2",
                                            f"sensing.estimator={est}", "run.duration=20"]),
                     out=out)
        x = {round(m["t"] / 0.05): m["x"] for m in messages(out, "/plant/state")}
        e = [np.array(m["xhat"]) - x[m["round"]] for m in messages(out, "/control/p1")
             if m["round"] >= 40]
        errs[est] = float(np.mean(np.square(e)))
    assert errs["ml"] == pytest.approx(1.5**2 / 2, rel=0.15)
    assert errs["kalman"] < 0.7 * errs["ml"]


def test_staggered_sensors_sample_the_current_plant_step(tmp_path):
    """Sensor i samples at t_j + i T_s / k_s the state of the current plant step (sigma = 0);
    the times are computed from integer indices so that none falls a hair before its step."""
    out = tmp_path / "stag.mcap"
    run_scenario(scenario.load(TABLE1, ["network.ideal=true", "sensing.sigma=0",
                                        "sensing.phase=staggered", "sensing.period=0.1",
                                        "sensing.ks=4", "run.duration=4"]), out=out)
    states = [m["x"] for m in messages(out, "/plant/state")]
    for m in messages(out, "/sensing/sample"):
        step = math.floor(m["t"] / 0.05 + 1e-9)
        assert m["y"] == states[step], (m["round"], m["sensor"], m["t"])


def test_a_delivery_on_the_step_grid_counts_for_that_step():
    """Frames of 1/300 s meet the 50 ms step grid; a command whose float delivery time lands
    a hair after m T_d is still applied at step m (docs/model.md: a delivery at a step's instant
    counts for it)."""
    for actuator in ("fresh-only", "buffer"):
        sc = scenario.from_dict({
            "run": {"duration": 10.0, "seed": 3, "mode": "open-loop"},
            "sensing": {"ks": 1},
            "control": {"command_bits": 1.0, "actuator": actuator},
            "network": {"fading": "awgn",
                        "uplink": {"bandwidth": 1e6, "deadline": 1.0},
                        "downlink": {"bandwidth": 6e4, "deadline": 1.0}}})
        loop = Loop(loop_spec(sc))
        bits = loop.downlink.frames.mean_bits()
        sc = sc.with_overrides({"control.command_bits": 13.5 * bits / 10})
        loop = Loop(loop_spec(sc))
        delivered: list[Round] = []
        depart = loop.downlink.on_depart

        def spy(p, t, dropped, depart=depart, delivered=delivered):
            depart(p, t, dropped)
            if not dropped:
                delivered.append(p.meta)

        loop.downlink.on_depart = spy
        loop.run()
        on_grid = [r for r in delivered
                   if abs(r.t_delivered / 0.05 - round(r.t_delivered / 0.05)) < 1e-9]
        assert len(on_grid) > 50
        for r in on_grid:
            assert r.t_applied is not None and abs(r.t_applied - r.t_delivered) < 1e-9, r.j


def test_no_feasible_ks_still_runs_with_a_fallback():
    """Even k_s = 1 overloads W_0: W_0 is split in proportion to the needs, the loop runs."""
    s = run_scenario(scenario.load(TABLE1, ["sensing.packet_bits=1e6", "sensing.ks=1",
                                            "run.duration=2"]))
    assert s["predicted"]["allocation"] == "infeasible_fallback"
    assert s["predicted"]["W_u"] + s["predicted"]["W_d"] == pytest.approx(1.5e6)
    assert s["links"]["uplink"]["dropped"] > 0
