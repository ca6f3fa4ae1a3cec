"""Reading a run's log into its figures: one streaming pass (``cosim replay``).

:func:`replay_log` feeds every message to a :class:`~cosim.log.accumulator.Replay`
(one per loop for a log of several loops, whose topics stand under
``/loop/<name>``) and returns the summary with the keys of ``cosim run
--json`` (docs/model.md section 4.4), plus the allocation the logged scenario
predicts. Times in s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator
from typing import Any

from cosim.errors import LogError
from cosim.log.accumulator import REQUIRED_TOPICS, Replay
from cosim.log.outfile import find_part
from cosim.log.reader import LogReader
from cosim.log.schemas import split_topic
from cosim.names import LINKS
from cosim.summary import combine_loops

__all__ = ["check_has_messages", "logged_scenario", "replay_log", "resolve_path"]


def logged_scenario(reader: LogReader) -> Any:
    """The logged scenario of ``reader``, validated as ``cosim run`` validates a file.

    :raises LogError: one line naming ``metadata.<field>`` (a missing or bad seed,
        a scenario that is not a JSON object, ...) or ``metadata.scenario.<dotted
        key>`` (a section that is not an object, a value the validator refuses).
    """
    from cosim.errors import ScenarioError
    from cosim.scenario import SCHEMA, from_json

    data = reader.metadata["scenario"]
    where = f"(in {reader.path})"
    for section in SCHEMA:
        node: Any = data
        for i, part in enumerate(section.split(".")):
            node = node.get(part) if isinstance(node, dict) else None
            if node is not None and not isinstance(node, dict):
                name = ".".join(section.split(".")[:i + 1])
                raise LogError(f"metadata.scenario.{name}: expected a JSON object, got "
                               f"{type(node).__name__} {where}")
    try:
        return from_json(reader.raw_metadata["scenario"])
    except ScenarioError as exc:
        raise LogError(" ".join(f"metadata.scenario.{exc} {where}".split())) from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        key = "metadata.scenario.loops" if data.get("loops") is not None else \
            "metadata.scenario"
        raise LogError(f"{key}: malformed ({type(exc).__name__}: {exc}) {where}") from None


def check_has_messages(reader: LogReader) -> None:
    """:class:`LogError` (one line naming the file) if ``reader``'s log has no intact
    message: nothing to report or verify (the first chunk is read to know)."""
    if next(iter(reader.messages()), None) is not None:
        return
    if reader.truncated:
        raise LogError(f"{reader.path}: truncated log with no intact messages (the run was cut "
                       "before its first chunk was written)")
    raise LogError(f"{reader.path}: the log holds no messages (nothing to verify)")


def resolve_path(path: str) -> tuple[str, bool]:
    """The file to read for ``path`` and whether it is the ``.part`` fallback.

    ``RUN.mcap`` that does not exist while a ``.part`` file of it does
    (``RUN.mcap.<pid>.<random>.part``, the newest) -> that file. A ``.part``
    path given directly is read as is.
    """
    part = None if os.path.exists(path) else find_part(path)
    return (part, True) if part else (path, False)


def _messages(reader: LogReader) -> Iterator[tuple[str, float, dict[str, Any]]]:
    for topic, ns, msg in reader.messages():
        if not isinstance(msg, dict):
            raise LogError(f"{reader.path}: {topic} message at t = {ns / 1e9:.9g} s is not a "
                           "JSON object")
        yield topic, ns / 1e9, msg


def _interruption(reader: LogReader) -> dict[str, Any] | None:
    """The log's ``interrupted`` record (docs/model.md section 4.6) as JSON data: the signal,
    the exit status and the simulated time ``t`` [s] the run reached; None if it finished."""
    rec = reader.interrupted
    return None if rec is None else dataclasses.asdict(rec)


def _allocation(sc: Any) -> tuple[dict[str, Any] | None, str]:
    """design_allocation of the logged (validated) scenario as a dict, or (None, why not)."""
    from cosim.budget import design_allocation
    from cosim.theory import PREDICTED_KEYS

    try:
        a, status = design_allocation(sc.loop_scenarios()[0][1])  # a file of one loop
    except Exception as exc:  # noqa: BLE001 - the figures still come from the messages
        return None, f"{type(exc).__name__}: {exc}"
    return {**a.as_dict(PREDICTED_KEYS), "allocation": status}, ""


def _feed(path: str, reader: LogReader, rps: dict[str, Replay]) -> None:
    """Every message of the log to the accumulator of its loop (``""``: a single loop).

    In a log of several loops, a link shared by them logs its packets to the
    single-loop topic (``/net/uplink/packet``) with the packet's ``loop``
    field: those messages go to that loop's accumulator.
    """
    topic, t = "", math.nan
    try:
        for topic, t, msg in _messages(reader):
            name, base = split_topic(topic)
            if not name and "" not in rps and "loop" in msg:  # a shared link's packet
                name = msg["loop"]
            rp = rps.get(name)
            if rp is None:
                raise LogError(f"{path}: topic {topic} of no loop of the logged scenario")
            rp.feed(base, t, msg)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        if isinstance(exc, LogError):
            raise
        raise LogError(f"{path}: malformed {topic} message at t = {t:.9g} s "
                       f"({type(exc).__name__}: {exc})") from None


def replay_log(path: str, *, series: bool = False) -> tuple[dict[str, Any], dict[str, Replay]]:
    """Read ``path`` once and return (summary dict, {loop name: its :class:`Replay`}); the
    one loop of a log without ``[[loops]]`` is named "".

    :raises LogError: not MCAP, corrupt, no cosim metadata, malformed messages,
        or none of :data:`REQUIRED_TOPICS`.
    """
    reader = LogReader(path)
    meta = reader.metadata
    sc = logged_scenario(reader)  # refused here, in one line, if the replay cannot read it
    loops = sc.loop_scenarios() if meta["scenario"].get("loops") else []
    if len(loops) > 1:
        return _replay_loops(path, reader, loops, series)
    if loops:  # a file of one loop entry: that loop's own scenario
        meta = _loop_meta(meta, loops[0][1])
    rp = Replay(meta, series=series)
    _feed(path, reader, {"": rp})
    missing = [tp for tp in REQUIRED_TOPICS if tp not in rp.counts]
    if missing:
        if reader.truncated and not rp.counts:
            check_has_messages(reader)
        raise LogError(f"{path}: lacks the topic(s) {', '.join(missing)} (not a cosim run log?)"
                       + (" (truncated log)" if reader.truncated else ""))
    alloc, why = _allocation(sc)
    summary = rp.summary(alloc)
    summary = {"log": path, "truncated": reader.truncated,
               "interrupted": _interruption(reader),
               "cosim_version": meta["cosim_version"], **summary}
    if why:
        summary["allocation_error"] = why
    return summary, {"": rp}


# --- logs of several loops --------------------------------------------------------------


def _loop_meta(meta: dict[str, Any], sc: Any) -> dict[str, Any]:
    """A loop's metadata: the log's, with the loop's own resolved scenario."""
    return {**meta, "scenario": json.loads(sc.to_json())}


def _loop_allocations(loops: list[tuple[str, Any]]) -> dict[str, dict[str, Any]]:
    from cosim.budget import multi_loop_allocations
    from cosim.theory import PREDICTED_KEYS

    allocs = multi_loop_allocations([lsc for _, lsc in loops])
    return {name: {**a.as_dict(PREDICTED_KEYS), "allocation": status}
            for (name, _), (a, status) in zip(loops, allocs, strict=True)}


def _replay_loops(path: str, reader: LogReader, loops: list[tuple[str, Any]],
                  series: bool) -> tuple[dict[str, Any], dict[str, Replay]]:
    """:func:`replay_log` of a log of several loops: one accumulator per loop."""
    rps = {name: Replay(_loop_meta(reader.metadata, lsc), series=series)
           for name, lsc in loops}
    _feed(path, reader, rps)
    for name, rp in rps.items():
        if not all(tp in rp.counts for tp in REQUIRED_TOPICS):
            raise LogError(f"{path}: loop {name} lacks the topic(s) "
                           f"{', '.join(REQUIRED_TOPICS)}"
                           + (" (truncated log)" if reader.truncated else ""))
    allocs = _loop_allocations(loops)
    per = {name: rp.summary(allocs.get(name)) for name, rp in rps.items()}
    summary = {"log": path, "truncated": reader.truncated,
               "interrupted": _interruption(reader),
               "cosim_version": reader.metadata["cosim_version"],
               **_span(per), **combine_loops(per, LINKS)}
    return summary, rps


def _span(per: dict[str, dict[str, Any]]) -> dict[str, float]:
    """``t_first`` and ``t_last`` [s] of a log of several loops: over all its loops."""
    def known(key: str) -> list[float]:
        return [s[key] for s in per.values() if s[key] is not None and not math.isnan(s[key])]

    return {"t_first": min(known("t_first"), default=None),
            "t_last": max(known("t_last"), default=math.nan)}
