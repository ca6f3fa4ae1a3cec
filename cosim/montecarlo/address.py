"""Addresses of an existing Dask scheduler (``cosim validate --scheduler ADDR``).

:func:`check_address` accepts ``tcp://HOST:PORT``, ``tls://HOST:PORT``,
``inproc://...`` (a scheduler in this very process, from the Python API) or
a bare ``HOST:PORT`` (TCP), and refuses anything else with one line
(:class:`~cosim.errors.UsageError`, exit status 2): another scheme, no port,
a port outside 1..65535. ``ucx://`` is refused (cosim does not drive UCX).
``tls://`` needs Dask's TLS configuration (``distributed.comm.tls.ca-file``,
``distributed.comm.tls.client.cert`` and ``.key``); without it, it is refused.

:func:`probe` connects and reads the scheduler's side of the Dask comm
handshake (the message a scheduler sends first on every connection: an
8-byte length, frames, a msgpack dict with ``compression`` and ``python``)
within ``timeout`` seconds; a peer that is silent (a plain listener, an HTTP
server waiting for a request), closes, or sends anything else (a banner)
raises :class:`NotAScheduler` (an OSError) naming what happened, so that
``--scheduler`` fails within about 10 s instead of hanging or allocating
what a banner's first bytes would claim.
"""

from __future__ import annotations

import socket
import struct
import time
from typing import Any

from cosim.errors import UsageError

__all__ = ["HANDSHAKE_TIMEOUT", "NotAScheduler", "check_address", "probe", "split_address"]

#: seconds to connect and read the scheduler's handshake
HANDSHAKE_TIMEOUT = 10.0
#: the largest handshake accepted [bytes] (a real one is ~100 bytes)
_MAX_HANDSHAKE = 1 << 16
_SCHEMES = ("tcp", "tls", "inproc")


class NotAScheduler(ConnectionError):
    """The address answers, but not as a Dask scheduler (or not in time)."""


def split_address(address: str) -> tuple[str, str, int]:
    """(scheme, host, port) of a TCP or TLS address; :class:`UsageError` if malformed."""
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    scheme = scheme.lower()
    if scheme == "ucx":
        raise UsageError(f"--scheduler: {address!r}: ucx:// is not supported by cosim "
                         "(use a tcp:// or tls:// address of the scheduler)")
    if scheme not in _SCHEMES:
        raise UsageError(f"--scheduler: {address!r}: unsupported address (use tcp://HOST:PORT, "
                         "tls://HOST:PORT, inproc://... or HOST:PORT)")
    if scheme == "inproc":
        return scheme, rest, 0
    host, colon, port_text = rest.rpartition(":")
    if host.startswith("[") and host.endswith("]"):  # [::1]:8786
        host = host[1:-1]
    if not colon or not host or "/" in rest:
        raise UsageError(f"--scheduler: {address!r}: expected {scheme}://HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise UsageError(f"--scheduler: {address!r}: the port must be an integer in 1..65535")
    return scheme, host, port


def _tls_context() -> Any:
    """The client ``ssl.SSLContext`` of Dask's configuration, or None when none is set."""
    from distributed.security import Security

    return Security().get_connection_args("client").get("ssl_context")


def check_address(address: str) -> None:
    """Refuse (UsageError, one line) an address cosim cannot use, before anything runs."""
    scheme, _host, _port = split_address(address)
    if scheme == "tls":
        try:
            ctx = _tls_context()
        except ImportError:  # the [dask] extra is missing: said by the caller
            return
        except Exception as exc:  # a broken TLS configuration (unreadable certificate, ...)
            raise UsageError(f"--scheduler: {address!r}: the Dask TLS configuration does not "
                             f"load ({exc})") from None
        if ctx is None:
            raise UsageError(f"--scheduler: {address!r}: tls:// needs Dask's TLS configuration "
                             "(distributed.comm.tls.ca-file, distributed.comm.tls.client.cert "
                             "and .key), and none is set")


def _recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    chunks, got = [], 0
    while got < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError
        sock.settimeout(left)
        chunk = sock.recv(min(n - got, 65536))
        if not chunk:
            raise NotAScheduler("the connection was closed before the Dask handshake")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _read_handshake(sock: socket.socket, deadline: float) -> dict[str, Any]:
    from distributed.protocol.core import loads
    from distributed.protocol.utils import unpack_frames

    (n,) = struct.unpack("<Q", _recv_exact(sock, 8, deadline))
    if not 0 < n <= _MAX_HANDSHAKE:
        raise NotAScheduler(f"it sent something else than a Dask handshake (a first frame of "
                            f"{n} bytes)")
    body = _recv_exact(sock, n, deadline)
    try:
        frames, buffers = unpack_frames(body, partial=True)
        if sum(buffers) > _MAX_HANDSHAKE:
            raise ValueError("oversized buffers")
        frames += [_recv_exact(sock, b, deadline) for b in buffers]
        msg = loads(frames, deserialize=False)
    except NotAScheduler:
        raise
    except Exception:
        raise NotAScheduler("it sent something else than a Dask handshake") from None
    if not (isinstance(msg, dict) and "compression" in msg and "python" in msg):
        raise NotAScheduler("it sent something else than a Dask handshake")
    return msg


def probe(address: str, timeout: float = HANDSHAKE_TIMEOUT) -> dict[str, Any] | None:
    """Read the scheduler's handshake at ``address`` within ``timeout`` s (None: inproc).

    :raises NotAScheduler: silent, closed, or not Dask; OSError: no connection.
    """
    scheme, host, port = split_address(address)
    if scheme == "inproc":
        return None
    deadline = time.monotonic() + timeout
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except TimeoutError:
        raise NotAScheduler(f"no connection within {timeout:g} s") from None
    try:
        if scheme == "tls":
            sock = _tls_context().wrap_socket(sock, server_hostname=host)
        return _read_handshake(sock, deadline)
    except TimeoutError:
        raise NotAScheduler(f"no Dask handshake within {timeout:g} s (not a Dask scheduler?)") \
            from None
    finally:
        sock.close()
