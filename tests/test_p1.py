"""Tests of the control stage of P1 (cosim.control.p1) against independent references.

References: the backward-Riccati finite-horizon LQR (cosim.control.lqr) for
the unconstrained problem, and cosim.theory.stability.stability_terms for the
slack of Theorem 3 (docs/model.md section 2, "P1" and "Which commands are free").
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from cosim.control.lqr import finite_horizon_lqr
from cosim.control.p1 import ControlStage
from cosim.theory.stability import agv_discrete, dare_lyapunov, lqr_gain, stability_terms

N = 10
P = np.diag([1.0, 1.0, 0.1])
R = 0.01
NOISE_VAR = 1.5**2 / 10  # sigma^2 / n at Table I values
X_INI = np.array([100.0, 0.0, 0.0])


def plant(disc: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    at, bt = agv_discrete(0.125, 0.05, disc)
    return at, bt, dare_lyapunov(at, bt, P, R)


@pytest.fixture(scope="module", params=["euler", "zoh"])
def unconstrained(request):
    at, bt, s = plant(request.param)
    return at, bt, s, ControlStage(at, bt, P, R, s, horizon=N, stability_constraint=False)


@pytest.fixture(scope="module")
def euler():
    return plant("euler")


@pytest.fixture(scope="module")
def constrained(euler):
    at, bt, s = euler
    return ControlStage(at, bt, P, R, s, horizon=N, stability_constraint=True)


def states(seed: int = 7, k: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [X_INI] + [rng.normal(0.0, [30.0, 5.0, 2.0]) for _ in range(k)]


def assert_close_rel(a, b, rtol=1e-6):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(1.0, float(np.max(np.abs(b))))
    assert np.max(np.abs(a - b)) <= rtol * scale, (a, b)


# ---------------------------------------------------------------- unconstrained = LQR
@pytest.mark.parametrize("eps_c", [0.0, 0.3])
def test_unconstrained_equals_finite_horizon_lqr(unconstrained, eps_c):
    at, bt, s, cs = unconstrained
    for x in states():
        cs.reset()
        res = cs.solve(x, eps_c=eps_c, noise_var=NOISE_VAR, d=0)
        ref = finite_horizon_lqr(at, bt, P, R, s, N, x, eps_c=eps_c)
        assert res.status == "optimal"
        assert res.u_sequence.shape == (N,)
        assert_close_rel(res.u_sequence, ref.u)
        assert res.J == pytest.approx(ref.cost, rel=1e-9)
        assert res.slack == 0.0
        assert_close_rel(res.x_pred, ref.x)


def test_unconstrained_nondare_terminal_weight(euler):
    """S = 10 P: the LQR guess is not optimal, so IPOPT really has to iterate."""
    at, bt, _ = euler
    cs = ControlStage(at, bt, P, R, 10 * P, horizon=N, stability_constraint=False)
    for x in states(seed=11):
        for eps_c in (0.0, 0.3):
            res = cs.solve(x, eps_c=eps_c)
            ref = finite_horizon_lqr(at, bt, P, R, 10 * P, N, x, eps_c=eps_c)
            assert res.status == "optimal"
            assert_close_rel(res.u_sequence, ref.u)


def test_fixed_commands_then_lqr_of_the_rest(unconstrained):
    at, bt, s, cs = unconstrained
    d = 3
    u_fixed = np.array([50.0, -20.0, 10.0, 99.0, 99.0])  # entries k >= d are ignored
    for eps_c in (0.0, 0.3):
        for x in states(seed=3, k=2):
            res = cs.solve(x, eps_c=eps_c, d=d, u_fixed=u_fixed)
            assert res.status == "optimal"
            assert np.array_equal(res.u_sequence[:d], u_fixed[:d])
            # The state after the fixed commands, by hand.
            xd = np.asarray(x, float)
            for k in range(d):
                xd = at @ xd + (1 - eps_c) * bt[:, 0] * u_fixed[k]
            ref = finite_horizon_lqr(at, bt, P, R, s, N - d, xd, eps_c=eps_c)
            assert_close_rel(res.u_sequence[d:], ref.u)
            assert_close_rel(res.x_pred[d], xd)


def test_all_commands_fixed(unconstrained):
    _, _, _, cs = unconstrained
    u_fixed = np.arange(N, dtype=float)
    res = cs.solve(X_INI, d=N, u_fixed=u_fixed)
    assert res.status == "optimal" and res.iterations == 0
    assert np.array_equal(res.u_sequence, u_fixed)


@settings(max_examples=40, deadline=None)
@given(
    x=st.tuples(*[st.floats(-200, 200) for _ in range(3)]),
    eps_c=st.floats(0.0, 0.9),
    d=st.integers(0, N - 1),
)
def test_property_unconstrained_matches_riccati(x, eps_c, d):
    at, bt, s = plant("euler")
    cs = _shared_unconstrained(at, bt, s)
    u_fixed = np.linspace(-5.0, 5.0, N)
    res = cs.solve(np.array(x), eps_c=eps_c, d=d, u_fixed=u_fixed)
    assert res.status == "optimal"
    assert np.array_equal(res.u_sequence[:d], u_fixed[:d])
    ref = finite_horizon_lqr(at, bt, P, R, s, N - d, res.x_pred[d], eps_c=eps_c)
    assert_close_rel(res.u_sequence[d:], ref.u, rtol=1e-6)


_CACHE: dict[str, ControlStage] = {}


def _shared_unconstrained(at, bt, s) -> ControlStage:
    if "cs" not in _CACHE:
        _CACHE["cs"] = ControlStage(at, bt, P, R, s, horizon=N, stability_constraint=False)
    return _CACHE["cs"]


# ---------------------------------------------------------------- stability slack
def independent_slack(res, d, at, bt, p_l, eps_c, noise_var, x_floor=1.0) -> float:
    xd = res.x_pred[d]
    f1, f2 = stability_terms(xd, xd, res.u_sequence[d], at, bt, p_l, noise_var, x_floor)
    return max(0.0, (1 - eps_c) * f1 - f2)


@pytest.mark.parametrize("d", [0, 2])
@pytest.mark.parametrize("eps_c", [0.0, 0.05])
def test_slack_is_theorem3_at_first_free_step(euler, constrained, d, eps_c):
    at, bt, p_l = euler
    cs = constrained
    rng = np.random.default_rng(5)
    u_fixed = rng.normal(0.0, 20.0, N)
    xs = states(seed=5, k=3) + [np.array([0.0, 0.3, 0.0]), np.array([0.2, -0.4, 0.1])]
    for x in xs:
        res = cs.solve(x, eps_c=eps_c, noise_var=NOISE_VAR, d=d, u_fixed=u_fixed)
        assert res.status in ("optimal", "acceptable")
        assert np.array_equal(res.u_sequence[:d], u_fixed[:d])
        ref = independent_slack(res, d, at, bt, p_l, eps_c, NOISE_VAR)
        assert res.slack >= 0.0
        assert res.slack == pytest.approx(ref, rel=1e-9, abs=1e-9)
        # The optimum is no worse than the unconstrained LQR sequence with its own slack.
        lqr = finite_horizon_lqr(at, bt, P, R, p_l, N - d, res.x_pred[d], eps_c=eps_c)
        u_alt = res.u_sequence.copy()
        u_alt[d:] = lqr.u
        x_alt = cs.predict(np.asarray(x, float), u_alt, eps_c)
        f1, f2 = stability_terms(x_alt[d], x_alt[d], u_alt[d], at, bt, p_l, NOISE_VAR, 1.0)
        j_alt = sum(x_alt[t] @ P @ x_alt[t] + R * u_alt[t] ** 2 for t in range(N))
        j_alt += x_alt[N] @ p_l @ x_alt[N]
        obj_alt = j_alt + cs.slack_penalty * max(0.0, (1 - eps_c) * f1 - f2)
        obj = res.J + cs.slack_penalty * res.slack
        assert obj <= obj_alt * (1 + 1e-9) + 1e-9


def test_slack_positive_near_zero_with_noise(euler, constrained):
    """At X_hat = [0, 0.3, 0] no command satisfies (1-eps_c) F1 <= F2: the slack is forced."""
    at, bt, p_l = euler
    x = np.array([0.0, 0.3, 0.0])

    def gap(u):
        f1, f2 = stability_terms(x, x, u, at, bt, p_l, NOISE_VAR, 1.0)
        return f1 - f2

    floor = minimize_scalar(gap).fun
    assert floor > 0.05  # the noise term keeps F1 > F2 for every command
    constrained.reset()
    res = constrained.solve(x, eps_c=0.0, noise_var=NOISE_VAR, d=0)
    assert res.status in ("optimal", "acceptable")
    assert res.slack >= floor - 1e-9
    assert res.slack > 0.0
    # Without noise the same state admits a command with F1 <= F2 on its own.
    res0 = constrained.solve(x, eps_c=0.0, noise_var=0.0, d=0, shift=0)
    assert res0.status in ("optimal", "acceptable")
    assert res0.slack < res.slack


def test_loop_never_stops_on_slack(euler, constrained):
    """A noisy receding-horizon loop near the origin: every solve succeeds."""
    at, bt, _ = euler
    rng = np.random.default_rng(2)
    constrained.reset()
    x = np.array([1.0, 0.5, 0.0])
    slacks = []
    for _ in range(30):
        xhat = x + rng.normal(0.0, np.sqrt(NOISE_VAR), 3)
        res = constrained.solve(xhat, eps_c=1e-3, noise_var=NOISE_VAR)
        assert res.status in ("optimal", "acceptable")
        assert np.all(np.isfinite(res.u_sequence))
        slacks.append(res.slack)
        x = at @ x + bt[:, 0] * res.u_sequence[0]
    assert max(slacks) > 0.0


# ---------------------------------------------------------------- warm start
@pytest.mark.parametrize("seed", [None, 0, 1, 2])
def test_warm_start_reduces_iterations(euler, seed):
    """Warm starts save at least a fifth of IPOPT's iterations over a 40-cycle approach.

    Measured: warm / cold = 0.53 on the noise-free approach from X_ini and 0.63-0.65
    with estimation noise (seeds 0-9), so the 0.8 margin holds with room; a warm start
    switched off gives 1.0.
    """
    at, bt, s = euler
    totals = {}
    for warm in (True, False):
        cs = ControlStage(at, bt, P, R, s, horizon=N, stability_constraint=True,
                          warm_start=warm)
        rng = None if seed is None else np.random.default_rng(seed)
        x = X_INI.copy()
        it = 0
        for _ in range(40):
            xhat = x if rng is None else x + rng.normal(0.0, np.sqrt(NOISE_VAR), 3)
            res = cs.solve(xhat, eps_c=1e-111, noise_var=NOISE_VAR, shift=1)
            assert res.status in ("optimal", "acceptable")
            it += res.iterations
            x = at @ x + bt[:, 0] * res.u_sequence[0]
        totals[warm] = it
    assert totals[True] <= 0.8 * totals[False], totals


# ---------------------------------------------------------------- failure path
def test_solver_failure_gives_lqr_fallback(euler):
    at, bt, s = euler
    cs = ControlStage(at, bt, P, R, s, horizon=N, stability_constraint=True,
                      ipopt_options={"max_iter": 0})
    res = cs.solve(X_INI, eps_c=0.0, noise_var=NOISE_VAR)
    assert res.status == "solver_fallback"
    assert np.all(np.isfinite(res.u_sequence)) and res.u_sequence.shape == (N,)
    # No previous sequence: the fallback is the LQR command on the predicted state.
    k = lqr_gain(at, bt, s, R).reshape(3)
    x = X_INI.copy()
    for t in range(N):
        assert res.u_sequence[t] == pytest.approx(-k @ x, rel=1e-12, abs=1e-12)
        x = at @ x + bt[:, 0] * res.u_sequence[t]
    assert np.isfinite(res.J) and res.slack >= 0.0


def test_nan_estimate_gives_shifted_fallback(euler, constrained):
    at, bt, s = euler
    constrained.reset()
    first = constrained.solve(X_INI, eps_c=0.0, noise_var=NOISE_VAR)
    assert first.status == "optimal"
    res = constrained.solve([np.nan, 0.0, 0.0], eps_c=0.0, noise_var=NOISE_VAR, shift=1)
    assert res.status == "solver_fallback"
    assert np.all(np.isfinite(res.u_sequence))
    assert np.array_equal(res.u_sequence[:-1], first.u_sequence[1:])
    k = lqr_gain(at, bt, s, R).reshape(3)
    assert res.u_sequence[-1] == pytest.approx(-k @ first.x_pred[N], rel=1e-9)
    # The next good estimate solves normally again.
    nxt = constrained.solve(X_INI, eps_c=0.0, noise_var=NOISE_VAR, shift=0)
    assert nxt.status == "optimal"


def test_rejects_bad_construction(euler):
    at, bt, s = euler
    with pytest.raises(ValueError):
        ControlStage(at, bt, P, R, s, horizon=0)
    with pytest.raises(ValueError):
        ControlStage(at, bt, P, R, s, x_floor=0.0)
    with pytest.raises(ValueError):
        ControlStage(at, bt, P, -1.0, s)
