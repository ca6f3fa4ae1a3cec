"""Hostile use of the command line: every case ends with the exit-status contract.

The contract (README "Errors and exit statuses", :mod:`cosim.cli.boundary`):
exactly one stderr line ``cosim: error: ...`` naming the argument, no
traceback, exit 2 for bad input, 1 for a failed run or an I/O failure,
130/143 for SIGINT/SIGTERM (also during start-up and after the output),
141 quietly for a broken pipe; and nothing left under a final name (the
target folder is listed before and after). In process (``cosim.cli.main``)
where nothing depends on signals or timing; real processes, real sockets,
real SQLite files and a real Dask scheduler elsewhere.
"""

from __future__ import annotations

import hashlib
import http.server
import json
import os
import resource
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_support import error_key

from cosim.cli import build_parser, main
from cosim.cli.boundary import guarded, one_line
from cosim.montecarlo.address import NotAScheduler, probe

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
FIG3A = str(ROOT / "scenarios" / "paper-fig3a-ks-calibrated.toml")
OPEN = ["--set", "run.mode='open-loop'"]
SHORT = ["--set", "run.duration=0.3"]
# a two-point open-loop slice of Fig. 3(a): quick replications with the vector engine
SWEEP = ["--set", "run.duration=1", "--set", "sweep.values=[5, 16]", *OPEN]


def listing(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` with the SHA-256 of its bytes."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_one_line(err: str, needle: str = "") -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("cosim: error: "), err
    assert "Traceback" not in err
    assert needle in lines[0], (needle, lines[0])
    return lines[0]


def cosim(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120, **kw)


def sqlite_db(path: Path, sql: str) -> Path:
    con = sqlite3.connect(path)
    con.executescript(sql)
    con.commit()
    con.close()
    return path


# -- fixtures: a log and a store to be hostile with ---------------------------------------------
@pytest.fixture(scope="module")
def log(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    assert main(["run", TABLE1, *OPEN, *SHORT, "--out", str(path)]) == 0
    return str(path)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("store") / "v.sqlite"
    assert main(["validate", FIG3A, "--reps", "2", "--workers", "1", "--engine", "vector",
                 "--store", str(path), *SWEEP]) == 0
    return str(path)


# -- bad input and bad paths, in process: (argv, status, needle) from the folder ---------------
def _file(t: Path, name: str = "file", text: str = "not a folder\n") -> Path:
    (t / name).write_text(text)
    return t / name


def _fifo(p: Path) -> str:
    os.mkfifo(p)  # opening it for reading would wait for a writer forever
    return str(p)


def _dir(t: Path, name: str) -> Path:
    (t / name).mkdir()
    return t / name


FOREIGN_SQL = "CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT);" \
              "INSERT INTO customers VALUES (1, 'Ada');"
LOOKALIKE_SQL = "CREATE TABLE scenario (hash TEXT); CREATE TABLE point (hash TEXT);" \
                "CREATE TABLE replication (hash TEXT, rep INTEGER);"
CASES = {
    # scenario and argument input
    "missing-scenario": lambda t: (["bounds", str(t / "missing.toml")], 2, "missing.toml"),
    "newline-in-path": lambda t: (["bounds", str(t / "a\nb.toml")], 2, "a\\nb.toml"),
    "escape-in-path": lambda t: (["bounds", str(t / "a\x1b[2Jb\r.toml")], 2, "a\\x1b[2Jb\\r"),
    "newline-in-key": lambda t: (["bounds", TABLE1, "--set", "network.bo\ngus=1"], 2,
                                 "network.bo\\ngus"),
    "escape-in-value": lambda t: (["bounds", TABLE1, "--set", "run.mode='\x1b[31mred'"], 2,
                                  "\\x1b[31mred"),
    "nul-free-bell": lambda t: (["bounds", TABLE1, "--set", "sensing.\x07ks=3"], 2, "\\x07"),
    "unknown-command": lambda t: (["frobnicate"], 2, "frobnicate"),
    "unknown-flag": lambda t: (["bounds", TABLE1, "--frobnicate"], 2, "--frobnicate"),
    # argparse's own lines name the argument first and the subcommand (it said "cosim: error:
    # cosim: unrecognized arguments: --bogus")
    "unrecognized-of-replay": lambda t: (["replay", str(t / "x.mcap"), "--bogus"], 2,
                                         "cosim: error: --bogus: unrecognized argument of "
                                         "cosim replay"),
    "unrecognized-of-keys": lambda t: (["keys", "extra", "more"], 2,
                                       "cosim: error: extra: unrecognized argument of cosim "
                                       "keys (and 1 more: more)"),
    "unrecognized-with-space": lambda t: (["keys", "a b"], 2,
                                          "cosim: error: 'a b': unrecognized argument of "),
    "unrecognized-long": lambda t: (["keys", "x" * 100_000, "y" * 100_000], 2,
                                    f"cosim: error: {'x' * 48}...: "
                                    f"unrecognized argument of cosim keys (and 1 more: "
                                    f"{'y' * 48}... (100000 characters))"),
    "required-scenario": lambda t: (["bounds"], 2,
                                    "cosim: error: scenario: required by cosim bounds"),
    "required-reps": lambda t: (["validate", TABLE1], 2,
                                "cosim: error: --reps: required by cosim validate"),
    "required-command": lambda t: ([], 2, "cosim: error: command: required by cosim, one of "
                                   "bounds, run, replay"),
    "ambiguous-option": lambda t: (["validate", TABLE1, "--rep", "1"], 2,
                                   "cosim: error: --rep: ambiguous option of cosim validate, "
                                   "could match --reps, --report"),
    "reps-zero": lambda t: (["validate", TABLE1, "--reps", "0"], 2, "--reps"),
    "workers-zero": lambda t: (["validate", TABLE1, "--reps", "1", "--workers", "0"], 2,
                               "--workers"),
    "batch-zero": lambda t: (["validate", TABLE1, "--reps", "1", "--batch-size", "0"], 2,
                             "--batch-size"),
    "reps-not-int": lambda t: (["validate", TABLE1, "--reps", "1e3"], 2, "--reps"),
    # refused before the scenario is read (sensing.ks = 0 would be refused after): 1e8 ran
    # out of memory after 18 s
    "reps-above-cap": lambda t: (["validate", TABLE1, "--reps", "100000000", "--set",
                                  "sensing.ks=0", "--store", str(t / "s.sqlite")], 2,
                                 "--reps: 100000000 replications per sweep point, above the "
                                 "cap of 1000000"),
    "reps-digits": lambda t: (["validate", TABLE1, "--reps", "9" * 5000, "--store",
                               str(t / "s.sqlite")], 2, "--reps: must be an integer in 1..1000000"),
    "workers-text": lambda t: (["validate", TABLE1, "--reps", "1", "--workers", "two"], 2,
                               "--workers: expected an integer"),
    # --workers 100000 forked 100000 processes; refused before the scenario is read
    "workers-above-cap": lambda t: (["validate", TABLE1, "--reps", "1", "--workers", "100000",
                                     "--set", "sensing.ks=0", "--store", str(t / "s.sqlite")],
                                    2, "--workers: 100000 worker processes, above the cap of "
                                    "1024"),
    "workers-1025": lambda t: (["validate", TABLE1, "--reps", "1", "--workers", "1025",
                                "--store", str(t / "s.sqlite")], 2, "above the cap of 1024"),
    # --seed of cosim run: run.seed's range, 0..2^63 - 1 (a log with another cannot replay)
    "seed-beyond-2^63": lambda t: (["run", TABLE1, *SHORT, "--seed", "9" * 23, "--out",
                                    str(t / "big.mcap")], 2,
                                   "--seed: must be an integer in 0..2^63 - 1"),
    "seed-2^63": lambda t: (["run", TABLE1, *SHORT, "--seed", str(2**63), "--out",
                             str(t / "big.mcap")], 2, f"got {2**63}"),
    "seed-negative": lambda t: (["run", TABLE1, *SHORT, "--seed=-1", "--out",
                                 str(t / "n.mcap")], 2, "--seed: must be an integer in 0.."),
    "seed-float": lambda t: (["run", TABLE1, *SHORT, "--seed", "3.7", "--out",
                              str(t / "f.mcap")], 2, "--seed: expected an integer, got '3.7'"),
    "seed-non-ascii-digit": lambda t: (["run", TABLE1, *SHORT, "--seed", "\u0663", "--out",
                                        str(t / "f.mcap")], 2, "--seed: expected an integer"),
    # argparse's own refusals name the argument first, as cosim's do (not "cosim run:
    # argument --port: ...")
    "port-text": lambda t: (["run", TABLE1, *SHORT, "--live", "--port", "abc", "--out",
                             str(t / "p.mcap")], 2, "cosim: error: --port: invalid int value"),
    "realtime-text": lambda t: (["run", TABLE1, *SHORT, "--realtime", "abc", "--out",
                                 str(t / "r.mcap")], 2,
                                "cosim: error: --realtime: invalid float value"),
    "engine-choice": lambda t: (["run", TABLE1, *SHORT, "--engine", "bogus"], 2,
                                "cosim: error: --engine: invalid choice: 'bogus'"),
    # --realtime 1e-300 ran for 2e299 s of wall time (until killed), its log half-written
    "realtime-tiny": lambda t: (["run", TABLE1, *SHORT, "--realtime", "1e-300", "--out",
                                 str(t / "r.mcap")], 2,
                                 "--realtime: FACTOR 1e-300 would pace run.duration"),
    # --out of cosim run: empty, or beside --no-log
    "out-and-no-log": lambda t: (["run", TABLE1, *SHORT, "--out", str(t / "x.mcap"),
                                  "--no-log"], 2, "--out: contradicts --no-log"),
    # --out of cosim run
    "out-is-directory": lambda t: (["run", TABLE1, *OPEN, *SHORT, "--out",
                                    str(_dir(t, "d.mcap"))], 2, "--out"),
    "out-under-file": lambda t: (["run", TABLE1, *OPEN, *SHORT, "--out",
                                  str(_file(t) / "x.mcap")], 2, "--out"),
    "out-under-file-deep": lambda t: (["run", TABLE1, *OPEN, *SHORT, "--out",
                                       str(_file(t) / "a" / "b" / "x.mcap")], 2, "--out"),
    "out-read-only": lambda t: (["run", TABLE1, *OPEN, *SHORT, "--out", "/sys/cosim-x.mcap"],
                                2, "--out"),
    # --store of cosim validate
    "store-is-directory": lambda t: (["validate", TABLE1, "--reps", "1", "--store",
                                      str(_dir(t, "s.sqlite"))], 2, "--store"),
    "store-under-file": lambda t: (["validate", TABLE1, "--reps", "1", "--store",
                                    str(_file(t) / "s.sqlite")], 2, "--store"),
    "store-foreign-sqlite": lambda t: (["validate", FIG3A, "--reps", "1", "--engine", "vector",
                                        *SWEEP, "--store",
                                        str(sqlite_db(t / "crm.db", FOREIGN_SQL))], 2,
                                       "not a cosim validation store"),
    "store-lookalike-tables": lambda t: (["validate", FIG3A, "--reps", "1", "--engine",
                                          "vector", *SWEEP, "--store",
                                          str(sqlite_db(t / "l.db", LOOKALIKE_SQL))], 2,
                                         "not a cosim validation store"),
    "store-empty-sqlite": lambda t: (["validate", FIG3A, "--reps", "1", "--engine", "vector",
                                      *SWEEP, "--store", str(sqlite_db(t / "e.db", ""))], 2,
                                     "--store"),
    "store-not-sqlite": lambda t: (["validate", FIG3A, "--reps", "1", "--engine", "vector",
                                    *SWEEP, "--store", str(_file(t, "notes.txt"))], 2,
                                   "not an SQLite database"),
    "store-empty-file": lambda t: (["validate", FIG3A, "--reps", "1", "--engine", "vector",
                                    *SWEEP, "--store", str(_file(t, "zero", ""))], 2,
                                   "an empty file"),
    "report-arg-is-file": lambda t: (["validate", TABLE1, "--reps", "1", "--store",
                                      str(t / "s.sqlite"), "--report", str(_file(t))], 2,
                                     "--report"),
    "report-arg-under-file": lambda t: (["validate", TABLE1, "--reps", "1", "--store",
                                         str(t / "s.sqlite"), "--report",
                                         str(_file(t) / "rep")], 2, "--report"),
    # --scheduler by scheme (no connection is tried)
    "scheduler-http": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                  "http://127.0.0.1:8787"], 2, "unsupported address"),
    "scheduler-ucx": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                 "ucx://127.0.0.1:8786"], 2, "ucx://"),
    "scheduler-tls-unconfigured": lambda t: (["validate", TABLE1, "--reps", "1",
                                              "--scheduler", "tls://127.0.0.1:8786"], 2,
                                             "TLS configuration"),
    "scheduler-no-port": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                     "tcp://127.0.0.1"], 2, "--scheduler"),
    "scheduler-port-range": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                        "127.0.0.1:99999"], 2, "1..65535"),
    "scheduler-port-text": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                       "127.0.0.1:abc"], 2, "--scheduler"),
    "scheduler-newline": lambda t: (["validate", TABLE1, "--reps", "1", "--scheduler",
                                     "tcp://a\nb:1"], 2, "a\\nb"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_in_process(case, tmp_path, capsys):
    argv, status, needle = CASES[case](tmp_path)
    before = listing(tmp_path)
    assert main(argv) == status
    out, err = capsys.readouterr()
    assert out == ""
    assert_one_line(err, needle)
    error_key(err)  # "cosim: error: <argument>: <reason>"
    assert listing(tmp_path) == before  # nothing written, nothing changed (a foreign DB too)


def test_workers_beyond_the_batches_are_not_started(tmp_path, capsys, monkeypatch):
    """--workers 64 for two batches starts a pool of two processes, and says so; run again,
    everything is reused and no pool starts at all."""
    from cosim.montecarlo import sweep

    pools: list[int] = []
    real = sweep.make_executor

    def spy(kind, workers=None, scheduler=None):
        ex = real(kind, workers, scheduler)
        pools.append(ex.pool._max_workers)  # the processes the pool forks
        return ex

    monkeypatch.setattr(sweep, "make_executor", spy)
    argv = ["validate", FIG3A, "--reps", "1", "--workers", "64", "--engine", "vector",
            "--store", str(tmp_path / "s.sqlite"), *SWEEP]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert pools == [2]
    assert "on local x2 (2 batches, of 64 workers; vector engine)" in out
    assert main([*argv, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert pools == [2]  # nothing to run: no pool
    assert (res["workers"], res["workers_asked"], res["batches"]) == (0, 64, 0)
    assert main(["validate", FIG3A, "--reps", "2", "--workers", "1", "--engine", "vector",
                 "--store", str(tmp_path / "s.sqlite"), *SWEEP]) == 0
    assert pools == [2, 1]
    assert "on local x1 (vector engine)" in capsys.readouterr().out  # as asked: no note


def test_empty_out_is_refused_not_the_default_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # where runs/<scenario>-seed<N>.mcap would go
    assert main(["run", TABLE1, *OPEN, *SHORT, "--out", ""]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert_one_line(err, "--out: must be a file name")
    assert listing(tmp_path) == {}


def test_seed_takes_exactly_the_range_of_run_seed(tmp_path, capsys):
    """What --seed accepts, run.seed accepts, and the log replays with that seed."""
    for seed in (0, 2**63 - 1):
        path = tmp_path / f"s{seed}.mcap"
        assert main(["run", TABLE1, *OPEN, *SHORT, "--seed", str(seed), "--out",
                     str(path)]) == 0
        capsys.readouterr()
        assert main(["replay", str(path), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["seed"] == seed
    for seed in (-1, 2**63, 10**22):
        assert main(["run", TABLE1, *OPEN, *SHORT, f"--seed={seed}", "--no-log"]) == 2
        assert_one_line(capsys.readouterr().err, "--seed: must be an integer in 0..2^63 - 1")
        assert main(["run", TABLE1, *OPEN, *SHORT, "--set", f"run.seed={seed}",
                     "--no-log"]) == 2
        assert_one_line(capsys.readouterr().err, "run.seed: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s0.mcap", f"s{2**63 - 1}.mcap"]


def test_help_texts_give_ranges_and_no_stale_extra(capsys):
    for command in ("run", "validate"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "extra" not in text  # foxglove-sdk is a core dependency
    assert "--reps N replications per sweep point, 1..1000000" in text
    assert "--seed N root seed, an integer in 0..2^63 - 1 = 9223372036854775807" in text
    assert "--workers K worker processes, 1..1024" in text
    assert "..1e" not in text  # an integer bound the command line would refuse as written
    # the bounds as the help writes them are taken
    assert build_parser().parse_args(["validate", TABLE1, "--reps", "1000000", "--workers",
                                      "1024"]).reps == 10**6
    assert build_parser().parse_args(["run", TABLE1, "--seed",
                                      "9223372036854775807"]).seed == 2**63 - 1
    assert "--port PORT TCP port of --live, 0..65535" in text
    assert ("(1: real time, 0.5: half speed), finite and > 0, with run.duration / FACTOR at "
            "most 1000000 s of wall time (default: off," in text)
    for command in ("bounds", "run", "validate"):
        with pytest.raises(SystemExit):
            build_parser().parse_args([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "repeatable (cosim keys lists the keys)" in text, command


REPLAY_CASES = {
    "plot-is-directory": lambda t, log: (["replay", log, "--plot", str(_dir(t, "f.png"))], 2,
                                         "--plot"),
    "plot-under-file": lambda t, log: (["replay", log, "--plot", str(_file(t) / "f.png")], 2,
                                       "--plot"),
    "plot-bad-extension": lambda t, log: (["replay", log, "--plot", str(t / "f.jpg")], 2,
                                          "--plot"),
    "plot-read-only": lambda t, log: (["replay", log, "--plot", "/sys/cosim-f.png"], 2,
                                      "--plot"),
    "replay-not-mcap": lambda t, log: (["replay", str(_file(t, "x.mcap", "junk" * 10))], 2,
                                       "x.mcap"),
    "replay-newline-path": lambda t, log: (["replay", str(t / "r\nun.mcap")], 2, "un.mcap"),
    "replay-fifo": lambda t, log: (["replay", _fifo(t / "pipe.mcap")], 2,
                                   "pipe.mcap: a FIFO (named pipe), not an MCAP log"),
    "replay-loop-of-one-loop": lambda t, log: (["replay", log, "--loop", ""], 2,
                                               "--loop: "),
    "replay-device": lambda t, log: (["replay", "/dev/zero"], 2,
                                     "/dev/zero: a character device, not an MCAP log"),
}


@pytest.mark.parametrize("case", sorted(REPLAY_CASES))
def test_bad_replay_in_process(case, tmp_path, capsys, log):
    argv, status, needle = REPLAY_CASES[case](tmp_path, log)
    before = listing(tmp_path)
    assert main(argv) == status
    out, err = capsys.readouterr()
    assert out == ""
    assert_one_line(err, needle)
    assert listing(tmp_path) == before


REPORT_CASES = {
    "report-out-is-file": lambda t, st: (["report", st, "--out", str(_file(t))], 2, "--out"),
    "report-out-under-file": lambda t, st: (["report", st, "--out", str(_file(t) / "r")], 2,
                                            "--out"),
    "report-out-read-only": lambda t, st: (["report", st, "--out", "/sys/cosim-report"], 2,
                                           "--out"),
    "report-foreign-store": lambda t, st: (["report", str(sqlite_db(t / "crm.db", FOREIGN_SQL)),
                                            "--out", str(t / "r")], 2,
                                           "not a cosim validation store"),
    "report-text-store": lambda t, st: (["report", str(_file(t, "s.sqlite")), "--out",
                                         str(t / "r")], 2, "not an SQLite database"),
    "report-unknown-hash": lambda t, st: (["report", st, "--out", str(t / "r"), "--scenario",
                                           "ffffffff"], 2, "--scenario"),
    # it said "STORE: /tmp: no such file"
    "report-store-is-directory": lambda t, st: (["report", str(_dir(t, "d")), "--out",
                                                 str(t / "r")], 2,
                                                "a directory, not a cosim validation store (a "
                                                "store is the SQLite file that cosim validate "
                                                "--store writes"),
    "report-store-missing": lambda t, st: (["report", str(t / "none.sqlite"), "--out",
                                            str(t / "r")], 2, "none.sqlite: no such file (a "
                                           "store is the SQLite file"),
}


@pytest.mark.parametrize("case", sorted(REPORT_CASES))
def test_bad_report_in_process(case, tmp_path, capsys, store):
    argv, status, needle = REPORT_CASES[case](tmp_path, store)
    digest = hashlib.sha256(Path(store).read_bytes()).hexdigest()
    before = listing(tmp_path)
    assert main(argv) == status
    out, err = capsys.readouterr()
    assert out == ""
    assert_one_line(err, needle)
    after = listing(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("r/")} == before
    assert not [k for k in after if k.startswith("r/")]  # no page, no figure
    assert hashlib.sha256(Path(store).read_bytes()).hexdigest() == digest


# -- the boundary itself ------------------------------------------------------------------------
def _fails(argv: list[str]) -> int:
    return 1 // len(argv[1:])  # an error nobody foresaw: ZeroDivisionError


def test_an_unforeseen_error_is_one_line_exit_1(capsys):
    assert guarded(["x"], _fails, process=False) == 1
    out, err = capsys.readouterr()
    line = assert_one_line(err, "unexpected ZeroDivisionError")
    assert "--debug" in line and out == ""


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(how, capsys, monkeypatch):
    argv = ["--debug", "x"] if how == "flag" else ["x"]
    if how == "env":
        monkeypatch.setenv("COSIM_DEBUG", "1")
    assert guarded(argv, _fails, process=False) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "_fails" in err
    assert err.splitlines()[-1].startswith("cosim: error: unexpected ZeroDivisionError")


def test_debug_flag_is_accepted_anywhere(capsys):
    assert main(["--debug", "bounds", TABLE1, "--json"]) == 0
    assert main(["bounds", TABLE1, "--json", "--debug"]) == 0
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(("text", "escaped"), [
    ("a\nb", "a\\nb"), ("a\rb", "a\\rb"), ("\x1b[31m", "\\x1b[31m"), ("tab\there", "tab\\there"),
    ("line\u2028sep", "line\\u2028sep"), ("plain é ü", "plain é ü"), ("\x85", "\\x85"),
])
def test_one_line_escapes_control_characters(text, escaped):
    assert one_line(text) == escaped
    assert len(one_line(text).splitlines()) == 1


# -- streams, in real processes ----------------------------------------------------------------
def test_stdout_to_a_full_device():
    with open("/dev/full", "w") as full:
        r = subprocess.run([sys.executable, "-m", "cosim", "keys"], stdout=full,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1
    assert_one_line(r.stderr, "stdout")


def _limited_memory() -> None:
    """In the child: at most 2 GiB of address space, so that an unbounded read fails fast
    (MemoryError) instead of filling the machine."""
    resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/dev/zero, mkfifo")
@pytest.mark.parametrize("command", ["bounds", "run", "validate"])
def test_endless_and_blocking_scenario_files_are_refused(command, tmp_path):
    """``cosim run /dev/zero`` read until it ran out of memory; a FIFO blocked the open."""
    fifo = tmp_path / "scenario.fifo"
    os.mkfifo(fifo)
    extra = {"bounds": [], "run": ["--no-log"],
             "validate": ["--reps", "1", "--store", str(tmp_path / "s.sqlite")]}[command]
    for path, kind in (("/dev/zero", "a character device"), (str(fifo), "a FIFO"),
                       (str(tmp_path), "a directory")):
        r = cosim(command, path, *extra, preexec_fn=_limited_memory)
        assert r.returncode == 2, (path, r.stderr)
        assert_one_line(r.stderr, f"cosim: error: {path}: {kind}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scenario.fifo"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mkfifo, /dev/zero")
def test_a_store_that_is_no_regular_file_is_refused(tmp_path):
    """A FIFO as --store (or STORE) blocked the read of its header until killed."""
    fifo = tmp_path / "store.fifo"
    os.mkfifo(fifo)
    for path, kind in ((str(fifo), "a FIFO"), ("/dev/zero", "a character device")):
        r = cosim("validate", FIG3A, "--reps", "1", "--engine", "vector", *SWEEP, "--store",
                  path)
        assert r.returncode == 2, r.stderr
        assert_one_line(r.stderr, f"--store: {path}: {kind}")
        r = cosim("report", path, "--out", str(tmp_path / "rep"))
        assert r.returncode == 2, r.stderr
        assert_one_line(r.stderr, f"STORE: {path}: {kind}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store.fifo"]


def test_broken_pipe_exits_quietly():
    p = subprocess.Popen([sys.executable, "-m", "cosim", "bounds", TABLE1], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before the output is written (| head -0)
    err = p.stderr.read().decode()
    assert p.wait(timeout=60) == 141 and err == ""


# -- signals: start-up, after the output, during a P1 solve -----------------------------------
def _caught(pid: int) -> int:
    """The caught-signals mask of ``pid`` (/proc/PID/status SigCgt)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:"):
                return int(line.split()[1], 16)
    except FileNotFoundError:
        pass
    return 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/PID/status")
@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_start_up(sig, status):
    """Sent the moment cosim/__main__.py has set its handlers, before the heavy imports."""
    p = subprocess.Popen([sys.executable, "-m", "cosim", "bounds", TABLE1], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not _caught(p.pid) & (1 << (signal.SIGTERM - 1)) and time.monotonic() < deadline:
        time.sleep(0.0005)
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == status, err
    assert out == "" and err == "cosim: interrupted\n"


def _ready(p: subprocess.Popen) -> float:
    """Wait until cosim/__main__.py has set its handlers (SIGTERM caught); the time then."""
    deadline = time.monotonic() + 30
    while not _caught(p.pid) & (1 << (signal.SIGTERM - 1)) and time.monotonic() < deadline:
        time.sleep(0.0005)
    return time.monotonic()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/PID/status")
def test_signal_at_any_instant_cuts_no_output():
    """SIGINT at instants spread over a whole ``cosim bounds`` (from the moment cosim's code
    runs; before that the interpreter itself starts): the output is whole or absent."""
    ref = cosim("bounds", TABLE1)
    assert ref.returncode == 0

    def shoot(p: subprocess.Popen, delay: float) -> None:
        time.sleep(max(0.0, _ready(p) + delay - time.monotonic()))
        p.send_signal(signal.SIGINT)

    procs, shooters = [], []
    for delay in np.linspace(0.0, 1.2, 8):
        p = subprocess.Popen([sys.executable, "-m", "cosim", "bounds", TABLE1], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(p)
        shooters.append(threading.Thread(target=shoot, args=(p, delay)))
        shooters[-1].start()
    seen = set()
    for p, th in zip(procs, shooters, strict=True):
        out, err = p.communicate(timeout=60)
        th.join()
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
        assert out in ("", ref.stdout), out  # never a cut summary
        # -SIGINT: Python ends by SIGINT itself (a shell shows 130) once a KeyboardInterrupt
        # went through an extension's initialisation, even though cosim caught it
        status = 130 if p.returncode == -signal.SIGINT else p.returncode
        assert status in (0, 130), (p.returncode, err)
        assert (status == 0) == (err == ""), err
        assert len(err.splitlines()) <= 1, err
        seen.add((status, out == ""))
    assert (130, True) in seen  # the early signals did interrupt


class _Stop(BaseException):
    pass


def test_sigint_during_a_p1_solve_is_never_swallowed():
    """SIGINT at random instants of back-to-back solves: the handler's exception always
    surfaces (CasADi used to swallow it: a fallback, or 'NoneType' has no 'ravel')."""
    from cosim.control.p1 import ControlStage
    from cosim.theory.stability import agv_discrete, dare_lyapunov

    p_w, r_w = np.diag([1.0, 1.0, 0.1]), 0.01
    at, bt = agv_discrete(0.125, 0.05, "euler")
    stage = ControlStage(at, bt, p_w, r_w, dare_lyapunov(at, bt, p_w, r_w), horizon=10,
                         stability_constraint=True)
    fired: list[int] = []

    def handler(signum, frame):
        fired.append(signum)
        raise _Stop()

    old = signal.signal(signal.SIGINT, handler)
    rng = np.random.default_rng(3)
    stops = solves = held = 0
    try:
        for _ in range(60):
            fired.clear()
            timer = threading.Timer(rng.uniform(0.0005, 0.004), os.kill,
                                    (os.getpid(), signal.SIGINT))
            try:
                timer.start()
                while True:
                    res = stage.solve(rng.normal(0, [30.0, 5.0, 2.0]), 1e-3, 0.2)
                    solves += 1
                    assert not fired, f"the signal was swallowed: {res.return_status}"
                    assert res.status != "solver_fallback", res.return_status
            except _Stop as exc:
                stops += 1
                tb = exc.__traceback__
                while tb is not None:  # raised by the handler that signals_held called
                    held += tb.tb_frame.f_code.co_name == "_deliver"
                    tb = tb.tb_next
            finally:
                timer.join()
    finally:
        signal.signal(signal.SIGINT, old)
    assert stops == 60 and solves > 0
    assert held >= 20  # most signals landed inside a solve (and waited for its end)


def test_sigint_during_a_closed_loop_run_finishes_the_log(tmp_path):
    out = tmp_path / "run.mcap"
    p = subprocess.Popen([sys.executable, "-m", "cosim", "run", TABLE1, "--set",
                          "run.duration=600", "--out", str(out)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60

    def parts() -> list[Path]:  # the writer's unique RUN.mcap.<pid>.<random>.part
        return list(tmp_path.glob("run.mcap.*.part"))

    while time.monotonic() < deadline and not any(q.stat().st_size > 0 for q in parts()):
        time.sleep(0.02)
    time.sleep(0.3)  # in the P1 loop: most of its wall time is in IPOPT
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith(
        "cosim: interrupted")
    assert out.exists() and not parts()
    assert main(["replay", str(out), "--json"]) == 0  # complete: summary and footer


# -- files: a full disk ------------------------------------------------------------------------
def _small_disk(limit: int):
    def pre() -> None:  # files may not grow past ``limit`` bytes: EFBIG, as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


def test_report_on_a_full_disk_leaves_nothing_partial(tmp_path, store):
    out = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "cosim", "report", store, "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120,
                       preexec_fn=_small_disk(40_000))
    assert r.returncode == 1, r.stderr
    assert_one_line(r.stderr, "--out")
    files = listing(tmp_path)
    assert "rep/index.html" not in files and "rep/summary.md" not in files
    assert not [f for f in files if ".tmp" in f]
    for f in files:  # whatever figure got written is whole: a PNG with its end chunk
        assert (tmp_path / f).read_bytes().endswith(b"IEND\xaeB`\x82"), f


def test_log_on_a_full_disk_is_one_line(tmp_path):
    out = tmp_path / "run.mcap"
    r = subprocess.run([sys.executable, "-m", "cosim", "run", TABLE1, *OPEN, "--set",
                        "run.duration=30", "--out", str(out)], capture_output=True, text=True,
                       cwd=ROOT, timeout=120, preexec_fn=_small_disk(200_000))
    assert r.returncode in (1, 2), r.stderr
    assert_one_line(r.stderr, "--out")
    assert not out.exists()


def test_store_on_a_full_disk_is_one_line_and_stays_a_store(tmp_path):
    s = tmp_path / "s.sqlite"
    r = subprocess.run([sys.executable, "-m", "cosim", "validate", FIG3A, "--reps", "3",
                        "--workers", "1", "--engine", "vector", *SWEEP, "--store", str(s)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120,
                       preexec_fn=_small_disk(60_000))
    assert r.returncode == 1, r.stderr
    assert_one_line(r.stderr, "--store")
    assert not [f for f in listing(tmp_path) if ".tmp" in f]
    if s.exists():  # what it holds is whole transactions of a cosim store
        from cosim.montecarlo.store import check_store_file

        check_store_file(s)
        con = sqlite3.connect(s)
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        con.close()


def test_a_failed_sweep_leaves_no_store(tmp_path, capsys):
    s = tmp_path / "s.sqlite"
    assert main(["validate", FIG3A, "--reps", "1", "--engine", "vector", *SWEEP, "--set",
                 "run.mode='closed-loop'", "--store", str(s)]) == 2
    assert_one_line(capsys.readouterr().err, "--engine")
    assert listing(tmp_path) == {}


# -- worker hygiene: SIGKILL of a running validate ---------------------------------------------
def _cosim_processes(tag: str) -> list[str]:
    """The command lines of the live processes that run cosim with ``tag`` in them."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = next((ln for ln in (proc / "status").read_text().splitlines()
                          if ln.startswith("State:")), "")
        except OSError:
            continue
        if "cosim" in args and tag in args and "zombie" not in state:
            found.append(f"{proc.name} {args}")
    return found


def _records(path: Path) -> dict[tuple[int, int], tuple[dict, bytes]]:
    """(point, rep) -> (record without its wall-clock fields, arrays) of the ok rows."""
    con = sqlite3.connect(path)
    try:
        rows = con.execute("SELECT point, rep, record, arrays FROM replication "
                           "WHERE status = 'ok'").fetchall()
    finally:
        con.close()
    return {(p, r): ({k: v for k, v in json.loads(rec).items() if not k.startswith("wall")},
                     arr) for p, r, rec, arr in rows}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc, fork")
def test_sigkill_of_validate_takes_its_workers_and_resumes_exactly(tmp_path):
    store = tmp_path / "killed.sqlite"
    sweep = ["--set", "run.duration=1", "--set", "sweep.values=[5, 16]"]
    cmd = [sys.executable, "-m", "cosim", "validate", FIG3A, "--reps", "8", "--workers", "2",
           "--batch-size", "1", "--store", str(store), *sweep]
    fresh = tmp_path / "fresh.sqlite"  # the same sweep, uninterrupted, meanwhile
    whole_run = subprocess.Popen([*cmd[:-len(sweep) - 1], str(fresh), *sweep], cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 90
    n = 0
    while time.monotonic() < deadline and p.poll() is None and n < 2:
        time.sleep(0.05)
        if store.exists():
            try:
                n = len(_records(store))
            except sqlite3.OperationalError:
                pass
    assert p.poll() is None, "the sweep ended before it could be killed"
    assert len(_cosim_processes(str(store))) == 3, "the sweep and its two workers"
    p.kill()
    p.communicate(timeout=5)  # the workers held the pipes: they are closed, so they are gone
    time.sleep(0.2)
    assert _cosim_processes(str(store)) == []
    before = _records(store)
    assert 2 <= len(before) < 16, "killed part-way"
    r = cosim("validate", FIG3A, "--reps", "8", "--workers", "2", "--store", str(store),
              "--json", *sweep)
    assert r.returncode == 0, r.stderr
    assert whole_run.wait(timeout=120) == 0, whole_run.stderr.read()
    resumed, whole = _records(store), _records(fresh)
    assert len(resumed) == 16 and resumed == whole
    assert all(resumed[k] == v for k, v in before.items())


# -- Dask addresses that are no scheduler: real sockets in threads -----------------------------
class _Listener:
    """A TCP listener on 127.0.0.1 that greets each connection with ``banner`` (None: silent)."""

    def __init__(self, banner: bytes | None = None, close: bool = False) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.banner, self.close_at_once, self.conns = banner, close, []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            if self.banner:
                c.sendall(self.banner)
            if self.close_at_once:
                c.close()

    def stop(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()


@pytest.fixture
def http_server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv.server_address[1]
    srv.shutdown()
    srv.server_close()


@pytest.mark.parametrize(("banner", "close", "why"), [
    (None, False, "no Dask handshake"),
    (b"SSH-2.0-OpenSSH_9.6\r\n", False, "something else than a Dask handshake"),
    (b"220 smtp.example ESMTP ready\r\n", False, "something else than a Dask handshake"),
    (b"\x10\x00\x00\x00\x00\x00\x00\x00" + b"x" * 16, False,
     "something else than a Dask handshake"),
    (None, True, "closed before the Dask handshake"),
])
def test_probe_refuses_what_is_not_a_scheduler(banner, close, why):
    lst = _Listener(banner, close)
    try:
        t0 = time.monotonic()
        with pytest.raises(NotAScheduler, match=why):
            probe(f"tcp://127.0.0.1:{lst.port}", timeout=0.3)
        assert time.monotonic() - t0 < 3.0
    finally:
        lst.stop()


def test_probe_refuses_an_http_server(http_server):
    t0 = time.monotonic()
    with pytest.raises(NotAScheduler, match="no Dask handshake"):
        probe(f"127.0.0.1:{http_server}", timeout=0.3)
    assert time.monotonic() - t0 < 3.0


def test_probe_reads_a_real_scheduler_handshake():
    import logging

    import distributed

    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tcp://",
                                  host="127.0.0.1", dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        msg = probe(cluster.scheduler_address, timeout=5.0)
    assert isinstance(msg, dict) and tuple(msg["python"])[:2] == sys.version_info[:2]


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_address_with_dask_tls_configuration_is_probed(tmp_path):
    """tls:// works when Dask's TLS configuration is set: a real TLS scheduler's handshake."""
    import logging

    import dask
    import distributed
    from distributed.security import Security

    from cosim.montecarlo.address import check_address

    cert, key = str(tmp_path / "cert.pem"), str(tmp_path / "key.pem")
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key,
                    "-out", cert, "-days", "1", "-subj", "/CN=127.0.0.1", "-addext",
                    "basicConstraints=critical,CA:TRUE"], check=True, capture_output=True)
    sec = Security(tls_ca_file=cert, tls_scheduler_cert=cert, tls_scheduler_key=key,
                   tls_client_cert=cert, tls_client_key=key, require_encryption=True)
    with distributed.LocalCluster(n_workers=0, processes=False, protocol="tls://",
                                  host="127.0.0.1", security=sec, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tls://")
        with dask.config.set({"distributed.comm.tls.ca-file": cert,
                              "distributed.comm.tls.client.cert": cert,
                              "distributed.comm.tls.client.key": key}):
            check_address(addr)
            assert "compression" in probe(addr, timeout=5.0)
            lst = _Listener(None)  # TLS to a silent plain listener: bounded too
            try:
                with pytest.raises(NotAScheduler):
                    probe(f"tls://127.0.0.1:{lst.port}", timeout=0.3)
            finally:
                lst.stop()


def test_scheduler_with_a_banner_fails_at_once(tmp_path, capsys):
    lst = _Listener(b"SSH-2.0-OpenSSH_9.6\r\n")  # its first 8 bytes read as 2.8 EiB
    try:
        t0 = time.monotonic()
        assert main(["validate", TABLE1, "--reps", "1", "--store", str(tmp_path / "s.sqlite"),
                     "--scheduler", f"tcp://127.0.0.1:{lst.port}"]) == 2
        assert time.monotonic() - t0 < 8.0
    finally:
        lst.stop()
    assert_one_line(capsys.readouterr().err, "--scheduler")
    assert listing(tmp_path) == {}


@pytest.fixture(scope="module", autouse=True)
def silent_scheduler_run(tmp_path_factory):
    """``cosim validate --scheduler`` at a listener that never speaks, started with the
    module so that its 10 s wait overlaps the other tests: (result, seconds, folder)."""
    folder = tmp_path_factory.mktemp("silent")
    lst = _Listener(None)
    done: dict[str, object] = {}

    def go() -> None:
        t0 = time.monotonic()
        done["r"] = cosim("validate", TABLE1, "--reps", "1", "--store", str(folder / "s.sqlite"),
                          "--scheduler", f"127.0.0.1:{lst.port}")
        done["took"] = time.monotonic() - t0

    th = threading.Thread(target=go)
    th.start()

    def result():
        th.join(timeout=120)
        return done["r"], done["took"], folder

    yield result
    th.join(timeout=120)
    lst.stop()


def test_silent_scheduler_fails_within_about_10_s(silent_scheduler_run):
    r, took, folder = silent_scheduler_run()
    assert r.returncode == 2
    assert_one_line(r.stderr, "--scheduler")
    assert "no Dask handshake within 10 s" in r.stderr
    assert 9.0 < took < 25.0, took
    assert listing(folder) == {}


def test_refused_connection_is_one_line(tmp_path, capsys):
    s = socket.create_server(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    assert main(["validate", TABLE1, "--reps", "1", "--store", str(tmp_path / "s.sqlite"),
                 "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    assert_one_line(capsys.readouterr().err, "--scheduler")
    assert listing(tmp_path) == {}
