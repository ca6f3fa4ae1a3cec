"""Monte Carlo validation of several loops: per-loop records, verdicts, resume, count
sweeps, the report's per-loop parts and the vector engine's per-loop check."""

from __future__ import annotations

import json
import sqlite3
from functools import partial
from pathlib import Path

import pytest
from support import without_wall

from cosim import scenario
from cosim.cli.validate import print_validation
from cosim.errors import EngineError
from cosim.montecarlo.codec import unpack_arrays
from cosim.montecarlo.sweep import prepare, validate

ROOT = Path(__file__).resolve().parents[1]
# two identical Table I AGVs on 3 MHz: each gets the single-loop stage at 1.5 MHz
TWO = {"run": {"duration": 1.0}, "network": {"bandwidth_total": 3e6},
       "loops": [{"name": "agv", "count": 2}]}
ONE = {"run": {"duration": 1.0}, "network": {"bandwidth_total": 1.5e6}}
# one to three AGVs on 300 kHz, 1 s each
COUNT = {"run": {"duration": 1.0}, "network": {"bandwidth_total": 300e3},
         "loops": [{"name": "agv", "count": 2}],
         "sweep": {"parameter": "loops.agv.count", "values": [1, 2, 3], "label": "AGVs"}}


_nowall = partial(without_wall, prefix="wall_")


def _rows(path: Path) -> list[tuple[int, int, dict, dict]]:
    con = sqlite3.connect(path)
    out = [(p, r, json.loads(rec), unpack_arrays(arr)) for p, r, rec, arr in con.execute(
        "SELECT point, rep, record, arrays FROM replication ORDER BY point, rep")]
    con.close()
    return out


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    d = tmp_path_factory.mktemp("two")
    res = {}
    for key, raw in (("two", TWO), ("one", ONE)):
        res[key] = validate(scenario.from_dict(raw), 2, workers=2, store=str(d / f"{key}.sqlite"),
                            progress=False)
    return d, res


def test_every_verdict_of_several_loops_names_its_loop(two):
    _d, res = two
    pt = res["two"]["points"][0]
    assert pt["n_loops"] == 2 and pt["replications"] == 2
    assert list(pt["predicted"]) == list(pt["measured"]) == ["agv-0", "agv-1"]
    assert all(v["loop"] in ("agv-0", "agv-1") for v in pt["verdicts"])
    per = {n: [v for v in pt["verdicts"] if v["loop"] == n] for n in ("agv-0", "agv-1")}
    single = res["one"]["points"][0]
    assert "n_loops" not in single and all("loop" not in v for v in single["verdicts"])
    # loop 0 draws the streams of the one-loop file at its share of the band: the same verdicts
    assert [{k: v for k, v in x.items() if k != "loop"} for x in per["agv-0"]] == \
        single["verdicts"]
    assert pt["predicted"]["agv-0"] == single["predicted"]
    assert pt["measured"]["agv-0"] == single["measured"]
    assert len(per["agv-1"]) == len(per["agv-0"])
    assert sum(pt["tally"].values()) == len(pt["verdicts"])


def test_loop_zero_record_equals_the_one_loop_record(two):
    d, _res = two
    one, multi = _rows(d / "one.sqlite"), _rows(d / "two.sqlite")
    assert len(one) == len(multi) == 2
    for (p1, r1, rec1, arr1), (p2, r2, rec2, arr2) in zip(one, multi, strict=True):
        assert (p1, r1) == (p2, r2) and rec1["seed"] == rec2["seed"]
        assert set(rec2) == {"point", "rep", "seed", "cosim_version", "loops", "wall_seconds",
                             "wall_simulation_seconds"}
        assert list(rec2["loops"]) == ["agv-0", "agv-1"]
        assert _nowall(rec2["loops"]["agv-0"]) == _nowall(rec1)
        assert _nowall(rec2["loops"]["agv-1"]) != _nowall(rec1)  # its own streams
        loop0 = {k.split("/", 1)[1]: v for k, v in arr2.items() if k.startswith("agv-0/")}
        assert loop0.keys() == arr1.keys()
        for k in arr1:
            assert arr1[k].tobytes() == loop0[k].tobytes(), k
        assert {k.split("/", 1)[0] for k in arr2} == {"agv-0", "agv-1"}


def test_second_run_reuses_every_replication(two):
    d, res = two
    again = validate(scenario.from_dict(TWO), 2, workers=2, store=str(d / "two.sqlite"),
                     progress=False)
    assert (again["reused"], again["ran"], again["replications"]) == (2, 0, 2)
    assert _nowall(again["points"]) == _nowall(res["two"]["points"])


def test_text_output_names_the_loops(two, capsys):
    print_validation(two[1]["two"])
    out = capsys.readouterr().out
    assert "2 loops" in out and "loop agv-0:" in out and "loop agv-1:" in out


@pytest.fixture(scope="module")
def count_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("count")
    sc = scenario.from_dict(COUNT)
    res = validate(sc, 2, workers=2, store=str(d / "s.sqlite"), progress=False)
    return d, sc, res


def test_count_sweep_points_run_one_to_three_loops(count_sweep):
    _d, sc, res = count_sweep
    assert [psc.n_loops for _ov, psc in prepare(sc)] == [1, 2, 3]
    pts = res["points"]
    assert [p["overrides"] for p in pts] == [{"loops.agv.count": k} for k in (1, 2, 3)]
    # one copy is the one loop of a file without [[loops]]: no loop field
    assert "n_loops" not in pts[0] and all("loop" not in v for v in pts[0]["verdicts"])
    assert [p["n_loops"] for p in pts[1:]] == [2, 3]
    assert {v["loop"] for v in pts[2]["verdicts"]} == {"agv-0", "agv-1", "agv-2"}
    assert res["replications"] == 6 and res["failed"] == 0


def test_report_has_a_part_per_loop_and_the_comparison_figure(count_sweep, tmp_path):
    from cosim.report.html import write_report

    d, _sc, res = count_sweep
    paths = write_report(d / "s.sqlite", tmp_path / "rep")
    tag = res["scenario_hash"][:12]
    names = {Path(f).name for f in paths["figures"]}
    assert f"{tag}-loops.png" in names
    for loop, n_points in (("agv-0", 3), ("agv-1", 2), ("agv-2", 1)):
        assert f"{tag}-{loop}-sweep.png" in names
        assert sum(1 for f in names if f.startswith(f"{tag}-{loop}-point")) == n_points
    md = Path(paths["markdown"]).read_text()
    html = Path(paths["html"]).read_text()
    for text in (md, html):
        assert "Capacity: predicted against simulated" in text
        assert all(f"Loop {n}" in text for n in ("agv-0", "agv-1", "agv-2"))
    assert f"figures/{tag}-loops.png" in md
    assert "(loop agv-2): loops.agv.count = 3" in md


def test_vector_engine_is_checked_per_loop(tmp_path):
    closed = scenario.from_dict(TWO)
    with pytest.raises(EngineError, match="run.mode"):
        validate(closed, 1, store=str(tmp_path / "c.sqlite"), engine="vector", progress=False)
    assert not (tmp_path / "c.sqlite").exists()
    open_loop = scenario.from_dict({
        "run": {"duration": 2.0, "mode": "open-loop"},
        "network": {"bandwidth_total": 220e3}, "sensing": {"ks": 16},
        "loops": [{"name": "agv", "count": 2}]})
    a = validate(open_loop, 1, workers=1, store=str(tmp_path / "s.sqlite"), progress=False)
    b = validate(open_loop, 1, workers=1, store=str(tmp_path / "v.sqlite"), progress=False,
                 engine="vector")
    assert [v["verdict"] for v in a["points"][0]["verdicts"]] == \
        [v["verdict"] for v in b["points"][0]["verdicts"]]
    ra, rb = _rows(tmp_path / "s.sqlite"), _rows(tmp_path / "v.sqlite")
    _same([_nowall(x[2]) for x in ra], [_nowall(x[2]) for x in rb])
    assert all(r[2]["loops"][n]["links"]["uplink"]["dropped"] > 0
               for r in ra for n in ("agv-0", "agv-1"))


def _same(a, b, path=""):
    """Equal, floats to 1e-9 (the engines may round differently)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9, nan_ok=True), (path, a, b)
    else:
        assert a == b, (path, a, b)
