"""Benchmark of MCAP logging alone: µs per message for each encoder + writer, one process.

200 000 packet-shaped messages (``/net/uplink/packet``, one NaN-free dict of
ten fields, as the loop logs them) are written, zstd chunks of 1 MiB, by:

1. ``json+mcap (today)``: the previous writer: the ``json`` C encoder (strict,
   cleaner on NaN/inf) and the ``mcap`` writer, with a per-message channel
   lookup, sequence dict and dirty/clean bookkeeping;
2. ``orjson+mcap``: the same bookkeeping, orjson as the encoder;
3. ``orjson+LogWriter``: :class:`cosim.log.LogWriter` (orjson, the ``mcap``
   writer, per-topic work hoisted) -- the chosen writer;
4. ``orjson+foxglove`` (if ``foxglove-sdk`` is installed): its Rust
   ``MCAPWriter``, measured for comparison (it cannot write the header's
   library string ``cosim <version>``, see docs/model.md section 4.6).

Message generation is not timed. The machine is shared: compare the ratios.

    python tools/bench_log.py [--messages 200000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from json.encoder import c_make_encoder, encode_basestring_ascii
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's cosim

from cosim.jsonsafe import clean  # noqa: E402
from cosim.log import LogReader, LogWriter  # noqa: E402
from cosim.log.schemas import schema_bytes, schema_name  # noqa: E402

TOPIC = "/net/uplink/packet"
FOX = "orjson+foxglove MCAPWriter"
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


class _FoxgloveWriter:
    """foxglove-sdk's ``MCAPWriter`` (Rust) fed orjson bytes, one channel per topic."""

    def __init__(self, path: Path) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.fg = foxglove
        self.ctx = foxglove.Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, profile="",
                                chunk_size=1 << 20, compression_threads=0)
        self.path = path
        self.w = foxglove.open_mcap(path, allow_overwrite=True, context=self.ctx,
                                    writer_options=opts)
        self.logs: dict[str, Callable[..., None]] = {}

    def write(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        log = self.logs.get(topic)
        if log is None:
            schema = self.fg.Schema(name=schema_name(topic), encoding="jsonschema",
                                    data=schema_bytes(topic))
            log = self.logs[topic] = self.fg.Channel(
                topic, schema=schema, message_encoding="json", context=self.ctx).base.log
        log(orjson_encode(msg), round(t * 1e9))

    def close(self) -> None:
        self.w.close()
        fd = os.open(self.path, os.O_RDONLY)  # as LogWriter.close
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _log_writer(path: Path) -> LogWriter:
    return LogWriter(str(path), scenario={}, seed=0, cosim_version="bench")


def timed(make: Callable[[Path], Any], path: Path, n: int) -> tuple[float, float]:
    """Wall seconds to write ``n`` messages, and to close (generation excluded)."""
    w = make(path)
    wall = 0.0
    write = w.write
    for batch in packet_batches(n):
        t0 = time.perf_counter()
        for t, msg in batch:
            write(TOPIC, t, msg)
        wall += time.perf_counter() - t0
    t0 = time.perf_counter()
    w.close()  # summary, footer, fsync
    return wall, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=3, help="best of this many, interleaved")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cosim-bench-log-"))
    cases: dict[str, Callable[[Path], Any]] = {
        "json+mcap (today)": lambda p: _PreviousWriter(p, json_encode),
        "orjson+mcap": lambda p: _PreviousWriter(p, orjson_encode),
        "orjson+LogWriter (chosen)": _log_writer,
    }
    best = dict.fromkeys(cases, math.inf)
    close = dict.fromkeys(cases, math.inf)

    def measure(names: list[str]) -> None:
        for _ in range(args.repeat):
            for name in names:
                w, c = timed(cases[name], tmp / f"{list(cases).index(name)}.mcap", args.messages)
                best[name], close[name] = min(best[name], w), min(close[name], c)

    measure(list(cases))
    try:  # last, in case its runtime's threads slow down what runs next
        import foxglove  # noqa: F401

        cases[FOX] = _FoxgloveWriter
        best[FOX] = close[FOX] = math.inf
        measure([FOX])
    except ImportError:
        print("(foxglove-sdk not installed: its MCAPWriter is not measured)")
    ref = best["json+mcap (today)"]
    print(f"{args.messages} packet messages, zstd, best of {args.repeat} "
          "(write; the close with its fsync is timed apart):")
    for i, (name, wall) in enumerate(best.items()):
        size = os.path.getsize(tmp / f"{i}.mcap")
        print(f"  {name:28s} {1e6 * wall / args.messages:6.2f} us per message  "
              f"{ref / wall:5.2f}x today  (close {1e3 * close[name]:.0f} ms, "
              f"{size / 1e6:.1f} MB)")
    # the chosen writer's output is a valid cosim log with every message
    n_read = sum(1 for _ in LogReader(str(tmp / "2.mcap")).messages())
    first = next(LogReader(str(tmp / "2.mcap")).messages())[2]
    assert n_read == args.messages, n_read
    assert first == json.loads(json_encode(next(packet_batches(args.messages))[0][1])), first


if __name__ == "__main__":
    main()
