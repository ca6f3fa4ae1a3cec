"""Live view: the run's topics served over the Foxglove WebSocket protocol (``cosim run --live``).

:class:`LiveLog` has the interface of :class:`cosim.log.LogWriter` (``write(topic,
t, msg)``, ``flush()``) and publishes every message on a foxglove-sdk WebSocket
server bound to 127.0.0.1: one channel per topic, created on the topic's first
message, with the topic's JSON Schema (:func:`cosim.log.schemas.schema_for`)
and the message encoded exactly as in the MCAP log
(:func:`cosim.log.writer.encode_message`); the message time is the simulated
time [ns], as the MCAP log time. A message is encoded only while a client is
subscribed to its channel. :class:`TeeLog` writes to two logs (the MCAP log and
the live view). foxglove-sdk is a core dependency (it also writes the MCAP
log); see docs/model.md section 4 for the topics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from .schemas import schema_bytes, schema_name
from .writer import encode_message

__all__ = ["HOST", "LiveLog", "LiveUnavailable", "PortInUse", "TeeLog"]

#: The only interface the live server binds to.
HOST = "127.0.0.1"


class LiveUnavailable(RuntimeError):
    """foxglove-sdk is not installed (the ``live`` extra)."""


class PortInUse(RuntimeError):
    """The live server could not bind its port; ``port`` is the port asked for."""

    def __init__(self, port: int, reason: str) -> None:
        super().__init__(port, reason)
        self.port = port
        self.reason = reason

    def __str__(self) -> str:
        return f"cannot serve on {HOST}:{self.port} ({self.reason})"


class LiveLog:
    """A foxglove-sdk WebSocket server on ``127.0.0.1:port`` fed like a log.

    ``port`` 0 picks a free port (:attr:`port` is the one bound). The server
    runs from construction to :meth:`close` (idempotent), in foxglove-sdk's own
    threads, with its own ``foxglove.Context`` so nothing else in the process
    is published. :raises LiveUnavailable: foxglove-sdk missing; :raises
    PortInUse: the port cannot be bound.
    """

    def __init__(self, port: int = 8765, *, name: str = "cosim") -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveUnavailable("foxglove-sdk is not installed") from None
        self._foxglove = foxglove
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=HOST, port=port,
                                                 context=self._context)
        except RuntimeError as exc:  # FoxgloveError: Failed to bind port: ...
            raise PortInUse(port, str(exc).removeprefix("FoxgloveError: ")) from None
        #: the port the server listens on
        self.port: int = int(self._server.port)
        self._channels: dict[str, Any] = {}
        self._closed = False

    @property
    def url(self) -> str:
        """The server's address, ``ws://127.0.0.1:<port>``."""
        return f"ws://{HOST}:{self.port}"

    def _channel(self, topic: str) -> Any:
        fg = self._foxglove
        schema = fg.Schema(name=schema_name(topic), encoding="jsonschema",
                           data=schema_bytes(topic))
        ch = self._channels[topic] = fg.Channel(topic, schema=schema, message_encoding="json",
                                                context=self._context)
        return ch

    def write(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        """Publish ``msg`` on ``topic`` at simulated time ``t`` [s] (message time ``round(t 1e9)``
        ns); nothing if no client is subscribed to the topic."""
        if self._closed:
            return
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channel(topic)
        if ch.has_sinks():  # a client is subscribed: encode and send
            ch.log(encode_message(msg), log_time=max(round(t * 1e9), 0))

    def flush(self) -> None:
        """Nothing to do: messages leave as they are written."""

    def close(self) -> None:
        """Unadvertise the channels and stop the server."""
        if self._closed:
            return
        self._closed = True
        for ch in self._channels.values():
            ch.close()
        self._channels = {}
        self._server.stop()


class TeeLog:
    """Writes every message to ``first`` then ``second`` (the MCAP log and a :class:`LiveLog`)."""

    __slots__ = ("first", "second")

    def __init__(self, first: Any, second: Any) -> None:
        self.first = first
        self.second = second

    def write(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        """Log ``msg`` on ``topic`` at simulated time ``t`` [s] in both logs."""
        self.first.write(topic, t, msg)
        self.second.write(topic, t, msg)

    def flush(self) -> None:
        """Flush both logs."""
        self.first.flush()
        self.second.flush()
