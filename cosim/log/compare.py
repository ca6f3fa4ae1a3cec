"""Compare two cosim logs message by message (``cosim replay --verify``).

Messages are matched topic by topic in log order; fields named ``wall_*``
(wall-clock measurements) are ignored. A truncated recorded log is compared
as a per-topic prefix of the other. A log of an interrupted run (its
``interrupted`` record, docs/model.md section 4.6) must hold exactly the other's
messages up to the recorded time: a per-topic prefix, lacking none that the
other logged before that time, and holding none after it.
"""

from __future__ import annotations

import math
from collections import deque
from itertools import zip_longest
from typing import Any

from cosim.log.reader import LogReader

__all__ = ["compare_logs"]


def _first_diff(a: Any, b: Any, where: str = "") -> tuple[str, Any, Any] | None:
    """(field path, value in a, value in b) of the first difference, skipping ``wall_*``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k.startswith("wall_"):
                continue
            field = f"{where}.{k}" if where else k
            if k not in b:
                return field, a[k], "<absent>"
            if k not in a:
                return field, "<absent>", b[k]
            d = _first_diff(a[k], b[k], field)
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            d = _first_diff(x, y, f"{where}[{i}]")
            if d:
                return d
        if len(a) != len(b):
            return f"{where} (length)", len(a), len(b)
        return None
    if type(a) is not type(b) or a != b:
        return where or "<message>", a, b
    return None


_MAX_BACKLOG = 100_000  # messages waiting for their counterpart before giving up


def compare_logs(recorded: str, rerun: str, *,
                 cut: tuple[float, float] | None = None) -> tuple[bool, int, str]:
    """Compare two logs topic by topic in log order.

    Returns (identical, messages compared, one-line verdict); a recorded log without
    messages is not verified. The recorded log may be truncated: then its intact
    messages must be a per-topic prefix of the re-run's. ``cut`` = (t, lag) [s]: the
    recorded run was interrupted at simulated time t; then its messages must be a
    per-topic prefix of the re-run's, none later than t, and every re-run message it
    lacks must be logged at t - lag or later (lag: how far before the clock a message
    may be stamped, the actuator's 1e-9 T_d; one ns more for rounding).
    """
    ra, rb = LogReader(recorded), LogReader(rerun)
    qa: dict[str, deque] = {}
    qb: dict[str, deque] = {}
    index: dict[str, int] = {}
    n = 0
    extra_b = 0
    prefix = ra.truncated or cut is not None  # the re-run may have more
    high = low = 0
    if cut is not None:
        high, low = round(cut[0] * 1e9), math.floor((cut[0] - cut[1]) * 1e9) - 1

    def lacking(topic: str, ns: int) -> str | None:
        """The verdict on a re-run message the recorded log lacks, logged at ``ns``."""
        if not prefix:
            return (f"not verified: the re-run has more {topic} messages than the log "
                    f"(first extra at t = {ns / 1e9:.9g} s)")
        if cut is not None and ns < low:
            return (f"not verified: the log lacks the re-run's {topic} message at t = "
                    f"{ns / 1e9:.9g} s, before the interrupt at t = {cut[0]:.9g} s")
        return None

    def match(topic: str) -> str | None:
        nonlocal n
        a_q, b_q = qa.get(topic), qb.get(topic)
        i = index.get(topic, 0)
        while a_q and b_q:
            (ta, ma), (tb, mb) = a_q.popleft(), b_q.popleft()
            i = index.get(topic, 0)
            index[topic] = i + 1
            d = ("log_time", ta, tb) if ta != tb else _first_diff(ma, mb)
            if d is not None:
                field, va, vb = d
                return (f"not verified: {topic} message {i} at t = {ta / 1e9:.9g} s differs in "
                        f"field {field}: log {va!r}, re-run {vb!r}")
            n += 1
        if len(a_q or ()) > _MAX_BACKLOG or len(b_q or ()) > _MAX_BACKLOG:
            return f"not verified: the order of messages differs around {topic} message {i}"
        return None

    a_done = False
    for a, b in zip_longest(ra.messages(), rb.messages()):
        a_done = a_done or a is None
        for item, q in ((a, qa), (b, qb)):
            if item is None:
                continue
            topic, ns, msg = item
            if q is qa and cut is not None and ns > high:
                return False, n, (f"not verified: the log has a {topic} message at t = "
                                  f"{ns / 1e9:.9g} s, after the interrupt it records at "
                                  f"t = {cut[0]:.9g} s")
            if q is qb and a_done and not qa.get(topic):
                verdict = lacking(topic, ns)
                if verdict:
                    return False, n, verdict
                extra_b += 1
                continue
            q.setdefault(topic, deque()).append((ns, msg))
            verdict = match(topic)
            if verdict:
                return False, n, verdict
    for topic, q in qa.items():
        if q:
            ns = q[0][0]
            return False, n, (f"not verified: the log has more {topic} messages than the re-run "
                              f"(first extra at t = {ns / 1e9:.9g} s)")
    for topic, q in qb.items():
        verdict = lacking(topic, q[0][0]) if q else None
        if verdict:
            return False, n, verdict
    if n == 0:
        return False, n, f"not verified: {recorded} holds no message to compare"
    tail = " (the log is truncated: its intact part was compared)" if ra.truncated else ""
    return True, n, f"verified: {n} messages identical{tail}"
