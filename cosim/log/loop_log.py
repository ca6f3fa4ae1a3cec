"""One loop's view of a log shared by several loops: its topics under ``/loop/<name>``.

The single loop of a scenario without ``[[loops]]`` writes the topics of
docs/model.md section 4 as they are; each of several loops writes them below
``/loop/<name>`` (``/loop/agv-0/plant/state``), with the same schemas.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cosim.log.schemas import loop_topic


class LoopLog:
    """Writes to ``log`` with every topic prefixed by ``/loop/<name>``."""

    __slots__ = ("_log", "_topics", "name")

    def __init__(self, log: Any, name: str) -> None:
        self._log = log
        self.name = name
        self._topics: dict[str, str] = {}

    def write(self, topic: str, t: float, msg: Mapping[str, Any]) -> None:
        """Log ``msg`` on this loop's ``topic`` at simulated time ``t`` [s]."""
        full = self._topics.get(topic)
        if full is None:
            full = self._topics[topic] = loop_topic(self.name, topic)
        self._log.write(full, t, msg)

    def flush(self) -> None:
        """Flush the shared log."""
        self._log.flush()
