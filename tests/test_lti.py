"""Any linear plant and input limits (docs/model.md section 2.7), against independent truth.

The references here are written in the test: the zero-order hold of a double integrator by
hand, finite-horizon LQR by a backward Riccati recursion, the DARE by scipy, the trace form
of the noise term. P1 runs on the real IPOPT.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from scipy.linalg import expm, solve_discrete_are

from cosim import scenario
from cosim.control.p1 import ControlStage
from cosim.engine.loop import Loop
from cosim.errors import ScenarioError
from cosim.log import LogReader
from cosim.log.schemas import TOPIC_SCHEMAS
from cosim.runner import run_scenario
from cosim.spec import loop_spec
from cosim.theory.stability import agv_discrete, dare_lyapunov, lti_discrete, stability_terms

ROOT = Path(__file__).resolve().parents[1]
ARM = ROOT / "scenarios" / "arm-2input.toml"
CARTPOLE = ROOT / "scenarios" / "cartpole-lti.toml"
AGV = ROOT / "scenarios" / "agv-realistic.toml"
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"
#: the network total [Hz] at which `cosim bounds` predicts eps_c > 0.3 for the cart-pole
CARTPOLE_STARVED_W0 = 2.4e5


def cosim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


def messages(path, topic):
    return [m for _, _, m in LogReader(path).messages(topic)]


def arm_matrices():
    a = np.array([[0.0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    b = np.array([[0.0, 0], [2, -2], [0, 0], [-2, 6]])
    return a, b


def riccati_reference(ad, bd, q, r, s, horizon, x0):
    """Finite-horizon LQR, written here: backward recursion, then the forward rollout."""
    p = s
    gains = []
    for _ in range(horizon):
        k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
        p = q + ad.T @ p @ (ad - bd @ k)
        gains.append(k)
    gains.reverse()
    x, u = np.array(x0, dtype=float), []
    for k in gains:
        u.append(-k @ x)
        x = ad @ x + bd @ u[-1]
    return np.array(u)


# -- discretisation -------------------------------------------------------------------------

@pytest.mark.parametrize("dt", [0.01, 0.05, 0.3])
def test_zoh_of_a_double_integrator_by_hand(dt):
    ad, bd = lti_discrete(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt,
                          "zoh")
    np.testing.assert_allclose(ad, [[1.0, dt], [0.0, 1.0]], rtol=0, atol=1e-14)
    np.testing.assert_allclose(bd, [[dt * dt / 2], [dt]], rtol=1e-12, atol=1e-15)
    ae, be = lti_discrete(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt,
                          "euler")
    np.testing.assert_array_equal(ae, [[1.0, dt], [0.0, 1.0]])
    np.testing.assert_array_equal(be, [[0.0], [dt]])


def test_spec_of_the_arm_is_the_zoh_and_discrete_keys_skip_it():
    spec = loop_spec(scenario.load(ARM))
    a, b = arm_matrices()
    m = np.zeros((6, 6))
    m[:4, :4], m[:4, 4:] = a * 0.01, b * 0.01
    e = expm(m)
    np.testing.assert_allclose(spec.at, e[:4, :4], atol=1e-15)
    np.testing.assert_allclose(spec.bt, e[:4, 4:], atol=1e-15)
    assert spec.inputs == 2 and spec.x0 == (0.5, 0.0, -0.3, 0.0)
    np.testing.assert_array_equal(spec.control.u_max, [5.0, 5.0])
    sc = scenario.from_dict({"plant": {"model": "lti", "Ad": [[1.0, 0.1], [0.0, 1.0]],
                                       "Bd": [0.0, 0.1], "x0": [1.0, 0.0]}})
    sp = loop_spec(sc)
    np.testing.assert_array_equal(sp.at, [[1.0, 0.1], [0.0, 1.0]])
    np.testing.assert_array_equal(sp.bt, [[0.0], [0.1]])
    assert sc.get("plant.discretization") == "zoh" and sp.inputs == 1


# -- the control stage in n states and m inputs ---------------------------------------------

def test_ideal_network_commands_of_a_4_state_2_input_plant_equal_finite_horizon_lqr(tmp_path):
    sc = scenario.load(ARM, ["network.ideal=true", "sensing.sigma=0",
                             "control.stability_constraint=false", "run.duration=1",
                             "control.u_min=-inf", "control.u_max=inf"])
    out = tmp_path / "ideal.mcap"
    run_scenario(sc, out=out)
    a, b = arm_matrices()
    m = np.zeros((6, 6))
    m[:4, :4], m[:4, 4:] = a * 0.01, b * 0.01
    e = expm(m)
    ad, bd = e[:4, :4], e[:4, 4:]
    q, r = np.diag([10.0, 1.0, 10.0, 1.0]), np.diag([0.1, 0.1])
    s = solve_discrete_are(ad, bd, q, r)
    p1 = messages(out, "/control/p1")
    assert len(p1) == 51
    for msg in p1:
        assert msg["eps_c"] == 0.0
        ref = riccati_reference(ad, bd, q, r, s, 20, msg["xhat"])
        assert np.shape(msg["u_sequence"]) == (20, 2)
        np.testing.assert_allclose(msg["u_sequence"], ref, rtol=1e-6, atol=1e-8)


def test_stability_terms_for_m_inputs_equal_the_trace_form():
    rng = np.random.default_rng(3)
    a, b = arm_matrices()
    ad, bd = lti_discrete(a, b, 0.01, "zoh")
    p_l = dare_lyapunov(ad, bd, np.eye(4), np.eye(2))
    for _ in range(20):
        x = rng.normal(size=4) * 3
        xh = x + rng.normal(size=4) * 0.1
        u = rng.normal(size=2)
        nv = 0.01
        f1, f2 = stability_terms(x, xh, u, ad, bd, p_l, nv, x_floor=0.5)
        d = max(xh @ xh, 0.25)
        k = np.outer(u, xh) / d  # the minimum-norm gain
        nxt = ad @ x + bd @ (k @ x)
        trace = nv * np.trace(k.T @ bd.T @ p_l @ bd @ k)
        want = nxt @ p_l @ nxt + trace - (ad @ x) @ p_l @ (ad @ x)
        assert f1 == pytest.approx(want, rel=1e-10, abs=1e-12)
        assert f2 == pytest.approx(x @ p_l @ x - (ad @ x) @ p_l @ (ad @ x), rel=1e-12)
    # one input given as a list of one equals the scalar form
    ad1, bd1 = agv_discrete(0.125, 0.05)
    p1 = dare_lyapunov(ad1, bd1, np.eye(3), 1.0)
    x, xh = x[:3], xh[:3]
    assert stability_terms(x, xh, [0.7], ad1, bd1, p1, 0.01) == pytest.approx(
        stability_terms(x, xh, 0.7, ad1, bd1, p1, 0.01), rel=1e-12)


def test_p1_slack_for_two_inputs_is_theorem_3_at_the_first_free_step():
    a, b = arm_matrices()
    ad, bd = lti_discrete(a, b, 0.01, "zoh")
    q, r = np.diag([10.0, 1.0, 10.0, 1.0]), np.diag([0.1, 0.1])
    stage = ControlStage(ad, bd, q, r, horizon=8, slack_penalty=0.0, x_floor=1.0)
    xh = np.array([0.5, 0.0, -0.3, 0.0])
    res = stage.solve(xh, eps_c=0.05, noise_var=0.04, d=2, u_fixed=[[0.1, -0.2], [0.3, 0.0]])
    assert res.status in ("optimal", "acceptable")
    np.testing.assert_array_equal(res.u_sequence[:2], [[0.1, -0.2], [0.3, 0.0]])
    xd = res.x_pred[2]
    f1, f2 = stability_terms(xd, xd, res.u_sequence[2], ad, bd, stage.p_l, 0.04, 1.0)
    assert res.slack == pytest.approx(max(0.0, 0.95 * f1 - f2), rel=1e-6, abs=1e-9)


def test_box_constraints_keep_free_commands_inside_and_committed_ones_pinned():
    a, b = arm_matrices()
    ad, bd = lti_discrete(a, b, 0.01, "zoh")
    q, r = np.diag([10.0, 1.0, 10.0, 1.0]), np.diag([0.1, 0.1])
    free = ControlStage(ad, bd, q, r, horizon=10, stability_constraint=False)
    box = ControlStage(ad, bd, q, r, horizon=10, stability_constraint=False,
                       u_min=[-1.0, -0.5], u_max=[1.0, 0.5])
    xh = np.array([2.0, 0.0, -1.0, 0.0])
    assert np.max(np.abs(free.solve(xh).u_sequence[:, 0])) > 1.0  # the box binds
    res = box.solve(xh, d=1, u_fixed=[[3.0, -3.0]])
    assert res.status == "optimal"
    np.testing.assert_array_equal(res.u_sequence[0], [3.0, -3.0])  # committed: pinned
    u = res.u_sequence[1:]
    assert np.all(u[:, 0] >= -1.0) and np.all(u[:, 0] <= 1.0)
    assert np.all(u[:, 1] >= -0.5) and np.all(u[:, 1] <= 0.5)
    assert np.isclose(np.max(np.abs(u[:, 0])), 1.0)


def test_infinite_bounds_are_the_unconstrained_p1():
    at, bt = agv_discrete(0.125, 0.05)
    p = np.diag([1.0, 1.0, 0.1])
    a = ControlStage(at, bt, p, 0.01)
    b = ControlStage(at, bt, p, 0.01, u_min=-math.inf, u_max=math.inf)
    for xh in ([100.0, 0.0, 0.0], [3.0, -1.0, 0.5]):
        ra, rb = a.solve(xh, 1e-3, 0.2, d=1, u_fixed=[0.0]), b.solve(xh, 1e-3, 0.2, d=1,
                                                                       u_fixed=[0.0])
        np.testing.assert_array_equal(ra.u_sequence, rb.u_sequence)
        assert ra.J == rb.J and ra.slack == rb.slack


def test_unconstrained_bounds_give_todays_run():
    base = run_scenario(scenario.load(TABLE1, ["run.duration=5"]), out=None)
    same = run_scenario(scenario.load(TABLE1, ["run.duration=5", "control.u_min=-inf",
                                               "control.u_max=inf"]), out=None)
    base.pop("wall_seconds")
    same.pop("wall_seconds")
    assert base == same
    assert scenario.load(TABLE1, ["control.u_max=inf"]).digest() == \
        scenario.load(TABLE1).digest()


# -- input limits in the loop ---------------------------------------------------------------

def test_applied_and_planned_commands_stay_within_the_limits(tmp_path):
    sc = scenario.load(ARM, ["run.duration=1.5", "control.u_min=[-1.5, -2.0]",
                             "control.u_max=[1.5, 2.0]"])
    out = tmp_path / "arm.mcap"
    summary = run_scenario(sc, out=out)
    lo, hi = np.array([-1.5, -2.0]), np.array([1.5, 2.0])
    applied = np.array([m["u"] for m in messages(out, "/plant/state")])
    assert applied.shape[1] == 2
    assert np.all(applied >= lo) and np.all(applied <= hi)
    assert np.any(np.isclose(applied, lo) | np.isclose(applied, hi))  # the limits bind
    for m in messages(out, "/control/p1"):
        if m["u_sequence"] is not None:
            u = np.array(m["u_sequence"])
            assert np.all(u >= lo) and np.all(u <= hi)
    assert summary["p1_status"].get("solver_fallback", 0) == 0


def test_realistic_agv_arrives_with_its_acceleration_limited():
    spec = loop_spec(scenario.load(AGV))
    res = Loop(spec).run()
    assert np.max(np.abs(res.commands)) <= 2.0
    s = res.summary()
    assert 14.0 < s["settling_time"] < 20.0
    assert abs(s["final_state"][0]) < 5.0


# -- the unstable cart-pole over the network ------------------------------------------------

def test_cartpole_settles_over_the_default_network():
    sc = scenario.load(CARTPOLE)
    x0 = np.array(sc.get("plant.x0"))
    s = run_scenario(sc, out=None)
    assert s["loss_rate"] < 0.01
    assert np.linalg.norm(s["final_state"]) < 0.05 * np.linalg.norm(x0)
    assert s["settling_time"] < 4.0


def test_cartpole_falls_where_the_predicted_loop_loss_exceeds_a_third():
    w0 = f"network.bandwidth_total={CARTPOLE_STARVED_W0}"
    r = cosim("bounds", str(CARTPOLE), "--json", "--set", w0)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["eps_c"] > 0.3
    sc = scenario.load(CARTPOLE, [w0])
    s = run_scenario(sc, out=None)
    assert s["loss_rate"] > 0.3
    assert np.linalg.norm(s["final_state"]) > 10 * np.linalg.norm(sc.get("plant.x0"))
    assert math.isnan(s["settling_time"])  # never settles


# -- logs -----------------------------------------------------------------------------------

def test_two_input_log_validates_and_replays(tmp_path):
    out = tmp_path / "arm.mcap"
    run_scenario(scenario.load(ARM, ["run.duration=0.5"]), out=out)
    for topic in ("/plant/state", "/control/p1"):
        msgs = messages(out, topic)
        assert msgs
        for m in msgs:
            Draft202012Validator(TOPIC_SCHEMAS[topic]).validate(m)
    u = messages(out, "/plant/state")[-1]["u"]
    assert isinstance(u, list)
    r = cosim("replay", str(out), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr
    text = cosim("replay", str(out)).stdout  # the command in 4 digits, as the state
    assert f"command u [{', '.join(f'{v:.4g}' for v in u)}]" in text, text


# -- validation -----------------------------------------------------------------------------

LTI = {"model": "lti", "A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "x0": [1.0, 0.0]}


@pytest.mark.parametrize(
    ("plant", "control", "needle"),
    [
        ({"A": [[0.0, 1.0]]}, {}, "plant.A"),                      # not square
        ({"B": [[0.0], [1.0], [2.0]]}, {}, "plant.B"),             # rows != n
        ({"A": [[0.0, math.nan], [0.0, 0.0]]}, {}, "plant.A"),     # non-finite
        ({"B": [[0.0], [math.inf]]}, {}, "plant.B"),
        ({"Ad": [[1.0, 0.1], [0.0, 1.0]]}, {}, "plant.Ad"),        # A and Ad both
        ({"x0": [1.0, 0.0, 0.0]}, {}, "plant.x0"),                 # x0 of length != n
        ({}, {"P": [1.0, 1.0, 0.1]}, "control.P"),                 # P of the AGV's size
        ({}, {"u_min": 1.0, "u_max": -1.0}, "control.u_min"),      # u_min > u_max
        ({}, {"u_max": [1.0, 2.0]}, "control.u_max"),              # not m entries
        ({}, {"p1": "joint"}, "control.p1"),
        ({"A": [[0.0, 0.0], [0.0, 1.0]]}, {}, "plant.A"),          # not stabilisable
    ],
)
def test_bad_lti_input_names_the_key(plant, control, needle):
    with pytest.raises(ScenarioError) as exc:
        scenario.from_dict({"plant": {**LTI, **plant}, "control": control})
    assert str(exc.value).startswith(needle), str(exc.value)


def test_no_x0_and_agv_matrices_are_errors():
    with pytest.raises(ScenarioError, match="^plant.x0"):
        scenario.from_dict({"plant": {k: v for k, v in LTI.items() if k != "x0"}})
    with pytest.raises(ScenarioError, match="^plant.A"):
        scenario.from_dict({"plant": {"A": [[1.0]]}})
    with pytest.raises(ScenarioError, match="^control.R"):
        scenario.from_dict({"plant": {**LTI, "B": [[0.0, 1.0], [1.0, 0.0]]},
                            "control": {"R": [[1.0, 2.0], [2.0, 1.0]]}})


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        (["plant.A=[[1.0, 0.0], [0.0, 1.0]]", "plant.B=[[1.0], [0.0]]"], "plant.A"),
        (["plant.Ad=[[1.0, 0.0], [0.0, 1.0]]"], "plant.Ad"),
        (["plant.B=[[0.0], [nan]]"], "plant.B"),
    ],
)
def test_cli_exits_2_naming_the_key(tmp_path, sets, needle):
    f = tmp_path / "lti.toml"
    f.write_text('[plant]\nmodel = "lti"\nA = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0], [1.0]]\n'
                 "x0 = [1.0, 0.0]\n")
    args = [x for s in sets for x in ("--set", s)]
    r = cosim("bounds", str(f), *args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_validate_reports_the_starved_cartpole_falling(tmp_path):
    """Issue 10: where the predicted eps_c exceeds ~0.3 the pole falls, and validate says so."""
    import cosim

    cart = str(Path(__file__).resolve().parents[1] / "scenarios" / "cartpole-lti.toml")
    store = tmp_path / "cp.sqlite"
    fine = cosim.validate(cart, reps=1, workers=1, store=store)["points"][0]
    sc = cosim.load_scenario(cart, {"network.bandwidth_total": 240e3})
    bad = cosim.validate(sc, reps=1, workers=1, store=store)["points"][0]
    assert fine["measured"]["control"]["settled_share"] == 1.0
    assert bad["predicted"]["eps_c"] > 0.3
    assert bad["measured"]["control"]["settled_share"] == 0.0
    assert bad["measured"]["control"]["final_error_max"] > 1e3 * \
        fine["measured"]["control"]["final_error_max"]
    verdict = {v["bound"]: v for v in bad["verdicts"] if v.get("link") is None}
    assert verdict["round_loss"]["measured"] > 0.3
    assert verdict["round_loss"]["verdict"] != "holds"
