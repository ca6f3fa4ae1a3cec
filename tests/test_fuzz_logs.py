"""Fuzzing the log readers (issue 13, part 5): mutated MCAP logs through ``cosim replay``.

Hypothesis cuts, flips, deletes and duplicates the bytes and records of a real log
(a short closed-loop run, written again in small chunks so that a cut leaves a
readable prefix), sets record fields to extremes, and edits its metadata and
messages; each mutant goes through ``cosim replay``, ``--json``, ``--verify`` and
``--plot`` in process (:func:`cosim.cli.main`). The contract: exit 0 (a readable
prefix; on stderr at most a warning and the figure's line; ``--verify``: at least
one message compared), 1 only for ``--verify`` naming a difference, or 2 with exactly
one line ``cosim: error: ...``; never an unhandled exception, and no figure left under
its final name on failure.
Derandomised: every run draws the same cases. Findings are kept as explicit cases.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import os
import re
import struct
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from cosim.cli import main
from cosim.log import LogReader, LogWriter

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = str(ROOT / "scenarios" / "paper-table1.toml")
MAGIC = b"\x89MCAP0\r\n"
FUZZ = dict(derandomize=True, database=None, deadline=None,
            suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
# more examples: COSIM_FUZZ_EXAMPLES=2000 python -m pytest tests/test_fuzz_logs.py
SCALE = int(os.environ.get("COSIM_FUZZ_EXAMPLES", "0"))


def examples(n: int) -> int:
    return max(n, SCALE)


# --- the base log ------------------------------------------------------------------------


@functools.cache
def run_log() -> str:
    """A 0.3 s closed-loop run of Table I by ``cosim run``."""
    run = os.path.join(tempfile.mkdtemp(prefix="cosim-fuzz-"), "run.mcap")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["run", TABLE1, "--set", "run.duration=0.3", "--out", run, "--json"]) == 0
    return run


@functools.cache
def base_log() -> bytes:
    """:func:`run_log` written again by :class:`LogWriter` in 2 KiB chunks (same messages)."""
    reader = LogReader(run_log())
    meta = reader.metadata
    out = os.path.join(os.path.dirname(run_log()), "chunked.mcap")
    with LogWriter(out, scenario=meta["scenario"], seed=meta["seed"],
                   cosim_version=meta["cosim_version"], chunk_size=2048) as log:
        for topic, ns, msg in reader.messages():
            assert round(ns / 1e9 * 1e9) == ns
            log.write(topic, ns / 1e9, msg)
    return Path(out).read_bytes()


def rewrite(data: bytes, metadata: dict[str, str], chunk_size: int = 2048,
            edit: Any = None) -> bytes:
    """``data``'s schemas, channels and messages with the metadata record ``metadata``;
    ``edit(i, topic, data)`` may replace the data of message ``i``."""
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    w.start(profile="", library="fuzz")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    w.add_metadata("scenario", metadata)
    for i, (schema, channel, msg) in enumerate(make_reader(io.BytesIO(data)).iter_messages(
            log_time_order=False)):
        if schema.id not in schemas:
            schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                      schemas[schema.id])
        body = msg.data if edit is None else edit(i, channel.topic, msg.data)
        w.add_message(channels[channel.id], msg.log_time, body, msg.publish_time, msg.sequence)
    w.finish()
    return out.getvalue()


def records(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each top-level record after the leading magic."""
    spans, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            break
        spans.append((pos, end))
        pos = end
    return spans


def base_metadata() -> dict[str, str]:
    return {m.name: dict(m.metadata) for m in make_reader(io.BytesIO(base_log())).iter_metadata()
            }["scenario"]


# --- running the command line ------------------------------------------------------------


def replay(capsys: Any, tmp: Path, data: bytes, *flags: str) -> tuple[int, str, str]:
    log = tmp / "mutant.mcap"
    log.write_bytes(data)
    status = main(["replay", str(log), *flags])
    out, err = capsys.readouterr()
    return status, out, err


def check_contract(status: int, out: str, err: str, flags: tuple[str, ...]) -> None:
    lines = err.splitlines()
    assert "Traceback" not in err
    if status == 2:
        assert len(lines) == 1 and lines[0].startswith("cosim: error: "), err
        assert "\r" not in err
    elif status == 1:
        assert "--verify" in flags and len(out.splitlines()) == 1, (out, err)
    else:
        assert status == 0, (status, out, err)
        if "--verify" in flags:  # something was compared: a log without a message is exit 2
            verdict = re.match(r"verified: (\d+) messages identical", out)
            assert verdict and int(verdict.group(1)) > 0, (out, err)
        assert len(lines) <= 2 and all(line.startswith("cosim: ") for line in lines), err
        assert not any(line.startswith("cosim: error") for line in lines), err


def run_all(capsys: Any, tmp: Path, data: bytes, flags: tuple[str, ...]) -> int:
    png = tmp / "fig.png"
    if png.exists():
        png.unlink()
    argv = ("--plot", str(png)) if flags == ("--plot",) else flags
    status, out, err = replay(capsys, tmp, data, *argv)
    check_contract(status, out, err, flags)
    if flags == ("--plot",):
        assert png.exists() == (status == 0)
    leftover = sorted(p.name for p in tmp.iterdir()) if status != 0 else []
    assert all(name in ("mutant.mcap",) for name in leftover), leftover
    return status


# --- mutations -----------------------------------------------------------------------------


@st.composite
def byte_mutants(draw: Any) -> bytes:
    data = bytearray(base_log())
    kind = draw(st.sampled_from(["cut", "flip", "delete", "duplicate", "cut+flip", "field"]))
    if kind == "field":  # a length, count, offset or time in a record's head set to an extreme
        spans = records(bytes(data))
        a, b = spans[draw(st.integers(0, len(spans) - 1))]
        at = a + draw(st.integers(0, min(64, b - a) - 1))
        width = draw(st.sampled_from([4, 8]))
        value = draw(st.sampled_from([0, 1, 2**31, 2**32 - 1, 2**40, 2**63, 2**64 - 1]))
        data[at:at + width] = (value % 2 ** (8 * width)).to_bytes(width, "little")
        data = data[: len(base_log()) + 16]
    if kind in ("flip", "cut+flip"):
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= draw(st.integers(1, 255))
    if kind in ("delete", "duplicate"):
        spans = records(bytes(data))
        a, b = spans[draw(st.integers(0, len(spans) - 1))]
        data[a:b] = data[a:b] * 2 if kind == "duplicate" else b""
    if kind in ("cut", "cut+flip"):
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


@st.composite
def cut_mutants(draw: Any) -> bytes:
    """The base log cut after its first chunks (a killed run: a readable prefix)."""
    data = base_log()
    return data[: draw(st.integers(len(data) // 4, len(data)))]


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
    max_leaves=6)


def _paths(tree: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in tree.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out += _paths(v, (*prefix, k))
    return out


@st.composite
def metadata_mutants(draw: Any, numbers: bool = True) -> bytes:
    """The base log with one metadata value edited (``numbers``: also numeric scenario values,
    which may ask a re-run for a long run)."""
    meta = dict(base_metadata())
    key = draw(st.sampled_from(["scenario", "scenario", "seed", "cosim_version", "versions",
                                "drop"]))
    if key == "drop":
        del meta[draw(st.sampled_from(sorted(meta)))]
    elif key == "scenario":
        sc = json.loads(meta["scenario"])
        path = draw(st.sampled_from(_paths(sc)))
        node = sc
        for k in path[:-1]:
            node = node[k]
        if draw(st.booleans()):
            del node[path[-1]]
        else:
            value = draw(JSON_VALUES if numbers else JSON_VALUES.filter(
                lambda v: not isinstance(v, int | float) or isinstance(v, bool)))
            node[path[-1]] = value
        meta["scenario"] = json.dumps(sc)
    else:
        meta[key] = draw(st.text(max_size=12) | st.sampled_from(
            ["-1", "0", "1e400", "NaN", "[]", "{}", "null", "18446744073709551616", '"1"',
             '{"numpy": 1}', "[1, 2]"]))
    return rewrite(base_log(), meta)


@st.composite
def message_mutants(draw: Any) -> bytes:
    """The base log with one field of some messages set to any JSON value (or removed),
    or a message that is not a JSON object."""
    n = sum(1 for _ in make_reader(io.BytesIO(base_log())).iter_messages())
    which = set(draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3)))
    field = draw(st.sampled_from(["t", "x", "u", "y", "delay", "dropped", "round", "sensor",
                                  "seq", "t_depart", "t_enqueue", "deadline", "xhat",
                                  "u_sequence", "status", "W_u", "D_u_max", "eps_u", "lost",
                                  "cycle_time", "wall_solve_ms", "n_samples", "loop"]))
    value = draw(JSON_VALUES | st.just(_ABSENT))
    whole = draw(st.sampled_from([None, b"[]", b"null", b"1", b"{", b"\xff"]))

    def edit(i: int, topic: str, data: bytes) -> bytes:
        if i not in which:
            return data
        if whole is not None:
            return whole
        msg = json.loads(data)
        if value is _ABSENT:
            msg.pop(field, None)
        else:
            msg[field] = value
        return json.dumps(msg).encode()

    return rewrite(base_log(), base_metadata(), edit=edit)


_ABSENT = object()


# --- the properties ------------------------------------------------------------------------


@settings(max_examples=examples(60), **FUZZ)
@given(data=byte_mutants(), json_out=st.booleans())
def test_replay_of_a_damaged_log_keeps_the_contract(capsys, tmp_path, data, json_out):
    run_all(capsys, tmp_path, data, ("--json",) if json_out else ())


@settings(max_examples=examples(40), **FUZZ)
@given(data=metadata_mutants(), json_out=st.booleans())
def test_replay_of_edited_metadata_keeps_the_contract(capsys, tmp_path, data, json_out):
    run_all(capsys, tmp_path, data, ("--json",) if json_out else ())


@settings(max_examples=examples(30), **FUZZ)
@given(data=message_mutants(), json_out=st.booleans())
def test_replay_of_edited_messages_keeps_the_contract(capsys, tmp_path, data, json_out):
    run_all(capsys, tmp_path, data, ("--json",) if json_out else ())


@settings(max_examples=examples(8), **FUZZ)
@given(data=cut_mutants() | byte_mutants() | metadata_mutants(numbers=False))
def test_verify_of_a_damaged_log_keeps_the_contract(capsys, tmp_path, data):
    run_all(capsys, tmp_path, data, ("--verify",))


@settings(max_examples=examples(3), **FUZZ)
@given(data=cut_mutants() | byte_mutants() | metadata_mutants())
def test_plot_of_a_damaged_log_keeps_the_contract(capsys, tmp_path, data):
    run_all(capsys, tmp_path, data, ("--plot",))


def test_the_base_log_replays_and_verifies(capsys, tmp_path):
    """The fuzzers' starting point is a good log: the mutants start from a valid case."""
    assert run_all(capsys, tmp_path, base_log(), ("--verify",)) == 0
    # the same messages written by the ``mcap`` Python writer, as cosim 0.2.0 wrote logs
    # (sequences from 0, its own header): still verified against a re-run by this writer
    old_style = rewrite(base_log(), base_metadata())
    assert make_reader(io.BytesIO(old_style)).get_header().library == "fuzz"
    assert run_all(capsys, tmp_path, old_style, ("--verify",)) == 0
    assert run_all(capsys, tmp_path, base_log(), ("--plot",)) == 0
    cut = base_log()[: len(base_log()) * 3 // 4]  # a killed run: its prefix is plotted
    assert run_all(capsys, tmp_path, cut, ("--plot",)) == 0
    assert len(records(base_log())) > 20  # many chunks: a cut leaves a prefix to read


# --- the fuzzers' findings, kept as explicit cases -------------------------------------------


@pytest.mark.parametrize("flags", [("--verify",), ("--verify", "--json")])
def test_verify_of_a_cut_before_the_first_chunk_is_exit_2(capsys, tmp_path, flags):
    """Header and metadata, the first chunk cut: no message to compare, so not verified
    (it was "verified: 0 messages identical", exit 0, without --json)."""
    data = base_log()
    first_chunk = next(a for a, _ in records(data) if data[a] == 0x06)
    assert run_all(capsys, tmp_path, data[: first_chunk + 100], flags) == 2


def edited(changes: dict[str, Any], cut_summary: bool = False, drop_metadata: bool = False
           ) -> bytes:
    """The base log with scenario keys (dotted) or metadata keys (``meta:NAME``) changed;
    ``cut_summary``: cut at the DataEnd record (a run that did not finish)."""
    meta = dict(base_metadata())
    sc = json.loads(meta["scenario"])
    for key, value in changes.items():
        if key.startswith("meta:"):
            meta[key[5:]] = value
            continue
        node = sc
        *head, last = key.split(".")
        for k in head:
            node = node[k]
        node[last] = value
    meta["scenario"] = json.dumps(sc)
    data = rewrite(base_log(), meta)
    if drop_metadata:
        a, b = next((a, b) for a, b in records(data) if data[a] == 0x0C)
        data = data[:a] + data[b:]
    if cut_summary:
        data = data[: next(a for a, _ in records(data) if data[a] == 0x0F)]  # DataEnd
    return data


FINDINGS = [
    # 1-4: a logged value of the wrong type reached the arithmetic (TypeError/ValueError)
    ({"sensing.ks": {"a": 1}}, {}, (), "metadata.scenario.sensing.ks: expected an integer"),
    ({"sensing.ks": "\r\x80n"}, {}, ("--json",), "metadata.scenario.sensing.ks: "),
    ({"plant.x0": [{"a": 2**70}, [], {}]}, {}, (), "metadata.scenario.plant.x0: "),
    ({"run.duration": []}, {}, (), "metadata.scenario.run.duration: expected a number"),
    # 5: a negative seed reached numpy's SeedSequence in the re-run (ValueError)
    ({"meta:seed": "-1"}, {}, ("--verify",), "metadata.seed: must be an integer"),
    # 6: versions that are not an object were iterated by the re-run's report
    ({"meta:versions": "[1, 2]"}, {}, ("--json",), "metadata.versions: expected a JSON object"),
    # 6b: a version with a control character (U+001E ends a line) made the verdict two lines
    ({"meta:cosim_version": "\x1e"}, {}, ("--verify",),
     "metadata.cosim_version: not printable text"),
    ({"meta:versions": '{"numpy": "1\\n2"}'}, {}, (),
     "metadata.versions: expected a JSON object of package"),
    # 7: a truncated log without metadata: the truncation warning and the error (two lines)
    ({}, {"cut_summary": True, "drop_metadata": True}, ("--verify",),
     "no 'scenario' metadata record"),
    # 8: a logged scenario the re-run refuses, with --plot: the figure was written first
    #    (left under its final name) and the truncation warning preceded the error
    ({"network.eps_max": "high"}, {"cut_summary": True}, ("--verify", "--plot"),
     "metadata.scenario.network.eps_max: "),
]


@pytest.mark.parametrize(("changes", "how", "flags", "error"), FINDINGS)
def test_fuzz_finding(capsys, tmp_path, changes, how, flags, error):
    png = tmp_path / "fig.png"
    argv = [f if f != "--plot" else f"--plot={png}" for f in flags]
    status, out, err = replay(capsys, tmp_path, edited(changes, **how), *argv)
    assert status == 2 and out == "", (out, err)
    assert err.count("\n") == 1 and err.startswith("cosim: error: ") and error in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mutant.mcap"]  # no figure
