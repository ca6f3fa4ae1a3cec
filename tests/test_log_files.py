"""Safe log files (issue 13, part 3): a unique ``.part`` per writer, a lock per log path,
nothing under the final name on failure. Real processes, the real MCAP reader."""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from cosim.cli import main
from cosim.log import LogBusy, LogReader, LogWriteError, LogWriter, read_metadata

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
OPEN = ["--set", "run.mode=open-loop"]
MSG = {"t": 0.0, "round": 0, "t_sense": 0.0, "t_applied": None, "cycle_time": None,
       "lost": True}


def cosim(*argv: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cosim", *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def leftovers(folder: Path, name: str) -> list[str]:
    """What writers of ``folder/name`` left beside it: ``.part`` and ``.lock`` files."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(name + "."))


def assert_complete_log(path: Path, seed: int) -> None:
    """The official reader reads a summary and every message; the metadata holds ``seed``."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        assert stats.message_count > 0
        assert sum(1 for _ in reader.iter_messages()) == stats.message_count
    assert read_metadata(path)["seed"] == seed and not LogReader(path).truncated


# --- in one process ------------------------------------------------------------------------


def test_a_second_writer_to_the_same_path_is_refused_until_the_first_is_done(tmp_path):
    path = tmp_path / "run.mcap"
    first = LogWriter(path, scenario={}, seed=1, cosim_version="t")
    with pytest.raises(LogBusy) as err:
        LogWriter(path, scenario={}, seed=2, cosim_version="t")
    assert str(err.value) == f"{path} is being written by another cosim run (pid {os.getpid()})"
    assert leftovers(tmp_path, "run.mcap") == sorted(
        [Path(first.part_path).name, "run.mcap.lock"])  # the refused writer made nothing
    other = LogWriter(tmp_path / "other.mcap", scenario={}, seed=3, cosim_version="t")
    other.abort()  # another path in the same folder is not blocked
    first.write("/loop/cycle", 0.0, MSG)
    first.close()
    assert leftovers(tmp_path, "run.mcap") == []  # lock file removed by its holder
    second = LogWriter(path, scenario={}, seed=2, cosim_version="t")
    second.abort()  # after an abort the path is free again
    with LogWriter(path, scenario={}, seed=4, cosim_version="t") as log:
        log.write("/loop/cycle", 0.0, MSG)
    assert read_metadata(path)["seed"] == 4 and sorted(os.listdir(tmp_path)) == ["run.mcap"]


def test_a_stale_lock_file_of_a_killed_writer_is_taken_over(tmp_path):
    path = tmp_path / "run.mcap"
    (tmp_path / "run.mcap.lock").write_text("999999\n")  # no process holds it
    with LogWriter(path, scenario={}, seed=5, cosim_version="t") as log:
        log.write("/loop/cycle", 0.0, MSG)
    assert read_metadata(path)["seed"] == 5 and sorted(os.listdir(tmp_path)) == ["run.mcap"]


def test_out_onto_a_directory_is_refused_before_the_run(capsys, tmp_path):
    target = tmp_path / "taken.mcap"
    target.mkdir()
    t0 = time.perf_counter()
    status = main(["run", TABLE1, *OPEN, "--set", "run.duration=30", "--out", str(target)])
    err = capsys.readouterr().err
    assert status == 2 and time.perf_counter() - t0 < 5  # refused up front, not after 30 s
    assert err.startswith("cosim: error: --out: ") and err.count("\n") == 1  # one line
    assert str(target) in err and "directory" in err
    assert sorted(os.listdir(tmp_path)) == ["taken.mcap"] and not any(target.iterdir())


# --- real processes --------------------------------------------------------------------------


def wait_for_part(out: Path, p: subprocess.Popen) -> Path:
    """The run's ``.part`` file, once a first chunk of messages is in it."""
    deadline = time.monotonic() + 60
    head = None
    while time.monotonic() < deadline:
        parts = list(out.parent.glob(out.name + ".*.part"))
        if parts:
            size = parts[0].stat().st_size
            head = size if head is None else head  # header and metadata
            if size > head:
                return parts[0]
        assert p.poll() is None, p.communicate()
        time.sleep(0.02)
    p.kill()
    raise AssertionError("no .part file within 60 s")


def test_a_second_run_to_the_same_log_refuses_with_one_line(tmp_path):
    """Run A holds the path (stopped mid-run, so the test does not depend on timing);
    run B to the same path refuses at start; A's log is complete and holds A's seed."""
    out = tmp_path / "runs" / "table1-seed1.mcap"
    a = cosim("run", TABLE1, *OPEN, "--set", "run.duration=3000", "--seed", "11",
              "--out", str(out))
    wait_for_part(out, a)
    os.kill(a.pid, signal.SIGSTOP)
    try:
        b = cosim("run", TABLE1, *OPEN, "--set", "run.duration=0.5", "--seed", "22",
                  "--out", str(out))
        b_out, b_err = b.communicate(timeout=60)
    finally:
        os.kill(a.pid, signal.SIGCONT)
    assert b.returncode == 2 and b_out == ""
    assert b_err == (f"cosim: error: --out: {out} is being written by another cosim run "
                     f"(pid {a.pid})\n")
    a.send_signal(signal.SIGINT)  # A finishes its log
    _, a_err = a.communicate(timeout=60)
    assert a.returncode == 130, a_err
    assert_complete_log(out, 11)
    assert leftovers(out.parent, out.name) == []
    # once A is done the path is free: B writes its own log over A's
    b = cosim("run", TABLE1, *OPEN, "--set", "run.duration=0.5", "--seed", "22",
              "--out", str(out))
    assert b.wait(timeout=60) == 0
    assert_complete_log(out, 22)


def test_two_runs_started_together_never_mix_their_logs(tmp_path):
    """Both start at once: each either writes a complete log or refuses with one line;
    the file under the final name is complete and holds the seed of a run that succeeded."""
    out = tmp_path / "same.mcap"
    runs = {seed: cosim("run", TABLE1, *OPEN, "--set", "run.duration=5", "--seed", str(seed),
                        "--json", "--out", str(out)) for seed in (31, 32)}
    done = {seed: p.communicate(timeout=120) for seed, p in runs.items()}
    ok = []
    for seed, (stdout, stderr) in done.items():
        if runs[seed].returncode == 0:
            assert json.loads(stdout)["seed"] == seed
            ok.append(seed)
        else:
            assert runs[seed].returncode == 2, stderr
            assert re.fullmatch(rf"cosim: error: --out: {re.escape(str(out))} is being written "
                                r"by another cosim run \(pid \d+\)\n", stderr), stderr
    assert ok
    assert read_metadata(out)["seed"] in ok
    assert_complete_log(out, read_metadata(out)["seed"])
    assert leftovers(tmp_path, out.name) == []


def _small_file_limit(limit: int):
    def pre() -> None:  # in the child: files larger than ``limit`` bytes fail with EFBIG
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


def test_a_full_disk_mid_run_fails_with_one_line_and_leaves_nothing(tmp_path):
    """RLIMIT_FSIZE stands in for a full disk (writes fail with EFBIG, as ENOSPC would)."""
    out = tmp_path / "big.mcap"
    p = cosim("run", TABLE1, *OPEN, "--set", "run.duration=200", "--out", str(out),
              preexec_fn=_small_file_limit(60_000))
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 1, stderr
    assert stderr.startswith("cosim: error: --out: cannot write ") and stderr.count("\n") == 1
    assert str(out) in stderr and "File too large" in stderr
    assert stdout == "" and os.listdir(tmp_path) == []


def test_a_write_error_is_raised_at_the_next_flush_and_removes_the_part(tmp_path):
    """In process: the same limit, the error surfaces as LogWriteError from flush()."""
    code = (
        "import resource, signal, sys\n"
        "from cosim.log import LogWriter, LogWriteError\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "log = LogWriter(sys.argv[1], scenario={}, seed=1, cosim_version='t', chunk_size=4096)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))\n"
        "try:\n"
        "    for i in range(20_000):\n"
        "        log.write('/net/uplink/packet', i * 1e-3, {'t': i * 1e-3, 'seq': i,\n"
        "                  'round': i, 'sensor': 0, 'bits': 1, 't_enqueue': 0.0,\n"
        "                  't_depart': 0.0, 'deadline': None, 'delay': 0.0 + i,\n"
        "                  'dropped': False})\n"
        "    log.flush()\n"
        "except LogWriteError as exc:\n"
        "    print(exc.errno, exc)\n")
    out = tmp_path / "x.mcap"
    r = subprocess.run([sys.executable, "-c", code, str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout == f"27 cannot write {out} (File too large)\n"  # EFBIG
    assert os.listdir(tmp_path) == []
    assert issubclass(LogWriteError, OSError)
