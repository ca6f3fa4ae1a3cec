"""The Python API (cosim.load_scenario, simulate, bounds, replay, validate) against the CLI."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import without_wall

import cosim

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
SHORT = {"run.duration": 2.0}


def cli_json(*args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


no_wall = without_wall


def test_the_readme_example_runs_as_printed(monkeypatch, capsys):
    text = (ROOT / "README.md").read_text()
    code = re.search(r"## Python API.*?```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(ROOT)
    exec(compile(code, "README.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "240"
    assert lines[1].startswith("(101, 3)")


def test_overrides_as_mapping_or_strings_are_the_same():
    a = cosim.load_scenario(TABLE1, {"sensing.ks": 12, "network.uplink.snr_db": 10.0})
    b = cosim.load_scenario(TABLE1, ["sensing.ks=12", "network.uplink.snr_db=10.0"])
    assert a.data == b.data and a["sensing"]["ks"] == 12
    assert a["network"]["uplink"]["snr"] == pytest.approx(10.0)
    c = cosim.load_scenario({"sensing": {"ks": 12}, "network": {"uplink": {"snr_db": 10.0}}})
    assert c.data == a.data
    assert cosim.load_scenario(a) is a
    d = cosim.load_scenario(a, {"sensing.ks": 3})  # a resolved scenario, overridden again
    assert d["sensing"]["ks"] == 3
    assert d["network"]["uplink"]["snr"] == a["network"]["uplink"]["snr"]


@pytest.mark.parametrize("bad, key", [
    ({"sensing.kz": 1}, "sensing.kz"), ({"sensing.ks": 0}, "sensing.ks"),
    (["sensing.ks=abc def"], "sensing.ks"), ("sensing.ks=3", "overrides"),
])
def test_bad_input_raises_the_error_the_cli_prints(bad, key):
    with pytest.raises(cosim.ScenarioError) as exc:
        cosim.load_scenario(TABLE1, bad)
    msg = str(exc.value)
    assert msg.startswith(key) and "\n" not in msg
    if isinstance(bad, list):  # the command line says the very same line
        r = subprocess.run([sys.executable, "-m", "cosim", "bounds", TABLE1, "--set", bad[0]],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 2 and r.stderr.strip() == f"cosim: error: {msg}"


def test_simulate_equals_cosim_run_json_and_its_arrays_are_the_run(tmp_path):
    sc = cosim.load_scenario(TABLE1, SHORT)
    run = cosim.simulate(sc, seed=3, log=tmp_path / "r.mcap")
    cli = cli_json("run", TABLE1, "--set", "run.duration=2.0", "--seed", "3", "--json",
                   "--out", str(tmp_path / "c.mcap"))
    a, b = no_wall(run.summary), no_wall(cli)
    assert a.pop("log") == str(tmp_path / "r.mcap") and b.pop("log")
    assert a == b
    s = run.summary
    assert run.trajectory.shape == (41, 3) and run.t[-1] == pytest.approx(2.0)
    assert run.trajectory[-1].tolist() == s["final_state"]
    assert run.delays["uplink"].size == s["links"]["uplink"]["delivered"]
    assert float(np.quantile(run.delays["uplink"], 0.5)) == s["links"]["uplink"]["delay_p50"]
    assert run.cycle_times.size == s["rounds"] and int(run.lost.sum()) == s["rounds_lost"]
    assert np.all(np.diff(run.departures["downlink"]) >= 0)
    # the log replays to the same figures
    rep = cosim.replay(tmp_path / "r.mcap")
    assert rep["loss_rate"] == s["loss_rate"] and rep["cycle_time_p99"] == s["cycle_time_p99"]
    assert rep == no_wall(cli_json("replay", str(tmp_path / "r.mcap"), "--json")) | {
        k: v for k, v in rep.items() if k.startswith("wall")}


def test_simulate_on_the_vector_engine():
    sc = cosim.load_scenario(TABLE1, {"run.mode": "open-loop", "run.duration": 2.0})
    a, b = cosim.simulate(sc), cosim.simulate(sc, engine="vector")
    assert no_wall(a.summary) == no_wall(b.summary)
    assert np.array_equal(a.delays["uplink"], b.delays["uplink"])
    with pytest.raises(cosim.EngineError, match="run.mode"):
        cosim.simulate(TABLE1, engine="vector")


def test_bounds_equals_cosim_bounds_json():
    sc = cosim.load_scenario(TABLE1, {"network.bandwidth_total": 110e3})
    b = cosim.bounds(sc)
    assert b == cli_json("bounds", TABLE1, "--set", "network.bandwidth_total=110e3", "--json")
    assert b["ks_knee"] == 17 and math.isfinite(b["eps_c"])


def test_validate_equals_cosim_validate_json(tmp_path):
    sc = {"run": {"duration": 1.0}, "sweep": {"parameter": "sensing.ks", "values": [1, 4]}}
    res = cosim.validate(sc, reps=2, workers=2, store=tmp_path / "v.sqlite",
                         report=tmp_path / "rep")
    assert [p["overrides"] for p in res["points"]] == [{"sensing.ks": 1}, {"sensing.ks": 4}]
    assert (tmp_path / "rep" / "index.html").is_file()
    path = tmp_path / "s.toml"
    path.write_text('[run]\nduration = 1.0\n[sweep]\nparameter = "sensing.ks"\n'
                    "values = [1, 4]\n")
    cli = cli_json("validate", str(path), "--reps", "2", "--store", str(tmp_path / "v.sqlite"),
                   "--json")
    assert cli["reused"] == 4 and cli["replications"] == 4
    assert no_wall(cli)["points"] == no_wall(res)["points"]
    assert os.path.getsize(tmp_path / "v.sqlite") > 0


@pytest.mark.parametrize("seed, says", [
    (3.7, "seed: expected an integer, got 3.7 (a float)"),
    (3.0, "seed: expected an integer, got 3.0 (a float)"),
    ("3", "seed: expected an integer, got \"3\" (a str)"),
    (True, "seed: expected an integer, got true (a bool)"),
    (-1, "seed: must be an integer in 0..2^63 - 1, got -1"),
    (2**63, f"seed: must be an integer in 0..2^63 - 1, got {2**63}"),
])
def test_simulate_refuses_a_seed_the_command_line_refuses(seed, says):
    with pytest.raises(cosim.ScenarioError) as exc:
        cosim.simulate(TABLE1, seed=seed)
    assert str(exc.value) == says


def test_numpy_integers_are_integers_to_the_api():
    sc = cosim.load_scenario(TABLE1, {"run.mode": "open-loop", **SHORT})
    a = cosim.simulate(sc, seed=np.int64(5))
    b = cosim.simulate(sc, seed=5)
    assert no_wall(a.summary) == no_wall(b.summary)
    np_ks = cosim.load_scenario(TABLE1, {"sensing.ks": np.int64(12)})
    assert np_ks["sensing"]["ks"] == 12 and type(np_ks["sensing"]["ks"]) is int
    assert cosim.load_scenario({"sensing": {"ks": np.int32(12)}}).data == np_ks.data


@pytest.mark.parametrize("kwargs, says", [
    ({"reps": 0}, "reps: must be an integer in 1..1000000, got 0"),
    ({"reps": "2"}, "reps: expected an integer, got \"2\" (a str)"),
    ({"reps": 10**8}, "reps: 100000000 replications per sweep point, above the cap of 1000000"),
    ({"reps": 1, "workers": 0}, "workers: must be an integer in 1..1024, got 0"),
    ({"reps": 1, "workers": 100_000}, "workers: 100000 worker processes, above the cap of 1024"),
])
def test_validate_refuses_bad_counts_before_it_starts(kwargs, says, tmp_path):
    store = tmp_path / "s.sqlite"
    with pytest.raises(cosim.ScenarioError) as exc:
        cosim.validate(TABLE1, store=store, **kwargs)
    assert str(exc.value) == says
    assert not store.exists()


def test_every_refusal_of_the_api_is_an_input_error(tmp_path):
    """One ``except cosim.InputError`` catches a bad scenario, a bad log and a bad engine."""
    not_a_log = tmp_path / "bad.mcap"
    not_a_log.write_text("not MCAP")
    from cosim.errors import StoreError

    cases = [(lambda: cosim.load_scenario(TABLE1, {"sensing.ks": 0}), cosim.ScenarioError),
             (lambda: cosim.replay(not_a_log), cosim.LogError),
             (lambda: cosim.simulate(TABLE1, engine="vector"), cosim.EngineError),
             (lambda: cosim.validate(TABLE1, reps=1, store=tmp_path), StoreError),
             (lambda: cosim.validate(TABLE1, reps=1, store=tmp_path / "s.sqlite",
                                     executor="bogus"), cosim.InputError)]
    for call, kind in cases:
        with pytest.raises(cosim.InputError) as exc:
            call()
        assert type(exc.value) is kind and "\n" not in str(exc.value), exc.value
    assert not (tmp_path / "s.sqlite").exists()  # refused before the store is made
