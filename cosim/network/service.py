"""Per-frame service of one link, reproducible by frame index (counter-based draws).

Units: bits per frame; a frame is ``n = blocklength`` channel uses and lasts
``T_f = n / W`` seconds at bandwidth ``W`` Hz; ``snr`` is linear.

Frames draw their gains and decoding errors from the counter-based streams of
:mod:`cosim.network.counter` (whose docstring defines the streams: the
contract a second engine follows to regenerate the very same frames), frame
``k`` being index ``k`` of each stream.

Bits served by frame ``k`` (gain ``g_k``, uniform ``u_k``):

- ``"fbl"``: ``S_k = n fbl_rate(snr g_k, n, e)`` if ``u_k >= e`` else 0
  (decoding error: the frame is lost and the bits stay queued);
- ``"shannon"``: ``S_k = n log2(1 + snr g_k)``, no decoding errors;
- ``"paper"``: ``S = paper_rate(W, snr, n, e) * n / W`` for every frame
  (the paper's eq. 6 times ``T_f``; fading and errors ignored), so it needs
  the bandwidth ``W``.

This module is the one implementation of frame bits: the SimPy link reads
frames by range and bisection (:meth:`FrameService.finish_frame`), the vector
queues read chosen frames (:meth:`FrameService.bits_at`), and a frame's bits
depend only on its index, never on how it was read. See ``docs/model.md``.
"""

from __future__ import annotations

import math
from bisect import bisect_left

import numpy as np
from scipy import integrate

from cosim.names import FADINGS, RATE_MODELS
from cosim.network.counter import DEFAULT_BLOCK, BlockRuns, CounterStream, as_seed_sequence, gather
from cosim.theory.fbl import fbl_rate, paper_rate, shannon_rate

BIT_TOL = 1e-6
"""Bits: a packet needing at most this many more bits than a frame offers
finishes in that frame (absorbs float rounding of cumulative sums)."""

NEVER = -1
"""Returned by :meth:`FrameService.finish_frame` when no frame ever serves a bit."""


def check_deadline(deadline: float) -> float:
    """A link's relative deadline [s] as a float: ``d >= 0``, or inf for none.

    The one domain of every link of both engines (SimPy links and vector
    queues). ``d = 0`` is allowed: every packet then misses its deadline.
    Negative or NaN: ValueError.
    """
    d = float(deadline)
    if not d >= 0:
        raise ValueError(f"deadline must be >= 0 s or inf, got {d!r}")
    return d


class FrameService:
    """Bits served by each frame k of one link, reproducible by frame index.

    Parameters: ``snr`` (linear, >= 0), ``blocklength`` n (channel uses per
    frame, >= 1), ``error_prob`` e in (0, 1), ``fading`` in
    :data:`FADINGS`, ``nakagami_m`` (>= 0.5), ``rate_model`` in
    :data:`RATE_MODELS`, ``fading_seed`` / ``error_seed`` (SeedSequence or
    int; each required only when its stream is used: fading unless
    ``"awgn"``, errors for ``"fbl"``), ``block_size`` frames per block.

    Frame bits do not depend on the bandwidth except for ``"paper"``
    (:attr:`bandwidth_dependent`); methods take ``bandwidth`` (Hz) for it and
    ignore it otherwise.
    """

    def __init__(
        self,
        snr: float,
        blocklength: int,
        error_prob: float = 1e-3,
        *,
        fading: str = "rayleigh",
        nakagami_m: float = 1.0,
        rate_model: str = "fbl",
        fading_seed: np.random.SeedSequence | int | None = None,
        error_seed: np.random.SeedSequence | int | None = None,
        block_size: int = DEFAULT_BLOCK,
    ) -> None:
        if fading not in FADINGS:
            raise ValueError(f"fading must be one of {FADINGS}, got {fading!r}")
        if rate_model not in RATE_MODELS:
            raise ValueError(f"rate_model must be one of {RATE_MODELS}, got {rate_model!r}")
        if not (math.isfinite(snr) and snr >= 0):
            raise ValueError("snr must be a finite linear SNR >= 0")
        if not (blocklength >= 1 and math.isfinite(blocklength)):
            raise ValueError("blocklength must be >= 1 channel use")
        if not 0.0 < error_prob < 1.0:
            raise ValueError("error_prob must be a probability in (0, 1)")
        if fading == "nakagami" and not nakagami_m >= 0.5:
            raise ValueError("nakagami_m must be >= 0.5")
        self.snr = float(snr)
        self.blocklength = blocklength
        self.error_prob = float(error_prob)
        self.fading = fading
        self.nakagami_m = float(nakagami_m)
        self.rate_model = rate_model
        self.block_size = int(block_size)
        self.bandwidth_dependent = rate_model == "paper"
        n = float(blocklength)
        self._n = n

        self._gain: CounterStream | None = None
        self._err: CounterStream | None = None
        if rate_model != "paper":
            if fading == "rayleigh":
                self._gain = CounterStream(
                    as_seed_sequence(fading_seed, "fading_seed"),
                    lambda rng, size: rng.standard_exponential(size),
                    block_size,
                )
            elif fading == "nakagami":
                m = self.nakagami_m
                self._gain = CounterStream(
                    as_seed_sequence(fading_seed, "fading_seed"),
                    lambda rng, size: rng.gamma(m, 1.0 / m, size),
                    block_size,
                )
            if rate_model == "fbl":
                self._err = CounterStream(
                    as_seed_sequence(error_seed, "error_seed"),
                    lambda rng, size: rng.random(size),
                    block_size,
                )
        # Bits of an error-free frame at g = 1 (awgn) decide whether anything is ever served.
        self._awgn_bits = float(n * self._rate(np.array(self.snr)))
        self._cum_cache: dict[tuple[int, float | None], list[float]] = {}

    # -- per-frame quantities ---------------------------------------------------------------

    def _rate(self, snr: np.ndarray) -> np.ndarray:
        if self.rate_model == "shannon":
            return shannon_rate(snr)
        return fbl_rate(snr, self._n, self.error_prob)

    def paper_frame_bits(self, bandwidth: float) -> float:
        """Bits per frame of ``rate_model = "paper"``: ``paper_rate(W, snr, n, e) * n / W``."""
        if bandwidth is None or not bandwidth > 0:
            raise ValueError("rate_model 'paper' needs a bandwidth > 0 Hz")
        r = paper_rate(bandwidth, self.snr, self._n, self.error_prob)
        return float(r) * self._n / float(bandwidth)

    def frame_duration(self, bandwidth: float) -> float:
        """Frame duration ``T_f = n / W`` [s]."""
        return self._n / float(bandwidth)

    def gains(self, k0: int, k1: int) -> np.ndarray:
        """Power gains g_k of frames ``[k0, k1)`` (ones for awgn and ``"paper"``)."""
        if self._gain is None:
            return np.ones(_length(k0, k1))
        return self._gain.values(k0, k1)

    def uniforms(self, k0: int, k1: int) -> np.ndarray:
        """Decoding-error uniforms u_k of frames ``[k0, k1)`` (frame lost iff u_k < e; fbl only)."""
        if self._err is None:
            raise ValueError(f"rate_model {self.rate_model!r} draws no decoding errors")
        return self._err.values(k0, k1)

    def _block_bits(self, b: int, bandwidth: float | None) -> np.ndarray:
        size = self.block_size
        if self.rate_model == "paper":
            return np.full(size, self.paper_frame_bits(bandwidth))
        if self._gain is None:
            bits = np.full(size, self._awgn_bits)
        else:
            bits = self._n * self._rate(self.snr * self._gain.block(b))
        if self._err is not None:
            bits = np.where(self._err.block(b) >= self.error_prob, bits, 0.0)
        return bits

    def bits(self, k0: int, k1: int, bandwidth: float | None = None) -> np.ndarray:
        """Bits served by frames ``[k0, k1)`` (float64 array; 0 for a decoding error)."""
        return gather(lambda b: self._block_bits(b, bandwidth), self.block_size, k0, k1)

    def bits_at(self, frames: np.ndarray, bandwidth: float | None = None) -> np.ndarray:
        """Bits served by the given frames (any order), identical to :meth:`bits` at them.

        The rate is evaluated only at those frames, so frames never asked for
        cost nothing beyond their block's draws. Cheapest when ``frames`` is
        non-decreasing.
        """
        fr = np.asarray(frames, dtype=np.int64).ravel()
        if fr.size and int(fr.min()) < 0:
            raise ValueError("frame indices must be >= 0")
        if self.rate_model == "paper":
            return np.full(fr.size, self.paper_frame_bits(bandwidth))
        if fr.size == 0:
            return np.empty(0)
        if self._gain is None and self._err is None:
            return np.full(fr.size, self._awgn_bits)
        if fr.size > 1 and bool((fr[1:] < fr[:-1]).any()):
            order = np.argsort(fr, kind="stable")
            out = np.empty(fr.size)
            out[order] = self.bits_at(fr[order], bandwidth)
            return out
        runs = BlockRuns(fr, self.block_size)  # the streams share the block size
        if self._gain is not None:
            bits = self._n * self._rate(self.snr * self._gain._at_sorted(fr, runs))
        else:
            bits = np.full(fr.size, self._awgn_bits)
        if self._err is not None:
            bits = np.where(self._err._at_sorted(fr, runs) >= self.error_prob, bits, 0.0)
        return bits

    def nominal_bits(self, bandwidth: float | None = None) -> float:
        """Bits of an error-free frame at gain 1 (``"paper"``: its constant frame bits)."""
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth)
        return self._awgn_bits

    def cumulative_bits(self, k0: int, k1: int, bandwidth: float | None = None) -> np.ndarray:
        """Inclusive cumulative sum of :meth:`bits`: entry i = bits of frames k0..k0+i.

        ``k0 + numpy.searchsorted(c, x)`` is the first frame by whose end the
        frames from ``k0`` on have served at least ``x`` bits (``k1`` if none).
        """
        return np.cumsum(self.bits(k0, k1, bandwidth))

    # -- the link's search ----------------------------------------------------------------------

    def block_cumsum(self, b: int, bandwidth: float | None = None) -> list[float]:
        """Inclusive cumulative bits within block ``b`` as a list of Python floats (cached)."""
        key = (b, bandwidth if self.bandwidth_dependent else None)
        cum = self._cum_cache.get(key)
        if cum is None:
            if self.rate_model == "paper":
                s = self.paper_frame_bits(bandwidth)
                cum = (s * np.arange(1, self.block_size + 1, dtype=float)).tolist()
            else:
                cum = np.cumsum(self._block_bits(b, bandwidth)).tolist()
            if len(self._cum_cache) >= 4:
                self._cum_cache.pop(next(iter(self._cum_cache)))
            self._cum_cache[key] = cum
        return cum

    def serves(self, bandwidth: float | None = None) -> bool:
        """False when no frame can ever serve a bit (zero rate), so a search would not end."""
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth) > 0.0
        if self._gain is None:
            return self._awgn_bits > 0.0
        # A gain above 50 has probability below 1e-10 under both fading laws (m >= 0.5).
        return float(self._rate(np.array(self.snr * 50.0))) > 0.0

    def finish_frame(
        self, k_start: int, need: float, bandwidth: float | None = None
    ) -> tuple[int, float]:
        """Where ``need`` bits served from the start of frame ``k_start`` on are complete.

        Returns ``(k, left)``: ``k`` is the first frame >= ``k_start`` with
        ``sum(S_j, j = k_start..k) >= need - BIT_TOL`` and ``left`` (>= 0) the
        bits of frame ``k`` still unused after them; ``(NEVER, 0.0)`` if no
        frame ever serves a bit. Cost: one bisection per block crossed.
        """
        size = self.block_size
        b, j = divmod(k_start, size)
        cum = self.block_cumsum(b, bandwidth)
        target = (cum[j - 1] if j else 0.0) + need
        while True:
            i = bisect_left(cum, target - BIT_TOL, j)
            if i < size:
                left = cum[i] - target
                return b * size + i, (left if left > 0.0 else 0.0)
            if cum[-1] == 0.0 and not self.serves(bandwidth):
                return NEVER, 0.0
            target -= cum[-1]
            b += 1
            j = 0
            cum = self.block_cumsum(b, bandwidth)

    # -- summaries ---------------------------------------------------------------------------

    def mean_bits(self, bandwidth: float | None = None) -> float:
        """Expected bits per frame E[S] (numerical integration over the gain law)."""
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth)
        ok = (1.0 - self.error_prob) if self.rate_model == "fbl" else 1.0
        if self.fading == "awgn":
            return ok * self._awgn_bits
        if self.fading == "rayleigh":
            pdf = lambda g: math.exp(-g)  # noqa: E731
        else:
            m = self.nakagami_m
            c = m**m / math.gamma(m)
            pdf = lambda g: c * g ** (m - 1.0) * math.exp(-m * g)  # noqa: E731
        f = lambda g: self._n * float(self._rate(np.array(self.snr * g))) * pdf(g)  # noqa: E731
        val, _ = integrate.quad(f, 0.0, np.inf, limit=200)
        return ok * val


def _length(k0: int, k1: int) -> int:
    if k0 < 0 or k1 < k0:
        raise ValueError(f"need 0 <= k0 <= k1, got [{k0}, {k1})")
    return int(k1) - int(k0)


def server_stream(kind: str, mu: float | None, rate: float | None,
                  seed: np.random.SeedSequence | int | None,
                  block_size: int = DEFAULT_BLOCK) -> CounterStream | None:
    """Checked parameters and service-time stream of a verification server.

    ``"exponential"`` (``mu`` packets/s): Exp(1) draws indexed by packet
    ``seq`` (divide by mu); ``"deterministic"`` (``rate`` bit/s): no stream.
    """
    if kind == "exponential":
        if mu is None or not (mu > 0 and math.isfinite(mu)):
            raise ValueError("service 'exponential' needs mu > 0 (packets/s)")
        return CounterStream(as_seed_sequence(seed, "seed"),
                             lambda rng, n: rng.standard_exponential(n), block_size)
    if kind == "deterministic":
        if rate is None or not (rate > 0 and math.isfinite(rate)):
            raise ValueError("service 'deterministic' needs rate > 0 (bit/s)")
        return None
    raise ValueError(f"server kind must be 'exponential' or 'deterministic', got {kind!r}")
