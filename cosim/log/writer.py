"""MCAP log writer: JSON messages with ``jsonschema`` schemas, one per topic.

docs/model.md section 4.6. Messages are kept as they are written and, :data:`BATCH`
at a time, encoded with orjson and written by foxglove-sdk's MCAP writer (Rust, about
1 µs per message), which buffers the chunk in progress in memory and writes only whole
chunks. The log is written
to a unique ``RUN.mcap.<pid>.<random>.part`` under a lock
(:class:`cosim.log.outfile.OutFile`) and renamed to ``RUN.mcap`` by
:meth:`LogWriter.close`, so a file under the final name is always complete.
:meth:`LogWriter.flush` closes the chunk in progress and fsyncs, so a crashed
run leaves a ``.part`` file that :class:`cosim.log.reader.LogReader` reads up
to the last flushed (or full) chunk.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import sys
from collections.abc import Callable, Mapping
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from types import TracebackType
from typing import IO, Any

import numpy as np
import orjson

from cosim.jsonsafe import clean

from .outfile import PART_SUFFIX, LogWriteError, OutFile
from .reader import INTERRUPTED
from .schemas import schema_bytes, schema_name

__all__ = ["BATCH", "LogWriter", "PART_SUFFIX", "encode_message", "package_versions"]

_PACKAGES = ("numpy", "scipy", "simpy", "casadi", "mcap", "foxglove-sdk")
_MODULES = {"foxglove-sdk": "foxglove"}  # import name where it differs from the distribution's

_COMPRESSION = {"zstd": "Zstd", "lz4": "Lz4", "none": None, "": None}

#: Messages encoded and written to the MCAP writer together (:meth:`LogWriter.write` keeps
#: them until then). In one tight loop, away from the simulation's own code and data, they
#: cost 0.7 to 1 us less per message in the closed loop at Table I than one by one (CPU,
#: the logged ``cosim run`` path of ``tools/bench_loop.py``, batch sizes interleaved in one
#: process); 256 to 512 cost least, 2048 and more cost more again (the batch leaves the cache).
BATCH = 512

#: zstd level of the chunks. On cosim's JSON messages level 1 writes smaller chunks than
#: the default level 3 (2.96 against 3.10 MB for the Table I closed loop, 100 s) with about
#: 1.3k fewer machine instructions per message (callgrind), and its tables (32 kB hash,
#: 512 kB window) leave more of a 1 MiB L2 cache to the run than level 3's (768 kB, 2 MB).
_ZSTD_LEVEL = 1


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    out = [("python", platform.python_version())]
    for name in _PACKAGES:
        # An imported module's __version__ is its distribution's version (a test checks
        # it); reading that instead of the installed metadata saves ~1 ms per package.
        mod = sys.modules.get(_MODULES.get(name, name))
        v = getattr(mod, "__version__", None)
        if not isinstance(v, str):
            try:
                v = _dist_version(name)
            except PackageNotFoundError:
                continue
        out.append((name, v))
    return tuple(out)


def package_versions() -> dict[str, str]:
    """Versions of python and of the numerical packages; missing ones are omitted.

    Read once per process (the packages cannot change under a running process).
    """
    return dict(_versions())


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


class _Sink:
    """The ``.part`` file as foxglove-sdk's writer sees it (``write``/``seek``/``flush``).

    The first ``OSError`` (disk full, file too large) is kept in ``error`` and
    not raised into the Rust writer (which would print it and refuse every
    later call); from then on bytes are dropped, and :class:`LogWriter` raises
    the error at its next flush or close.
    """

    __slots__ = ("_pos", "error", "file")

    def __init__(self, file: IO[bytes]) -> None:
        self.file = file
        self.error: OSError | None = None
        self._pos = 0

    def write(self, data: bytes) -> int:
        n = len(data)
        if self.error is None:
            try:
                self.file.write(data)
            except OSError as exc:
                self.error = exc
        self._pos += n
        return n

    def seek(self, offset: int, whence: int = 0) -> int:
        if whence == 0:
            self._pos = offset
        elif whence == 1:
            self._pos += offset
        if self.error is None and not (whence == 1 and offset == 0):
            try:
                self._pos = self.file.seek(offset, whence)
            except OSError as exc:
                self.error = exc
        return self._pos

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self.error is None:
            try:
                self.file.flush()
            except OSError as exc:
                self.error = exc


class LogWriter:
    """Write one simulation run as an MCAP file (context manager).

    :param path: final file name (e.g. ``RUN.mcap``); data go to a unique
        ``RUN.mcap.<pid>.<random>.part`` beside it until :meth:`close`.
    :param scenario: the resolved scenario (JSON-serialisable; numpy allowed).
    :param seed: the run's seed.
    :param cosim_version: version of cosim that produced the run (metadata
        ``cosim_version``; the header's library string is foxglove-sdk's).
    :param chunk_size: uncompressed chunk size [byte] at which a chunk is closed.
    :param compression: ``"zstd"`` (default; level 1, :data:`_ZSTD_LEVEL`), ``"lz4"`` or
        ``"none"``.
    :raises IsADirectoryError: ``path`` is a directory; :raises LogBusy:
        another process is writing ``path``; :raises OSError: it cannot be created.

    Leaving the ``with`` block normally calls :meth:`close`; leaving it with an
    exception calls :meth:`abort` (no file is left behind). A failed write
    surfaces as :class:`~cosim.log.outfile.LogWriteError` from :meth:`flush`
    or :meth:`close`, with the partial file removed.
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
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        try:
            ctype = _COMPRESSION[compression.lower() if compression else ""]
        except KeyError:
            raise ValueError(
                f"compression must be 'zstd', 'lz4' or 'none', not {compression!r}"
            ) from None
        self.path: str = os.fspath(path)
        metadata = {
            # Python JSON (inf as Infinity) so that the scenario round-trips.
            "scenario": _LENIENT.encode(dict(scenario)),
            "seed": str(int(seed)),
            "cosim_version": str(cosim_version),
            "versions": json.dumps(package_versions()),
        }
        self._fg = foxglove
        #: topic -> the foxglove channel's ``log(data, log_time)``; emptied when closed.
        self._logs: dict[str, Callable[[bytes, int], None]] = {}
        #: messages written but not yet encoded: (the channel's log, log time [ns], message)
        self._pending: list[tuple[Callable[[bytes, int], None], int, Mapping[str, Any]]] = []
        self._channels: list[Any] = []
        self._closed = False
        self._out = OutFile(self.path)
        self.part_path: str = self._out.part_path
        self._sink = _Sink(self._out.file)
        try:
            self._ctx = foxglove.Context()
            options = MCAPWriteOptions(
                compression=None if ctype is None else getattr(MCAPCompression, ctype),
                compression_level=_ZSTD_LEVEL if ctype == "Zstd" else 0,
                profile="", chunk_size=int(chunk_size), compression_threads=0,
                disable_seeking=True)  # whole chunks only: a .part never ends in a stub
            self._mcap = foxglove.open_mcap(self._sink, context=self._ctx,
                                            writer_options=options)
            self._mcap.write_metadata("scenario", metadata)
            self._mcap.flush()  # a .part file always starts with header and metadata
            self._check()
        except BaseException:
            self._abandon()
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

    def _channel(self, topic: str) -> Callable[[bytes, int], None]:
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        schema = self._fg.Schema(name=schema_name(topic), encoding="jsonschema",
                                 data=schema_bytes(topic))  # KeyError: a topic without schema
        # identical schemas are written once, however many loops use them
        channel = self._fg.Channel(topic, schema=schema, message_encoding="json",
                                   context=self._ctx)
        self._channels.append(channel)
        log = self._logs[topic] = channel.base.log
        return log

    def write(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        """Log ``msg`` on ``topic`` at simulated time ``t`` [s].

        Log time and publish time are ``round(t * 1e9)`` [ns]; ``msg`` should
        contain ``t`` itself (the schema requires it). NaN and +-inf become
        null; numpy arrays/scalars are converted to plain JSON. Sequence
        numbers count each channel's messages from 1.

        ``msg`` is kept and encoded later, with the next :data:`BATCH` - 1 messages
        (or at :meth:`flush`, :meth:`mark_interrupted` or :meth:`close`): it must not
        be changed after this call, and a value that is not JSON data raises
        TypeError there. A closed log, a topic without schema and a negative time
        are refused here.
        """
        log = self._logs.get(topic)
        if log is None:
            log = self._channel(topic)
        ns = round(t * 1e9)
        if ns < 0:
            raise ValueError(f"log time must be >= 0 s, got t = {t!r} on {topic}")
        pending = self._pending
        pending.append((log, ns, msg))
        if len(pending) >= BATCH:
            self._write_pending()

    def _write_pending(self) -> None:
        """Encode the pending messages and hand them to the MCAP writer, in write order."""
        pending, self._pending = self._pending, []
        for log, ns, msg in pending:
            try:
                data = _dumps(msg, _default, _ORJSON_OPTIONS)  # positional: no keyword parsing
            except TypeError:  # orjson refused a value: the cleaner and json
                try:
                    data = _encode_slow(msg)
                except TypeError as exc:
                    raise TypeError(f"{exc} (a message logged at t = {ns / 1e9:.9g} s)") \
                        from None
            log(data, ns)

    def mark_interrupted(self, signal_name: str, exit_status: int, t: float) -> None:
        """Write the metadata record ``interrupted`` (docs/model.md section 4.6): the run
        was stopped by ``signal_name`` (``"SIGINT"``, ``"SIGTERM"``) with ``exit_status``
        at simulated time ``t`` [s], so the log holds its messages up to there only.
        Call it once, before :meth:`close`; the messages already written are unchanged."""
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        self._write_pending()  # the record follows every message written
        self._mcap.write_metadata(INTERRUPTED, {"signal": str(signal_name),
                                                "exit_status": str(int(exit_status)),
                                                "t": repr(float(t))})

    def flush(self) -> None:
        """Close the chunk in progress, write it and fsync the ``.part`` file.

        After this returns, every message written so far survives a crash
        (it can be read back from the ``.part`` file). Each call ends a
        chunk, so flushing very often lowers compression. :raises
        LogWriteError: a write failed (the partial file is removed).
        """
        if self._closed:
            return
        self._write_pending()
        self._mcap.flush()
        self._check()
        try:
            self._out.sync()
        except OSError as exc:
            self._sink.error = exc
            self._check()

    def _check(self) -> None:
        """Raise the sink's first write error as :class:`LogWriteError`, after aborting."""
        exc = self._sink.error
        if exc is not None:
            self.abort()
            raise LogWriteError(exc.errno, exc.strerror or str(exc), self.path) from None

    def _end(self) -> bool:
        """Mark the log finished; False if it already was (close and abort run once)."""
        if self._closed:
            return False
        self._closed = True
        self._logs = {}  # a later write() goes through _channel(), which refuses
        return True

    def close(self) -> None:
        """Write the summary and footer, fsync, and rename to the final path.

        :raises LogWriteError: a write failed (nothing is left under either name).
        """
        if self._closed:
            return
        try:
            self._write_pending()
            self._mcap.close()
        except BaseException:
            self._abandon()
            raise
        self._check()
        self._end()
        self._out.commit()

    def abort(self) -> None:
        """Stop writing and delete the partial file; nothing is left behind."""
        if self._end():
            self._abandon()

    def _abandon(self) -> None:
        self._closed = True
        self._logs = {}
        self._pending = []
        self._sink.error = self._sink.error or OSError("aborted")  # drop what follows
        mcap = getattr(self, "_mcap", None)
        if mcap is not None:
            try:
                mcap.close()  # writes nothing more (the sink drops it)
            except Exception:
                pass
        self._out.discard()
