"""Several loops on one band ([[loops]], FDMA): the one-loop case, streams, allocation, logs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from support import copy_log, without_wall

import cosim
from cosim import scenario
from cosim.budget import network_model
from cosim.spec import loop_specs
from cosim.theory import network_stage

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "scenarios" / "paper-table1.toml"
SHORT = "[run]\nduration = 2.0\n"


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def cosim_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


no_wall = partial(without_wall, drop=("log",))


def test_a_one_entry_file_is_the_file_without_loops(tmp_path):
    plain = write(tmp_path, SHORT + "[sensing]\nks = 6\n[plant]\nx0 = [80.0, 0.0, 0.0]\n",
                  "plain.toml")
    one = write(tmp_path, SHORT + '[[loops]]\nname = "agv"\nsensing.ks = 6\n'
                "plant.x0 = [80.0, 0.0, 0.0]\n", "one.toml")
    a = cosim_cli("run", str(plain), "--json", "--out", str(tmp_path / "a.mcap"))
    b = cosim_cli("run", str(one), "--json", "--out", str(tmp_path / "b.mcap"))
    assert a.returncode == b.returncode == 0, a.stderr + b.stderr
    sa, sb = json.loads(a.stdout), json.loads(b.stdout)
    assert "loops" not in sb and no_wall(sa) == no_wall(sb)
    topics = {c.topic for c in make_reader(open(tmp_path / "b.mcap", "rb"))
              .get_summary().channels.values()}
    assert "/plant/state" in topics and not any(t.startswith("/loop/agv") for t in topics)
    ba, bb = cosim.bounds(plain), cosim.bounds(one)
    assert ba == bb and ba["ks"] == 6


def test_several_loops_run_log_and_replay(tmp_path):
    path = write(tmp_path, SHORT + '[[loops]]\nname = "agv"\ncount = 2\nsensing.ks = 4\n'
                 '[[loops]]\nname = "far"\nplant.x0 = [150.0, 0.0, 0.0]\n')
    log = tmp_path / "r.mcap"
    r = cosim_cli("run", str(path), "--json", "--out", str(log))
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert list(s["loops"]) == ["agv-0", "agv-1", "far"] and s["n_loops"] == 3
    per = s["loops"].values()
    assert s["rounds"] == sum(x["rounds"] for x in per) == 3 * 40
    assert s["packets"]["uplink"] == sum(x["packets"]["uplink"] for x in per)
    assert s["loops"]["agv-0"]["links"]["uplink"]["arrived"] == 4 * 41
    assert s["loops"]["far"]["links"]["uplink"]["arrived"] == 10 * 41
    # the bandwidth is shared: the three allocations fill W_0 = 1.5 MHz
    w = sum(x["predicted"]["W_u"] + x["predicted"]["W_d"] for x in per)
    assert w == pytest.approx(1.5e6, rel=1e-9)
    # each loop starts where its own scenario says and moves toward 0
    assert abs(s["loops"]["far"]["final_state"][0]) < 150
    # the log: every loop's topics under /loop/<name>, a schema per topic
    summ = make_reader(open(log, "rb")).get_summary()
    topics = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
    for name in ("agv-0", "agv-1", "far"):
        assert topics[f"/loop/{name}/plant/state"] == topics[f"/loop/{name}/plant/state"]
        assert f"/loop/{name}/control/p1" in topics and f"/loop/{name}/loop/cycle" in topics
    assert not any(t == "/plant/state" for t in topics)
    rep = cosim.replay(log)
    for name, x in s["loops"].items():
        for key in ("rounds", "rounds_lost", "loss_rate", "cycle_time_p50", "cycle_time_p99"):
            assert rep["loops"][name][key] == x[key], (name, key)
        assert rep["loops"][name]["final_state"] == x["final_state"]
        assert rep["loops"][name]["links"]["uplink"]["delay_p99"] == \
            x["links"]["uplink"]["delay_p99"]
    v = cosim_cli("replay", str(log), "--verify")
    assert v.returncode == 0 and "identical" in v.stdout


def test_a_log_of_several_loops_cut_short_is_read_up_to_its_last_intact_chunk(tmp_path):
    """A crashed run of several loops (a log without summary and footer, as SIGKILL leaves
    it): replay reads every loop up to the last intact chunk and says so, exit 0."""
    path = write(tmp_path, SHORT + '[[loops]]\nname = "agv"\ncount = 2\n')
    full = tmp_path / "full.mcap"
    assert cosim_cli("run", str(path), "--out", str(full)).returncode == 0
    small = tmp_path / "small-chunks.mcap"
    copy_log(full, small, chunk_size=16_384)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small.read_bytes()[: small.stat().st_size * 2 // 3])
    whole = json.loads(cosim_cli("replay", str(small), "--json").stdout)
    r = cosim_cli("replay", str(cut), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["truncated"] is True and rep["interrupted"] is None
    assert 0 < rep["t_last"] < whole["t_last"]
    last = 0  # the last message time of the intact chunks, by the official stream reader
    with open(cut, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                last = max(last, getattr(rec, "log_time", 0))
        except Exception:  # noqa: BLE001 - the cut record at the end
            pass
    assert rep["t_last"] == last / 1e9
    assert 0 < rep["rounds"] < whole["rounds"]
    assert r.stderr.splitlines()[-1] == (f"cosim: warning: {cut} is truncated (no summary/footer:"
                                         f" the run did not finish); read up to t = "
                                         f"{rep['t_last']:.6g} s")
    text = cosim_cli("replay", str(cut))
    assert text.returncode == 0 and "[TRUNCATED]" in text.stdout, text.stderr


def test_adding_a_loop_changes_no_draw_of_the_others():
    two = {"run": {"duration": 1.0},
           "loops": [{"name": "a", "sensing": {"ks": 3}}, {"name": "b", "sensing": {"ks": 5}}]}
    three = {**two, "loops": two["loops"] + [{"name": "c", "sensing": {"ks": 2}}]}
    s2 = {s.name: s for s in loop_specs(scenario.from_dict(two))}
    s3 = {s.name: s for s in loop_specs(scenario.from_dict(three))}
    assert list(s3) == ["a", "b", "c"]
    for name in ("a", "b"):
        for i in range(s2[name].ks):  # sensor noise
            assert np.array_equal(s2[name].rng("sensor", i).normal(size=50),
                                  s3[name].rng("sensor", i).normal(size=50))
        for link in ("uplink", "downlink"):  # fading and decoding-error draws
            for attr in ("fading_seed", "error_seed"):
                a = getattr(getattr(s2[name], link), attr)
                b = getattr(getattr(s3[name], link), attr)
                assert np.array_equal(a.generate_state(4), b.generate_state(4))
    # ... while the loops' streams differ from each other
    assert not np.array_equal(s3["b"].rng("sensor", 0).normal(size=5),
                              s3["c"].rng("sensor", 0).normal(size=5))
    # the first loop keeps the streams of a file without [[loops]]
    plain = loop_specs(scenario.from_dict({"run": {"duration": 1.0}, "sensing": {"ks": 3}}))[0]
    assert np.array_equal(plain.rng("sensor", 0).normal(size=5),
                          s3["a"].rng("sensor", 0).normal(size=5))


def test_loops_whose_stream_names_collide_are_refused():
    """"plumless" and "buckeroo" have the same CRC-32 (a known pair), so the streams
    loop/<name>/<component> of equal-length names do too: the same draws for two loops."""
    import zlib

    from cosim.streams import first_collision

    assert zlib.crc32(b"plumless") == zlib.crc32(b"buckeroo")
    assert zlib.crc32(b"loop/plumless/sensor") == zlib.crc32(b"loop/buckeroo/sensor")
    assert first_collision(["", "plumless", "buckeroo"]) == ("plumless", "buckeroo")
    assert first_collision(["", "plumless", "other", "cell-0", "cell-1"]) is None
    loops = [{"name": n} for n in ("first", "plumless", "other", "buckeroo")]
    with pytest.raises(cosim.ScenarioError, match=r"^loops\.buckeroo\.name: .*'plumless'"):
        scenario.from_dict({"run": {"duration": 1.0}, "loops": loops})
    ok = loop_specs(scenario.from_dict({"run": {"duration": 1.0}, "loops": loops[:3]}))
    draws = [s.rng("sensor", 0).normal(size=4).tolist() for s in ok]
    assert len({tuple(d) for d in draws}) == 3


@pytest.mark.parametrize("m", [2, 7, 23, 24, 50])
def test_identical_loops_get_the_single_loop_stage_at_a_share(m):
    rep = cosim.bounds(scenario.from_dict({"loops": [{"name": "agv", "count": m}]}))
    single = scenario.load(TABLE1, [])
    alone = network_stage(dataclasses.replace(network_model(single), bandwidth_total=1.5e6 / m))
    assert rep["n_loops"] == m and rep["max_loops"] == cosim.bounds(single)["max_loops"]
    for row in rep["loops"]:
        if alone.feasible:
            assert row["allocation"] == "optimal"
            for key in ("W_u", "W_d", "D_u_max", "D_d_max"):
                assert row[key] == pytest.approx(getattr(alone, key), rel=1e-6)
            assert row["log10_eps_c"] == pytest.approx(alone.log10_eps_c, rel=1e-6)
        else:
            assert row["allocation"] == "infeasible_fallback"
    assert rep["feasible"] == alone.feasible == (m <= rep["max_loops"])


def test_max_loops_is_the_largest_feasible_share():
    net = network_model(scenario.load(TABLE1, []))
    feasible = [m for m in range(1, 60)
                if network_stage(dataclasses.replace(net, bandwidth_total=1.5e6 / m)).feasible]
    assert cosim.bounds(TABLE1)["max_loops"] == max(feasible)


@pytest.mark.parametrize("body, key", [
    ('[[loops]]\nname = "a b"\n', "loops[0].name"),
    ('[[loops]]\nname = "a"\nnetwork.fading = "awgn"\n', "loops.a.network.fading"),
    ('[[loops]]\nname = "a"\nsensing.ks = 0\n', "loops.a.sensing.ks"),
    ('[[loops]]\nname = "a"\ncount = 0\n', "loops.a.count"),
    ('[[loops]]\nname = "a"\n[[loops]]\nname = "a"\n', "loops.a"),
    ('[[loops]]\nname = "a"\nsensing.kz = 1\n', "loops.a.sensing.kz"),
])
def test_bad_loops_exit_2_naming_the_key(tmp_path, body, key):
    r = cosim_cli("bounds", str(write(tmp_path, body)))
    assert r.returncode == 2
    assert r.stderr.strip().startswith(f"cosim: error: {key}") and "\n" not in r.stderr.strip()


def test_set_reaches_one_loop_and_validate_runs_several(tmp_path):
    path = write(tmp_path, SHORT + '[[loops]]\nname = "a"\n[[loops]]\nname = "b"\n')
    sc = scenario.load(path, ["loops.b.sensing.ks=3"])
    ks = {s.name: s.ks for s in loop_specs(sc)}
    assert ks == {"a": 10, "b": 3}
    bad = cosim_cli("run", str(path), "--set", "loops.zz.sensing.ks=3")
    assert bad.returncode == 2 and "loops.zz" in bad.stderr
    store = tmp_path / "v.sqlite"
    v = cosim_cli("validate", str(path), "--reps", "1", "--store", str(store))
    assert v.returncode == 0 and "loop a:" in v.stdout and "loop b:" in v.stdout  # issue 10


def test_a_loop_starts_from_the_given_values_not_the_top_levels_defaults(tmp_path):
    path = write(tmp_path, SHORT + "[control]\nu_min = -3.0\n"
                 '[[loops]]\nname = "dbl"\nplant.model = "lti"\n'
                 "plant.A = [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0],"
                 " [0.0, 0.0, 0.0, 0.0]]\n"
                 "plant.B = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]\n"
                 "plant.x0 = [1.0, 0.0, -1.0, 0.0]\n"
                 '[[loops]]\nname = "agv"\n')
    sc = scenario.load(path)
    loops = dict(sc.loop_scenarios())
    assert loops["dbl"]["plant"]["discretization"] == "zoh"  # the LTI default, not the AGV's
    assert loops["agv"]["plant"]["discretization"] == "euler"
    specs = {s.name: s for s in loop_specs(sc)}
    assert specs["dbl"].control.u_min.tolist() == [-3.0, -3.0]  # a scalar limit per input
    assert dict(scenario.from_json(sc.to_json()).loop_scenarios())["dbl"].data == \
        loops["dbl"].data
    more = cosim.load_scenario(sc, {"loops.agv.sensing.ks": 4})
    assert dict(more.loop_scenarios())["agv"]["sensing"]["ks"] == 4


def test_joint_p1_is_refused_with_several_loops():
    with pytest.raises(scenario.ScenarioError, match=r"^loops\.b\.control\.p1"):
        scenario.from_dict({"loops": [{"name": "a"},
                                      {"name": "b", "control": {"p1": "joint"}}]})
    one = scenario.from_dict({"loops": [{"name": "a", "control": {"p1": "joint"}}]})
    assert one.loop_scenarios()[0][1]["control"]["p1"] == "joint"  # one loop may


def test_replay_of_a_one_entry_file_reads_the_loops_own_scenario(tmp_path):
    one = write(tmp_path, SHORT + '[[loops]]\nname = "near"\nsensing.ks = 2\n'
                "plant.x0 = [30.0, 0.0, 0.0]\n")
    run = cosim.simulate(one, log=tmp_path / "one.mcap")
    rep = cosim.replay(tmp_path / "one.mcap")
    for key in ("rounds", "loss_rate", "cycle_time_p99", "settling_time", "final_state"):
        assert rep[key] == run.summary[key], key
    assert rep["settling_threshold"] == pytest.approx(1.5)


def test_replay_plots_one_loop_of_several(tmp_path):
    path = write(tmp_path, SHORT + '[[loops]]\nname = "a"\n[[loops]]\nname = "b"\n'
                 "plant.x0 = [50.0, 0.0, 0.0]\n")
    log = tmp_path / "r.mcap"
    assert cosim_cli("run", str(path), "--out", str(log)).returncode == 0
    need = cosim_cli("replay", str(log), "--plot", str(tmp_path / "x.png"))
    assert need.returncode == 2 and "--loop" in need.stderr and "a, b" in need.stderr
    assert not (tmp_path / "x.png").exists()
    bad = cosim_cli("replay", str(log), "--loop", "zz", "--verify")  # checked before a re-run
    assert bad.returncode == 2 and "zz" in bad.stderr and bad.stderr.count("\n") == 1
    # --loop alone reports that loop only, with the log's own fields; a new folder is made
    whole = json.loads(cosim_cli("replay", str(log), "--json").stdout)
    one = json.loads(cosim_cli("replay", str(log), "--json", "--loop", "b").stdout)
    assert one == {"log": str(log), "truncated": False, "interrupted": None,
                   "cosim_version": whole["cosim_version"], "loop": "b", **whole["loops"]["b"]}
    text = cosim_cli("replay", str(log), "--loop", "b", "--plot",
                     str(tmp_path / "new" / "dir" / "b.png"))
    assert text.returncode == 0 and (tmp_path / "new" / "dir" / "b.png").stat().st_size > 10_000
    pos = f"position {whole['loops']['b']['final_state'][0]:.4g} m"
    assert "loop a:" not in text.stdout and pos in text.stdout
    assert whole["loops"]["a"]["final_state"][0] != whole["loops"]["b"]["final_state"][0]
    assert text.stdout.startswith(f"cosim replay: {log}  (closed-loop, seed 1")


def test_the_factory_log_has_a_schema_per_topic_and_verifies(tmp_path):
    log = tmp_path / "factory.mcap"
    r = cosim_cli("run", str(ROOT / "scenarios" / "factory.toml"), "--set", "run.duration=0.5",
                  "--out", str(log))
    assert r.returncode == 0, r.stderr
    summ = make_reader(open(log, "rb")).get_summary()
    assert all(c.schema_id in summ.schemas for c in summ.channels.values())
    names = {c.topic.split("/")[2] for c in summ.channels.values()}
    assert names == {"agv-0", "agv-1", "agv-2", "agv-3", "sparse-0", "sparse-1", "dense",
                     "cartpole"}
    v = cosim_cli("replay", str(log), "--verify")
    assert v.returncode == 0 and "identical" in v.stdout
    pts = scenario.load(ROOT / "scenarios" / "factory.toml").sweep_points()
    assert [p["loops.agv.count"] for p in pts] == [1, 4, 8, 12]
