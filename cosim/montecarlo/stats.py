"""Interval estimates and verdicts of the Monte Carlo validation.

* :func:`clopper_pearson`: exact two-sided binomial interval for a probability
  (drop rates, loop loss, Pr{D > d}); counts are pooled over replications.
* :func:`quantile_ci`: distribution-free order-statistic interval for a
  quantile of a pooled sample (delays, cycle times in s).
* :func:`bootstrap_ci`: percentile bootstrap interval of any statistic (used for
  the empirical effective bandwidth and the realised cost), with a fixed seed so
  that a report is reproducible.
* :func:`t_interval`: Student t interval of a mean of a few (nearly) independent
  estimates: batch means, or one estimate per replication.
* :func:`verdict`: "holds" / "violated" / "inconclusive" for one bound.

Caveat, stated in the report: pooling treats packets (or rounds) as
independent trials. Packets of one synchronous batch are not, so the pooled
intervals of per-packet probabilities are narrower than the truth when drops
come in bursts; the replication count is the honest sample size then.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy import stats as _st

CONFIDENCE = 0.95
#: relative tolerance of the comparisons (a measured value equal to the prediction
#: up to rounding is on the safe side)
RTOL = 1e-9

HOLDS, VIOLATED, INCONCLUSIVE = "holds", "violated", "inconclusive"


def clopper_pearson(k: Any, n: Any, confidence: float = CONFIDENCE) -> tuple[Any, Any]:
    """Exact (Clopper-Pearson) two-sided interval for a binomial probability.

    ``k`` successes out of ``n`` trials (ints or arrays, broadcast). Returns
    ``(low, high)``, floats or arrays; ``n = 0`` gives ``(0, 1)``. Agrees with
    ``scipy.stats.binomtest(k, n).proportion_ci(confidence, method="exact")``.
    """
    k_arr = np.asarray(k, dtype=float)
    n_arr = np.asarray(n, dtype=float)
    if np.any(k_arr < 0) or np.any(k_arr > n_arr):
        raise ValueError("need 0 <= k <= n")
    alpha = 1.0 - confidence
    with np.errstate(invalid="ignore", divide="ignore"):
        lo = np.where(k_arr > 0, _st.beta.ppf(alpha / 2, k_arr, n_arr - k_arr + 1), 0.0)
        hi = np.where(k_arr < n_arr, _st.beta.ppf(1 - alpha / 2, k_arr + 1, n_arr - k_arr), 1.0)
    lo = np.where(n_arr > 0, lo, 0.0)
    hi = np.where(n_arr > 0, hi, 1.0)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def proportion(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(k/n, low, high)`` with the Clopper-Pearson interval; NaN estimate when n = 0."""
    lo, hi = clopper_pearson(k, n, confidence)
    return (k / n if n else math.nan), lo, hi


def quantile_ci(sample: Sequence[float] | np.ndarray, q: float,
                confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """Order-statistic interval for the ``q`` quantile of a sample (any unit).

    Returns ``(estimate, low, high)``: the numpy quantile and the order
    statistics x_(l), x_(u) (1-based) with l = F^-1(alpha/2), u = F^-1(1-alpha/2)+1
    for F the Binomial(n, q) distribution, so that Pr{x_(l) <= xi_q <= x_(u)}
    >= confidence. An end that falls outside the sample is -inf / +inf;
    an empty sample gives NaN for all three.
    """
    x = np.sort(np.asarray(sample, dtype=float))
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return math.nan, math.nan, math.nan
    alpha = 1.0 - confidence
    est = float(np.quantile(x, q))
    lo_i = int(_st.binom.ppf(alpha / 2, n, q))  # 1-based index l
    hi_i = int(_st.binom.ppf(1 - alpha / 2, n, q)) + 1
    lo = float(x[lo_i - 1]) if lo_i >= 1 else -math.inf
    hi = float(x[hi_i - 1]) if hi_i <= n else math.inf
    return est, lo, hi


def t_interval(values: Sequence[float] | np.ndarray,
               confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student t interval ``(low, high)`` for the mean of ``values`` (any unit).

    mean +- t_{n-1, 1-alpha/2} s / sqrt(n), s the sample standard deviation:
    the interval of batch means or of one estimate per replication, whose
    values are nearly independent where single samples are not. Fewer than two
    values give ``(nan, nan)``.
    """
    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return math.nan, math.nan
    half = float(_st.t.ppf(0.5 + confidence / 2, v.size - 1)) * float(v.std(ddof=1))
    half /= math.sqrt(v.size)
    mean = float(v.mean())
    return mean - half, mean + half


def bootstrap_ci(data: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray],
                 resamples: int = 1000, confidence: float = CONFIDENCE,
                 seed: int = 12345) -> tuple[float, float, float]:
    """Percentile bootstrap ``(estimate, low, high)`` of ``statistic`` over the rows of ``data``.

    ``statistic`` maps an array of shape (B, n) of resampled rows to B values
    (vectorised) and must also accept shape (1, n) for the estimate. The
    generator is seeded, so the interval is a deterministic function of the data.
    """
    data = np.asarray(data, dtype=float)
    n = data.shape[0]
    if n == 0:
        return math.nan, math.nan, math.nan
    est = float(statistic(data[None, :])[0])
    if n == 1:
        return est, est, est
    rng = np.random.default_rng(seed)
    # resample in chunks of about 2e6 elements: memory stays bounded for any n, and the
    # draws are the same stream as one (resamples, n) draw
    chunk = max(1, min(resamples, int(2_000_000 // n)))
    vals = np.empty(resamples)
    for start in range(0, resamples, chunk):
        rows = min(chunk, resamples - start)
        idx = rng.integers(0, n, size=(rows, n))
        vals[start:start + rows] = np.asarray(statistic(data[idx]), dtype=float)
    alpha = 1.0 - confidence
    lo, hi = np.quantile(vals, [alpha / 2, 1 - alpha / 2])
    return est, float(min(lo, est)), float(max(hi, est))


def verdict(predicted: float, ci_low: float, ci_high: float, sense: str = "upper",
            rtol: float = RTOL) -> str:
    """The verdict of one bound at 95 %.

    ``sense = "upper"`` (the prediction bounds the measured value from above,
    as for every loss, violation, delay and bandwidth bound): "holds" when
    ci_high <= predicted, "violated" when ci_low > predicted. ``"lower"`` (the
    prediction is a floor, as for the stability share): "holds" when ci_low >=
    predicted, "violated" when ci_high < predicted. Anything else, or any NaN,
    is "inconclusive". Comparisons allow a relative tolerance ``rtol``.
    """
    vals = (predicted, ci_low, ci_high)
    if any(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals):
        return INCONCLUSIVE
    tol = rtol * max(abs(predicted), 1e-300)
    if sense == "upper":
        if ci_high <= predicted + tol:
            return HOLDS
        if ci_low > predicted + tol:
            return VIOLATED
        return INCONCLUSIVE
    if sense == "lower":
        if ci_low >= predicted - tol:
            return HOLDS
        if ci_high < predicted - tol:
            return VIOLATED
        return INCONCLUSIVE
    raise ValueError(f"sense must be 'upper' or 'lower', got {sense!r}")


def ratio(measured: float, predicted: float) -> float | None:
    """measured / predicted; None when undefined (0/0 or NaN), inf when only predicted is 0."""
    if measured is None or predicted is None or math.isnan(measured) or math.isnan(predicted):
        return None
    if predicted == 0:
        return None if measured == 0 else math.inf
    return measured / predicted


#: unit of a verdict's predicted and measured values, by bound (the others are probabilities)
VALUE_UNITS = {"departure_eb": "bit/s", "cycle_time_p99": "s"}


def value_unit(bound: str) -> str:
    """The unit of ``bound``'s predicted and measured values ("" for a probability)."""
    return VALUE_UNITS.get(bound, "")


def make_verdict(bound: str, predicted: float, measured: float, ci_low: float, ci_high: float,
                 *, link: str | None = None, at: float | None = None, sense: str = "upper",
                 **extra: Any) -> dict[str, Any]:
    """One verdict record (docs/model.md section 4): bound, link, at, predicted, measured,
    ci_low, ci_high, ratio (measured / predicted), sense and verdict, plus ``extra`` fields."""
    rec: dict[str, Any] = {
        "bound": bound, "link": link, "at": at, "predicted": predicted, "measured": measured,
        "ci_low": ci_low, "ci_high": ci_high, "ratio": ratio(measured, predicted),
        "sense": sense, "verdict": verdict(predicted, ci_low, ci_high, sense),
    }
    rec.update(extra)
    return rec
