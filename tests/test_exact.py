"""The exact control stage (cosim.control.exact) against IPOPT (cosim.control.p1).

Over 1000 control problems: random states, committed commands, d, eps_c, noise
variances, slack penalties and active input limits on the AGV and on a 4-state
2-input LTI plant, and the fused estimates of a logged Table I run. On each,
"exact" matches "ipopt": cost within 1e-7 relative, commands within 1e-6, the
same slack (1e-7 absolute or relative). The reference is IPOPT tightened to
tol 1e-12 with bound_relax_factor 0: at its default tol 1e-8 IPOPT relaxes
every bound by about 1e-8, and with a limit active at |X| ~ 100 its slack
(evaluated at its unclipped iterate) is then off by up to ~3e-7 relative
(docs/model.md section 2.10, "Exact control stage").
"""

from __future__ import annotations

import subprocess
import sys
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cosim.control.exact import ExactControlStage
from cosim.control.p1 import ControlStage
from cosim.log import LogReader
from cosim.theory.stability import agv_discrete, lti_discrete

ROOT = Path(__file__).resolve().parents[1]
TIGHT = {"tol": 1e-12, "bound_relax_factor": 0.0}
P = np.diag([1.0, 1.0, 0.1])
R = 0.01


def agv() -> tuple:
    at, bt = agv_discrete(0.125, 0.05, "euler")
    return at, bt, P, R


def lti() -> tuple:
    a = np.array([[0.0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    b = np.array([[0.0, 0], [2, -2], [0, 0], [-2, 6]])
    ad, bd = lti_discrete(a, b, 0.01, "zoh")
    return ad, bd, np.diag([10.0, 1.0, 10.0, 1.0]), np.diag([0.1, 0.1])


def assert_match(ref, got, where: str) -> None:
    du = float(np.max(np.abs(np.asarray(ref.u_sequence) - np.asarray(got.u_sequence))))
    assert du <= 1e-6, (where, "commands", du)
    assert abs(ref.J - got.J) <= 1e-7 * max(abs(ref.J), 1e-300), (where, "J", ref.J, got.J)
    ds = abs(ref.slack - got.slack)
    assert ds <= 1e-7 or ds <= 1e-7 * abs(ref.slack), (where, "slack", ref.slack, got.slack)
    assert got.status == "optimal" and ref.status in ("optimal", "acceptable"), where


def draw(rng: np.random.Generator, scale: np.ndarray, m: int, n: int) -> tuple:
    """(xhat, eps_c, noise_var, d, u_fixed): states from 1e-2 to 1e2 times ``scale``."""
    xh = rng.normal(0.0, scale) * 10.0 ** rng.uniform(-2.0, 2.0)
    d = int(rng.choice([0, 0, 1, 2, 3, n - 1, n]))
    eps = float(rng.choice([0.0, 1e-111, 0.05, 0.3]))
    nv = float(rng.choice([0.0, 0.225, 5.0])) * float(scale[0])
    uf = rng.normal(0.0, 2.0, (d, m)) if m > 1 else rng.normal(0.0, 2.0, d)
    return xh, eps, nv, d, uf


CASES = [
    # (name, plant, stage keywords, problems)
    ("agv", agv, {}, 120),
    ("agv-rho1e3", agv, {"slack_penalty": 1e3}, 120),
    ("agv-box", agv, {"u_min": -2.0, "u_max": 1.5}, 120),
    ("agv-box-rho1e3", agv, {"u_min": -2.0, "u_max": 1.5, "slack_penalty": 1e3}, 100),
    ("agv-rho0-nostab", agv, {"slack_penalty": 0.0, "stability_constraint": False,
                              "u_min": -1.0}, 60),
    ("lti", lti, {}, 100),
    ("lti-rho1e2", lti, {"slack_penalty": 1e2}, 100),
    ("lti-box", lti, {"u_min": [-1.0, -0.5], "u_max": [1.0, 0.5]}, 120),
    ("lti-box-rho1e2", lti, {"u_min": [-1.0, -0.5], "u_max": [1.0, 0.5],
                             "slack_penalty": 1e2}, 100),
]


@pytest.mark.parametrize(("name", "plant", "kw", "count"), CASES, ids=[c[0] for c in CASES])
def test_exact_matches_tightened_ipopt_on_random_problems(name, plant, kw, count):
    at, bt, p, r = plant()
    n = 10
    ref = ControlStage(at, bt, p, r, horizon=n, ipopt_options=TIGHT, **kw)
    ex = ExactControlStage(at, bt, p, r, horizon=n, **kw)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    scale = np.array([60.0, 5.0, 3.0]) if at.shape[0] == 3 else np.ones(4)
    cases: Counter = Counter()
    active = 0
    for i in range(count):
        xh, eps, nv, d, uf = draw(rng, scale, bt.shape[1], n)
        shift = int(rng.integers(1, 3))
        a = ref.solve(xh, eps, nv, d, uf, shift=shift)
        b = ex.solve(xh, eps, nv, d, uf, shift=shift)
        assert_match(a, b, f"{name} #{i} d={d} eps={eps} nv={nv} x={xh}")
        if d < n:
            cases[ex.last_case] += 1
        if ex.bounded:
            u = np.asarray(b.u_sequence).reshape(n, -1)[d:]
            active += int(np.any(np.isclose(u, ex.u_min) | np.isclose(u, ex.u_max)))
    assert sum(cases.values()) > 0.6 * count
    if "box" in name:
        assert active > 0.2 * count, active  # the limits bind often
    if kw.get("stability_constraint", True) and kw.get("slack_penalty", 1.0) > 0:
        assert cases[1] and cases[2] + cases[3], cases  # both sides of the slack seen


def test_the_three_cases_of_the_scalar_step_all_occur_and_match():
    """Small states and large noise: the LQ minimiser violates the inequality, and with
    a large penalty the optimum sits on g = 0 (case 3), for m = 1 and m = 2."""
    for plant, scale in ((agv, np.array([1.0, 0.3, 0.3])), (lti, np.full(4, 0.3))):
        at, bt, p, r = plant()
        seen: Counter = Counter()
        for rho in (1e-2, 1.0, 1e2, 1e4):
            ref = ControlStage(at, bt, p, r, horizon=10, slack_penalty=rho, ipopt_options=TIGHT)
            ex = ExactControlStage(at, bt, p, r, horizon=10, slack_penalty=rho)
            rng = np.random.default_rng(int(rho * 100) + at.shape[0])
            for _ in range(25):
                xh = rng.normal(0.0, scale) * 10.0 ** rng.uniform(-1.0, 1.0)
                nv = float(10.0 ** rng.uniform(-3.0, 0.0))
                a = ref.solve(xh, 0.05, nv)
                b = ex.solve(xh, 0.05, nv)
                assert_match(a, b, f"rho={rho} x={xh} nv={nv}")
                seen[ex.last_case] += 1
        assert seen[1] and seen[2] and seen[3], seen


@pytest.fixture(scope="module")
def table1_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exact") / "t1.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "cosim", "run", "scenarios/paper-table1.toml", "--out",
         str(out), "--set", "run.duration=10.0"],
        capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.parametrize("kw", [{}, {"u_min": -1.5, "u_max": 1.5}], ids=["free", "box"])
def test_exact_matches_ipopt_on_the_estimates_of_a_logged_table1_run(table1_log, kw):
    """The logged /control/p1 estimates in order, with committed commands d = 0..3 taken
    from the previous logged sequence, sigma^2 / n_samples and the logged eps_c."""
    sigma = 1.5  # Table I
    msgs = [m for _, _, m in LogReader(table1_log).messages("/control/p1")
            if m["xhat"] is not None]
    assert len(msgs) >= 150
    at, bt, p, r = agv()
    ref = ControlStage(at, bt, p, r, horizon=10, ipopt_options=TIGHT, **kw)
    ex = ExactControlStage(at, bt, p, r, horizon=10, **kw)
    rng = np.random.default_rng(11)
    prev = np.zeros(10)
    for i, m in enumerate(msgs):
        d = int(rng.integers(0, 4))
        uf = np.concatenate([prev[1:], [0.0]])[:d]
        nv = sigma**2 / m["n_samples"]
        a = ref.solve(m["xhat"], m["eps_c"], nv, d, uf)
        b = ex.solve(m["xhat"], m["eps_c"], nv, d, uf)
        assert_match(a, b, f"logged #{i} d={d}")
        prev = np.asarray(m["u_sequence"], dtype=float)


def test_all_committed_and_non_finite_inputs_behave_as_the_ipopt_stage():
    at, bt, p, r = agv()
    ref = ControlStage(at, bt, p, r, horizon=4)
    ex = ExactControlStage(at, bt, p, r, horizon=4)
    xh = np.array([10.0, 1.0, 0.0])
    a, b = ref.solve(xh, 0.0, 0.1, 4, [1, 2, 3, 4]), ex.solve(xh, 0.0, 0.1, 4, [1, 2, 3, 4])
    assert b.return_status == a.return_status == "all_fixed"
    np.testing.assert_array_equal(a.u_sequence, b.u_sequence)
    assert b.J == pytest.approx(a.J, rel=1e-12) and a.slack == b.slack == 0.0
    a = ref.solve([np.nan, 0, 0], 0.0, 0.1, 1, [0.5])
    b = ex.solve([np.nan, 0, 0], 0.0, 0.1, 1, [0.5])
    assert a.status == b.status == "solver_fallback"
    assert b.return_status == "non_finite_input"
    np.testing.assert_allclose(b.u_sequence, a.u_sequence)


def test_closed_loop_table1_with_the_exact_solver_matches_ipopt():
    """`control.solver = "exact"`: the same run as IPOPT's to IPOPT's tolerance."""
    import json
    out = {}
    for solver in ("ipopt", "exact"):
        proc = subprocess.run(
            [sys.executable, "-m", "cosim", "run", "scenarios/paper-table1.toml", "--json",
             "--no-log", "--set", "run.duration=5.0", "--set", f'control.solver="{solver}"'],
            capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert proc.returncode == 0, proc.stderr
        out[solver] = json.loads(proc.stdout)
    np.testing.assert_allclose(out["exact"]["final_state"], out["ipopt"]["final_state"],
                               rtol=1e-6, atol=1e-6)
