"""The lean open-loop SimPy path against the per-step clock: every per-round and per-packet
figure identical.

An open-loop loop without a log evaluates its actuator only at the steps where its choice
can change (cosim.engine.actuator.LazyActuator), draws no sensor noise and puts Poisson
arrivals from callbacks; ``Loop(spec, lean=False)`` runs the original per-step clock
(docs/model.md section 3, Actuator). The two must agree to the bit on the closed rounds
(order, cycle times, first-application times), the delays, the departures, the counts and
the recorded trajectory and commands, for both actuator rules, every arrival pattern, a
short horizon (commands expiring before delivery), heavy load and command limits.
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim import scenario
from cosim.engine.actuator import step_instants
from cosim.engine.loop import Loop
from cosim.spec import loop_spec

OPEN = ['run.mode="open-loop"']
CASES = {
    "sync-buffer": ["run.duration=4", 'control.actuator="buffer"'],
    "sync-fresh": ["run.duration=4", 'control.actuator="fresh-only"', "plant.dt=0.01"],
    "staggered-fresh": ["run.duration=4", 'control.actuator="fresh-only"', "plant.dt=0.01",
                        'sensing.phase="staggered"', "network.uplink.bandwidth=140e3"],
    "heavy-short-horizon": ["run.duration=6", "control.horizon=2", "plant.dt=0.01",
                            'control.actuator="fresh-only"', "network.uplink.bandwidth=130e3"],
    "poisson-fresh": ["run.duration=6", "sensing.ks=1", 'sensing.arrivals="poisson"',
                      "sensing.period=0.004", "plant.dt=0.001", 'control.actuator="fresh-only"',
                      "control.horizon=3"],
    "poisson-buffer-slow-downlink": [
        "run.duration=6", "sensing.ks=1", 'sensing.arrivals="poisson"', "sensing.period=0.01",
        "plant.dt=0.002", "network.downlink.bandwidth=40e3", "network.downlink.deadline=0.01"],
    "limits": ["run.duration=4", "control.u_min=0.5", "control.u_max=2.0"],
    # both links drop, on one frame grid: rounds lost on both links at the same instants
    "poisson-both-drop-one-grid": [
        "run.duration=6", "sensing.ks=1", 'sensing.arrivals="poisson"', "sensing.period=0.001",
        "plant.dt=0.001", "network.uplink.bandwidth=1.5e6", "network.downlink.bandwidth=1.5e6",
        "network.uplink.deadline=0.0004", "network.downlink.deadline=0.0002",
        "network.downlink.snr=3"],
    "sync-both-drop-one-grid": [
        "run.duration=4", "network.uplink.bandwidth=120e3", "network.downlink.bandwidth=120e3",
        "network.uplink.deadline=0.02", "network.downlink.deadline=0.004",
        "network.downlink.snr=1"],
}


def _figures(loop: Loop) -> dict[str, np.ndarray]:
    r = loop.run()
    rd = r.rounds
    out = {"j": rd.j, "cycle_time": rd.cycle_time, "lost": rd.lost, "any_drop": rd.any_drop,
           "t_applied": rd.t_applied, "trajectory": r.trajectory, "commands": r.commands,
           "counts": np.array([[c.arrived, c.delivered, c.dropped, c.queued]
                               for c in r.counts.values()])}
    for k in r.delays:
        out["delay_" + k] = r.delays[k]
        out["depart_" + k] = r.departures[k]
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_lean_matches_per_step_clock(case: str) -> None:
    spec = loop_spec(scenario.load("scenarios/paper-table1.toml", OPEN + CASES[case]))
    lean, full = Loop(spec), Loop(spec, lean=False)
    assert lean.lean and not full.lean
    a, b = _figures(lean), _figures(full)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape, k
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    # first applications exercised; under heavy load with N = 2 every command expires unused
    assert np.isfinite(a["t_applied"]).any() == (case != "heavy-short-horizon")
    assert a["j"].size > 10


def test_step_instants_are_the_clocks() -> None:
    """p_m and a_m as a SimPy process waiting m T_d - now, then the lag, computes them."""
    import simpy

    for dt in (0.05, 0.001, 0.1 / 3):
        lag = 1e-9 * dt
        env, seen = simpy.Environment(), []

        def clock(env=env, seen=seen, dt=dt, lag=lag):
            for m in range(200):
                yield env.timeout(m * dt - env.now)
                p = env.now
                yield env.timeout(lag)
                seen.append((p, env.now))

        env.process(clock())
        env.run()
        p, a = step_instants(199, dt, lag)
        assert np.array_equal(p, [s[0] for s in seen]) and np.array_equal(a, [s[1] for s in seen])
