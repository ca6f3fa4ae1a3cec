"""MCAP logging of simulation runs (docs/model.md section 4, "MCAP log").

- :class:`LogWriter` writes JSON messages with ``jsonschema`` schemas, one
  channel per topic, log time = simulated time [ns], to a unique ``.part``
  file under a lock (:mod:`cosim.log.outfile`: :class:`LogBusy` if another
  process writes the same path, :class:`LogWriteError` if a write fails).
- :class:`LogReader`, :func:`read_metadata`, :func:`iter_messages` read them
  back (also from a truncated file); :class:`LogError` reports bad files.
- :data:`TOPIC_SCHEMAS` is the topic -> JSON Schema table.
- :mod:`cosim.log.replay` computes a run's figures from its log in one
  streaming pass (``cosim replay``), with the per-loop accumulators of
  :mod:`cosim.log.accumulator`; :mod:`cosim.log.compare` compares two logs
  message by message (``cosim replay --verify``).
- Messages are cleaned by :func:`cosim.jsonsafe.clean` (NaN/inf -> null, numpy -> plain).
"""

from .outfile import LogBusy, LogWriteError
from .reader import LogError, LogReader, iter_messages, read_metadata
from .schemas import P1_STATUSES, TOPIC_SCHEMAS
from .writer import LogWriter, encode_message, package_versions

__all__ = [
    "P1_STATUSES",
    "TOPIC_SCHEMAS",
    "LogBusy",
    "LogError",
    "LogReader",
    "LogWriteError",
    "LogWriter",
    "encode_message",
    "iter_messages",
    "package_versions",
    "read_metadata",
]
