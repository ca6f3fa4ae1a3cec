"""Shared links (``network.sharing = "shared"``) and a shared edge server (``[edge] cores``)."""

from __future__ import annotations

import json
import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import simpy
from support import without_wall

import cosim
from cosim import scenario
from cosim.budget import network_model, shared_model
from cosim.engine import EngineError, check
from cosim.engine.cell import Cell
from cosim.errors import ScenarioError
from cosim.log.reader import LogReader
from cosim.network.packet import Packet
from cosim.network.server import ServerLink
from cosim.runner import verify_log
from cosim.spec import loop_specs
from cosim.theory import network_stage

ROOT = Path(__file__).resolve().parents[1]

#: M Poisson loops (k_s = 1) on one exponential uplink and downlink, open loop, no deadlines
POISSON = {
    "run": {"mode": "open-loop", "duration": 20.0, "seed": 3},
    "sensing": {"ks": 1, "arrivals": "poisson", "period": 0.05},
    "network": {"sharing": "shared",
                "uplink": {"service": "exponential", "mu": 100.0, "deadline": "inf"},
                "downlink": {"service": "exponential", "mu": 150.0, "deadline": "inf"}},
    "loops": [{"name": "m", "count": 3}],
}

#: two AGVs and a sparse one on one fading uplink and downlink (closed loop): a band so
#: tight that the later packets of each synchronous batch miss their deadline
FADING = {
    "run": {"duration": 1.5, "seed": 5},
    "network": {"sharing": "shared", "bandwidth_total": 1.5e5},
    "loops": [{"name": "agv", "count": 2}, {"name": "sparse", "sensing": {"ks": 2}}],
}


no_wall = partial(without_wall, drop=("log",))


def restrict(d, like):
    """``d`` cut to the keys of ``like``, recursively."""
    if isinstance(like, dict):
        return {k: restrict(d[k], v) for k, v in like.items()}
    return d


def packets(path: Path, topic: str) -> list[dict]:
    return [m for t, _, m in LogReader(str(path)).messages() if t == topic]


def merged_queue(puts: list[tuple[float, float]], spec_link) -> list[float]:
    """Delays of one exponential FIFO server fed the merged stream ``puts`` = [(t, bits)]."""
    env = simpy.Environment()
    delays: dict[int, float] = {}
    link = ServerLink(env, "merged", kind=spec_link.service, mu=spec_link.mu,
                      rate=spec_link.rate, seed=spec_link.service_seed,
                      on_depart=lambda p, t, d: delays.__setitem__(p.seq, t - p.t_enqueue))

    def feed():
        for t, bits in puts:
            yield env.timeout(t - env.now)
            link.put(Packet(bits))

    env.process(feed())
    env.run()
    return [delays[i] for i in range(len(puts))]


# --- (a) a shared FIFO queue is the single queue of the merged stream ---------------------------


def test_shared_fifo_uplink_is_one_queue_fed_the_merged_stream(tmp_path):
    sc = scenario.from_dict(POISSON)
    log = tmp_path / "poisson.mcap"
    run = cosim.simulate(sc, log=log)
    spec = loop_specs(sc)[0]
    names = {f"m-{i}" for i in range(3)}
    for link in ("uplink", "downlink"):
        msgs = sorted(packets(log, f"/net/{link}/packet"), key=lambda m: m["seq"])
        assert [m["seq"] for m in msgs] == list(range(len(msgs)))
        assert {m["loop"] for m in msgs} == names  # every loop feeds the one queue
        assert not any(m["dropped"] for m in msgs)
        got = [m["delay"] for m in msgs]
        want = merged_queue([(m["t_enqueue"], m["bits"]) for m in msgs],
                            spec.uplink if link == "uplink" else spec.downlink)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)
        # ... and each loop's own delays are its packets' delays in the merged queue
        for name in names:
            own = [m["delay"] for m in sorted(msgs, key=lambda m: m["t_depart"])
                   if m["loop"] == name]
            assert np.allclose(run.loops[name].delays[link], own, rtol=0, atol=1e-12)
    # the merged stream is busier than any one loop: mean delay above one loop's alone
    alone = cosim.simulate(scenario.from_dict({k: v for k, v in POISSON.items()
                                               if k != "loops"}))
    shared_mean = np.mean(run.loops["m-0"].delays["uplink"])
    assert shared_mean > np.mean(alone.delays["uplink"])


def test_shared_model_sums_the_arrivals():
    sc = scenario.from_dict(FADING)
    models = [network_model(lsc) for _, lsc in sc.loop_scenarios()]
    agg = shared_model(models)
    assert agg.lambda_u == pytest.approx(sum(m.lambda_u for m in models), rel=1e-12)
    assert agg.horizon * agg.gamma / agg.period == pytest.approx(
        sum(m.horizon * m.gamma / m.period for m in models), rel=1e-12)
    rep = cosim.bounds(sc)
    best = network_stage(agg)
    assert rep["sharing"] == "shared" and rep["n_loops"] == 3
    assert rep["lambda_u"] == pytest.approx(agg.lambda_u)
    for row, m in zip(rep["loops"], models, strict=True):
        assert row["W_u"] == best.W_u and row["W_d"] == best.W_d
        assert row["eps_c"] == best.eps_c and row["D_u_max"] == best.D_u_max
        assert row["lambda_u"] == pytest.approx(m.lambda_u)
    assert sum(r["lambda_d"] for r in rep["loops"]) == pytest.approx(rep["lambda_d"])
    for spec in loop_specs(sc):  # every loop's spec carries the shared allocation
        assert spec.alloc.W_u == best.W_u and spec.uplink.deadline == best.D_u_max


# --- (b) a shared fading link: conservation, the loop field, replay -----------------------------


def test_shared_fading_link_conserves_and_logs_every_loop(tmp_path):
    sc = scenario.from_dict(FADING)
    log = tmp_path / "fading.mcap"
    run = cosim.simulate(sc, log=log)
    s = run.summary
    names = ["agv-0", "agv-1", "sparse"]
    assert list(s["loops"]) == names
    drops = 0
    for link in ("uplink", "downlink"):
        per = [s["loops"][n]["links"][link] for n in names]
        arrived = sum(p["arrived"] for p in per)
        assert arrived == sum(p["delivered"] + p["dropped"] + p["queued"] for p in per)
        drops += sum(p["dropped"] for p in per)
        msgs = packets(log, f"/net/{link}/packet")
        assert len(msgs) == sum(p["delivered"] + p["dropped"] for p in per)
        for n, p in zip(names, per, strict=True):
            mine = [m for m in msgs if m["loop"] == n]
            assert len(mine) == p["delivered"] + p["dropped"]
            assert sum(m["dropped"] for m in mine) == p["dropped"]
        seqs = sorted(m["seq"] for m in msgs)  # one link: one sequence across loops
        assert seqs == sorted(set(seqs))
    assert drops > 0  # the band is tight enough to lose packets
    topics = {t for t, _, _ in LogReader(str(log)).messages()}
    assert not any(t.startswith("/loop/") and "/net/" in t for t in topics)
    replayed = cosim.replay(log)  # the figures of cosim run --json, and more
    for n in names:
        mine = no_wall(s["loops"][n])
        assert restrict(replayed["loops"][n], mine) == mine, n
    status, line = verify_log(str(log))
    assert status == 0, line


def test_shared_cell_has_one_pair_of_links():
    specs = loop_specs(scenario.from_dict(FADING))
    cell = Cell(specs)
    res = cell.run()
    up, dn = cell.links
    assert all(lp.uplink.link is up and lp.downlink.link is dn for lp in cell.loops)
    assert up.arrived == sum(r.counts["uplink"].arrived for r in res.results)
    assert dn.dropped == sum(r.counts["downlink"].dropped for r in res.results)


# --- (c) the edge server's cores ------------------------------------------------------------------


def _cores(cores: int | None, m: int = 3, c: float = 0.01) -> dict:
    edge = {} if cores is None else {"edge": {"cores": cores}}
    return {"run": {"duration": 1.0}, "network": {"ideal": True},
            "control": {"compute_delay": c}, **edge, "loops": [{"name": "a", "count": m}]}


def test_one_core_queues_simultaneous_rounds_fifo():
    c, m = 0.01, 3
    one = cosim.simulate(scenario.from_dict(_cores(1, m, c)))
    free = cosim.simulate(scenario.from_dict(_cores(None, m, c)))
    for i in range(m):
        ct = one.loops[f"a-{i}"].cycle_times
        assert len(ct) == 20 and np.allclose(ct, (i + 1) * c, rtol=0, atol=1e-12)
        assert np.allclose(free.loops[f"a-{i}"].cycle_times, c, rtol=0, atol=1e-12)
    for i in range(m):  # the summary shows it too
        assert one.summary["loops"][f"a-{i}"]["cycle_time_mean"] == pytest.approx((i + 1) * c)
        assert free.summary["loops"][f"a-{i}"]["cycle_time_mean"] == pytest.approx(c)


def test_enough_cores_is_unlimited():
    free = cosim.simulate(scenario.from_dict(_cores(None)))
    many = cosim.simulate(scenario.from_dict(_cores(3)))
    assert no_wall(free.summary) == no_wall(many.summary)
    for name, lp in free.loops.items():
        assert np.array_equal(lp.trajectory, many.loops[name].trajectory)


def test_unset_cores_is_todays_scenario():
    sc = scenario.from_dict(_cores(None))
    assert "edge" not in json.loads(sc.to_json())
    assert sc["edge"]["cores"] is None and loop_specs(sc)[0].cores is None


# --- (d) bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize("override, key", [
    ("network.sharing=nope", "network.sharing"),
    ("network.scheduler=edf", "network.scheduler"),
    ("edge.cores=0", "edge.cores"),
    ("edge.cores=1.5", "edge.cores"),
    ("control.p1=joint", "control.p1"),
])
def test_bad_input_exits_2_naming_the_key(override, key):
    extra = ["--set", "network.sharing=shared"] if key == "control.p1" else []
    r = subprocess.run([sys.executable, "-m", "cosim", "run", "scenarios/factory.toml",
                        "--no-log", *extra, "--set", override], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cosim: error: {key}:"), r.stderr


def test_joint_in_a_loop_entry_is_refused_with_shared_links():
    with pytest.raises(ScenarioError, match=r"^loops\.agv\.control\.p1"):
        scenario.from_dict({"network": {"sharing": "shared"},
                            "loops": [{"name": "agv", "control": {"p1": "joint"}}]})


def test_vector_engine_refuses_shared_links():
    sc = scenario.from_dict(POISSON)
    with pytest.raises(EngineError, match=r"^network\.sharing"):
        check(loop_specs(sc)[0], "vector")
    fdma = scenario.from_dict({**POISSON, "network": {**POISSON["network"], "sharing": "fdma"}})
    check(loop_specs(fdma)[0], "vector")
