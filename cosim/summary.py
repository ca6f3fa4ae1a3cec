"""Run summaries: per-link delay statistics, loop loss and cycle times.

Shared by ``cosim run`` (from the simulation's own counters) and ``cosim
replay`` (from the messages of a log), so both report the same figures.
Times in s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np


def quantile(values: Sequence[float] | np.ndarray, q: float) -> float:
    """Empirical quantile (numpy's default, linear interpolation); NaN when empty."""
    if len(values) == 0:
        return math.nan
    return float(np.quantile(np.asarray(values, dtype=float), q))


def quantiles(values: np.ndarray, qs: Sequence[float]) -> list[float]:
    """Several empirical quantiles in one pass (the same values as :func:`quantile`)."""
    if len(values) == 0:
        return [math.nan] * len(qs)
    return [float(x) for x in np.quantile(np.asarray(values, dtype=float), list(qs))]


def link_summary(delays: Iterable[float], arrived: int, delivered: int, dropped: int,
                 queued: int) -> dict[str, float | int]:
    """Counts, drop rate (dropped / (delivered + dropped)) and delay quantiles of one link."""
    d = np.asarray(list(delays) if not isinstance(delays, np.ndarray) else delays, dtype=float)
    left = delivered + dropped
    p50, p99, p999 = quantiles(d, (0.5, 0.99, 0.999))
    return {
        "arrived": int(arrived),
        "delivered": int(delivered),
        "dropped": int(dropped),
        "queued": int(queued),
        "drop_rate": dropped / left if left else math.nan,
        "delay_mean": float(d.mean()) if d.size else math.nan,
        "delay_p50": p50,
        "delay_p99": p99,
        "delay_p999": p999,
        "delay_max": float(d.max()) if d.size else math.nan,
    }


def loop_summary(cycle_times: Sequence[float] | np.ndarray, rounds: int, lost: int,
                 any_drop: int | None = None) -> dict[str, float | int]:
    """Round loss rate and cycle-time quantiles over the ``rounds`` rounds that were resolved,
    ``lost`` of them lost and ``any_drop`` (None: not reported) with a dropped packet;
    ``cycle_times`` [s] of the delivered ones (only the finite ones count)."""
    ct = np.asarray(cycle_times, dtype=float)
    ct = ct[np.isfinite(ct)]
    c50, c99 = quantiles(ct, (0.5, 0.99))
    out: dict[str, float | int] = {
        "rounds": rounds,
        "rounds_lost": lost,
        "loss_rate": lost / rounds if rounds else math.nan,
        "cycle_time_mean": float(ct.mean()) if ct.size else math.nan,
        "cycle_time_p50": c50,
        "cycle_time_p99": c99,
        "cycle_time_max": float(ct.max()) if ct.size else math.nan,
    }
    if any_drop is not None:
        out["round_drop_rate"] = any_drop / rounds if rounds else math.nan
    return out


SETTLING_FRACTION = 0.05
"""The loop has settled once |position| stays within this share of |x0 position|."""


def settling_time(times: Sequence[float], positions: Sequence[float],
                  fraction: float = SETTLING_FRACTION) -> float:
    """First time [s] after which |position| stays below ``fraction`` * |initial position|.

    NaN if it never settles (or the initial position is 0).
    """
    x = np.abs(np.asarray(positions, dtype=float))
    if x.size == 0 or x[0] == 0:
        return math.nan
    outside = np.nonzero(x > fraction * x[0])[0]
    if outside.size == 0:
        return float(times[0])
    k = int(outside[-1]) + 1
    return float(times[k]) if k < len(times) else math.nan


def state_settling_time(times: Sequence[float], states: np.ndarray,
                        fraction: float = SETTLING_FRACTION) -> float:
    """The LTI plant's rule: first time [s] after which the Euclidean norm |X| of the state
    (rows of ``states``, one per time) stays below ``fraction`` * |X_0|; NaN if never."""
    x = np.asarray(states, dtype=float)
    return settling_time(times, np.linalg.norm(x.reshape(len(x), -1), axis=1), fraction)


def settling_signal(plant_model: str, states: np.ndarray) -> np.ndarray:
    """What the settling rule watches: the position (AGV, first state component) or the
    state norm |X| (LTI plant), one value per row of ``states``."""
    x = np.asarray(states, dtype=float)
    if plant_model == "lti":
        return np.linalg.norm(x.reshape(len(x), -1), axis=1)
    return x[:, 0]


JITTER_WINDOW = 5.0
"""s: :func:`jitter_rms` is taken over the last JITTER_WINDOW seconds of a run."""


def _signed_error(positions: Sequence[float] | np.ndarray, target: float) -> np.ndarray:
    """Position error [m] signed so that the initial error is >= 0 (overshoot is < 0)."""
    x = np.asarray(positions, dtype=float) - target
    return -x if x.size and x[0] < 0 else x


def overshoot(positions: Sequence[float] | np.ndarray, target: float = 0.0) -> float:
    """How far [m] the position goes past ``target`` [m], away from its start (0 if never)."""
    e = _signed_error(positions, target)
    return float(max(0.0, -np.min(e))) if e.size else math.nan


def time_to_fraction(times: Sequence[float], positions: Sequence[float] | np.ndarray,
                     fraction: float = 0.5, target: float = 0.0) -> float:
    """First time [s] at which the error to ``target`` is below ``fraction`` of the initial one.

    With x0 = 100 m, target 0 and fraction 1/2: the first time the position is below
    50 m. NaN if it never gets there.
    """
    e = _signed_error(positions, target)
    if e.size == 0:
        return math.nan
    i = np.flatnonzero(e < fraction * e[0])
    return float(times[int(i[0])]) if i.size else math.nan


def jitter_rms(times: Sequence[float], positions: Sequence[float] | np.ndarray,
               window: float = JITTER_WINDOW, target: float = 0.0) -> float:
    """RMS error [m] of the position around ``target`` over the last ``window`` s.

    ``times`` [s] uniformly spaced; the last round(window / dt) + 1 samples (the
    whole run if it is shorter).
    """
    x = np.asarray(positions, dtype=float) - target
    if x.size == 0:
        return math.nan
    dt = float(times[1]) - float(times[0]) if x.size > 1 else math.inf
    n = max(1, min(x.size, int(round(window / dt)) + 1)) if math.isfinite(dt) else 1
    tail = x[-n:]
    return float(np.sqrt(np.mean(tail**2)))


def trajectory_metrics(times: Sequence[float], positions: Sequence[float] | np.ndarray,
                       target: float = 0.0, window: float = JITTER_WINDOW) -> dict[str, float]:
    """What a position trajectory shows besides its settling time (``times`` in s, positions in m).

    ``overshoot`` [m] (:func:`overshoot`), ``time_to_half`` [s] (first time the error
    is below half the initial one, :func:`time_to_fraction`; NaN if never) and
    ``jitter_rms`` [m] (RMS error over the last ``window`` s, :func:`jitter_rms`).
    """
    return {
        "overshoot": overshoot(positions, target),
        "time_to_half": time_to_fraction(times, positions, 0.5, target),
        "jitter_rms": jitter_rms(times, positions, window, target),
    }


def combine_loops(per: dict[str, dict], links: tuple[str, ...] = ("uplink", "downlink")
                  ) -> dict[str, object]:
    """The totals of several loops' summaries (``per``: name -> summary), with them under
    ``loops``: rounds and lost rounds summed, the pooled and the worst loss rate, P1
    statuses and packets per link summed."""
    first = next(iter(per.values()))
    rounds = sum(s["rounds"] for s in per.values())
    lost = sum(s["rounds_lost"] for s in per.values())
    status: dict[str, int] = {}
    for s in per.values():
        for k, v in s["p1_status"].items():
            status[k] = status.get(k, 0) + v
    rates = [s["loss_rate"] for s in per.values()
             if s["loss_rate"] is not None and not math.isnan(s["loss_rate"])]
    return {
        "mode": first["mode"],
        "seed": first["seed"],
        "duration": first["duration"],
        "n_loops": len(per),
        "rounds": rounds,
        "rounds_lost": lost,
        "loss_rate": lost / rounds if rounds else math.nan,
        "loss_rate_worst": max(rates) if rates else math.nan,
        "p1_status": status,
        "packets": {k: sum(s["packets"][k] for s in per.values()) for k in links},
        "loops": per,
    }
