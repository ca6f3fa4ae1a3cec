"""Tests of cosim.log: MCAP writer, schemas and reader (docs/model.md section 4)."""

from __future__ import annotations

import json
import math
import platform
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from cosim.jsonsafe import clean as sanitize
from cosim.log import (
    P1_STATUSES,
    TOPIC_SCHEMAS,
    LogError,
    LogReader,
    LogWriter,
    encode_message,
    iter_messages,
    package_versions,
    read_metadata,
)

SCENARIO: dict[str, Any] = {
    "run": {"duration": 1.0, "seed": 7, "mode": "closed-loop"},
    "network": {"uplink": {"deadline": math.inf}, "bandwidth_total": 1.5e6},
    "control": {"P": np.diag([1.0, 1.0, 0.1])},
}
NAN, INF = math.nan, math.inf


def sample_messages(t: float, j: int) -> dict[str, dict[str, Any]]:
    """One message per topic at time t [s], with NaN/inf and numpy values."""
    return {
        "/plant/state": {"t": t, "x": np.array([100.0 - t, -1.0, INF]), "u": np.float64(0.5)},
        "/sensing/sample": {
            "t": t,
            "sensor": np.int64(2),
            "round": j,
            "y": [np.float32(1.5), NAN, 3.0],
        },
        "/net/uplink/packet": {
            "t": t,
            "seq": np.int32(j),
            "round": j,
            "sensor": 0,
            "bits": 100,
            "t_enqueue": t - 0.001,
            "t_depart": t,
            "deadline": INF,
            "delay": 0.001,
            "dropped": np.bool_(False),
        },
        "/net/downlink/packet": {
            "t": t,
            "seq": j,
            "round": j,
            "bits": 40,
            "t_enqueue": t - 0.002,
            "t_depart": t,
            "deadline": t + 0.01,
            "delay": 0.002,
            "dropped": True,
        },
        "/control/p1": {
            "t": t,
            "round": j,
            "xhat": np.array([99.0, 0.0, 0.0]),
            "n_samples": 4,
            "u_sequence": np.array([0.1, -INF, NAN, 0.2]),
            "W_u": 7.5e5,
            "W_d": 7.5e5,
            "eps_u": 1e-60,
            "eps_d": 1e-55,
            "eps_c": 1e-55,
            "D_u_max": 0.004,
            "D_d_max": 0.006,
            "C_u": 2.4e6,
            "C_d": 2.6e6,
            "lambda_u": 2e4,
            "lambda_d": 4e3,
            "J": 12.5,
            "slack": NAN,
            "status": P1_STATUSES[j % len(P1_STATUSES)],
            "iterations": None if j % 5 == 4 else 12,
            "wall_solve_ms": 1.25,
            "solver": "exact",  # a field since cosim 0.2.0
        },
        "/loop/cycle": {
            "t": t,
            "round": j,
            "t_sense": t - 0.01,
            "t_applied": None,
            "cycle_time": NAN,
            "lost": True,
        },
    }


def write_log(path: Path, rounds: int = 5, **kwargs: Any) -> list[tuple[str, int, dict]]:
    """Write `rounds` messages per topic; return what was written (topic, ns, msg)."""
    written = []
    with LogWriter(path, scenario=SCENARIO, seed=7, cosim_version="0.1.0", **kwargs) as log:
        for j in range(rounds):
            t = 0.01 * j + 1e-4
            for topic, msg in sample_messages(t, j).items():
                log.write(topic, t, msg)
                written.append((topic, round(t * 1e9), msg))
    return written


@pytest.fixture
def log_path(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    write_log(path)
    return path


# --- schemas ---------------------------------------------------------------------


def test_schemas_are_valid_and_documented() -> None:
    assert set(TOPIC_SCHEMAS) >= {
        "/plant/state",
        "/sensing/sample",
        "/net/uplink/packet",
        "/net/downlink/packet",
        "/control/p1",
        "/loop/cycle",
    }
    for topic, schema in TOPIC_SCHEMAS.items():
        Draft202012Validator.check_schema(schema)
        assert schema["title"], topic
        assert schema["required"] == list(schema["properties"]), topic
        for name, prop in schema["properties"].items():
            assert "[" in prop["description"], f"{topic}.{name} states no unit"
    assert TOPIC_SCHEMAS["/control/p1"]["properties"]["status"]["enum"] == list(P1_STATUSES)


def test_schema_rejects_missing_field_and_bad_status() -> None:
    msg = json.loads(encode_message(sample_messages(0.1, 0)["/control/p1"]))
    validator = Draft202012Validator(TOPIC_SCHEMAS["/control/p1"])
    assert validator.is_valid(msg)
    assert not validator.is_valid({**msg, "status": "solved"})
    del msg["J"]
    assert not validator.is_valid(msg)


# --- encoding --------------------------------------------------------------------


def test_encode_fast_path_and_sanitising() -> None:
    assert encode_message({"a": 1.5, "b": [1, 2]}) == b'{"a":1.5,"b":[1,2]}'
    out = json.loads(
        encode_message(
            {
                "a": NAN,
                "b": [1.0, -INF, [INF]],
                "c": np.array([[1.0, np.nan]]),
                "d": np.float32(np.inf),
                "e": np.int64(3),
                "f": (1, np.float64(np.nan)),
                "g": {"h": np.bool_(True)},
            }
        )
    )
    assert out == {
        "a": None,
        "b": [1.0, None, [None]],
        "c": [[1.0, None]],
        "d": None,
        "e": 3,
        "f": [1, None],
        "g": {"h": True},
    }
    assert sanitize({"x": (1.0, NAN)}) == {"x": [1.0, None]}
    with pytest.raises(TypeError, match="object"):
        encode_message({"a": object()})


# --- writing and reading back with the official reader ----------------------------


def test_official_reader_summary_encodings_and_messages(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written = write_log(path, rounds=5)
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        assert header.profile == ""
        assert header.library  # foxglove-sdk's writer; cosim's version is in the metadata
        assert next(reader.iter_metadata()).metadata["cosim_version"] == "0.1.0"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(written)
        assert {c.topic for c in summary.channels.values()} == set(TOPIC_SCHEMAS)
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        count = 0
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            file_schema = json.loads(schema.data)
            assert file_schema == TOPIC_SCHEMAS[channel.topic]
            assert schema.name == file_schema["title"]
            msg = json.loads(message.data)
            Draft202012Validator(file_schema).validate(msg)
            assert message.log_time == message.publish_time == round(msg["t"] * 1e9)
            count += 1
        assert count == len(written)


def test_metadata_record(log_path: Path) -> None:
    with open(log_path, "rb") as f:
        records = list(make_reader(f).iter_metadata())
    assert [r.name for r in records] == ["scenario"]
    raw = records[0].metadata
    assert set(raw) == {"scenario", "seed", "cosim_version", "versions"}
    assert raw["seed"] == "7" and raw["cosim_version"] == "0.1.0"
    versions = json.loads(raw["versions"])
    assert {"python", "numpy", "mcap"} <= set(versions)
    assert set(versions) <= {"python", "numpy", "scipy", "simpy", "casadi", "mcap",
                             "foxglove-sdk"}

    meta = read_metadata(log_path)
    assert meta["seed"] == 7 and meta["cosim_version"] == "0.1.0"
    assert meta["versions"] == versions
    assert meta["scenario"]["network"]["uplink"]["deadline"] == math.inf  # round-trips
    assert meta["scenario"]["control"]["P"] == [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.1]]
    assert LogReader(log_path).raw_metadata == raw


def test_versions_are_the_installed_distributions() -> None:
    """The versions logged (read from imported modules where possible) are the installed
    distributions' own, as importlib.metadata reads them."""
    import importlib

    from cosim.log.writer import _versions

    for module in ("numpy", "scipy", "simpy", "casadi", "mcap", "foxglove"):
        importlib.import_module(module)  # so that their __version__ is what is read
    _versions.cache_clear()  # read again, now that every module is imported
    got = package_versions()
    assert got.pop("python") == platform.python_version()
    for name in ("numpy", "scipy", "simpy", "casadi", "mcap", "foxglove-sdk"):
        try:
            want = version(name)
        except PackageNotFoundError:
            assert name not in got
            continue
        assert got.pop(name) == want, name
    assert got == {}
    assert package_versions() is not package_versions()  # callers get their own dict


def test_reader_round_trip_nan_becomes_null(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    written = write_log(path, rounds=3)
    reader = LogReader(path)
    assert not reader.truncated and reader.metadata["cosim_version"] == "0.1.0"
    got = list(reader.messages())
    assert [(t, ns) for t, ns, _ in got] == [(t, ns) for t, ns, _ in written]
    for topic, ns, msg in got:
        Draft202012Validator(TOPIC_SCHEMAS[topic]).validate(msg)
        assert ns == round(msg["t"] * 1e9)
    by_topic = {topic: msg for topic, _, msg in got}
    assert by_topic["/plant/state"]["x"][2] is None
    assert by_topic["/sensing/sample"]["y"] == [1.5, None, 3.0]
    assert by_topic["/net/uplink/packet"]["deadline"] is None
    assert by_topic["/net/uplink/packet"]["dropped"] is False
    assert by_topic["/control/p1"]["u_sequence"] == [0.1, None, None, 0.2]
    assert by_topic["/control/p1"]["slack"] is None
    assert by_topic["/loop/cycle"]["cycle_time"] is None


def test_topic_filter_and_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0", chunk_size=256) as log:
        for t in (0.3, 0.1, 0.2, 0.1):  # out of order, with a tie
            log.write("/loop/cycle", t, sample_messages(t, 0)["/loop/cycle"])
            log.write("/plant/state", t, sample_messages(t, 0)["/plant/state"])
    times = [ns for _, ns, _ in iter_messages(path, topics="/loop/cycle")]
    assert times == [100_000_000, 100_000_000, 200_000_000, 300_000_000]
    assert {topic for topic, _, _ in iter_messages(path)} == {"/loop/cycle", "/plant/state"}
    assert list(iter_messages(path, topics=["/control/p1"])) == []


def test_unknown_topic_rejected(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0") as log:
        with pytest.raises(KeyError, match="/no/such"):
            log.write("/no/such", 0.0, {"t": 0.0})
    assert path.exists()


def test_write_errors(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0")
    with pytest.raises(ValueError, match=">= 0"):
        log.write("/loop/cycle", -1.0, {"t": -1.0})
    log.write("/loop/cycle", 0.0, sample_messages(0.0, 0)["/loop/cycle"])
    log.close()
    with pytest.raises(ValueError, match="closed"):
        log.write("/loop/cycle", 1.0, sample_messages(1.0, 1)["/loop/cycle"])
    with pytest.raises(ValueError, match="compression"):
        LogWriter(tmp_path / "x.mcap", scenario={}, seed=1, cosim_version="0", compression="gz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_uncompressed_and_lz4_logs_read_back(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "run.mcap"
    written = write_log(path, rounds=2, compression=compression)
    assert [(t, ns) for t, ns, _ in iter_messages(path)] == [(t, ns) for t, ns, _ in written]
    with open(path, "rb") as f:  # the official reader: the chunks say what they hold
        chunks = [r for r in StreamReader(f, skip_magic=False, emit_chunks=True).records
                  if isinstance(r, Chunk)]
    assert chunks and {c.compression for c in chunks} == {"" if compression == "none" else "lz4"}


# --- atomic output ---------------------------------------------------------------


def test_nothing_under_final_name_before_close(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0") as log:
        part = Path(log.part_path)  # RUN.mcap.<pid>.<random>.part, beside the log
        assert part.parent == tmp_path and part.name.startswith("run.mcap.")
        assert part.name.endswith(".part")
        log.write("/loop/cycle", 0.0, sample_messages(0.0, 0)["/loop/cycle"])
        log.flush()
        assert part.exists() and not path.exists()
    assert path.exists() and not part.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]  # no lock file left
    assert log.closed


def test_abort_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0")
    log.write("/loop/cycle", 0.0, sample_messages(0.0, 0)["/loop/cycle"])
    log.abort()
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0") as log:
            log.write("/loop/cycle", 0.0, sample_messages(0.0, 0)["/loop/cycle"])
            raise RuntimeError("simulation failed")
    assert list(tmp_path.iterdir()) == []


# --- truncated and bad files -----------------------------------------------------


def _chunk_indexes(path: Path) -> list:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)


def _messages_in_chunk(path: Path, chunk_index: Any) -> int:
    with open(path, "rb") as f:
        f.seek(chunk_index.chunk_start_offset + 9)  # skip opcode and record length
        records = breakup_chunk(Chunk.read(ReadDataStream(f)))
    return sum(isinstance(r, Message) for r in records)


@pytest.mark.parametrize("where", ["mid_chunk", "chunk_record_header", "chunk_boundary"])
def test_truncated_file_reads_complete_chunks(tmp_path: Path, where: str) -> None:
    full = tmp_path / "full.mcap"
    write_log(full, rounds=60, chunk_size=4096, compression="zstd")
    chunks = _chunk_indexes(full)
    assert len(chunks) >= 4
    k = len(chunks) // 2
    cut_chunk = chunks[k]
    cut = {
        "mid_chunk": cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2,
        "chunk_record_header": cut_chunk.chunk_start_offset + 5,
        "chunk_boundary": cut_chunk.chunk_start_offset,
    }[where]
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(full.read_bytes()[:cut])

    # Times never decrease, so log-time order is file order: the survivors are the
    # first messages, as many as the complete chunks hold.
    everything = list(LogReader(full).messages())
    expected = everything[: sum(_messages_in_chunk(full, c) for c in chunks[:k])]
    assert 0 < len(expected) < len(everything)

    reader = LogReader(cut_path)
    assert reader.truncated
    assert list(reader.messages()) == expected
    assert reader.metadata == LogReader(full).metadata
    only = [m for m in expected if m[0] == "/control/p1"]
    assert list(reader.messages(topics={"/control/p1"})) == only


def test_flush_makes_part_file_readable(tmp_path: Path) -> None:
    """Crash safety: after flush() the .part file holds every message so far."""
    path = tmp_path / "run.mcap"
    log = LogWriter(path, scenario=SCENARIO, seed=3, cosim_version="0.1.0")
    for j in range(3):
        log.write("/loop/cycle", 0.1 * j, sample_messages(0.1 * j, j)["/loop/cycle"])
    log.flush()
    log.write("/loop/cycle", 0.5, sample_messages(0.5, 5)["/loop/cycle"])  # not flushed
    snapshot = tmp_path / "crashed.mcap"
    snapshot.write_bytes(Path(log.part_path).read_bytes())
    log.close()

    reader = LogReader(snapshot)
    assert reader.truncated
    assert [msg["round"] for _, _, msg in reader.messages()] == [0, 1, 2]
    assert reader.metadata["seed"] == 3
    # Zeros appended to a cut file (e.g. after a power loss) change nothing.
    with open(snapshot, "ab") as f:
        f.write(bytes(100))
    assert [msg["round"] for _, _, msg in LogReader(snapshot).messages()] == [0, 1, 2]


def test_messages_written_in_batches_reach_the_file_whole_and_in_order(tmp_path: Path) -> None:
    """Writes are encoded BATCH at a time: a run of 2.5 batches across topics reads back,
    with the official reader, as written (order, log times, values); a value that is not
    JSON data is refused at the flush, naming its time."""
    from mcap.reader import make_reader

    from cosim.log.writer import BATCH

    path = tmp_path / "run.mcap"
    written = []
    with LogWriter(path, scenario=SCENARIO, seed=3, cosim_version="0.1.0") as log:
        for j in range(BATCH * 5 // 2):
            topic = ("/loop/cycle", "/plant/state")[j % 2]
            msg = {"t": 0.001 * j, "round": j, "x": [0.5 * j, -j / 3]}
            log.write(topic, 0.001 * j, msg)
            written.append((topic, round(0.001 * j * 1e9), json.loads(json.dumps(msg))))
    with open(path, "rb") as f:
        got = [(c.topic, m.log_time, json.loads(m.data))
               for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == written
    bad = LogWriter(tmp_path / "bad.mcap", scenario=SCENARIO, seed=3, cosim_version="0.1.0")
    bad.write("/loop/cycle", 0.25, {"t": 0.25, "x": object()})
    with pytest.raises(TypeError, match="cannot log a value of type object .*t = 0.25 s"):
        bad.flush()
    bad.abort()


def test_truncated_file_with_backwards_chunks(tmp_path: Path) -> None:
    """A chunk that uses a channel defined in a later-starting chunk is still read."""
    path = tmp_path / "run.mcap"
    log = LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0")
    log.write("/loop/cycle", 10.0, sample_messages(10.0, 1)["/loop/cycle"])
    log.flush()
    log.write("/loop/cycle", 1.0, sample_messages(1.0, 0)["/loop/cycle"])
    log.flush()
    data = Path(log.part_path).read_bytes()
    log.abort()
    path.write_bytes(data)
    reader = LogReader(path)
    assert reader.truncated
    assert [(ns, m["round"]) for _, ns, m in reader.messages()] == [
        (1_000_000_000, 0),
        (10_000_000_000, 1),
    ]


def test_not_mcap_raises_log_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_text("this is not an mcap file\nsecond line\n")
    for path, match in [
        (bad, "not an MCAP file"),
        (tmp_path / "missing.mcap", "no such file"),
    ]:
        with pytest.raises(LogError, match=match) as err:
            LogReader(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    with pytest.raises(LogError, match="not an MCAP file"):
        iter_messages(bad)  # checked at call time, not on first next()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        read_metadata(empty)
    assert issubclass(LogError, ValueError)


def test_missing_file_hints_at_part(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = LogWriter(path, scenario={}, seed=1, cosim_version="0.1.0")
    with pytest.raises(LogError, match=r"partial log exists: .*run\.mcap\.\d+\.[0-9a-f]+\.part"):
        LogReader(path)
    # Before any flush the .part file already holds header and metadata.
    part = LogReader(log.part_path)
    assert part.truncated and part.metadata["seed"] == 1 and list(part.messages()) == []
    log.abort()


def test_corrupt_chunk_raises_log_error(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    write_log(path, rounds=20, chunk_size=2048)
    chunk = _chunk_indexes(path)[1]
    data = bytearray(path.read_bytes())
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[mid : mid + 16] = bytes(16)
    path.write_bytes(bytes(data))
    reader = LogReader(path)
    with pytest.raises(LogError, match="corrupt") as err:
        list(reader.messages())
    assert "\n" not in str(err.value)


def test_foreign_mcap_without_metadata(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    reader = LogReader(path)
    assert list(reader.messages()) == []
    with pytest.raises(LogError, match="no 'scenario' metadata"):
        _ = reader.metadata


# --- throughput (informative only, no timed assertion) ---------------------------


def test_throughput_smoke(tmp_path: Path) -> None:
    path = tmp_path / "bench.mcap"
    msgs = sample_messages(0.5, 1)
    packet, p1 = msgs["/net/uplink/packet"], msgs["/control/p1"]
    n = 5000
    start = time.perf_counter()
    with LogWriter(path, scenario={}, seed=0, cosim_version="0.1.0") as log:
        for i in range(n):
            t = i * 1e-3
            log.write("/net/uplink/packet", t, packet)
            log.write("/control/p1", t, p1)
    write_s = time.perf_counter() - start
    start = time.perf_counter()
    count = sum(1 for _ in iter_messages(path))
    read_s = time.perf_counter() - start
    assert count == 2 * n
    print(f"\nlog write {2 * n / write_s:,.0f} msg/s, read {count / read_s:,.0f} msg/s")
