"""Benchmark of MCAP logging alone: µs per message for each encoder + writer, one process.

200 000 packet-shaped messages (``/net/uplink/packet``, one NaN-free dict of
ten fields, as the loop logs them) are written, zstd chunks of 1 MiB, by:

1. ``json+mcap (0.1)``: the ``json`` C encoder (strict, cleaner on NaN/inf)
   and the ``mcap`` Python writer, with a per-message channel lookup, sequence
   dict and dirty/clean bookkeeping;
2. ``orjson+mcap (0.2.0 writer)``: the 0.2.0 ``LogWriter``: orjson and the
   ``mcap`` Python writer, per-topic work hoisted;
3. ``orjson+lean chunks (bound)``: a lower bound of a lean writer on top of
   the ``mcap`` record layout in Python (records packed into a bytearray,
   zstd per chunk, no CRCs or index records: not a valid file);
4. ``orjson+LogWriter (chosen)``: :class:`cosim.log.LogWriter`: orjson and
   foxglove-sdk's Rust ``MCAPWriter`` (docs/model.md section 4.6).

Message generation is not timed. The machine is shared: compare the ratios.

    python tools/bench_log.py [--messages 200000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import struct
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from json.encoder import c_make_encoder, encode_basestring_ascii
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zstandard
from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's cosim

from cosim.jsonsafe import clean  # noqa: E402
from cosim.log import LogReader, LogWriter  # noqa: E402
from cosim.log.schemas import schema_bytes, schema_name  # noqa: E402

TOPIC = "/net/uplink/packet"
CHOSEN = "orjson+LogWriter (chosen)"
BATCH = 10_000
Batch = list[tuple[float, dict[str, Any]]]


def packet_batches(n: int, seed: int = 1) -> Iterator[Batch]:
    """``n`` packet messages as (t [s], msg), in batches (same draws for every writer)."""
    rng = np.random.default_rng(seed)
    for start in range(0, n, BATCH):
        k = min(BATCH, n - start)
        t = (start + np.arange(k)) * 1e-4 + rng.random(k) * 1e-5
        delay = rng.exponential(2e-3, k)
        yield [(float(ti), {
            "t": float(ti), "seq": start + i, "round": (start + i) // 16,
            "sensor": (start + i) % 16, "bits": 1024, "t_enqueue": float(ti - di),
            "t_depart": float(ti), "deadline": float(ti - di + 0.01), "delay": float(di),
            "dropped": bool(di > 0.01)})
            for i, (ti, di) in enumerate(zip(t, delay, strict=True))]


# --- the previous writer's hot path, reproduced ---------------------------------


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(type(obj).__name__)


_it = c_make_encoder(None, _json_default, encode_basestring_ascii, None, ":", ",",
                     False, False, False)


def json_encode(msg: dict[str, Any]) -> bytes:
    """The previous encoder: the built-once strict ``json`` C encoder."""
    return "".join(_it(msg, 0)).encode()


def orjson_encode(msg: dict[str, Any]) -> bytes:
    return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)


class _PreviousWriter:
    """The previous ``LogWriter.write`` on an ``mcap`` writer, with a pluggable encoder."""

    def __init__(self, path: Path, encode: Callable[[dict[str, Any]], bytes]) -> None:
        self.encode = encode
        self.file = open(path, "wb")
        self.w = Writer(self.file, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="bench")
        self.channels: dict[str, int] = {}
        self.seq: dict[int, int] = {}
        self.dirty: dict[int, int] = {}

    def write(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        cid = self.channels.get(topic)
        if cid is None:
            sid = self.w.register_schema(schema_name(topic), "jsonschema", schema_bytes(topic))
            cid = self.channels[topic] = self.w.register_channel(topic, "json", sid)
            self.seq[cid] = self.dirty[cid] = 0
        dirty = self.dirty[cid]
        if dirty:
            self.dirty[cid] = dirty - 1
            data = self.encode(clean(msg))
        else:
            try:
                data = self.encode(msg)
            except ValueError:
                self.dirty[cid] = 64
                data = self.encode(clean(msg))
        ns = round(t * 1e9)
        if ns < 0:
            raise ValueError(t)
        seq = self.seq[cid]
        self.seq[cid] = (seq + 1) & 0xFFFFFFFF
        self.w.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=seq)

    def close(self) -> None:
        self.w.finish()
        self.file.flush()
        os.fsync(self.file.fileno())  # as LogWriter.close
        self.file.close()


class _Writer020:
    """The 0.2.0 ``LogWriter`` hot path: orjson and the ``mcap`` Python writer, per-topic
    channel and sequence counter hoisted into one dict lookup."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "wb")
        self.w = Writer(self.file, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="bench")
        self.add = self.w.add_message
        self.channels: dict[str, tuple[int, Iterator[int]]] = {}

    def write(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        entry = self.channels.get(topic)
        if entry is None:
            sid = self.w.register_schema(schema_name(topic), "jsonschema", schema_bytes(topic))
            cid = self.w.register_channel(topic, "json", sid)
            entry = self.channels[topic] = (cid, itertools.count())
        data = orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
        ns = round(t * 1e9)
        if ns < 0:
            raise ValueError(t)
        self.add(entry[0], ns, data, ns, next(entry[1]) & 0xFFFFFFFF)

    close = _PreviousWriter.close


_RECORD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time


class _LeanChunks:
    """A lower bound of a lean Python writer: message records packed into a bytearray and
    zstd-compressed per 1 MiB, with a per-channel (log time, offset) index kept but no
    CRCs, no chunk/index/summary records written (not a valid MCAP file)."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "wb")
        self.zstd = zstandard.ZstdCompressor()
        self.buf = bytearray()
        self.index: dict[int, list[tuple[int, int]]] = {}
        self.channels: dict[str, tuple[int, Iterator[int]]] = {}
        self.end = 0

    def write(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        entry = self.channels.get(topic)
        if entry is None:
            entry = self.channels[topic] = (len(self.channels) + 1, itertools.count())
        data = orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY)
        ns = round(t * 1e9)
        if ns < 0:
            raise ValueError(t)
        cid = entry[0]
        buf = self.buf
        ix = self.index.get(cid)
        if ix is None:
            ix = self.index[cid] = []
        ix.append((ns, len(buf)))
        buf += _RECORD.pack(5, 22 + len(data), cid, next(entry[1]) & 0xFFFFFFFF, ns, ns)
        buf += data
        if ns > self.end:
            self.end = ns
        if len(buf) >= 1 << 20:
            self._chunk()

    def _chunk(self) -> None:
        self.file.write(self.zstd.compress(bytes(self.buf)))
        self.buf = bytearray()
        self.index = {}

    def close(self) -> None:
        self._chunk()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()


def _log_writer(path: Path) -> LogWriter:
    return LogWriter(str(path), scenario={}, seed=0, cosim_version="bench")


def timed(make: Callable[[Path], Any], path: Path, n: int) -> tuple[float, float, float]:
    """Wall and CPU seconds (this process, all threads) to write ``n`` messages, and wall
    seconds to close (generation excluded)."""
    w = make(path)
    wall = cpu = 0.0
    write = w.write
    for batch in packet_batches(n):
        t0, c0 = time.perf_counter(), time.process_time()
        for t, msg in batch:
            write(TOPIC, t, msg)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
    t0 = time.perf_counter()
    w.close()  # summary, footer, fsync
    return wall, cpu, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many, interleaved")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cosim-bench-log-"))
    cases: dict[str, Callable[[Path], Any]] = {
        "json+mcap (0.1)": lambda p: _PreviousWriter(p, json_encode),
        "orjson+mcap (0.2.0 writer)": _Writer020,
        "orjson+lean chunks (bound)": _LeanChunks,
        CHOSEN: _log_writer,
    }
    best = dict.fromkeys(cases, math.inf)
    close = dict.fromkeys(cases, math.inf)
    cpu = dict.fromkeys(cases, math.inf)
    for _ in range(args.repeat):  # interleaved: the machine's load hits every case alike
        for i, (name, make) in enumerate(cases.items()):
            w, c, shut = timed(make, tmp / f"{i}.mcap", args.messages)
            best[name], close[name] = min(best[name], w), min(close[name], shut)
            cpu[name] = min(cpu[name], c)
    ref = best["orjson+mcap (0.2.0 writer)"]
    print(f"{args.messages} packet messages, zstd, best of {args.repeat} "
          "(write, wall and CPU; the close with its fsync is timed apart):")
    for i, (name, wall) in enumerate(best.items()):
        size = os.path.getsize(tmp / f"{i}.mcap")
        print(f"  {name:27s} {1e6 * wall / args.messages:6.2f} us per message  "
              f"{ref / wall:5.2f}x 0.2.0  (CPU {1e6 * cpu[name] / args.messages:.2f} us; "
              f"close {1e3 * close[name]:.0f} ms, {size / 1e6:.1f} MB)")
    # the chosen writer's output is a valid cosim log with every message
    chosen = str(tmp / f"{list(cases).index(CHOSEN)}.mcap")
    n_read = sum(1 for _ in LogReader(chosen).messages())
    first = next(LogReader(chosen).messages())[2]
    assert n_read == args.messages, n_read
    assert first == json.loads(json_encode(next(packet_batches(args.messages))[0][1])), first


if __name__ == "__main__":
    main()
