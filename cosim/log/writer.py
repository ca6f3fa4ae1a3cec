"""MCAP log writer: JSON messages with ``jsonschema`` schemas, one per topic.

The log is written to ``<path>.part`` and renamed to ``path`` by
:meth:`LogWriter.close`, so a file under the final name is always complete.
:meth:`LogWriter.flush` closes the chunk in progress and fsyncs, so a crashed
run leaves a ``.part`` file that :class:`cosim.log.reader.LogReader` reads up
to the last flushed (or full) chunk.
"""

from __future__ import annotations

import itertools
import json
import os
import platform
from collections.abc import Iterator, Mapping
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from types import TracebackType
from typing import IO, Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from cosim.jsonsafe import clean

from .schemas import schema_bytes, schema_name

__all__ = ["LogWriter", "PART_SUFFIX", "encode_message", "package_versions"]

#: Suffix of the file being written; renamed away on close.
PART_SUFFIX = ".part"

_PACKAGES = ("numpy", "scipy", "simpy", "casadi", "mcap")

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


def package_versions() -> dict[str, str]:
    """Versions of python and of the numerical packages; missing ones are omitted."""
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = _dist_version(name)
        except PackageNotFoundError:
            pass
    return out


# --- JSON encoding (hot path) ---------------------------------------------------

#: orjson options: numpy arrays and scalars serialised natively (NaN/inf as null).
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_dumps = orjson.dumps


def _default(obj: Any) -> Any:
    """Fallback for what orjson does not serialise itself (returns plain Python).

    numpy arrays orjson refuses (not C-contiguous, 0-d, object dtype) become
    lists, other numpy scalars Python scalars, sets lists.
    """
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"cannot log a value of type {type(obj).__name__}")


_STRICT = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_default)
_LENIENT = json.JSONEncoder(allow_nan=True, separators=(",", ":"), default=_default)


def _encode_slow(msg: Mapping[str, Any]) -> bytes:
    """The cleaner and ``json``, for what orjson refuses (integers beyond 64 bit,
    non-string keys, float subclasses, lone surrogates, mappings that are not dicts)."""
    return _STRICT.encode(clean(msg)).encode()


def encode_message(msg: Mapping[str, Any]) -> bytes:
    """Serialise ``msg`` to compact strict JSON (NaN/inf as null), UTF-8.

    orjson first (numpy handled natively, non-finite floats written as
    null); only if orjson refuses a value is the message sanitised with
    :func:`cosim.jsonsafe.clean` and encoded with ``json``. Both give the same
    values; numpy float32/float16 values are written with their own shortest
    digits. :raises TypeError: a value that is not JSON data.
    """
    try:
        return _dumps(msg, default=_default, option=_ORJSON_OPTIONS)
    except TypeError:  # orjson.JSONEncodeError is a TypeError
        return _encode_slow(msg)


# --- writer ---------------------------------------------------------------------


class LogWriter:
    """Write one simulation run as an MCAP file (context manager).

    :param path: final file name (e.g. ``RUN.mcap``); data go to ``path + ".part"``
        until :meth:`close`.
    :param scenario: the resolved scenario (JSON-serialisable; numpy allowed).
    :param seed: the run's seed.
    :param cosim_version: version of cosim that produced the run.
    :param chunk_size: uncompressed chunk size [byte] at which a chunk is closed.
    :param compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.

    Leaving the ``with`` block normally calls :meth:`close`; leaving it with an
    exception calls :meth:`abort` (no file is left behind).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        scenario: Mapping[str, Any],
        seed: int,
        cosim_version: str,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
    ) -> None:
        try:
            ctype = _COMPRESSION[compression.lower() if compression else ""]
        except KeyError:
            raise ValueError(
                f"compression must be 'zstd', 'lz4' or 'none', not {compression!r}"
            ) from None
        self.path: str = os.fspath(path)
        self.part_path: str = self.path + PART_SUFFIX
        #: topic -> (MCAP channel id, its sequence counter); emptied when closed.
        self._channels: dict[str, tuple[int, Iterator[int]]] = {}
        self._schema_ids: dict[str, int] = {}  # schema name -> MCAP schema id
        self._closed = False
        self._file: IO[bytes] = open(self.part_path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=ctype)
            self._add = self._writer.add_message
            self._writer.start(profile="", library=f"cosim {cosim_version}")
            self._writer.add_metadata(
                "scenario",
                {
                    # Python JSON (inf as Infinity) so that the scenario round-trips.
                    "scenario": _LENIENT.encode(dict(scenario)),
                    "seed": str(int(seed)),
                    "cosim_version": str(cosim_version),
                    "versions": json.dumps(package_versions()),
                },
            )
            self._file.flush()  # a .part file always starts with header and metadata
        except BaseException:
            self._file.close()
            _remove(self.part_path)
            raise

    # -- context manager -------------------------------------------------------

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing ---------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True after :meth:`close` or :meth:`abort`."""
        return self._closed

    def _channel(self, topic: str) -> tuple[int, Iterator[int]]:
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        name = schema_name(topic)  # KeyError naming the topic if it has no schema
        sid = self._schema_ids.get(name)
        if sid is None:  # one schema record per schema, however many loops use it
            sid = self._schema_ids[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=schema_bytes(topic))
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        entry = self._channels[topic] = (cid, itertools.count())
        return entry

    def write(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        """Log ``msg`` on ``topic`` at simulated time ``t`` [s].

        Log time and publish time are ``round(t * 1e9)`` [ns]; ``msg`` should
        contain ``t`` itself (the schema requires it). NaN and +-inf become
        null; numpy arrays/scalars are converted to plain JSON.
        """
        entry = self._channels.get(topic)
        if entry is None:
            entry = self._channel(topic)
        try:
            data = _dumps(msg, default=_default, option=_ORJSON_OPTIONS)
        except TypeError:  # orjson refused a value: the cleaner and json
            data = _encode_slow(msg)
        ns = round(t * 1e9)
        if ns < 0:
            raise ValueError(f"log time must be >= 0 s, got t = {t!r} on {topic}")
        # sequence: per channel from 0, modulo 2**32 (the record's field is 32-bit)
        self._add(entry[0], ns, data, ns, next(entry[1]) & 0xFFFFFFFF)

    def flush(self) -> None:
        """Close the chunk in progress, write it and fsync the ``.part`` file.

        After this returns, every message written so far survives a crash
        (it can be read back from the ``.part`` file). Each call ends a
        chunk, so flushing very often lowers compression.
        """
        if self._closed:
            return
        end_chunk = getattr(self._writer, "flush", None)
        if end_chunk is not None:
            end_chunk()  # mcap >= 1.6: finalises the chunk, writes it, flushes the stream
        # (older mcap has no public way to end a chunk: only full chunks reach the file)
        self._file.flush()
        os.fsync(self._file.fileno())

    def _end(self) -> bool:
        """Mark the log finished; False if it already was (close and abort run once)."""
        if self._closed:
            return False
        self._closed = True
        self._channels = {}  # a later write() goes through _channel(), which refuses
        return True

    def close(self) -> None:
        """Write the summary and footer, fsync, and rename to the final path."""
        if not self._end():
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except BaseException:
            self._file.close()
            _remove(self.part_path)
            raise
        self._file.close()
        os.replace(self.part_path, self.path)
        _fsync_dir(os.path.dirname(os.path.abspath(self.path)))

    def abort(self) -> None:
        """Stop writing and delete the partial file; nothing is left behind."""
        if not self._end():
            return
        try:
            self._file.close()
        finally:
            _remove(self.part_path)


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def _fsync_dir(directory: str) -> None:
    """Make a rename durable (POSIX); silently skipped where unsupported."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
