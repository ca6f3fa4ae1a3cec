"""MCAP log reader: metadata and decoded messages, streaming, tolerant of truncation.

A complete log (footer and summary present) is read with the official
``mcap.reader.make_reader`` (seeking reader, chunk index, log-time order,
one chunk decompressed at a time). A log without a footer (a crashed run's
``.part`` file, or a copy cut short) is scanned record by record: every
complete chunk is kept, the cut record at the end is ignored, and
:attr:`LogReader.truncated` is ``True``. Messages are still yielded in log-time
order with the same tie rule as ``mcap`` (file position), one chunk in memory
at a time plus the messages still waiting on overlapping chunks.
"""

from __future__ import annotations

import heapq
import io
import json
import math
import os
import stat
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from cosim.errors import LogError
from cosim.files import file_kind
from cosim.log.outfile import find_part

__all__ = ["INTERRUPTED", "Interruption", "LogError", "LogReader", "iter_messages",
           "read_metadata"]

#: the metadata record of a run stopped by a signal (docs/model.md section 4.6)
INTERRUPTED = "interrupted"

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, body length [byte]
_FOOTER_RECORD = 1 + 8 + 20  # opcode + length + (summary_start, summary_offset_start, crc)
_CHUNK_TIMES = struct.Struct("<QQ")  # message_start_time, message_end_time [ns]
_MESSAGE_PREFIX = struct.Struct("<HIQ")  # channel_id, sequence, log_time [ns]

#: One decoded message: (topic, log time [ns], message).
LogMessage = tuple[str, int, dict[str, Any]]


def _one_line(path: str, what: str, exc: BaseException | None = None) -> LogError:
    detail = f" ({type(exc).__name__}: {exc})" if exc is not None else ""
    return LogError(" ".join(f"{path}: {what}{detail}".split()))


@dataclass(frozen=True, slots=True)
class Interruption:
    """The ``interrupted`` metadata record: the run was stopped by ``signal`` (e.g.
    ``"SIGTERM"``, exit status ``exit_status``) at simulated time ``t`` [s]."""

    signal: str
    exit_status: int
    t: float


@dataclass(frozen=True, slots=True)
class _Entry:
    """A top-level chunk (or bare message) record found by scanning."""

    offset: int  # file offset of the record's opcode [byte]
    start: int  # earliest log time inside [ns]
    is_chunk: bool


class LogReader:
    """Read a cosim MCAP log.

    :param path: the ``.mcap`` file (or a ``.part`` file left by a crash).
    :param validate_crcs: check chunk CRCs while reading messages.
    :raises LogError: the file cannot be opened, is not MCAP or is corrupt.

    Attributes: ``path``, ``truncated`` (no footer: data after the last
    complete chunk were lost), ``library`` (the header's writer string).
    No file handle is kept open between calls.
    """

    def __init__(self, path: str | os.PathLike[str], *, validate_crcs: bool = True) -> None:
        self.path: str = os.fspath(path)
        self._validate_crcs = validate_crcs
        self._metadata_records: dict[str, dict[str, str]] | None = None
        self._entries: list[_Entry] = []
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._all_channels_loaded = False
        self.library: str = ""
        #: True if the last record of a truncated file could not be decoded (skipped).
        self.damaged_tail: bool = False
        with self._open() as f:
            size = f.seek(0, io.SEEK_END)
            f.seek(0)
            head = f.read(len(MAGIC))
            if len(head) == 0:
                raise _one_line(self.path, "not an MCAP file (empty)")
            if head != MAGIC:
                raise _one_line(self.path, "not an MCAP file (bad magic)")
            self.truncated: bool = not _has_footer(f, size)
            self._indexed = False
            if not self.truncated:
                self._indexed = self._read_summary(f)
            if not self._indexed:
                self._scan(f, size)

    # -- public API --------------------------------------------------------------

    @property
    def raw_metadata(self) -> dict[str, str]:
        """The ``scenario`` metadata record as stored (all values are strings)."""
        records = self._metadata()
        if "scenario" not in records:
            raise _one_line(self.path, "no 'scenario' metadata record (not a cosim log?)")
        return dict(records["scenario"])

    @property
    def metadata(self) -> dict[str, Any]:
        """The ``scenario`` metadata, parsed.

        Keys: ``scenario`` (dict), ``seed`` (int), ``cosim_version`` (str),
        ``versions`` (dict package -> version str).
        """
        raw = self.raw_metadata
        return {"scenario": self._field(raw, "scenario", dict, "a JSON object"),
                "seed": self._field(raw, "seed", int, "an integer"),
                "cosim_version": self._field(raw, "cosim_version", str, "a string"),
                "versions": self._field(raw, "versions", dict, "a JSON object")}

    @property
    def interrupted(self) -> Interruption | None:
        """The ``interrupted`` metadata record, parsed; None if the run was not stopped
        by a signal. :raises LogError: naming ``metadata.interrupted.<key>``."""
        raw = self._metadata().get(INTERRUPTED)
        if raw is None:
            return None
        bad = {k: f"metadata.{INTERRUPTED}.{k}" for k in ("signal", "exit_status", "t")}
        for key, where in bad.items():
            if key not in raw:
                raise LogError(f"{where}: missing (in {self.path})")
        sig, status, t = raw["signal"], raw["exit_status"], raw["t"]
        if not (sig.startswith("SIG") and sig[3:].isalnum() and sig.isascii()):
            raise LogError(f"{bad['signal']}: expected a signal name, got {sig[:40]!r} "
                           f"(in {self.path})")
        if not (status.isdigit() and status.isascii() and 0 < int(status) < 256):
            raise LogError(f"{bad['exit_status']}: expected an exit status 1..255, got "
                           f"{status[:40]!r} (in {self.path})")
        try:
            value = float(t)
        except ValueError:
            value = math.nan
        if not 0.0 <= value < math.inf:
            raise LogError(f"{bad['t']}: expected a finite time >= 0 [s], got {t[:40]!r} "
                           f"(in {self.path})")
        return Interruption(sig, int(status), value)

    def _field(self, raw: dict[str, str], key: str, kind: type, what: str) -> Any:
        """One field of the metadata record, parsed (JSON, an integer or the string itself);
        :class:`LogError` naming ``metadata.<key>`` when it is missing or not ``what``."""
        if key not in raw:
            raise self._bad(key, "missing")
        text = raw[key]
        try:
            value = text if kind is str else int(text) if kind is int else json.loads(text)
        except (ValueError, RecursionError):
            value = None
        if key == "seed" and not (isinstance(value, int) and 0 <= value < 2**63):
            raise self._bad(key, f"must be an integer in 0..2^63 - 1, got {text[:40]!r}")
        if not isinstance(value, kind):
            raise self._bad(key, f"expected {what}, got {text[:40]!r}")
        if key == "cosim_version" and not value.isprintable():  # echoed in one-line messages
            raise self._bad(key, f"not printable text: {ascii(value[:40])}")
        if key == "versions" and not all(isinstance(v, str) and v.isprintable()
                                         and k.isprintable() for k, v in value.items()):
            raise self._bad(key, "expected a JSON object of package -> version text")
        return value

    def _bad(self, key: str, what: str) -> LogError:
        return LogError(" ".join(f"metadata.{key}: {what} (in {self.path})".split()))

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[LogMessage]:
        """Yield ``(topic, log_time_ns, message)`` in log-time order, streaming.

        :param topics: only these topics (default: all).
        :raises LogError: while iterating, if a chunk or message is corrupt.
        """
        wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        if self._indexed:
            return self._messages_indexed(wanted)
        return self._messages_scanned(wanted)

    # -- helpers -----------------------------------------------------------------

    def _open(self) -> IO[bytes]:
        try:
            mode = os.stat(self.path).st_mode  # a FIFO would block the open, a device not end
            if not stat.S_ISREG(mode):
                raise _one_line(self.path, f"{file_kind(mode)}, not an MCAP log")
            return open(self.path, "rb")
        except FileNotFoundError:
            part = find_part(self.path)
            hint = f" (a partial log exists: {part})" if part else ""
            raise _one_line(self.path, f"no such file{hint}") from None
        except OSError as exc:
            raise _one_line(self.path, f"cannot open ({exc.strerror})") from None

    def _metadata(self) -> dict[str, dict[str, str]]:
        if self._metadata_records is None:
            records: dict[str, dict[str, str]] = {}
            try:
                with self._open() as f:
                    for rec in make_reader(f).iter_metadata():
                        records.setdefault(rec.name, dict(rec.metadata))
            except LogError:
                raise
            except Exception as exc:
                raise _one_line(self.path, "corrupt MCAP log", exc) from None
            self._metadata_records = records
        return self._metadata_records

    def _read_summary(self, f: IO[bytes]) -> bool:
        """Read header and summary; True if a chunk index allows indexed reading."""
        try:
            f.seek(0)
            reader = make_reader(f)
            self.library = reader.get_header().library
            summary = reader.get_summary()
        except Exception as exc:
            raise _one_line(self.path, "corrupt MCAP log", exc) from None
        return summary is not None and len(summary.chunk_indexes) > 0

    def _scan(self, f: IO[bytes], size: int) -> None:
        """Walk the top-level records; remember chunks, schemas, channels, metadata."""
        metadata: dict[str, dict[str, str]] = {}
        pos = len(MAGIC)
        f.seek(pos)
        first = True
        while True:
            head = f.read(_RECORD_HEADER.size)
            if len(head) < _RECORD_HEADER.size:
                break  # end of file (possibly mid record header)
            opcode, length = _RECORD_HEADER.unpack(head)
            end = pos + _RECORD_HEADER.size + length
            if end > size:
                break  # the record was cut
            if first:
                if opcode != Opcode.HEADER:
                    raise _one_line(self.path, f"corrupt MCAP log (first record opcode {opcode})")
                first = False
            if opcode == Opcode.CHUNK:
                start, _ = _CHUNK_TIMES.unpack(f.read(_CHUNK_TIMES.size))
                self._entries.append(_Entry(pos, start, True))
            elif opcode == Opcode.MESSAGE:
                _, _, log_time = _MESSAGE_PREFIX.unpack(f.read(_MESSAGE_PREFIX.size))
                self._entries.append(_Entry(pos, log_time, False))
            elif opcode in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                stream = ReadDataStream(io.BytesIO(f.read(length)))
                try:
                    if opcode == Opcode.HEADER:
                        self.library = Header.read(stream).library
                    elif opcode == Opcode.SCHEMA:
                        s = Schema.read(stream)
                        self._schemas[s.id] = s
                    elif opcode == Opcode.CHANNEL:
                        c = Channel.read(stream)
                        self._channels[c.id] = c
                    else:
                        m = Metadata.read(stream)
                        metadata.setdefault(m.name, dict(m.metadata))
                except Exception as exc:
                    raise _one_line(self.path, f"corrupt record at byte {pos}", exc) from None
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                break  # end of the data section
            pos = end
            f.seek(pos)
        if first:
            raise _one_line(self.path, "truncated before the MCAP header record")
        self._metadata_records = metadata

    def _messages_indexed(self, wanted: set[str] | None) -> Iterator[LogMessage]:
        decode = json.loads
        with self._open() as f:
            try:
                reader = make_reader(f, validate_crcs=self._validate_crcs)
                for _, channel, message in reader.iter_messages(topics=wanted):
                    if channel.message_encoding != "json":
                        raise _one_line(
                            self.path,
                            f"topic {channel.topic} has message encoding "
                            f"{channel.message_encoding!r}, expected 'json'",
                        )
                    yield channel.topic, message.log_time, decode(message.data)
            except LogError:
                raise
            except Exception as exc:
                raise _one_line(self.path, "corrupt MCAP log", exc) from None

    def _read_entry(self, f: IO[bytes], entry: _Entry) -> list[Message]:
        """Messages of one chunk (registering its schemas/channels), or a bare message."""
        f.seek(entry.offset)
        opcode, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
        stream = ReadDataStream(f)
        if not entry.is_chunk:
            return [Message.read(stream, length)]
        records = breakup_chunk(Chunk.read(stream), validate_crc=self._validate_crcs)
        out: list[Message] = []
        for rec in records:
            if isinstance(rec, Message):
                out.append(rec)
            elif isinstance(rec, Channel):
                self._channels[rec.id] = rec
            elif isinstance(rec, Schema):
                self._schemas[rec.id] = rec
        return out

    def _load_all_channels(self, f: IO[bytes]) -> None:
        """Slow path: a chunk uses a channel defined in a chunk not yet opened."""
        if not self._all_channels_loaded:
            self._all_channels_loaded = True
            for entry in self._entries:
                if entry.is_chunk:
                    self._read_entry(f, entry)

    def _topic(self, f: IO[bytes], channel_id: int, cache: dict[int, str]) -> str:
        channel = self._channels.get(channel_id)
        if channel is None:
            self._load_all_channels(f)
            channel = self._channels.get(channel_id)
            if channel is None:
                raise _one_line(self.path, f"message on unknown channel id {channel_id}")
        if channel.message_encoding != "json":
            raise _one_line(
                self.path,
                f"topic {channel.topic} has message encoding "
                f"{channel.message_encoding!r}, expected 'json'",
            )
        cache[channel_id] = channel.topic
        return channel.topic

    def _messages_scanned(self, wanted: set[str] | None) -> Iterator[LogMessage]:
        # Heap items: (log_time, record offset, index in chunk, payload). Entries use
        # index -1; (offset, index) is unique, so payloads are never compared.
        decode = json.loads
        heap: list[tuple[int, int, int, Any]] = [(e.start, e.offset, -1, e) for e in self._entries]
        heapq.heapify(heap)
        topics: dict[int, str] = {}
        with self._open() as f:
            try:
                while heap:
                    log_time, offset, index, item = heapq.heappop(heap)
                    if index < 0:
                        try:
                            chunk = self._read_entry(f, item)
                        except Exception:
                            if self.truncated and item is self._entries[-1]:
                                # A cut file's last record may be complete in length but
                                # hold garbage (e.g. zero-filled after a power loss).
                                self.damaged_tail = True
                                continue
                            raise
                        for i, msg in enumerate(chunk):
                            heapq.heappush(heap, (msg.log_time, offset, i, msg))
                        continue
                    topic = topics.get(item.channel_id) or self._topic(f, item.channel_id, topics)
                    if wanted is None or topic in wanted:
                        yield topic, log_time, decode(item.data)
            except LogError:
                raise
            except Exception as exc:
                raise _one_line(self.path, "corrupt MCAP log", exc) from None


def _has_footer(f: IO[bytes], size: int) -> bool:
    """True if the file ends with a footer record followed by the magic."""
    if size < 2 * len(MAGIC) + _FOOTER_RECORD:
        return False
    f.seek(size - len(MAGIC) - _FOOTER_RECORD)
    tail = f.read(len(MAGIC) + _FOOTER_RECORD)
    opcode, length = _RECORD_HEADER.unpack_from(tail)
    return tail.endswith(MAGIC) and opcode == Opcode.FOOTER and length == _FOOTER_RECORD - 9


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``scenario`` metadata record of a log (see :attr:`LogReader.metadata`)."""
    return LogReader(path).metadata


def iter_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | str | None = None
) -> Iterator[LogMessage]:
    """``(topic, log_time_ns, message)`` of a log in log-time order, streaming.

    The file is checked at once (:class:`LogError` here if it is not MCAP);
    messages are read lazily as the iterator is consumed.
    """
    return LogReader(path).messages(topics)
