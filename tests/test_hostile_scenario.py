"""A corpus of hostile scenarios, ``--set`` strings and edited logs, held to the contract.

Every case runs the real entry point in process (``cosim.cli.main``) and
asserts the bad input contract of docs/model.md section 4.1: exit status 2,
exactly one stderr line ``cosim: error: <dotted key>: <reason>``, no
traceback, and nothing written (no log, no ``.part``, no store). The cases
are those of issue 13 (an SNR whose finite-blocklength rate is zero, an SNR
in dB that overflows, ``deadline = -inf``, TOML dates and times, integers
beyond a float, 1e300 and 1e-300 on physical keys, a bandwidth of 1e308 on a
0.2 s run, logs with edited metadata) and what the fuzzers of
tests/test_fuzz_scenario.py found. A scripted sweep puts hostile values on
every numeric key of the Table I scenario.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hostile_support import (
    TABLE1,
    assert_refused,
    cli,
    edit_scenario,
    error_key,
    files_under,
    rewrite_metadata,
    small_log,
)

import cosim
from cosim.scenario import KEYS
from cosim.theory.capacity import _zero_rate_snr

OPEN = 'run.mode="open-loop"'
NAKAGAMI = 'network.fading="nakagami"'
HUGE = "1" + "0" * 400  # beyond a float
BIG = "123456789012345678901234567890"  # a float, but beyond 2^63 as an integer


def _nested(depth: int, inner: str = "") -> str:
    """``inner`` in ``depth`` nested TOML (or JSON) arrays."""
    return "[" * depth + inner + "]" * depth

# (--set strings, the key named, a part of the reason)
SET_CASES = [
    # an SNR whose FBL rate is zero at the link's blocklength and error probability
    (["network.uplink.snr=0.001"], "network.uplink.snr", "FBL rate is zero"),
    (["network.downlink.snr=1e-300"], "network.downlink.snr", "FBL rate is zero"),
    (["network.uplink.snr=0.05", 'network.fading="awgn"'], "network.uplink.snr",
     "FBL rate is zero"),
    (["network.uplink.snr_db=-40"], "network.uplink.snr_db", "FBL rate is zero"),
    (["network.uplink.snr=1e-300", 'network.rate_model="shannon"'], "network.uplink.snr",
     "Shannon rate is zero"),
    # an SNR in dB that overflows a float
    (["network.uplink.snr_db=1e10"], "network.uplink.snr_db", "overflows"),
    (["network.downlink.snr_db=3100"], "network.downlink.snr_db", "overflows"),
    (["network.uplink.snr_db=1e300"], "network.uplink.snr_db", "overflows"),
    # deadline = -inf (+inf means none)
    (["network.uplink.deadline=-inf", OPEN], "network.uplink.deadline", "-inf"),
    (["network.downlink.deadline=-inf"], "network.downlink.deadline", "-inf"),
    (["network.uplink.deadline=1e20", OPEN], "network.uplink.deadline", "cap of 1e12"),
    (["network.cycle_deadline=1e300"], "network.cycle_deadline", "cap of 1e12"),
    # TOML dates and times where a number or a string belongs
    (["run.duration=1979-05-27"], "run.duration", "expected a number"),
    (["sensing.sigma=07:32:00"], "sensing.sigma", "expected a number"),
    (["plant.dt=1979-05-27T07:32:00Z"], "plant.dt", "expected a number"),
    (["network.uplink.snr=1979-05-27T07:32:00"], "network.uplink.snr", "expected a number"),
    (["sensing.ks=1979-05-27"], "sensing.ks", "expected an integer"),
    (["control.compute_delay=07:32:00"], "control.compute_delay", "expected a number"),
    # "measured" is allowed too, so the line says so (it said "expected a number")
    (['control.compute_delay="foo"'], "control.compute_delay",
     'expected a number [s] or "measured", got "foo"'),
    (["sweep.label=1979-05-27"], "sweep.label", "expected a string"),
    (["run.mode=1979-05-27"], "run.mode", "must be one of"),
    (["plant.x0=[1979-05-27, 0, 0]"], "plant.x0", "expected a number"),
    # integers beyond a float, or beyond 2^63 where an integer is expected
    ([f"run.duration={HUGE}"], "run.duration", "too large for a float"),
    ([f"network.bandwidth_total={HUGE}"], "network.bandwidth_total", "too large for a float"),
    ([f"network.uplink.snr={HUGE}"], "network.uplink.snr", "too large for a float"),
    ([f"sensing.ks={BIG}"], "sensing.ks", "too large"),
    ([f"run.seed={2**63}"], "run.seed", "too large"),
    ([f"network.blocklength={HUGE}"], "network.blocklength", "too large"),
    ([f"control.horizon={2**53 + 1}"], "control.horizon", "cap of 1000"),
    # 1e300 and 1e-300 on physical keys: derived quantities not finite, or work past a cap
    (["sensing.sigma=1e300"], "sensing.sigma", "overflow"),
    (["plant.varsigma=1e-300"], "plant.varsigma", "Riccati"),
    (["plant.varsigma=1e300"], "plant.varsigma", "Riccati"),
    (["plant.dt=1e-300"], "plant.dt", "plant steps, above the cap of 1e9"),
    (["plant.dt=1e300"], "sensing.period", "T_s / T_d"),
    (["network.nakagami_m=1e300", NAKAGAMI], "network.nakagami_m", "quadrature"),
    ([f"network.nakagami_m={BIG}", NAKAGAMI], "network.nakagami_m", "quadrature"),
    (["network.nakagami_m=1e-300", NAKAGAMI], "network.nakagami_m", ">= 0.5"),
    (["run.duration=1e300"], "run.duration", "plant steps"),
    (["sensing.period=1e-300"], "sensing.period", "packets, above the cap"),
    (["sensing.ks=100000000"], "sensing.ks", "packets, above the cap"),
    (["network.bandwidth_total=1e12"], "network.bandwidth_total", "frames"),
    ([f"network.bandwidth_total={BIG}"], "network.bandwidth_total", "frames"),
    (["network.uplink.bandwidth=1e308", OPEN, "run.duration=0.2"], "network.uplink.bandwidth",
     "1e+305 frames"),
    (["network.blocklength=1000000000000000"], "network.blocklength", "bits"),
    (["sensing.packet_bits=1e300"], "sensing.packet_bits", "no split"),
    ([f"sensing.packet_bits={BIG}"], "sensing.packet_bits", "no split"),
    (["control.command_bits=1e-300"], "control.command_bits", "no split"),
    (["control.command_bits=1e300"], "control.command_bits", "no split"),
    (["network.uplink.theta=1e300"], "network.uplink.theta", "no split"),
    ([f"network.downlink.theta={BIG}"], "network.downlink.theta", "no split"),
    (["plant.x0=[1e300, 0, 0]"], "plant.x0", "overflows"),
    (["control.horizon=1001"], "control.horizon", "cap of 1000"),
    (["network.uplink.snr_db=nan"], "network.uplink.snr_db", "finite"),
    # found by the fuzzers: an empty key, a key with a control character, a bare word
    (["=1"], "--set", "expected dotted.key=value"),
    (["="], "--set", "expected dotted.key=value"),
    (["\x1b=1"], "'\\x1b'", "unknown key"),
    (["a\nb=1"], "'a\\nb'", "unknown key"),
    (["network.uplink.snr"], "--set", "expected dotted.key=value"),
    (["network.uplink.snr=[1,"], "network.uplink.snr", "cannot parse"),
    (["loops.x.count=2"], "loops.x", "no such loop"),
    (["0 0="], "'0 0'", "unknown key"),
    (["control.compute_delay=1.7976931348623157e308"], "control.compute_delay", "cap of 1e15"),
    ([f"control.R={HUGE}"], "control.R", "finite numbers"),
    ([f"control.P=[{HUGE}, 1, 1]"], "control.P", "finite numbers"),
    (["control.P=[true, 1, 1]"], "control.P", "finite numbers, got true"),  # it said "got 1"
    ([f"control.u_max={HUGE}"], "control.u_max", "expected a number"),
    (["control.u_max=-inf"], "control.u_max", "cannot be -inf"),
    (["sensing.period=1.7976931348623157e308"], "sensing.period", "T_s / T_d"),
    # the ratio is printed as it is: not rounded to an integer that would contradict the line
    (["sensing.period=0.1", "plant.dt=0.0500001"], "sensing.period",
     "0.1 / 0.0500001 = 1.9999960000080002"),
    (["network.bandwidth_total=1E-322"], "network.bandwidth_total", "frame time"),
    (["plant.varsigma=0.001953125"], "plant.varsigma", "numerically singular"),
    (["control.horizon=100", "plant.varsigma=0.02"], "plant.varsigma", "1.5^100"),
    (["network.uplink.bandwidth=5e-324", OPEN], "network.uplink.bandwidth", "frame time"),
    # snr and snr_db, never both: a --set of one replaces the file's other, two --set conflict
    # (the last one won)
    (["network.uplink.snr=20", "network.uplink.snr_db=13"], "network.uplink.snr_db",
     "give snr or snr_db, not both (overrides of network.uplink.snr and "
     "network.uplink.snr_db)"),
    (["network.downlink.snr_db=13", "network.downlink.snr=20"], "network.downlink.snr_db",
     "not both (overrides of network.downlink.snr and network.downlink.snr_db)"),
    # a sweep whose points are refused before anything runs
    (['sweep.parameter="network.uplink.snr"', "sweep.values=[20.0, 0.001]"],
     "sweep.values[1]", "FBL rate is zero"),
    (['sweep.parameter="run.duration"', "sweep.values=[1.0, 1979-05-27]"], "sweep.values[1]",
     "expected a number"),
    (['sweep.parameter="plant.dt"', "sweep.values=[0.05, 1e-300]"], "sweep.values[1]",
     "plant steps"),
    (['sweep.parameter="network.uplink.deadline"', "sweep.values=[-inf]", OPEN],
     "sweep.values[0]", "-inf"),
]


def _sets(strings: list[str]) -> list[str]:
    return [f"--set={s}" for s in strings]


@pytest.mark.parametrize("sets, key, reason", SET_CASES,
                         ids=[f"{i:02d}-{c[1]}" for i, c in enumerate(SET_CASES)])
def test_bounds_refuses_set_strings(sets, key, reason, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_refused(["bounds", TABLE1, *_sets(sets)], key, reason)
    assert files_under(tmp_path) == []


# the issue's own cases through every command that reads a scenario: nothing is written
_ISSUE = [("network.uplink.snr", "FBL"), ("network.uplink.snr_db", "overflows"),
          ("network.uplink.deadline", "-inf"), ("run.duration", "expected a number"),
          ("run.duration", "too large for a float"), ("sensing.ks", "too large"),
          ("sensing.sigma", "overflow"), ("plant.varsigma", "Riccati"),
          ("plant.dt", "plant steps"), ("network.nakagami_m", "quadrature"),
          ("network.uplink.bandwidth", "frames"), ("sweep.values[1]", "FBL")]
ISSUE_CASES = [next(c for c in SET_CASES if c[1] == k and r in c[2]) for k, r in _ISSUE]


@pytest.mark.parametrize("command", ["run", "validate"])
@pytest.mark.parametrize("sets, key, reason", ISSUE_CASES,
                         ids=[c[1] for c in ISSUE_CASES])
def test_run_and_validate_refuse_before_writing(command, sets, key, reason, tmp_path,
                                                monkeypatch):
    monkeypatch.chdir(tmp_path)
    extra = (["--out", str(tmp_path / "r.mcap")] if command == "run" else
             ["--reps", "1", "--store", str(tmp_path / "s.sqlite"), "--report",
              str(tmp_path / "report")])
    assert_refused([command, TABLE1, *extra, *_sets(sets)], key, reason)
    assert files_under(tmp_path) == [], "a refused command left a file (log, .part, store)"
    assert not (tmp_path / "runs").exists()


# --- scenario files ----------------------------------------------------------------------

FILE_CASES = [
    ("[run]\nduration = 1979-05-27\n", "run.duration", "expected a number"),
    ("[plant]\ndt = 07:32:00\n", "plant.dt", "expected a number"),
    ("[network.uplink]\nsnr = 1979-05-27T07:32:00Z\n", "network.uplink.snr",
     "expected a number"),
    ("[network.uplink]\nsnr = 0.001\n", "network.uplink.snr", "FBL rate is zero"),
    ("[network.uplink]\nsnr_db = 1e10\n", "network.uplink.snr_db", "overflows"),
    ('[run]\nmode = "open-loop"\n[network.uplink]\ndeadline = -inf\n',
     "network.uplink.deadline", "-inf"),
    ("[sensing]\nks = 100000000000000000000000\n", "sensing.ks", "too large"),
    (f"[run]\nduration = {HUGE}\n", "run.duration", "too large for a float"),
    ("[sensing]\nsigma = 1e300\n", "sensing.sigma", "overflow"),
    ("[plant]\nvarsigma = 1e-300\n", "plant.varsigma", "Riccati"),
    ("[plant]\ndt = 1e-300\n", "plant.dt", "plant steps"),
    ('[network]\nfading = "nakagami"\nnakagami_m = 1e300\n', "network.nakagami_m",
     "quadrature"),
    ('[run]\nduration = 0.2\nmode = "open-loop"\n[network.uplink]\nbandwidth = 1e308\n',
     "network.uplink.bandwidth", "frames"),
    ('"a\\nb" = 1\n', "'a\\nb'", "unknown key"),
    ('[plant]\n"x\\u0007" = 1\n', "'plant.x\\x07'", "unknown key"),
    ("plant = 3\n", "plant", "expected a table"),
    ('[sweep]\nparameter = "network.uplink.snr"\nvalues = [20.0, 0.001]\n', "sweep.values[1]",
     "FBL rate is zero"),
    ('[sweep]\nparameter = "sensing.sigma"\nvalues = [1.5, 1e300]\n', "sweep.values[1]",
     "overflow"),
    ('[[loops]]\nname = "a"\nsensing.sigma = 1e300\n', "loops.a.sensing.sigma", "overflow"),
    # an entry without a name is "missing" (it said "got null"), one with a bad name says so
    ("[[loops]]\ncount = 2\n", "loops[0].name", "missing (every [[loops]] entry needs a name"),
    ('[[loops]]\nname = "a"\n[[loops]]\nname = 3\n', "loops[1].name",
     "must be a name of letters, digits, - and _, got 3"),
    ('[control]\ncompute_delay = "fast"\n', "control.compute_delay",
     'expected a number [s] or "measured", got "fast"'),
    ('[[loops]]\nname = "a"\nplant.varsigma = 1e-300\n', "loops.a.plant.varsigma",
     "Riccati"),
    # found while fuzzing: the points of a sweep of a loop's key were not resolved at load
    ('[[loops]]\nname = "agv"\ncount = 2\n[sweep]\nparameter = "loops.agv.count"\n'
     "values = [2, 0]\n", "sweep.values[1]", "must be an integer in 1..1000"),
    ('[[loops]]\nname = "agv"\n[sweep]\nparameter = "loops.agv.sensing.sigma"\n'
     "values = [1.0, 1e300]\n", "sweep.values[1]", "overflow"),
    ('[sweep]\nparameter = "loops.agv.sensing.sigma"\nvalues = [1.0]\n', "sweep.values[0]",
     "no such loop"),
]


@pytest.mark.parametrize("command", ["bounds", "run", "validate"])
@pytest.mark.parametrize("text, key, reason", FILE_CASES,
                         ids=[f"{i:02d}-{c[1]}" for i, c in enumerate(FILE_CASES)])
def test_hostile_files_are_refused_by_every_command(command, text, key, reason, tmp_path,
                                                    monkeypatch):
    refuse_file(command, tmp_path / "hostile.toml", text, key, reason, monkeypatch)


def refuse_file(command: str, path: Path, text: str, key, reason: str, monkeypatch) -> None:
    """``cosim COMMAND path`` (``text`` in it) is refused naming ``key`` (a key, or a test
    of it) with ``reason``, run from an empty folder that it leaves empty."""
    work = path.parent / "work"
    work.mkdir()
    path.write_text(text, encoding="utf-8")
    monkeypatch.chdir(work)
    extra = {"bounds": [], "run": ["--out", str(work / "r.mcap")],
             "validate": ["--reps", "1", "--store", str(work / "s.sqlite")]}[command]
    assert_refused([command, str(path), *extra], key, reason)
    assert files_under(work) == []


def test_the_zero_rate_refusal_is_the_models_own_threshold():
    """Without fading the FBL rate is zero exactly below the zero-rate SNR (the model's own
    root): just above it the scenario is accepted, just below it refused."""
    s0 = _zero_rate_snr(200, 1e-3)
    assert 0.05 < s0 < 0.2  # log2(1 + s) = sqrt(V(s)/n) Q^-1(e) at n = 200, e = 1e-3
    awgn = ['--set=network.fading="awgn"', "--set=network.downlink.snr=30"]
    status, _, err = cli(["bounds", TABLE1, *awgn, f"--set=network.uplink.snr={s0 * 1.01!r}"])
    assert status == 0, err
    assert_refused(["bounds", TABLE1, *awgn, f"--set=network.uplink.snr={s0 * 0.99!r}"],
                   "network.uplink.snr", f"positive above snr = {s0:.3g}")


@pytest.mark.parametrize("sets", [
    ["sensing.sigma=1e-300"],  # sigma^2 underflows to 0: as sigma = 0, which is allowed
    ["network.uplink.deadline=inf", OPEN],  # +inf: no deadline (docs/model.md section 3.4)
    ["network.uplink.snr=1e300"],
    ["network.downlink.theta=1e-300"],
    [f"sensing.period={BIG}", "run.duration=0.2"],  # a float beyond 2^63: allowed as a float
    # Chang's C_u(theta*_u - c theta_d) far below 0: exp(-theta S) overflowed (a warning)
    ["network.blocklength=1000000000"],
    ["sensing.packet_bits=0.5"],
    # refused while that overflow made Theorem 2's downlink rate at W_u,min infinite
    ["control.command_bits=158260.0"],
    ["sensing.packet_bits=0.001", "network.bandwidth_total=1500.0"],
])
def test_extremes_inside_the_domain_are_accepted(sets):
    status, out, err = cli(["bounds", TABLE1, "--json", *_sets(sets)])
    assert status == 0, err
    assert err == ""  # no warning either
    rep = json.loads(out)
    assert math.isfinite(rep["W_u"]) and math.isfinite(rep["W_d"])
    assert math.isfinite(rep["lambda_d"])


# --- logs with edited metadata -----------------------------------------------------------


def _table(d: dict, dotted: str, value: object) -> dict:
    """``d`` with the dotted key set to ``value`` (sections created)."""
    out = json.loads(json.dumps(d))
    node = out
    *parts, last = dotted.split(".")
    for p in parts:
        node = node.setdefault(p, {})
    node[last] = value
    return out


LOG_CASES = [
    ("list", lambda md: {**md, "scenario": "[1, 2]"}, "metadata.scenario", "JSON object"),
    ("null", lambda md: {**md, "scenario": "null"}, "metadata.scenario", "JSON object"),
    ("not-json", lambda md: {**md, "scenario": "{"}, "metadata.scenario", "JSON object"),
    ("negative-seed", lambda md: {**md, "seed": "-1"}, "metadata.seed", "in 0..2^63 - 1"),
    ("missing-seed", lambda md: {k: v for k, v in md.items() if k != "seed"},
     "metadata.seed", "missing"),
    ("text-seed", lambda md: {**md, "seed": "one"}, "metadata.seed", "integer"),
    ("huge-seed", lambda md: {**md, "seed": str(10**30)}, "metadata.seed", "2^63"),
    ("newline-seed", lambda md: {**md, "seed": "1\n2"}, "metadata.seed", "integer"),
    ("missing-version", lambda md: {k: v for k, v in md.items() if k != "cosim_version"},
     "metadata.cosim_version", "missing"),
    ("versions-list", lambda md: {**md, "versions": "[]"}, "metadata.versions", "JSON object"),
    ("ks-text", edit_scenario(lambda d: _table(d, "sensing.ks", "ten")),
     "metadata.scenario.sensing.ks", "expected an integer"),
    ("x0-text", edit_scenario(lambda d: _table(d, "plant.x0", "abc")),
     "metadata.scenario.plant.x0", "expected a list"),
    ("mode-number", edit_scenario(lambda d: _table(d, "run.mode", 5)),
     "metadata.scenario.run.mode", "must be one of"),
    ("duration-negative", edit_scenario(lambda d: _table(d, "run.duration", -1)),
     "metadata.scenario.run.duration", "> 0"),
    ("plant-list", edit_scenario(lambda d: {**d, "plant": [1]}), "metadata.scenario.plant",
     "JSON object"),
    ("uplink-number", edit_scenario(lambda d: _table(d, "network.uplink", 5)),
     "metadata.scenario.network.uplink", "JSON object"),
    ("partial-bad", edit_scenario(lambda d: {"sensing": {"sigma": "loud"}}),
     "metadata.scenario.sensing.sigma", "expected a number"),
    ("zero-rate-snr", edit_scenario(lambda d: _table(d, "network.uplink.snr", 0.001)),
     "metadata.scenario.network.uplink.snr", "FBL rate is zero"),
    ("deadline-minus-inf", edit_scenario(lambda d: _table(d, "network.downlink.deadline",
                                                          "-inf")),
     "metadata.scenario.network.downlink.deadline", "expected a number"),
    ("loops-garbage", edit_scenario(lambda d: {**d, "loops": [1]}),
     "metadata.scenario.loops", "malformed"),
    ("sweep-unknown", edit_scenario(lambda d: {**d, "sweep": {"parameter": "x.y",
                                                               "values": [1]}}),
     "metadata.scenario.sweep.parameter", "unknown key"),
    # the error line's literal of the value recursed into a RecursionError (exit 1)
    ("sweep-deep", lambda md: {**md, "scenario": '{"sweep": {"parameter": "sensing.ks", '
                               f'"values": {_nested(900)}}}}}'},
     lambda k: k.startswith("metadata.scenario.sweep.values[0][0]"), "nested too deeply"),
]


@pytest.fixture(scope="module")
def valid_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_log(tmp_path_factory.mktemp("valid"))


@pytest.mark.parametrize("verify", [False, True], ids=["replay", "verify"])
@pytest.mark.parametrize("name, edit, key, reason", LOG_CASES, ids=[c[0] for c in LOG_CASES])
def test_logs_with_edited_metadata_are_refused(name, edit, key, reason, verify, valid_log,
                                               tmp_path, monkeypatch):
    log = rewrite_metadata(valid_log, tmp_path / f"{name}.mcap", edit)
    monkeypatch.chdir(tmp_path)
    line = assert_refused(["replay", *(["--verify"] if verify else []), str(log)], key, reason)
    assert str(log) in line
    assert files_under(tmp_path) == [log]


def test_an_edited_log_that_is_still_valid_replays(valid_log, tmp_path):
    """The rewrite itself changes nothing: a copy with the same metadata replays and
    verifies exactly (so the refusals above are the edits', not the copy's)."""
    copy = rewrite_metadata(valid_log, tmp_path / "copy.mcap", lambda md: md)
    status, out, err = cli(["replay", "--json", str(copy)])
    assert status == 0, err
    status0, out0, _ = cli(["replay", "--json", str(valid_log)])
    a, b = json.loads(out), json.loads(out0)
    a.pop("log"), b.pop("log")
    assert a == b
    status, out, err = cli(["replay", "--verify", str(copy)])
    assert status == 0, (out, err)


# --- every numeric key of Table I, hostile values -----------------------------------------

SWEEP_VALUES = ["0", "-1", "1e-300", "1e300", "nan", "inf", "-inf", HUGE, "1979-05-27",
                '"abc"', "[1, 2]"]
NUMERIC = sorted(k for k, s in KEYS.items() if s.kind in ("float", "int"))


def _context(key: str) -> list[str]:
    """Keys a value of ``key`` needs to be read at all (its service, mode or fading)."""
    link, name = key.rsplit(".", 1)
    sets = []
    if name in ("mu", "rate", "bandwidth", "eps", "deadline"):
        sets.append(OPEN)
    if name == "mu":
        sets.append(f'{link}.service="exponential"')
    if name == "rate":
        sets.append(f'{link}.service="deterministic"')
    if key == "network.nakagami_m":
        sets.append(NAKAGAMI)
    return sets


@pytest.mark.parametrize("key", NUMERIC)
def test_every_numeric_key_takes_hostile_values_by_the_contract(key, tmp_path, monkeypatch):
    """Each value either gives bounds (status 0, finite allocation, no warning) or the
    one-line refusal naming a key; the extremes bounds accepts also run 0.1 s cleanly."""
    monkeypatch.chdir(tmp_path)
    refused = 0
    for value in SWEEP_VALUES:
        argv = ["bounds", TABLE1, "--json", *_sets([*_context(key), f"{key}={value}"])]
        status, out, err = cli(argv)
        if status == 2:
            refused += 1
            named = error_key(err)
            assert named == key or named.startswith(("sensing.", "plant.", "network.",
                                                     "run.", "control.")), (value, err)
            continue
        assert status == 0 and err == "", (value, status, err)
        rep = json.loads(out)
        assert math.isfinite(rep["W_u"]) and math.isfinite(rep["W_d"]), (value, rep)
        if value in ("1e-300", "1e300") and key != "run.duration":
            sets = _sets([*_context(key), f"{key}={value}", "run.duration=0.1"])
            status, _, err = cli(["run", TABLE1, "--no-log", *sets])
            assert status == 0 and "Traceback" not in err, (value, status, err)
    assert refused >= 6  # nan, -inf, a huge integer, a date, a string, a list at least
    assert files_under(tmp_path) == []


# --- long keys and values: the line stays short ------------------------------------------

LONG = "a" * 100_000


@pytest.mark.parametrize("text, key, reason", [
    (f"network.{LONG}=1", "network." + "a" * 40 + "...", "(100010 characters)"),
    (f"loops.{LONG}.count=2", "loops." + "a" * 42 + "...", "no such loop"),
    (f"loops.x.network.{LONG}=1", "loops.x.network." + "a" * 32 + "...", "unknown key"),
    (f"run.mode={LONG}", "run.mode", "... (100002 characters)"),
    (f'run.mode="{LONG}"', "run.mode", "... (100002 characters)"),
    (f"plant.x0=[{LONG}", "plant.x0", "cannot parse value '[aaa"),
    (LONG, "--set", "'... (100000 characters)"),
    (f"run.duration=[1{'0' * 3000}]", "run.duration", "expected a number, got [100000..."),
])
def test_a_long_key_or_value_is_abridged_in_the_line(text, key, reason):
    """A 100 kB --set key made a 200 kB error line (the key, then the --set string)."""
    line = assert_refused(["bounds", TABLE1, f"--set={text}"], key, reason)
    assert len(line) < 300, len(line)


def test_a_long_key_in_a_file_is_abridged(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text(f"[run]\n{LONG} = 1\n", encoding="utf-8")
    line = assert_refused(["bounds", str(path)], "run." + "a" * 44 + "...", "unknown key")
    assert len(line) < 300, len(line)


# --- nesting beyond the parser's (or our walks') recursion --------------------------------


@pytest.mark.parametrize("text, key, reason", [
    # the parser recursed into a RecursionError: exit 1, "unexpected RecursionError"
    (f"control.P={_nested(5000)}", "control.P", "invalid TOML (nested too deeply)"),
    (f"control.P={'{a=' * 2000}1{'}' * 2000}", "control.P", "invalid TOML (nested too deeply)"),
    # parsed, but deeper than a scenario goes: refused before anything recurses over it
    (f"control.P={_nested(40, '1')}", "control.P[0][0][0][0][0][0][0][0][0][0][0][0][0]...",
     "nested too deeply (more than 32 levels"),
    (f"loops.x.count={_nested(33)}", ("loops.x.count" + "[0]" * 12)[:48] + "...",
     "nested too deeply"),
    # an integer beyond int(): ValueError, exit 1
    (f"sensing.ks=1{'0' * 5000}", "sensing.ks", "invalid TOML (an integer of more than 4300 "
     "digits)"),
])
def test_set_values_beyond_the_parser_are_invalid_toml(text, key, reason):
    assert_refused(["bounds", TABLE1, f"--set={text}"], key, reason)


DEEP_FILES = [
    (f"[control]\nP = {_nested(600)}\n", None, "invalid TOML (nested too deeply)"),
    (f"[control]\nP = {_nested(5000)}\n", None, "invalid TOML (nested too deeply)"),
    (f"[control]\nP = {'{a=' * 600}1{'}' * 600}\n", None, "invalid TOML (nested too deeply)"),
    (f"[run]\nduration = 1{'0' * 5000}\n", None, "invalid TOML (an integer of more than 4300"),
    (f"[control]\nP = {_nested(100, '1')}\n", "control.P[0][0]", "nested too deeply (more "
     "than 32 levels of tables and arrays)"),
    (f'[[loops]]\nname = "a"\nplant.x0 = {_nested(40)}\n', "loops[0].plant.x0[0]",
     "nested too deeply"),
]


@pytest.mark.parametrize("command", ["bounds", "run", "validate"])
@pytest.mark.parametrize("text, key, reason", DEEP_FILES,
                         ids=[f"{i}" for i in range(len(DEEP_FILES))])
def test_deep_files_are_refused_naming_the_file_or_the_key(command, text, key, reason,
                                                           tmp_path, monkeypatch):
    path = tmp_path / "deep.toml"
    refuse_file(command, path, text, str(path) if key is None else (lambda k: k.startswith(key)),
                reason, monkeypatch)


def test_the_api_refuses_deep_and_cyclic_values():
    deep: list = [1.0]
    for _ in range(5000):
        deep = [deep]
    cyclic: list = []
    cyclic.append(cyclic)
    tuples: tuple = (1.0,)
    for _ in range(5000):
        tuples = (tuples,)
    for make in (lambda: cosim.load_scenario({"control": {"P": deep}}),
                 lambda: cosim.load_scenario({"sensing": {"ks": tuples}}),
                 lambda: cosim.load_scenario(TABLE1, {"control.P": deep}),
                 lambda: cosim.load_scenario({"run": {"duration": cyclic}})):
        with pytest.raises(cosim.ScenarioError, match="nested too deeply"):
            make()


# --- scenario files too large ------------------------------------------------------------

def test_a_scenario_file_above_16_mib_is_refused_and_16_mib_is_read(tmp_path):
    from cosim.scenario_text import MAX_FILE_BYTES

    path = tmp_path / "big.toml"
    filler = b"# " + b"x" * 1021 + b"\n"  # 1 KiB comment lines
    body = b"[run]\nduration = 0.5\n"
    with open(path, "wb") as fh:
        fh.write(body + filler * ((MAX_FILE_BYTES - len(body)) // len(filler)))
        fh.write(b"#" * (MAX_FILE_BYTES - fh.tell() - 1) + b"\n")
    assert path.stat().st_size == MAX_FILE_BYTES
    status, out, err = cli(["bounds", str(path), "--json"])
    assert status == 0, err
    with open(path, "ab") as fh:
        fh.write(b"\n")
    assert_refused(["bounds", str(path)], str(path), "more than 16 MiB, too large for a "
                   "scenario file")


# --- encodings ---------------------------------------------------------------------------

def test_a_byte_order_mark_is_read_as_utf8(tmp_path):
    """A UTF-8 file with a byte-order mark was 'invalid TOML (Invalid statement (at line 1,
    column 1))'; it is the same scenario as without the mark."""
    text = Path(TABLE1).read_text(encoding="utf-8")
    plain, marked = tmp_path / "plain.toml", tmp_path / "marked.toml"
    plain.write_bytes(text.encode())
    marked.write_bytes(b"\xef\xbb\xbf" + text.encode())
    outs = []
    for path in (plain, marked):
        status, out, err = cli(["bounds", str(path), "--json"])
        assert status == 0, err
        outs.append(out)
    assert outs[0] == outs[1]
    assert cosim.load_scenario(marked).digest() == cosim.load_scenario(plain).digest()


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-be"])
def test_utf16_is_refused_by_its_mark(encoding, tmp_path):
    path = tmp_path / "wide.toml"
    path.write_bytes(("\ufeff" if encoding.endswith("be") else "").encode(encoding)
                     + "[run]\nduration = 0.5\n".encode(encoding))
    assert_refused(["bounds", str(path)], str(path), "UTF-16 text (by its byte-order mark), "
                   "not UTF-8")


def test_a_set_snr_replaces_the_files_snr_db_and_two_sets_conflict(tmp_path):
    """docs/model.md section 4.1: snr or snr_db, never both; a --set replaces the file's."""
    path = tmp_path / "db.toml"
    path.write_text("[network.uplink]\nsnr_db = 13\n", encoding="utf-8")
    assert_refused(["bounds", str(path), "--set=network.uplink.snr=20",
                    "--set=network.uplink.snr_db=10"], "network.uplink.snr_db", "not both")
    status, out, err = cli(["bounds", str(path), "--json", "--set=network.uplink.snr=20",
                            "--set=network.downlink.snr_db=10"])
    assert status == 0, err
    sc = cosim.load_scenario(path, ["network.uplink.snr=20", "network.uplink.snr=25"])
    assert sc.get("network.uplink.snr") == 25.0 and sc.get("network.uplink.snr_db") is None
    with pytest.raises(cosim.ScenarioError, match="network.uplink.snr_db: give snr or snr_db"):
        cosim.load_scenario(TABLE1, {"network.uplink.snr_db": 13, "network.uplink.snr": 20})
