"""``cosim replay``: figures from the log, --verify, --plot, crash safety, bad logs.

The figures are checked against an independent computation from the messages
(read with the official ``mcap`` reader) and against ``cosim run --json``.
Subprocess tests run ``python -m cosim replay`` as a user would.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from support import copy_log

from cosim import __version__
from cosim.cli import UsageError, build_parser
from cosim.cli.replay import cmd_replay
from cosim.log import LogError, LogReader, LogWriter
from cosim.log.accumulator import Thinned

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
LOSSY = ["--set", "run.mode=open-loop", "--set", "network.bandwidth_total=110e3",
         "--set", "sensing.ks=16", "--set", "run.duration=5"]
LONG = ["--set", "run.mode=open-loop", "--set", "run.duration=3000"]
LINK_FIELDS = ("delivered", "dropped", "drop_rate", "delay_mean", "delay_p50", "delay_p99",
               "delay_p999")


def cosim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)




def replay(capsys, *argv: str) -> tuple[int, str, str]:
    """``cosim replay ARGV`` in-process, with cli.main's error handling (exit 2, one line)."""
    p = build_parser()
    capsys.readouterr()
    try:
        args = p.parse_args(["replay", *argv])
        status = cmd_replay(args)
    except (UsageError, LogError) as exc:
        print(f"cosim: error: {exc}", file=sys.stderr)
        status = 2
    out = capsys.readouterr()
    return status, out.out, out.err


def replay_json(capsys, path: Path | str, *more: str) -> dict[str, Any]:
    status, out, err = replay(capsys, str(path), "--json", *more)
    assert status == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def lossy(tmp_path_factory) -> tuple[Path, dict[str, Any]]:
    """A 5 s open-loop run at W_0 = 110 kHz, k_s = 16 (uplink drops) and its run --json."""
    out = tmp_path_factory.mktemp("lossy") / "run.mcap"
    r = cosim("run", TABLE1, *LOSSY, "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


@pytest.fixture(scope="module")
def closed(tmp_path_factory) -> tuple[Path, dict[str, Any]]:
    """A 5 s closed-loop run at W_0 = 110 kHz, k_s = 16 (P1 every round) and its run --json."""
    out = tmp_path_factory.mktemp("closed") / "run.mcap"
    r = cosim("run", TABLE1, "--set", "network.bandwidth_total=110e3", "--set", "sensing.ks=16",
              "--set", "run.duration=5", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    return out, json.loads(r.stdout)


def direct_figures(path: Path) -> dict[str, Any]:
    """The figures computed here from the messages, read with the official mcap reader."""
    delays: dict[str, list[float]] = defaultdict(list)
    dropped: Counter = Counter()
    counts: Counter = Counter()
    cycle, lost, final, status = [], [], None, Counter()
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            m = json.loads(message.data)
            topic = channel.topic
            counts[topic] += 1
            if topic.startswith("/net/"):
                link = topic.split("/")[2]
                if m["dropped"]:
                    dropped[link] += 1
                else:
                    delays[link].append(m["delay"])
            elif topic == "/loop/cycle":
                lost.append(m["lost"])
                if m["cycle_time"] is not None:
                    cycle.append(m["cycle_time"])
            elif topic == "/plant/state":
                final = m["x"]
            elif topic == "/control/p1":
                status[m["status"]] += 1
    links = {}
    for link in ("uplink", "downlink"):
        d = np.array(delays[link])
        n = len(d) + dropped[link]
        links[link] = {"delivered": len(d), "dropped": dropped[link],
                       "drop_rate": dropped[link] / n if n else None,
                       "delay_mean": float(d.mean()), "delay_p50": float(np.quantile(d, 0.5)),
                       "delay_p99": float(np.quantile(d, 0.99)),
                       "delay_p999": float(np.quantile(d, 0.999))}
    ct = np.array(cycle)
    return {"loss_rate": sum(lost) / len(lost), "rounds": len(lost),
            "cycle_time_p50": float(np.quantile(ct, 0.5)),
            "cycle_time_p99": float(np.quantile(ct, 0.99)), "links": links,
            "final_state": final, "p1_status": dict(status), "messages": dict(counts),
            "samples": counts["/sensing/sample"]}


# --- figures -------------------------------------------------------------------------------


def test_figures_equal_the_messages_and_cosim_run(capsys, lossy):
    path, run = lossy
    rep = replay_json(capsys, path)
    direct = direct_figures(path)
    assert rep["truncated"] is False
    assert run["links"]["uplink"]["dropped"] > 0  # the point of this scenario
    for key in ("loss_rate", "rounds", "cycle_time_p50", "cycle_time_p99", "final_state",
                "p1_status"):
        assert rep[key] == direct[key] == run[key], key
    for link in ("uplink", "downlink"):
        for f in LINK_FIELDS:
            assert rep["links"][link][f] == direct["links"][link][f] == run["links"][link][f], \
                (link, f)
        # arrived / queued: exact for the uplink, inferred for the downlink
        for f in ("arrived", "queued"):
            assert rep["links"][link][f] == run["links"][link][f], (link, f)
    assert rep["packets"] == run["packets"]
    assert rep["packets"]["uplink"] == direct["samples"]
    for k in ("round_drop_rate", "cycle_time_mean", "cycle_time_max", "rounds_lost", "duration",
              "mode", "seed"):
        assert rep[k] == run[k], k
    assert rep["messages"] == direct["messages"]
    # D_max next to the delays: the design allocation of the logged scenario
    for link, key in (("uplink", "D_u_max"), ("downlink", "D_d_max")):
        assert rep["links"][link]["D_max"] == run["predicted"][key]
        assert rep["links"][link]["D_max_source"] == "allocation"
    assert rep["settling_time"] is None  # open loop: the vehicle never moves


def test_closed_loop_figures_equal_cosim_run(capsys, closed):
    path, run = closed
    rep = replay_json(capsys, path)
    assert run["p1_status"], "the closed-loop run solved P1 no time"
    for key, value in run.items():
        if key in ("wall_seconds", "log", "links", "predicted"):
            continue
        assert rep[key] == value, key
    for link in ("uplink", "downlink"):
        assert {f: rep["links"][link][f] for f in run["links"][link]} == run["links"][link]
        assert rep["links"][link]["D_max_source"] == "/control/p1"
    assert {k: rep["predicted"][k] for k in run["predicted"]} == run["predicted"]
    assert rep["p1_solve_ms_p50"] > 0


def test_text_report_says_what_matters(capsys, lossy):
    status, out, _ = replay(capsys, str(lossy[0]))
    assert status == 0
    for text in ("duration", "loss rate", "cycle time", "p99", "uplink", "downlink", "D_max",
                 "dropped", "final state", "settling time", "ms", "P1"):
        assert text in out, text


def test_text_report_gives_p1_solve_times_in_one_unit(capsys, closed):
    """The solve times are logged in ms: printed with an SI prefix of seconds (77.09 us,
    not '77.09 mms'), the same figure as --json's."""
    path, _ = closed
    figures = replay_json(capsys, path)
    status, out, _ = replay(capsys, str(path))
    assert status == 0
    got = re.search(r"solve time p50 ([0-9.]+) (us|ms|s), p99 ([0-9.]+) (us|ms|s), "
                    r"max ([0-9.]+) (us|ms|s) \(wall clock\)", out)
    assert got, out
    scale = {"us": 1e-3, "ms": 1.0, "s": 1e3}
    for i, key in ((1, "p1_solve_ms_p50"), (3, "p1_solve_ms_p99"), (5, "p1_solve_ms_max")):
        assert float(got[i]) * scale[got[i + 1]] == pytest.approx(figures[key], rel=1e-3)


def test_thinned_series_keeps_at_most_max_rows():
    s = Thinned(2, max_rows=100)
    for i in range(10_000):
        s.add(float(i), 2.0 * i)
    rows = s.rows()
    assert len(rows) <= 100 and s.stride == 128
    assert np.all(rows[:, 0] % s.stride == 0) and np.all(rows[:, 1] == 2 * rows[:, 0])


# --- verify ----------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["lossy", "closed"])
def test_verify_passes_on_a_fresh_log(capsys, request, which):
    path = request.getfixturevalue(which)[0]
    status, out, err = replay(capsys, str(path), "--verify")
    assert status == 0, out + err
    n = sum(direct_figures(path)["messages"].values())
    assert out.strip() == f"verified: {n} messages identical"


@pytest.mark.parametrize("target", ["/net/downlink/packet", "/control/p1"])
def test_verify_names_the_first_changed_message(capsys, lossy, closed, tmp_path, target):
    path = closed[0] if target == "/control/p1" else lossy[0]
    assert target in direct_figures(path)["messages"], f"the run has no {target} messages"
    seen = {}

    def change(topic, i, msg):
        if topic == target and i == 7:
            msg = copy.deepcopy(msg)
            if topic == "/control/p1":
                msg["u_sequence"][0] += 1e-3
            else:
                msg["bits"] += 1
            seen["t"] = msg["t"]
        return msg

    bad = tmp_path / "changed.mcap"
    copy_log(path, bad, change=change)
    status, out, _ = replay(capsys, str(bad), "--verify")
    assert status == 1
    lines = out.strip().splitlines()
    assert len(lines) == 1
    field = "u_sequence[0]" if target == "/control/p1" else "bits"
    assert target in lines[0] and f"field {field}" in lines[0]
    assert f"t = {seen['t']:.9g} s" in lines[0]


def test_verify_refuses_other_version_and_measured_compute_delay(capsys, lossy, tmp_path):
    other = tmp_path / "other.mcap"
    copy_log(lossy[0], other, version="0.0.1")
    status, out, _ = replay(capsys, str(other), "--verify")
    assert status == 1 and "cosim 0.0.1" in out and f"cosim {__version__}" in out

    sc = copy.deepcopy(LogReader(lossy[0]).metadata["scenario"])
    sc["control"]["compute_delay"] = "measured"
    measured = tmp_path / "measured.mcap"
    copy_log(lossy[0], measured, scenario=sc)
    status, out, err = replay(capsys, str(measured), "--verify")
    assert status == 2 and "compute_delay" in err and len(err.strip().splitlines()) == 1


# --- plot ------------------------------------------------------------------------------------


def test_plot_png_and_svg(capsys, lossy, tmp_path):
    png, svg = tmp_path / "fig.png", tmp_path / "fig.svg"
    assert replay(capsys, str(lossy[0]), "--plot", str(png))[0] == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert replay(capsys, str(lossy[0]), "--plot", str(svg), "--json")[0] == 0
    text = svg.read_text()
    assert "<svg" in text[:2000] and "delay [ms]" in text
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]


def test_plot_with_p1_and_motion(capsys, lossy, tmp_path):
    """A closed-loop-like log (synthesised: motion and /control/p1) plots all panels."""
    r = LogReader(lossy[0])
    meta = r.metadata
    sc = copy.deepcopy(meta["scenario"])
    sc["run"]["mode"] = "closed-loop"
    path = tmp_path / "closed.mcap"
    with LogWriter(path, scenario=sc, seed=meta["seed"], cosim_version=__version__) as w:
        for topic, ns, msg in r.messages():
            t = ns / 1e9
            if topic == "/plant/state":
                msg = {"t": t, "x": [100 * math.exp(-t), -100 * math.exp(-t), 0.0], "u": -1.0}
            elif topic == "/loop/cycle":
                w.write("/control/p1", t, {
                    "t": t, "round": msg["round"], "xhat": [0, 0, 0], "n_samples": 3,
                    "u_sequence": [0.0] * 10, "W_u": 9e4, "W_d": 2e4, "eps_u": 1e-4,
                    "eps_d": 1e-5, "eps_c": 1.1e-4, "D_u_max": 0.03, "D_d_max": 0.12, "C_u": 1.0,
                    "C_d": 1.0, "lambda_u": 1.0, "lambda_d": 1.0, "J": 1.0, "slack": 0.0,
                    "status": "optimal", "iterations": 5, "wall_solve_ms": 2.5,
                    "solver": "exact"})
            w.write(topic, t, msg)
    png = tmp_path / "closed.png"
    rep = replay_json(capsys, path, "--plot", str(png))
    assert png.stat().st_size > 10_000
    assert rep["links"]["uplink"]["D_max"] == 0.03
    assert rep["links"]["uplink"]["D_max_source"] == "/control/p1"
    assert rep["p1_status"] == {"optimal": rep["rounds"]}
    assert rep["p1_solve_ms_p50"] == 2.5
    # settling: the first logged step from which |x| < 0.05 * 100 m for good (e^-t < 0.05)
    assert rep["settling_time"] == pytest.approx(math.ceil(math.log(20) / 0.05) * 0.05)


def test_plot_bad_extension_is_a_usage_error(capsys, lossy, tmp_path):
    status, out, err = replay(capsys, str(lossy[0]), "--plot", str(tmp_path / "fig.pdf"))
    assert status == 2 and out == "" and "--plot" in err and len(err.strip().splitlines()) == 1


# --- crash safety ----------------------------------------------------------------------------


def parts(out: Path) -> list[Path]:
    """The ``.part`` files of writers of ``out`` (``RUN.mcap.<pid>.<random>.part``)."""
    return sorted(out.parent.glob(out.name + ".*.part"))


def start_long_run(out: Path) -> subprocess.Popen:
    """A long open-loop run, returned once its first chunk is on disk (the loop is running)."""
    p = subprocess.Popen([sys.executable, "-m", "cosim", "run", TABLE1, *LONG, "--out",
                          str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        found = parts(out)
        if found and found[0].stat().st_size > 100_000:
            return p
        if p.poll() is not None:
            raise AssertionError(f"run ended early: {p.communicate()}")
        time.sleep(0.05)
    p.kill()
    raise AssertionError("the run wrote no chunk within 60 s")


@pytest.mark.parametrize(("sig", "times", "status"), [(signal.SIGINT, 1, 130),
                                                       (signal.SIGTERM, 1, 143),
                                                       (signal.SIGINT, 3, 130)])
def test_signal_finishes_the_log(capsys, tmp_path, sig, times, status):
    out = tmp_path / "run.mcap"
    p = start_long_run(out)
    for _ in range(times):
        p.send_signal(sig)
        time.sleep(0.01)
    _, err = p.communicate(timeout=60)
    # A repeated signal may land after the log is finished and the handlers are restored,
    # killing the process by that signal: a shell reports that as 128 + N too.
    assert p.returncode == status or (times > 1 and p.returncode == -sig), err
    assert "Traceback" not in err
    assert out.exists() and not parts(out)
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count
    rep = replay_json(capsys, out)
    assert rep["truncated"] is False and rep["t_last"] > 0


def test_signal_inside_a_log_write_waits_for_the_next_write(tmp_path):
    """A signal whose handler runs inside the log's code (here: under LoopLog.write, in
    cosim.log) is not raised there: the write completes, the next write writes its message
    and then raises Interrupted, and every message is in the closed log."""
    from cosim.log.loop_log import LoopLog
    from cosim.runner import Interrupted, _GuardedLog, _SignalGuard

    with pytest.raises(Interrupted):  # outside the log's code: at once
        _SignalGuard().handler(signal.SIGINT, sys._getframe())
    # cosim.log code running without a guarded log (a --no-log run importing a module):
    # no later write would raise the signal, so it is raised at once
    in_log: dict = {"__name__": "cosim.log.schemas", "sys": sys}
    exec("def here():\n    return sys._getframe()\n", in_log)
    with pytest.raises(Interrupted):
        _SignalGuard().handler(signal.SIGINT, in_log["here"]())
    guard = _SignalGuard()
    writer = LogWriter(str(tmp_path / "run.mcap"), scenario={}, seed=0, cosim_version="t")

    class Probe:  # the writer, with a signal delivered in the middle of the first write
        fired = False

        def write(self, topic, t, msg):
            if not Probe.fired:
                Probe.fired = True
                guard.handler(signal.SIGINT, sys._getframe())  # LoopLog.write is a caller
            writer.write(topic, t, msg)

        def flush(self):
            writer.flush()

    log = LoopLog(_GuardedLog(Probe(), guard), "a")
    log.write("/loop/cycle", 0.5, {"t": 0.5})  # the handler ran inside: nothing raised
    with pytest.raises(Interrupted) as exc:
        log.write("/loop/cycle", 1.0, {"t": 1.0})
    assert exc.value.status == 130
    with pytest.raises(Interrupted):  # swallowed: the next write raises it again
        log.write("/loop/cycle", 1.5, {"t": 1.5})
    with pytest.raises(Interrupted):  # armed, but outside the log's code: at once
        guard.handler(signal.SIGINT, sys._getframe())
    guard.closing = True
    writer.close()
    got = [(topic, m["t"]) for topic, _, m in LogReader(str(tmp_path / "run.mcap")).messages()]
    assert got == [("/loop/a/loop/cycle", 0.5), ("/loop/a/loop/cycle", 1.0),
                   ("/loop/a/loop/cycle", 1.5)]


def test_paced_log_raises_a_signal_when_its_write_returns(tmp_path):
    """A paced run (--realtime) may be wall seconds from its next message: there a signal
    held inside a write is raised as soon as that write returns, after its message."""
    from cosim.runner import Interrupted, _GuardedLog, _SignalGuard

    guard = _SignalGuard()
    writer = LogWriter(str(tmp_path / "run.mcap"), scenario={}, seed=0, cosim_version="t")

    class Probe:  # the writer, with a signal delivered in the middle of the write
        def write(self, topic, t, msg):
            guard.handler(signal.SIGINT, sys._getframe())  # _GuardedLog.write is a caller
            writer.write(topic, t, msg)

    log = _GuardedLog(Probe(), guard, armed=True)
    with pytest.raises(Interrupted) as exc:
        log.write("/loop/cycle", 0.5, {"t": 0.5})
    assert exc.value.status == 130
    guard.closing = True
    writer.close()
    assert [m["t"] for _, _, m in LogReader(str(tmp_path / "run.mcap")).messages()] == [0.5]


def test_signal_while_the_log_closes_is_reported(tmp_path, monkeypatch):
    """A real SIGINT delivered while the finished run's log is being closed cannot cut the
    footer; the log is complete, and the run reports the interruption (exit 130)."""
    from cosim import scenario
    from cosim.runner import Interrupted, simulate_scenario

    close = LogWriter.close

    def close_with_a_signal(self):
        os.kill(os.getpid(), signal.SIGINT)  # its handler runs at the next bytecode
        close(self)

    monkeypatch.setattr(LogWriter, "close", close_with_a_signal)
    sc = scenario.load(str(ROOT / "scenarios" / "paper-table1.toml"), ["run.duration=0.5"])
    out = tmp_path / "run.mcap"
    with pytest.raises(Interrupted) as exc:
        simulate_scenario(sc, out=out, handle_signals=True)
    assert exc.value.status == 130
    reader = LogReader(str(out))
    assert sum(1 for _ in reader.messages()) > 0 and not parts(out)
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None  # the footer and summary are there


def count_intact_messages(part: Path) -> int:
    """Messages in the complete chunks of a cut file, by the official stream reader."""
    n = 0
    with open(part, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                n += type(rec).__name__ == "Message"
        except Exception:  # the cut record at the end
            pass
    return n


def test_sigkill_leaves_a_part_log_that_replay_reads(capsys, tmp_path):
    out = tmp_path / "run.mcap"
    p = start_long_run(out)
    time.sleep(0.5)
    p.kill()
    p.communicate(timeout=30)
    assert not out.exists() and len(parts(out)) == 1
    part = parts(out)[0]
    assert part.name.startswith(f"run.mcap.{p.pid}.")  # the killed writer's own .part
    rep = replay_json(capsys, part)
    assert rep["truncated"] is True and rep["t_last"] > 0 and rep["rounds"] > 0
    assert sum(rep["messages"].values()) == count_intact_messages(part)
    status, out_text, err = replay(capsys, str(out), "--json")  # the final name: falls back
    assert status == 0 and "truncated" in err and str(part) in err
    assert json.loads(out_text)["messages"] == rep["messages"]


def test_a_log_cut_short_is_read_up_to_its_last_intact_chunk(capsys, lossy, tmp_path):
    small = tmp_path / "small-chunks.mcap"
    copy_log(lossy[0], small, chunk_size=16_384)
    data = small.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    rep = replay_json(capsys, cut)
    full = replay_json(capsys, small)
    assert rep["truncated"] is True and 0 < rep["t_last"] < full["t_last"]
    assert sum(rep["messages"].values()) == count_intact_messages(cut)
    cut.write_bytes(data[:2000])  # header and metadata only: nothing to report
    status, _, err = replay(capsys, str(cut))
    assert status == 2 and "no intact messages" in err


def test_verify_of_a_log_cut_short_re_runs_only_past_its_last_message(lossy, tmp_path,
                                                                     monkeypatch):
    """The intact part is compared as a prefix of a re-run stopped just past its last message
    (a SIGKILL-ed 2000 s run's ``.part`` is not re-run for 2000 s)."""
    import cosim.runner as runner

    small = tmp_path / "small-chunks.mcap"
    copy_log(lossy[0], small, chunk_size=16_384)
    cut = tmp_path / "cut.mcap"
    data = small.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    t_last = max(ns for _, ns, _ in LogReader(cut).messages()) / 1e9
    stops: list[float | None] = []
    real = runner.simulate_scenario

    def spy(*args, **kw):
        stops.append(kw.get("stop_after"))
        return real(*args, **kw)

    monkeypatch.setattr(runner, "simulate_scenario", spy)
    status, line = runner.verify_log(str(cut))
    assert status == 0 and line.endswith("(the log is truncated: its intact part was "
                                         "compared)"), line
    assert stops == [pytest.approx(t_last + 1e-6, abs=1e-9)] and t_last < 4.0
    status, _ = runner.verify_log(str(small))  # a whole log: the whole run
    assert status == 0 and stops[-1] is None


# --- bad logs --------------------------------------------------------------------------------


def bad_logs(tmp_path: Path, good: Path) -> dict[str, Path]:
    text = tmp_path / "text.mcap"
    text.write_text("this is not an MCAP file\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    corrupt = tmp_path / "corrupt.mcap"
    data = bytearray(good.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)  # zero a stretch inside a chunk
    corrupt.write_bytes(bytes(data))
    foreign = tmp_path / "foreign.mcap"  # MCAP, cosim metadata, none of the cosim topics
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("scenario", LogReader(good).raw_metadata)
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/other", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    malformed = tmp_path / "malformed.mcap"  # a /plant/state message without its x
    with open(malformed, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("scenario", LogReader(good).raw_metadata)
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/plant/state", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, data=b'{"t": 0.0}', publish_time=0)
        w.finish()
    nometa = tmp_path / "nometa.mcap"  # MCAP without the cosim metadata
    with open(nometa, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    return {"text": text, "empty": empty, "corrupt": corrupt, "foreign": foreign,
            "malformed": malformed, "nometa": nometa, "missing": tmp_path / "missing.mcap"}


@pytest.mark.parametrize("kind", ["text", "empty", "corrupt", "foreign", "malformed", "nometa",
                                  "missing"])
def test_bad_logs_exit_2_with_one_line(capsys, lossy, tmp_path, kind):
    path = bad_logs(tmp_path, lossy[0])[kind]
    status, out, err = replay(capsys, str(path))
    assert status == 2, (out, err)
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in err
    if kind in ("foreign", "malformed"):
        assert "/plant/state" in lines[0]


# --- through the real command line (once `replay` is registered in cosim.cli) ---------------


def test_cli_replay_json_equals_run_json(lossy):
    path, run = lossy
    r = cosim("replay", str(path), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    for key in ("loss_rate", "cycle_time_p50", "cycle_time_p99", "final_state"):
        assert rep[key] == run[key]
    for link in ("uplink", "downlink"):
        assert {f: rep["links"][link][f] for f in LINK_FIELDS} == \
            {f: run["links"][link][f] for f in LINK_FIELDS}
    assert rep["truncated"] is False


def test_cli_verify_and_bad_input(lossy, tmp_path):
    r = cosim("replay", str(lossy[0]), "--verify")
    assert r.returncode == 0 and r.stdout.startswith("verified: "), r.stderr
    for path in bad_logs(tmp_path, lossy[0]).values():
        r = cosim("replay", str(path))
        assert r.returncode == 2 and r.stdout == "", (path, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    r = cosim("replay", str(lossy[0]), "--plot", str(tmp_path / "x.jpeg"))
    assert r.returncode == 2 and "--plot" in r.stderr
