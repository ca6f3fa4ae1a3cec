"""Trajectory metrics against hand-computed trajectories, and tools/reproduce_paper.py:
a --quick run draws every Fig. 3 panel (and the SNC design beside the paper's), writes the
tables, and a second run reuses its store."""

from __future__ import annotations

import json
import math
import os
import sqlite3
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim import scenario
from cosim.errors import StoreError
from cosim.montecarlo.codec import unpack_arrays
from cosim.montecarlo.sweep import validate
from cosim.summary import (
    JITTER_WINDOW,
    jitter_rms,
    overshoot,
    settling_time,
    time_to_fraction,
    trajectory_metrics,
)

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "reproduce_paper.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNGS = ("fig3a.png", "fig3a-calibrated.png", "fig3a-calibrated-snc.png", "fig3a-designs.png",
        "fig3b.png", "fig3c.png")


# -- the metrics, on trajectories whose answers are known in closed form ----------------------
def test_exponential_decay():
    # x(t) = 100 exp(-t / tau): half way at tau ln 2, within 5 % at tau ln 20, no overshoot
    tau, dt = 1.0, 0.01
    t = np.arange(2001) * dt  # 0 .. 20 s
    x = 100.0 * np.exp(-t / tau)
    m = trajectory_metrics(t, x)
    assert set(m) == {"overshoot", "time_to_half", "jitter_rms"}
    assert m["overshoot"] == 0.0
    # the first sample past tau ln 2 = 0.6931 s
    assert m["time_to_half"] == pytest.approx(math.ceil(tau * math.log(2) / dt) * dt)
    assert settling_time(t, x) == pytest.approx(math.ceil(tau * math.log(20) / dt) * dt)
    # RMS over the last 5 s: sqrt(1/5 int_15^20 1e4 exp(-2 t) dt)
    exact = 100.0 * math.sqrt((math.exp(-30.0) - math.exp(-40.0)) / (2.0 * JITTER_WINDOW))
    assert m["jitter_rms"] == pytest.approx(exact, rel=2e-2)


def test_underdamped_overshoot():
    # x(t) = x0 exp(-s t) (cos(w t) + s/w sin(w t)) starts at x0 at rest; its first minimum is at
    # t = pi / w with x = -x0 exp(-s pi / w): the overshoot of a second-order step response
    s, w, dt = 0.5, 2.0, 1e-4
    t = np.arange(int(20 / dt) + 1) * dt
    x = 100.0 * np.exp(-s * t) * (np.cos(w * t) + s / w * np.sin(w * t))
    assert overshoot(x) == pytest.approx(100.0 * math.exp(-s * math.pi / w), rel=1e-6)
    # from the other side, and around a target that is not 0
    assert overshoot(-x) == pytest.approx(100.0 * math.exp(-s * math.pi / w), rel=1e-6)
    assert overshoot(x + 7.0, target=7.0) == pytest.approx(overshoot(x), rel=1e-12)


def test_step_with_known_overshoot_and_jitter():
    # 100 m for 1 s, -3 m for 1 s, then a square wave of +-0.2 m around the target 0
    dt = 0.05
    t = np.arange(401) * dt  # 0 .. 20 s
    x = np.where(t < 1.0 - 1e-9, 100.0, np.where(t < 2.0 - 1e-9, -3.0, 0.0))
    x[t >= 2.0 - 1e-9] = 0.2 * np.where(np.arange(int(np.sum(t >= 2.0 - 1e-9))) % 2, 1, -1)
    m = trajectory_metrics(t, x)
    assert m["overshoot"] == pytest.approx(3.0)
    assert m["time_to_half"] == pytest.approx(1.0)
    assert m["jitter_rms"] == pytest.approx(0.2)
    assert settling_time(t, x) == pytest.approx(1.0)  # -3 m is within 5 % of 100 m
    # a window longer than the run takes the whole run
    whole = math.sqrt(np.mean(x**2))
    assert jitter_rms(t, x, window=100.0) == pytest.approx(whole)
    # time until the error is below three quarters of the initial one
    assert time_to_fraction(t, x, 0.75) == pytest.approx(1.0)


def test_constant_offset_and_never_half_way():
    t = np.arange(101) * 0.1
    x = np.full(t.size, 80.0)
    m = trajectory_metrics(t, x)
    assert math.isnan(m["time_to_half"])
    assert m["overshoot"] == 0.0
    assert m["jitter_rms"] == pytest.approx(80.0)
    assert jitter_rms(t, x, target=80.0) == 0.0


# -- the script ------------------------------------------------------------------------------
def png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk (fails if it is not a PNG)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def run_script(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str, dict, str]:
    """Two --quick runs on the same output directory: the directory, both stderrs, and
    the PNGs and fig3.md of the first run."""
    out = tmp_path_factory.mktemp("fig3")
    first = run_script("--quick", "--out", str(out))
    pngs = {n: (out / n).read_bytes() for n in PNGS}
    md = (out / "fig3.md").read_text(encoding="utf-8")
    second = run_script("--quick", "--out", str(out))
    return out, first.stderr, second.stderr, pngs, md


def test_quick_run_writes_pngs_and_tables(quick) -> None:
    out = quick[0]
    for name in PNGS:
        p = out / name
        assert p.is_file() and p.stat().st_size > 10_000, name
        w, h = png_size(p)
        assert w > 800 and h > 300, (name, w, h)
        assert p.stat().st_size < 300_000, name
    md = (out / "fig3.md").read_text(encoding="utf-8")
    for title in ("Fig. 3(a), literal", "Fig. 3(a), calibrated", "Fig. 3(b)", "Fig. 3(c)",
                  "Fig. 3(a), calibrated, designed with the SNC bound",
                  "The calibrated Fig. 3(a) designed with the SNC bound"):
        assert f"## {title}" in md
    heads = [ln for ln in md.splitlines() if ln.startswith("| ") and "sample drop rate" in ln]
    assert len(heads) == 5
    for col in ("round loss rate", "cycle time p50", "settling time", "overshoot",
                "RMS position", "P1 status", "predicted eps_c", "knee"):
        assert all(col in h for h in heads), col
    # three values per panel in --quick: 5 panels and the two designs' table, each
    # header + rule + 3 rows
    rows = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len(rows) == 6 * 5
    assert md.count("**What the simulation shows**") == 5
    assert md.count("**Verdict**") == 5
    assert "- SNC design: no eps_u, eps_d or eps_c verdict is violated" in md
    assert (out / "fig3.json").is_file()


def test_second_run_reuses_the_store(quick) -> None:
    out, first, second, pngs, md = quick
    assert (out / "fig3.sqlite").is_file()
    assert first.count("(0 reused, 3 run, 0 failed)") == 5, first
    assert second.count("(3 reused, 0 run, 0 failed)") == 5, second
    # the same figures and numbers; only the wall-time sentence differs
    for name in PNGS:
        assert (out / name).read_bytes() == pngs[name], name
    md2 = (out / "fig3.md").read_text(encoding="utf-8")
    assert md2.splitlines()[3:] == md.splitlines()[3:]
    assert "0 replications run, 15 reused" in md2


def test_store_records_carry_the_trajectory_metrics(quick) -> None:
    con = sqlite3.connect(quick[0] / "fig3.sqlite")
    rows = con.execute("SELECT seed, record, arrays FROM replication").fetchall()
    con.close()
    assert len(rows) == 15
    for seed, rec, blob in rows:
        assert seed == 1  # common random numbers: run.seed + rep at every value
        ctl = json.loads(rec)["control"]
        pos = unpack_arrays(blob)["position"]
        want = trajectory_metrics(np.arange(pos.size) * 0.05, pos)
        for k, v in want.items():
            assert (ctl[k] is None and math.isnan(v)) or ctl[k] == v, k


def test_store_refuses_another_seeding(quick, tmp_path) -> None:
    sc = scenario.load(ROOT / "scenarios" / "paper-fig3a-ks.toml").with_overrides(
        {"run.duration": 2.0, "sweep.values": [1, 10, 20]})
    store = str(quick[0] / "fig3.sqlite")
    res = validate(sc, 1, workers=1, store=store, seeding="common", progress=False)
    assert (res["reused"], res["ran"]) == (3, 0)
    with pytest.raises(StoreError, match="seeding"):
        validate(sc, 1, workers=1, store=store, progress=False)
