"""The command line, driven as a user would: a subprocess per call."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")


def cosim(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=cwd or ROOT, timeout=120)


def test_bounds_json_table1():
    r = cosim("bounds", TABLE1, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    for key in ("lambda_u", "lambda_d", "c_u", "c_d", "theta_star_u", "W_u_min", "W_d_min",
                "ks_knee", "feasible", "W_u", "W_d", "eps_u", "eps_d", "eps_c", "D_u_max",
                "D_d_max", "D_c_max"):
        assert key in rep, key
    assert rep["lambda_u"] == pytest.approx(200e3)
    assert rep["lambda_d"] == pytest.approx(4e3)
    assert round(rep["c_u"], 2) == 3.21 and round(rep["c_d"], 2) == 3.45
    assert rep["ks_knee"] == 240 and rep["feasible"] is True
    assert rep["D_c_max"] <= 0.15 * (1 + 1e-9)
    assert rep["W_u"] + rep["W_d"] <= 1.5e6 * (1 + 1e-9)
    assert -112 < rep["log10_eps_c"] < -109


def test_bounds_table_has_units():
    r = cosim("bounds", TABLE1)
    assert r.returncode == 0, r.stderr
    for text in ("200 kbit/s", "bit/s/Hz", "knee", "240", "ms"):
        assert text in r.stdout


def test_bounds_literal_paper_rate_knee():
    r = cosim("bounds", TABLE1, "--set", "network.rate_model=paper", "--json")
    assert json.loads(r.stdout)["ks_knee"] == 329


def test_bounds_infeasible_reports_fallback():
    r = cosim("bounds", TABLE1, "--set", "network.bandwidth_total=50e3", "--json")
    rep = json.loads(r.stdout)
    assert rep["feasible"] is False and rep["reason"] == "bandwidth"
    assert rep["allocation"] == "infeasible_fallback"
    assert rep["W_u"] + rep["W_d"] == pytest.approx(50e3)


def test_a_starved_band_reads_without_nan():
    """W_0 = 1 Hz: no decay rate, packets left queued, no downlink packet; the text says
    so in words ("n/a", "none: ...", "left queued"), never "nan"."""
    b = cosim("bounds", TABLE1, "--set", "network.bandwidth_total=1")
    assert b.returncode == 0, b.stderr
    assert "nan" not in b.stdout and "-0.00" not in b.stdout
    assert "theta*_u        none: lambda_u >= the mean service rate" in b.stdout
    import cosim as api

    up = api.simulate(api.load_scenario(TABLE1, {"network.bandwidth_total": 1.0,
                                                 "run.duration": 0.5})).summary["links"]["uplink"]
    assert up["queued"] > 0 and up["arrived"] == up["delivered"] + up["dropped"] + up["queued"]
    t = cosim("run", TABLE1, "--no-log", "--set", "network.bandwidth_total=1",
              "--set", "run.duration=0.5")
    assert t.returncode == 0 and "nan" not in t.stdout, t.stdout
    assert f"{up['dropped']} dropped (rate 1), {up['queued']} left queued;" in t.stdout
    assert "downlink 0 packets, 0 delivered, 0 dropped (rate n/a);" in t.stdout


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["bounds", "missing.toml"], "missing.toml"),
        (["bounds", TABLE1, "--set", "network.bogus=1"], "network.bogus"),
        (["bounds", TABLE1, "--set", "sensing.ks=2.5"], "sensing.ks"),
        (["bounds", TABLE1, "--set", "network.eps_max=2"], "network.eps_max"),
        (["bounds", TABLE1, "--set", "plant.dt=0.03"], "sensing.period"),
        (["bounds", TABLE1, "--set", "sensing.arrivals=poisson"], "sensing.arrivals"),
        (["bounds", TABLE1, "--set", "network.uplink.service=exponential"],
         "network.uplink.service"),
        (["bounds", TABLE1, "--set", "noequals"], "--set"),
        (["bounds"], "scenario"),
        (["bounds", TABLE1, "--frobnicate"], "--frobnicate"),
        (["nosuchcommand"], "nosuchcommand"),
        (["run", TABLE1, "--out", "/proc/cosim-test.mcap"], "--out"),
        (["run", TABLE1, "--out", "log.txt"], "--out"),
        (["run", TABLE1, "--seed", "-1", "--no-log"], "--seed"),
        (["run", TABLE1, "--engine", "vector"], "run.mode"),
        (["replay", str(ROOT / "README.md")], "README.md"),
        (["validate", TABLE1, "--reps", "1", "--scheduler", "nonsense"], "--scheduler"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, needle):
    r = cosim(*args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert needle in lines[0]


def test_both_snr_and_snr_db_in_a_file(tmp_path):
    f = tmp_path / "both.toml"
    f.write_text("[network.uplink]\nsnr = 20.0\nsnr_db = 13.0\n")
    r = cosim("bounds", str(f))
    assert r.returncode == 2 and "network.uplink.snr_db" in r.stderr
