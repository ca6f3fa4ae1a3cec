"""Arrival envelopes of the SNC bounds, exact for the simulation's arrival models.

Units: bits, seconds. docs/model.md section "SNC bounds".

A tagged packet p is late (its no-drop sojourn exceeds d) iff some packet q
ahead of it or p itself has ``bits(q..p) > service offered from q's first
frame until the last frame that ends by t_p + d``. The packets ahead are
grouped into *terms*: a term is a head (bits ``h`` that surely face only
``f`` whole frames before the tagged packet's first frame, ``f`` a lower
bound that holds for every frame alignment) followed, when ``walk`` is set,
by a random walk of steps of ``step_packets`` packets against
``step_frames`` frames (``step_time`` s for a per-packet server). A term's
probability is bounded with the Kingman martingale bound on the walk's
supremum (:mod:`cosim.theory.snc`); terms of one tagged position are joined
by a union bound, positions (the tagged packet's place in its batch) are
averaged with their weights, as the simulation counts every packet.

Frame counts use ``ceil(x) - ceil(y) >= floor(x - y)`` for the first frame
start at or after each arrival, minus ``ETA`` frames of floating-point
slack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

#: floating-point slack [frames] on every frame count (the grids are computed in floats)
ETA = 1e-6
KINDS = ("batch", "staggered", "poisson", "periodic-jitter")
#: a release jitter longer than this many periods is treated as no envelope (bound 1):
#: the terms of the rounds released late would be that many (and the bound near 1 anyway)
MAX_JITTER_PERIODS = 10_000


@dataclass(frozen=True)
class Arrivals:
    """An arrival model of one link, exact for the simulation's.

    ``kind``: "batch" (``packets`` packets at once every ``period`` s, the
    synchronous sensors), "staggered" (``packets`` per period, evenly spread:
    sensor i at j T + i T / k_s), "poisson" (Poisson packets of mean rate
    ``packets / period``; with ``jitter`` > 0 each is delayed by at most
    ``jitter`` s in FIFO order, the downlink fed by Poisson rounds) or
    "periodic-jitter" (at most one packet per period, round j's at most
    ``jitter`` s after j T, the downlink fed by rounds). ``packet_bits`` [bit],
    ``packets`` per period, ``period`` [s], ``jitter`` [s].
    """

    kind: str
    packet_bits: float
    packets: float
    period: float
    jitter: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not (self.packet_bits > 0 and math.isfinite(self.packet_bits)):
            raise ValueError("packet_bits must be > 0 bit")
        if not (self.packets > 0 and math.isfinite(self.packets)):
            raise ValueError("packets must be > 0 per period")
        if self.kind in ("batch", "staggered") and self.packets != int(self.packets):
            raise ValueError("packets must be a whole number for batch and staggered arrivals")
        if self.kind == "periodic-jitter" and self.packets != 1:
            raise ValueError("periodic-jitter arrivals have one packet per period")
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError("period must be > 0 s")
        if not self.jitter >= 0:
            raise ValueError("jitter must be >= 0 s (inf: unknown)")

    @property
    def enveloped(self) -> bool:
        """Whether the arrivals have an envelope the bounds use: a jitter of at most
        MAX_JITTER_PERIODS periods (beyond it, or inf, the bound is the trivial 1)."""
        return self.jitter <= MAX_JITTER_PERIODS * self.period

    @property
    def rate(self) -> float:
        """Mean arrival rate [bit/s]."""
        return self.packet_bits * self.packets / self.period


def sensor_arrivals(arrivals: str, phase: str, packet_bits: float, ks: int,
                    period: float) -> Arrivals:
    """The uplink's arrivals as the simulation makes them (docs/model.md section 3):
    ``arrivals = "poisson"``: one Poisson sensor of mean period ``period`` [s];
    otherwise k_s packets of ``packet_bits`` [bit] per ``period``, at once
    (``phase = "synchronous"``) or evenly spread ("staggered")."""
    if arrivals == "poisson":
        return Arrivals("poisson", packet_bits, 1.0, period)
    kind = "batch" if phase == "synchronous" else "staggered"
    return Arrivals(kind, packet_bits, float(ks), period)


@dataclass(frozen=True)
class Terms:
    """The terms of one link's bound (see the module docstring).

    ``pos``, ``weight``: tagged position of each term and its weight (the
    weights of distinct positions sum to 1); ``h`` head bits [bit] (frames) or
    head packets (per-packet server); ``f`` head frames (frames) or head
    time credit [s] (per-packet server); ``walk``: the walk follows.
    """

    pos: tuple[int, ...]
    weight: tuple[float, ...]
    h: tuple[float, ...]
    f: tuple[float, ...]
    walk: tuple[bool, ...]
    step_packets: float
    step_frames: int
    step_time: float


def _frames(x: float) -> int:
    """Whole frames surely in a span of ``x`` frames, >= 0."""
    return max(0, math.floor(x - ETA))


def _dedup(rows: list[tuple[int, float, float, float, bool]]):
    """Keep, per (position, f), the largest head; the walk is on if any row has it.

    Valid: for a shared f and walk, the event with the largest head contains
    the others (the walk's supremum is >= 0).
    """
    best: dict[tuple[int, float], list] = {}
    for pos, w, h, f, walk in rows:
        key = (pos, f)
        if key not in best:
            best[key] = [pos, w, h, f, walk]
        else:
            b = best[key]
            b[2] = max(b[2], h)
            b[4] = b[4] or walk
    return [tuple(v) for v in best.values()]


def _pack(rows, step_packets: float, step_frames: int, step_time: float) -> Terms:
    rows = _dedup(rows)
    cols = list(zip(*rows, strict=True))
    return Terms(tuple(int(x) for x in cols[0]), tuple(float(x) for x in cols[1]),
                 tuple(float(x) for x in cols[2]), tuple(float(x) for x in cols[3]),
                 tuple(bool(x) for x in cols[4]), float(step_packets), int(step_frames),
                 float(step_time))


@lru_cache(maxsize=4096)
def walk_periods(ratio: float) -> int:
    """Periods per walk step for ``ratio`` frames per period.

    A step of P periods holds floor(P ratio) whole frames for sure, so its
    service rate floor(P ratio) / P frames per period grows towards ratio with
    the right P (15.33 frames per period: 15 for P = 1, 46/3 for P = 3). The
    fewest periods within 0.1 % of the best rate over P <= max(8, 4/ratio),
    at most 256: more periods per step cost union terms (P per place).
    """
    top = min(256, max(8, math.ceil(4.0 / ratio)))
    rates = [(_frames(p * ratio) / p, p) for p in range(1, top + 1)]
    best = max(r for r, _ in rates)
    if best <= 0:
        return top
    return min(p for r, p in rates if r >= best * (1 - 1e-3))


@lru_cache(maxsize=4096)
def frame_terms(arr: Arrivals, frame_time: float, position: int | None = None) -> Terms:
    """Terms of a frame server (frames of ``frame_time`` s); bits in ``h``, frames in ``f``.

    ``position`` (batch only, 1..k_s): the tagged packet's place in its batch
    (default: every place, weight 1/k_s each). Poisson sources are handled by
    :mod:`cosim.theory.snc` (their head is random); here they give no terms.
    """
    beta, tf, per = arr.packet_bits, frame_time, arr.period
    ratio = per / tf  # frames per period
    p_step = walk_periods(ratio)
    n_step = _frames(p_step * ratio)
    rows: list[tuple[int, float, float, float, bool]] = []
    if arr.kind == "batch":
        ks = int(arr.packets)
        places = range(1, ks + 1) if position is None else (int(position),)
        if position is not None and not 1 <= position <= ks:
            raise ValueError(f"position must be in 1..{ks}")
        w = 1.0 / len(places)
        for i in places:
            for r in range(p_step):
                rows.append((i, w, i * beta + r * ks * beta, _frames(r * ratio), True))
        return _pack(rows, p_step * ks, n_step, p_step * per)
    if arr.kind == "staggered":
        ks = int(arr.packets)
        for q in range(p_step * ks):
            rows.append((0, 1.0, (q + 1) * beta, _frames(q * ratio / ks), True))
        return _pack(rows, p_step * ks, n_step, p_step * per)
    if arr.kind == "periodic-jitter":
        jit = arr.jitter
        if not math.isfinite(jit):
            raise ValueError("periodic-jitter needs a finite jitter")
        m1 = math.ceil(jit / per) if jit > 0 else 0
        for m in range(m1):
            rows.append((0, 1.0, (m + 1) * beta, 0.0, False))
        for m in range(m1, m1 + p_step):
            rows.append((0, 1.0, (m + 1) * beta, _frames((m * per - jit) / tf), True))
        return _pack(rows, p_step, n_step, p_step * per)
    raise ValueError("poisson arrivals have no static terms")


@lru_cache(maxsize=1024)
def packet_terms(arr: Arrivals, position: int | None = None) -> Terms:
    """Terms of a per-packet server: head packets in ``h``, time credit [s] in ``f``.

    The walk steps one period (``packets`` packets against ``period`` s).
    Poisson sources: one term, the tagged packet alone, its walk the M/./1 one.
    """
    per = arr.period
    rows: list[tuple[int, float, float, float, bool]] = []
    if arr.kind == "batch":
        ks = int(arr.packets)
        places = range(1, ks + 1) if position is None else (int(position),)
        w = 1.0 / len(places)
        rows = [(i, w, float(i), 0.0, True) for i in places]
        return _pack(rows, ks, 0, per)
    if arr.kind == "staggered":
        ks = int(arr.packets)
        rows = [(0, 1.0, float(q + 1), q * per / ks, True) for q in range(ks)]
        return _pack(rows, ks, 0, per)
    if arr.kind == "periodic-jitter":
        jit = arr.jitter
        if not math.isfinite(jit):
            raise ValueError("periodic-jitter needs a finite jitter")
        m1 = math.ceil(jit / per) if jit > 0 else 0
        rows = [(0, 1.0, float(m + 1), 0.0, False) for m in range(m1)]
        rows.append((0, 1.0, float(m1 + 1), m1 * per - jit, True))
        return _pack(rows, 1, 0, per)
    return _pack([(0, 1.0, 1.0, 0.0, True)], 1, 0, 0.0)
