"""One sensing round j: its samples, its command packet and its fate (docs/model.md section 3).

Shared by the packet engine, which creates and closes rounds, and the edge
controller, which fuses a round's samples and answers with a command. Times in s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class Round:
    """Round ``j``, sensed at ``t_sense`` = t_j (plant step ``m``), expecting ``expected``
    uplink packets; ``t_ready`` when the last was resolved, ``t_delivered`` when its
    command arrived (NaN if never), ``t_applied`` when the actuator first used it.
    ``loop``: the loop that sensed it (how a link shared by several loops hands a
    departing packet back to its loop)."""

    __slots__ = ("j", "t_sense", "m", "expected", "resolved", "samples", "any_drop",
                 "t_ready", "command", "u_sequence", "t_delivered", "t_applied", "lost",
                 "done", "loop")

    def __init__(self, j: int, t_sense: float, m: int, expected: int, loop: Any = None) -> None:
        self.j = j
        self.t_sense = t_sense
        self.m = m  # the plant step at which it was sensed
        self.expected = expected
        self.resolved = 0
        self.samples: list[np.ndarray] = []
        self.any_drop = False
        self.t_ready = math.nan
        self.command: Any = None  # the downlink packet carrying u_sequence
        self.u_sequence: list[float] | None = None
        self.t_delivered = math.nan
        self.t_applied: float | None = None
        self.lost = False
        self.done = False
        self.loop = loop


class BareRound:
    """Round ``j`` of one sensor on the lean open-loop path (docs/model.md section 3.9), sensed
    at ``t_sense`` = t_j [s] (plant step ``m``): only what its closing and the actuator read
    (``t_delivered`` when its command arrived, NaN if never; ``t_applied`` when the actuator
    first used it), none of a :class:`Round`'s samples, readiness or command."""

    __slots__ = ("j", "t_sense", "m", "any_drop", "t_delivered", "t_applied", "lost", "done")

    def __init__(self, j: int, t_sense: float, m: int) -> None:
        self.j = j
        self.t_sense = t_sense
        self.m = m
        self.any_drop = False
        self.t_delivered = math.nan
        self.t_applied: float | None = None
        self.lost = False
        self.done = False
