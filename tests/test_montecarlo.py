"""Monte Carlo validation: statistics, seeds, store, executors, resume and failures."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as st

import cosim
from cosim import scenario
from cosim.montecarlo import stats
from cosim.montecarlo.analysis import analyse_point, empirical_eb
from cosim.montecarlo.sweep import replication_seed, validate

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
FIG3A = str(ROOT / "scenarios" / "paper-fig3a-ks-calibrated.toml")
# a two-point slice of the calibrated Fig. 3(a) sweep, 1 s of simulated time per replication
SMALL = ["run.duration=1", "sweep.values=[5, 16]"]
VERDICT_KEYS = {"bound", "link", "at", "predicted", "measured", "ci_low", "ci_high", "verdict"}


def _stored(path: Path) -> dict[tuple[int, int], dict]:
    """Per-replication records of a store, without wall_* fields, with their arrays."""
    con = sqlite3.connect(path)
    out = {}
    for p, r, status, rec, arr in con.execute(
            "SELECT point, rep, status, record, arrays FROM replication"):
        d = json.loads(rec) if rec else {}
        out[(p, r)] = {"status": status, "arrays": arr,
                       "record": {k: v for k, v in d.items() if not k.startswith("wall_")}}
    con.close()
    return out


# -- statistics ------------------------------------------------------------------------------
@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 10), (3, 10), (10, 10), (0, 8000),
                                 (17, 8000), (499, 1000), (1, 3)])
def test_clopper_pearson_matches_scipy(k, n):
    lo, hi = stats.clopper_pearson(k, n)
    ref = st.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert lo == pytest.approx(ref.low, rel=1e-9, abs=1e-15)
    assert hi == pytest.approx(ref.high, rel=1e-9, abs=1e-15)


def test_clopper_pearson_vectorised_and_empty():
    k = np.array([0, 2, 5])
    lo, hi = stats.clopper_pearson(k, np.array([5, 5, 5]))
    for i in range(3):
        ref = st.binomtest(int(k[i]), 5).proportion_ci(method="exact")
        assert lo[i] == pytest.approx(ref.low, abs=1e-12)
        assert hi[i] == pytest.approx(ref.high, abs=1e-12)
    assert stats.clopper_pearson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        stats.clopper_pearson(4, 3)


def test_quantile_ci_covers_and_brackets():
    rng = np.random.default_rng(7)
    hits = 0
    trials = 400
    for _ in range(trials):
        x = rng.exponential(1.0, 200)
        est, lo, hi = stats.quantile_ci(x, 0.9)
        assert lo <= est <= hi
        hits += lo <= -math.log(0.1) <= hi
    assert hits / trials >= 0.92  # nominal >= 0.95
    # too few points for the upper end of a 99 % quantile: open interval
    est, lo, hi = stats.quantile_ci(np.arange(50.0), 0.99)
    assert math.isinf(hi) and lo <= est
    assert all(math.isnan(v) for v in stats.quantile_ci([], 0.5))


@pytest.mark.parametrize("pred,lo,hi,sense,expected", [
    (0.1, 0.01, 0.05, "upper", "holds"),
    (0.1, 0.2, 0.3, "upper", "violated"),
    (0.1, 0.05, 0.2, "upper", "inconclusive"),
    (1e-111, 0.0, 4.6e-4, "upper", "inconclusive"),  # a tiny bound is never confirmed
    (0.1, 0.0, 0.1, "upper", "holds"),  # touching the prediction is on the safe side
    (0.1, 0.1, 0.3, "upper", "inconclusive"),
    (0.9, 0.95, 0.99, "lower", "holds"),
    (0.9, 0.5, 0.8, "lower", "violated"),
    (0.9, 0.85, 0.95, "lower", "inconclusive"),
    (math.nan, 0.0, 0.1, "upper", "inconclusive"),
    (0.1, math.nan, math.nan, "upper", "inconclusive"),
])
def test_verdict_logic(pred, lo, hi, sense, expected):
    assert stats.verdict(pred, lo, hi, sense) == expected


def test_make_verdict_record():
    k, n = 30, 1000
    est, lo, hi = stats.proportion(k, n)
    v = stats.make_verdict("eps_u", 1e-3, est, lo, hi, link="uplink")
    assert VERDICT_KEYS <= set(v)
    assert v["verdict"] == "violated" and v["ratio"] == pytest.approx(30.0)
    v0 = stats.make_verdict("eps_u", 0.0, 0.0, 0.0, 0.003)
    assert v0["ratio"] is None and v0["verdict"] == "inconclusive"


def test_empirical_effective_bandwidth():
    tau = 0.25
    const = np.full(40, 5e4)  # 5e4 bits every block: L_hat = 2e5 bit/s at any theta
    for theta in (1e-6, 1e-3, 0.1):
        est, lo, hi = empirical_eb(const, theta, tau)
        assert est == pytest.approx(2e5, rel=1e-9) and lo <= est <= hi
    # Poisson block counts of 1-bit packets:
    # (1/(theta tau)) ln E e^{theta A} = m (e^theta - 1) / (theta tau)
    rng = np.random.default_rng(3)
    m, theta = 50.0, 0.05
    est, lo, hi = empirical_eb(rng.poisson(m, 4000).astype(float), theta, tau)
    assert est == pytest.approx(m * math.expm1(theta) / (theta * tau), rel=0.02)
    assert lo < est < hi


def test_analysis_pools_replications():
    model = {
        "allocation": "optimal", "feasible": True, "eps_c": 0.01, "log10_eps_c": -2.0,
        "D_c_max": 0.1, "D_0": 0.1, "dt": 0.05, "x0": [100.0, 0.0, 0.0],
        "links": {name: {"W": 1e5, "theta": 1e-3, "C": 1e4, "lambda": 5e3, "theta_star": 2e-3,
                         "eps": 0.005, "D_max": 0.05, "deadline": 0.05, "frame": 0.002,
                         "check_d": [0.05], "grid": [0.0, 0.01, 0.05]}
                  for name in ("uplink", "downlink")},
        "departure": {"tau": 0.5, "thetas": [{"label": "c*theta_d", "theta": 1e-5,
                                              "L_u": 5e3}]},
    }

    def rec(dropped, late):
        link = {"arrived": 100, "delivered": 100 - dropped, "dropped": dropped, "queued": 0,
                "delivered_gt": [100 - dropped, 10, late]}
        return {"links": {"uplink": link, "downlink": link},
                "loop": {"rounds": 50, "lost": 1, "any_drop": 2, "late": 0},
                "control": {"J": 1.0, "settling_time": 1.0, "final_error": 0.1},
                "stability": {"solves": 10, "held": 8, "cycles": 10, "converged": 9,
                              "held_cycles": 8, "held_converged": 8},
                "departures": {"tau": 0.5, "block_bits": [2500.0, 2500.0]}}

    out = analyse_point(model, [(rec(1, 0), None), (rec(3, 2), None)])
    by = {(v["bound"], v.get("link"), v.get("theta")): v for v in out["verdicts"]}
    assert by[("eps_u", "uplink", None)]["measured"] == pytest.approx(4 / 200)
    lo, hi = stats.clopper_pearson(4, 200)
    assert by[("eps_u", "uplink", None)]["ci_low"] == pytest.approx(lo)
    assert by[("eps_u", "uplink", None)]["ci_high"] == pytest.approx(hi)
    # Pr{D > D_max}: (late delivered + dropped) / packets = (2 + 4) / 200
    dv = by[("delay_violation", "uplink", "design")]
    assert dv["measured"] == pytest.approx(6 / 200)
    assert dv["predicted"] == pytest.approx(math.exp(-1e-3 * 1e4 * 0.05))
    assert by[("eps_c", None, None)]["measured"] == pytest.approx(4 / 100)
    assert by[("round_loss", None, None)]["measured"] == pytest.approx(2 / 100)
    assert by[("departure_eb", "uplink", "c*theta_d")]["measured"] == pytest.approx(5e3)
    s = by[("stability", None, None)]
    assert s["predicted"] == pytest.approx(0.8) and s["measured"] == pytest.approx(0.9)
    assert s["sense"] == "lower"


def test_replication_seeds():
    seeds = {replication_seed(1, p, r) for p in range(5) for r in range(50)}
    assert len(seeds) == 250
    assert replication_seed(1, 2, 3) == replication_seed(1, 2, 3)
    assert replication_seed(2, 2, 3) != replication_seed(1, 2, 3)
    assert all(0 <= s < 2**63 for s in seeds)


# -- executors and store ------------------------------------------------------------------------
def test_local_pool_and_dask_cluster_store_the_same_results(tmp_path):
    sc = scenario.load(FIG3A, SMALL)
    a, b = tmp_path / "local.sqlite", tmp_path / "dask.sqlite"
    ra = validate(sc, 2, executor="local", workers=2, store=str(a), progress=False)
    rb = validate(sc, 2, executor="dask", workers=2, store=str(b), progress=False,
                  batch_size=1)
    assert ra["replications"] == rb["replications"] == 4
    assert ra["failed"] == rb["failed"] == 0
    sa, sb = _stored(a), _stored(b)
    assert sa.keys() == sb.keys() == {(p, r) for p in range(2) for r in range(2)}
    for key in sa:
        assert sa[key]["record"] == sb[key]["record"], key
        assert sa[key]["arrays"] == sb[key]["arrays"], key
    assert ra["points"][0]["verdicts"] == rb["points"][0]["verdicts"]
    # the two points and two replications really differ from one another
    recs = [json.dumps(v["record"]["links"]) for v in sa.values()]
    assert len(set(recs)) == 4


def test_failed_replication_is_retried_then_recorded(tmp_path, monkeypatch):
    sc = scenario.load(FIG3A, SMALL)
    store = tmp_path / "s.sqlite"
    # point 0 rep 1 fails on its first attempt only; point 1 rep 0 on every attempt
    monkeypatch.setenv("COSIM_FAIL_REPS", "0:1,1:0:always")
    res = validate(sc, 3, workers=2, store=str(store), progress=False)
    assert res["failed"] == 1
    assert res["replications"] == 5
    assert res["retried"] == 2
    assert [p["failed"] for p in res["points"]] == [0, 1]
    assert [p["replications"] for p in res["points"]] == [3, 2]
    rows = _stored(store)
    assert rows[(1, 0)]["status"] == "failed" and rows[(0, 1)]["status"] == "ok"
    con = sqlite3.connect(store)
    attempts, err = con.execute("SELECT attempts, error FROM replication WHERE point = 1 AND "
                                "rep = 0").fetchone()
    con.close()
    assert attempts == 2 and "InjectedFailure" in err
    # run again without the hook: only the failed one runs, nothing is counted twice
    monkeypatch.delenv("COSIM_FAIL_REPS")
    again = validate(sc, 3, workers=2, store=str(store), progress=False)
    assert (again["replications"], again["reused"], again["failed"], again["ran"]) == (6, 5, 0, 1)
    assert len(_stored(store)) == 6


def test_worker_crash_is_retried(tmp_path, monkeypatch):
    sc = scenario.load(FIG3A, SMALL)
    monkeypatch.setenv("COSIM_FAIL_REPS", "1:1:crash")
    res = validate(sc, 2, workers=2, store=str(tmp_path / "s.sqlite"), progress=False,
                   batch_size=1)
    assert (res["replications"], res["failed"]) == (4, 0)
    assert res["retried"] >= 1


def test_killed_sweep_resumes_with_exactly_n_per_point(tmp_path):
    store = tmp_path / "s.sqlite"
    reps, points = 6, 2
    cmd = [sys.executable, "-m", "cosim", "validate", FIG3A, "--reps", str(reps),
           "--workers", "1", "--batch-size", "1", "--store", str(store)]
    for o in SMALL:
        cmd += ["--set", o]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    stored = 0
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if store.exists():
                try:
                    con = sqlite3.connect(store, timeout=5)
                    stored = con.execute("SELECT COUNT(*) FROM replication").fetchone()[0]
                    con.close()
                except sqlite3.OperationalError:
                    continue
                if stored >= 3:
                    break
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the sweep, its pool and forkserver
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the sweep finished before it could be killed"
    before = _stored(store)
    assert 3 <= len(before) < reps * points
    sc = scenario.load(FIG3A, SMALL)
    res = validate(sc, reps, workers=2, store=str(store), progress=False)
    assert res["replications"] == reps * points
    assert res["reused"] == len(before)
    assert res["ran"] == reps * points - len(before)
    assert res["failed"] == 0
    after = _stored(store)
    assert len(after) == reps * points
    assert all(after[k]["record"] == v["record"] for k, v in before.items())
    assert [p["replications"] for p in res["points"]] == [reps] * points


def test_resume_does_not_depend_on_batching(tmp_path):
    sc = scenario.load(FIG3A, SMALL)
    a, b = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    validate(sc, 3, workers=1, store=str(a), progress=False, batch_size=3)
    validate(sc, 1, workers=2, store=str(b), progress=False, batch_size=1)
    res = validate(sc, 3, workers=2, store=str(b), progress=False, batch_size=2)
    assert (res["reused"], res["ran"]) == (2, 4)
    sa, sb = _stored(a), _stored(b)
    assert all(sa[k]["record"] == sb[k]["record"] for k in sa)


# -- command line -------------------------------------------------------------------------------
def test_cmd_validate_bad_arguments(tmp_path):
    from cosim.cli import UsageError, build_parser, main

    ns = argparse.Namespace(scenario=TABLE1, reps=0, executor=None, workers=None,
                            scheduler=None, store=str(tmp_path / "s.sqlite"), report=None,
                            batch_size=None, overrides=[], json=True)
    from cosim.cli.validate import cmd_validate

    with pytest.raises(UsageError, match="--reps"):
        build_parser().parse_args(["validate", TABLE1, "--reps", "0"])
    with pytest.raises(UsageError, match="--scheduler"):
        cmd_validate(argparse.Namespace(**{**vars(ns), "reps": 1, "executor": "local",
                                           "scheduler": "tcp://127.0.0.1:1"}))
    assert main(["validate", TABLE1, "--reps", "1", "--set", "sensing.ks=0",
                 "--store", str(tmp_path / "s.sqlite")]) == 2
    assert not (tmp_path / "s.sqlite").exists()


def test_help_texts_format():
    from cosim.cli import build_parser

    p = build_parser()
    assert "validate" in p.format_help() and "report" in p.format_help()
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name in ("validate", "report"):
                assert "--" in action.choices[name].format_help()


def test_cmd_validate_json(tmp_path, capsys):
    from cosim.cli.validate import cmd_validate

    ns = argparse.Namespace(scenario=FIG3A, reps=1, executor=None, workers=2, scheduler=None,
                            store=str(tmp_path / "s.sqlite"), report=None, batch_size=None,
                            overrides=SMALL, json=True)
    assert cmd_validate(ns) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["replications"], out["reused"], out["failed"]) == (2, 0, 0)
    assert [p["overrides"] for p in out["points"]] == [{"sensing.ks": 5}, {"sensing.ks": 16}]
    bounds = {v["bound"] for v in out["points"][1]["verdicts"]}
    assert {"delay_violation", "eps_u", "eps_d", "eps_c", "round_loss", "cycle_time",
            "departure_eb", "stability"} <= bounds
    for v in out["points"][1]["verdicts"]:
        assert VERDICT_KEYS <= set(v)
        assert v["verdict"] in ("holds", "violated", "inconclusive")
    # at k_s = 16 the uplink deadline is below one batch's clearance: drops far above eps_u
    eps_u = next(v for v in out["points"][1]["verdicts"] if v["bound"] == "eps_u")
    assert eps_u["verdict"] == "violated" and eps_u["measured"] > 0.1


def test_cosim_validate_subprocess_json_and_resume(tmp_path):
    store = tmp_path / "s.sqlite"
    cmd = [sys.executable, "-m", "cosim", "validate", FIG3A, "--reps", "2", "--workers", "2",
           "--store", str(store), "--json"]
    for o in SMALL:
        cmd += ["--set", o]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert (out["replications"], out["reused"], out["failed"]) == (4, 0, 0)
    assert len(out["points"]) == 2 and all("verdicts" in p for p in out["points"])
    r2 = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    again = json.loads(r2.stdout)
    assert (again["replications"], again["reused"], again["failed"]) == (4, 4, 0)
    bad = subprocess.run([sys.executable, "-m", "cosim", "validate", TABLE1, "--reps", "0"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


# -- the vector engine --------------------------------------------------------------------------
# open loop at a narrow W_0 and k_s = 16: uplink drops in most rounds
OPEN_DROPS = ['run.mode="open-loop"', "network.bandwidth_total=110e3", "sensing.ks=16",
              "run.duration=5"]
# staggered sensors at a narrower W_0: rounds lost for want of samples and on the downlink
OPEN_LOST = ['run.mode="open-loop"', "network.bandwidth_total=30e3", "sensing.ks=4",
             "run.duration=5", 'sensing.phase="staggered"']


def _same(a, b, path=""):
    """Equal JSON-like values, floats to 1e-9 (relative above 1), NaN == NaN, wall_* skipped."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if not k.startswith("wall_"):
                _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple, np.ndarray)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None, (path, a, b)
        assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-9, abs=1e-9), \
            (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("overrides", [OPEN_DROPS, OPEN_LOST], ids=["drops", "lost"])
def test_vector_replication_equals_simpy(overrides):
    from cosim.jsonsafe import clean
    from cosim.montecarlo.model import point_model
    from cosim.montecarlo.worker import run_replication

    sc = scenario.load(TABLE1, overrides)
    model = json.loads(json.dumps(clean(point_model(sc))))
    for rep in range(2):
        seed = replication_seed(1, 0, rep)
        rec_s, arr_s = run_replication(sc, model, 0, rep, seed)
        rec_v, arr_v = run_replication(sc, model, 0, rep, seed, "vector")
        _same(rec_s, rec_v)
        _same(arr_s, arr_v)
        assert rec_s["links"]["uplink"]["dropped"] > 0
        if overrides is OPEN_LOST:
            assert 0 < rec_s["loop"]["lost"] < rec_s["loop"]["rounds"]
            assert any(math.isnan(x) for x in arr_s["cycle_time"][:-10])


def test_validate_vector_engine_stores_the_simpy_records(tmp_path):
    sc = scenario.load(TABLE1, OPEN_DROPS)
    a, b = tmp_path / "simpy.sqlite", tmp_path / "vector.sqlite"
    ra = validate(sc, 2, workers=2, store=str(a), progress=False)
    rb = validate(sc, 2, workers=2, store=str(b), progress=False, engine="vector")
    assert (ra["engine"], rb["engine"]) == ("simpy", "vector")
    assert ra["replications"] == rb["replications"] == 2
    sa, sb = _stored(a), _stored(b)
    assert sa.keys() == sb.keys()
    from cosim.montecarlo.codec import unpack_arrays

    for key in sa:
        _same(sa[key]["record"], sb[key]["record"])
        _same(unpack_arrays(sa[key]["arrays"]), unpack_arrays(sb[key]["arrays"]))
    assert [v["verdict"] for v in ra["points"][0]["verdicts"]] == \
        [v["verdict"] for v in rb["points"][0]["verdicts"]]
    with pytest.raises(ValueError, match="run.mode"):
        validate(scenario.load(TABLE1, ["run.duration=1"]), 1, store=str(a), engine="vector")


def test_cosim_validate_engine_vector_refuses_closed_loop(tmp_path):
    store = tmp_path / "s.sqlite"
    r = subprocess.run([sys.executable, "-m", "cosim", "validate", TABLE1, "--reps", "1",
                        "--engine", "vector", "--store", str(store)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    code, err = r.returncode, r.stderr
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--engine" in lines[0] and "closed-loop" in lines[0]
    assert not store.exists()


def test_replications_of_another_cosim_version_are_run_again(tmp_path):
    """A store written by another version is not reused: its random streams may differ."""
    import sqlite3

    store = tmp_path / "v.sqlite"
    sc = scenario.load(TABLE1, ["run.duration=1.0"])
    first = validate(sc, 1, workers=1, store=str(store), progress=False)
    assert first["ran"] == 1
    with sqlite3.connect(store) as conn:
        conn.execute("UPDATE replication SET cosim_version = '0.0.1'")
    again = validate(sc, 1, workers=1, store=str(store), progress=False)
    assert again["reused"] == 0 and again["ran"] == 1
    with sqlite3.connect(store) as conn:
        versions = {v for (v,) in conn.execute("SELECT cosim_version FROM replication")}
    assert versions == {cosim.__version__}
    assert validate(sc, 1, workers=1, store=str(store), progress=False)["reused"] == 1


def test_validate_text_gives_the_units_of_quantities(tmp_path, capsys):
    """Probabilities bare, cycle times in s and effective bandwidths in bit/s, with SI
    prefixes (the rows had no units: 'predicted 0.15 measured 0.00478')."""
    from cosim.cli.validate import print_validation

    res = validate(scenario.load(TABLE1, ["run.duration=1.0"]), 1, workers=1,
                   store=str(tmp_path / "s.sqlite"), progress=False)
    capsys.readouterr()
    print_validation(res)
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()
            if line.startswith("    ")}
    v = next(x for x in res["points"][0]["verdicts"] if x["bound"] == "cycle_time_p99")
    assert f"predicted {v['predicted'] * 1e3:.4g} ms" in " ".join(rows["cycle_time_p99"].split())
    assert "bit/s" in rows["departure_eb"] and " s" not in rows["eps_c"].split("predicted")[1]
