"""``cosim replay --verify`` of a log cut short: by a signal (verified up to where the run
was stopped), by hand or a bug (not verified), or with no message at all (exit 2).

The runs are real ``cosim run`` processes stopped by a real SIGINT or SIGTERM; the logs
are read, and their altered copies written, with the official ``mcap`` reader and
writer, so the checks do not rest on cosim's own log code.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
#: (run overrides, signal, exit status): a closed loop (P1 every round) and the lean
#: open-loop path, each long enough that the signal lands mid-run
RUNS = {"closed": (["--set", "run.duration=300"], signal.SIGTERM, 143),
        "open": (["--set", "run.mode=open-loop", "--set", "run.duration=800"],
                 signal.SIGINT, 130)}
VERIFIED = re.compile(r"verified: (\d+) messages identical \(the run was interrupted by "
                      r"(SIG[A-Z]+) at t = ([0-9.e+-]+) s; the re-run matched it up to there\)")


def cosim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def interrupted_run(out: Path, overrides: list[str], sig: int) -> subprocess.CompletedProcess:
    """``cosim run`` stopped by ``sig`` half a second after its first flush."""
    p = subprocess.Popen([sys.executable, "-m", "cosim", "run", TABLE1, *overrides,
                          "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not any(
            q.stat().st_size > 50_000 for q in out.parent.glob(out.name + ".*.part")):
        assert p.poll() is None, p.communicate()
        time.sleep(0.02)
    time.sleep(0.5)
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=60)
    return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)


@pytest.fixture(scope="module", params=sorted(RUNS))
def stopped(request, tmp_path_factory) -> tuple[Path, int, int]:
    """(log, signal, exit status) of an interrupted run."""
    overrides, sig, status = RUNS[request.param]
    out = tmp_path_factory.mktemp(request.param) / "run.mcap"
    r = interrupted_run(out, overrides, sig)
    assert r.returncode == status, r.stderr
    assert out.exists() and "Traceback" not in r.stderr
    return out, sig, status


def read(path: Path) -> tuple[dict[str, dict[str, str]], list[tuple[str, int, bytes]]]:
    """(metadata records by name, [(topic, log time ns, data)] in log order), by ``mcap``."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
    return meta, msgs


def rewrite(src: Path, dst: Path, *, keep: Callable[[int, int], bool] = lambda i, ns: True,
            edit: Callable[[int, str, bytes], bytes] | None = None,
            drop_record: str | None = None) -> None:
    """``src`` written again by the ``mcap`` writer: messages ``i`` with ``keep(i, ns)``,
    ``edit(i, topic, data)`` applied, every metadata record but ``drop_record``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        for m in reader.iter_metadata():
            if m.name != drop_record:
                w.add_metadata(m.name, dict(m.metadata))
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for i, (schema, channel, msg) in enumerate(reader.iter_messages()):
            if not keep(i, msg.log_time):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic,
                                                          channel.message_encoding,
                                                          schemas[schema.id])
            data = msg.data if edit is None else edit(i, channel.topic, msg.data)
            w.add_message(channels[channel.id], msg.log_time, data, msg.publish_time,
                          msg.sequence)
        w.finish()


def test_an_interrupted_log_says_so_and_verifies(stopped):
    path, sig, _ = stopped
    meta, msgs = read(path)
    assert set(meta) == {"scenario", "interrupted"}
    assert set(meta["scenario"]) == {"scenario", "seed", "cosim_version", "versions"}
    rec = meta["interrupted"]
    assert rec["signal"] == signal.Signals(sig).name
    assert int(rec["exit_status"]) == 128 + sig
    t_cut = float(rec["t"])
    duration = json.loads(meta["scenario"]["scenario"])["run"]["duration"]
    assert msgs and 0 < max(ns for _, ns, _ in msgs) <= round(t_cut * 1e9) < duration * 1e9
    r = cosim("replay", str(path), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr
    m = VERIFIED.fullmatch(r.stdout.strip())
    assert m, r.stdout
    assert int(m.group(1)) == len(msgs) and m.group(2) == rec["signal"]
    assert m.group(3) == f"{t_cut:.9g}"  # the time the run reached, to 9 digits
    assert r.stderr == ""


def test_replay_of_an_interrupted_log_says_where_the_run_was_stopped(stopped):
    """Text and JSON name the signal, the exit status and the simulated time reached."""
    from cosim.cli.replay import format_summary
    from cosim.log.replay import replay_log

    path, sig, status = stopped
    t_cut = float(read(path)[0]["interrupted"]["t"])
    rep, _ = replay_log(str(path))  # what replay --json prints (one read: the log is long)
    assert rep["interrupted"] == {"signal": signal.Signals(sig).name, "exit_status": status,
                                  "t": t_cut}
    assert rep["truncated"] is False and rep["t_last"] <= t_cut + 1e-9 < rep["duration"]  # ns
    line = next(x for x in format_summary(rep).splitlines()
                if x.lstrip().startswith("interrupted"))
    assert f"by {signal.Signals(sig).name} at t = " in line and f"exit status {status}" in line


def test_an_interrupted_log_with_a_message_altered_fails(stopped, tmp_path):
    path, _, _ = stopped
    meta, msgs = read(path)
    assert "interrupted" in meta
    i = len(msgs) // 2
    topic, ns, data = msgs[i]
    msg = json.loads(data)
    msg["t"] += 1e-6

    bad = tmp_path / "altered.mcap"
    rewrite(path, bad, edit=lambda j, _, d: json.dumps(msg).encode() if j == i else d)
    assert read(bad)[0] == read(path)[0]  # the interrupted record is kept
    r = cosim("replay", str(bad), "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    line = r.stdout.strip()
    assert line.startswith("not verified: ") and topic in line and "field t" in line
    assert f"t = {ns / 1e9:.9g} s" in line and "\n" not in line


def test_an_interrupted_log_with_its_last_messages_removed_fails(stopped, tmp_path):
    path, _, _ = stopped
    meta, msgs = read(path)
    last = max(ns for _, ns, _ in msgs)
    cut = last - 1_000_000_000  # the last simulated second of messages goes
    removed = [ns for _, ns, _ in msgs if ns >= cut]
    assert removed and min(removed) < round(float(meta["interrupted"]["t"]) * 1e9) - 500_000_000
    short = tmp_path / "short.mcap"
    rewrite(path, short, keep=lambda i, ns: ns < cut)
    r = cosim("replay", str(short), "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    line = r.stdout.strip()
    assert line.startswith("not verified: the log lacks the re-run's ") and "\n" not in line
    assert "before the interrupt at t = " in line


def test_a_short_log_without_the_record_fails(stopped, tmp_path):
    """The same messages without the ``interrupted`` record: a log cut by hand or by a bug,
    compared with the whole re-run, is not verified."""
    path, _, _ = stopped
    assert "interrupted" in read(path)[0]
    short = tmp_path / "unmarked.mcap"
    rewrite(path, short, drop_record="interrupted")
    assert set(read(short)[0]) == {"scenario"}
    r = cosim("replay", str(short), "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    assert r.stdout.startswith("not verified: the re-run has more "), r.stdout


@pytest.mark.parametrize("json_out", [False, True])
def test_verify_of_a_log_without_messages_is_one_error_line(stopped, tmp_path, json_out):
    path, _, _ = stopped
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:5000])  # header and metadata, no whole chunk
    empty = tmp_path / "empty.mcap"  # a complete log, footer and all, without a message
    rewrite(path, empty, keep=lambda i, ns: False)
    for log, what in ((cut, "no intact messages"), (empty, "")):
        r = cosim("replay", str(log), "--verify", *(["--json"] if json_out else []))
        assert r.returncode == 2, (log, r.stdout, r.stderr)
        assert r.stdout == ""
        lines = r.stderr.splitlines()
        assert len(lines) == 1 and lines[0].startswith("cosim: error: "), r.stderr
        assert str(log) in lines[0] and what in lines[0]
