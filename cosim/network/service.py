"""Per-frame service of one link, reproducible by frame index (counter-based draws).

Units: bits per frame; a frame is ``n = blocklength`` channel uses and lasts
``T_f = n / W`` seconds at bandwidth ``W`` Hz; ``snr`` is linear.

Frames draw their gains and decoding errors from the counter-based streams of
:mod:`cosim.network.counter` (whose docstring defines the streams: the
contract a second engine follows to regenerate the very same frames), frame
``k`` being index ``k`` of each stream: a pure function of (stream key, k),
drawn only for the frames asked for.

Bits served by frame ``k`` (gain ``g_k``, uniform ``u_k``):

- ``"fbl"``: ``S_k = n fbl_rate(snr g_k, n, e)`` if ``u_k >= e`` else 0
  (decoding error: the frame is lost and the bits stay queued);
- ``"shannon"``: ``S_k = n log2(1 + snr g_k)``, no decoding errors;
- ``"paper"``: ``S = paper_rate(W, snr, n, e) * n / W`` for every frame
  (the paper's eq. 6 times ``T_f``; fading and errors ignored), so it needs
  the bandwidth ``W``.

This module is the one implementation of frame bits: the SimPy link reads
the frames a packet needs, in short windows from its first frame on
(:meth:`FrameService.finish_frame`), the vector queues read chosen frames
(:meth:`FrameService.bits_at`), and a frame's bits depend only on its index,
never on how it was read. See ``docs/model.md`` section 3.4. (The vector engine's
compiled queue, :mod:`cosim.network.frame_kernel`, computes them again in C, operation
for operation, and is used only where its bits are these, float for float.)
"""

from __future__ import annotations

import math
from bisect import bisect_left
from typing import Any

import numpy as np
from scipy import integrate
from scipy.special import gammaincinv

from cosim.names import FADINGS, RATE_MODELS
from cosim.network.counter import (
    DEFAULT_BLOCK,
    CounterStream,
    as_seed_sequence,
    exponential,
    joint_words_at,
    uniforms_of,
)
from cosim.theory.fbl import LOG2E, paper_rate, qinv, shannon_rate

BIT_TOL = 1e-6
"""Bits: a packet needing at most this many more bits than a frame offers
finishes in that frame (absorbs float rounding of cumulative sums)."""

_LOG2E_SQ = LOG2E**2

NEVER = -1
"""Returned by :meth:`FrameService.finish_frame` when no frame ever serves a bit."""

WINDOW_BUSY = 4096
"""Frames: the largest window opened where the previous one ended (a busy period goes on)."""

WINDOW_MAX = 1 << 16
"""Frames: the largest search window (a search needing more opens several)."""

_NEAR = 16
"""Frames: a search looks this far from its first frame before bisecting the rest."""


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
    ``"awgn"``, errors for ``"fbl"``); ``block_size`` is accepted and ignored
    (the streams have no blocks).

    :attr:`lookahead` (frames, class default 4096) is drawn past each fresh
    search window of :meth:`finish_frame`: a pure cost knob (frame bits are a
    function of the frame index, so results never depend on it); 0 draws only
    the frames that serve bits, more lets nearby packets share one draw. A
    numpy draw costs about 11 us of calls plus about 4 ns per frame, so 4096
    frames per fresh window is the SimPy link's cheapest setting at light and
    heavy load (``tools/bench_link.py --lookahead``); the vector engine draws
    the frames of busy periods only (its compiled queue also a few idle frames
    inside a batch), whatever it is.

    Frame bits do not depend on the bandwidth except for ``"paper"``
    (:attr:`bandwidth_dependent`); methods take ``bandwidth`` (Hz) for it and
    ignore it otherwise.
    """

    lookahead: int = 4096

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
        self._gain_of = exponential
        if fading == "nakagami":
            m = self.nakagami_m

            def gamma(u: np.ndarray) -> np.ndarray:  # Gamma(m, 1/m) by inversion
                g = gammaincinv(m, u)
                g /= m
                return g

            self._gain_of = gamma
        if rate_model != "paper":
            if fading != "awgn":
                self._gain = CounterStream(as_seed_sequence(fading_seed, "fading_seed"),
                                           self._gain_of)
            if rate_model == "fbl":
                self._err = CounterStream(as_seed_sequence(error_seed, "error_seed"))
        self._qinv = float(qinv(self.error_prob))
        # Bits of an error-free frame at g = 1 (awgn) decide whether anything is ever served.
        self._awgn_bits = float(n * self._rate(np.array([self.snr]))[0])
        # The SimPy link's search window: cumulative bits of frames _w0, _w0 + 1, ...
        self._w0 = 0
        self._wcum: memoryview | list[float] = []
        self._wbw: float | None = None
        self._mean: float | None = None  # mean_bits, for the window estimate

    @property
    def stream_keys(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Philox keys (two uint64 words each) of the fading and the decoding-error streams,
        None for a stream the service does not draw (awgn; no errors unless ``"fbl"``)."""
        return (None if self._gain is None else self._gain.key,
                None if self._err is None else self._err.key)

    # -- per-frame quantities ---------------------------------------------------------------

    def _rate(self, snr: np.ndarray) -> np.ndarray:
        """Rate [bit per channel use] at linear SNRs ``snr`` (float64 array; may be overwritten).

        ``"fbl"``: the operations of :func:`cosim.theory.fbl.fbl_rate`, in its
        order, without its argument checks (so the same floats).
        """
        if self.rate_model == "shannon":
            return shannon_rate(snr)
        t = np.add(snr, 1.0)
        v = np.multiply(t, t)  # (1 + snr) ** 2, as numpy's power computes it
        np.divide(1.0, v, out=v)
        np.subtract(1.0, v, out=v)
        np.multiply(v, _LOG2E_SQ, out=v)
        np.divide(v, self._n, out=v)
        np.sqrt(v, out=v)
        np.multiply(v, self._qinv, out=v)
        np.log2(t, out=t)
        np.subtract(t, v, out=t)
        return np.maximum(t, 0.0, out=t)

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

    def _bits_of(self, ug: np.ndarray | None, ue: np.ndarray | None, size: int) -> np.ndarray:
        """Frame bits from fading uniforms ``ug`` (None: g = 1) and error uniforms ``ue``.

        The one computation of frame bits (both engines): ``ug`` (contiguous,
        overwritten) becomes ``snr g`` with ``g`` the stream's gain, exactly
        ``snr * gains()``; ``ue`` None means no decoding errors.
        """
        if ug is None:
            bits = np.full(size, self._awgn_bits)
        else:
            if self.fading == "rayleigh":  # snr g = snr (-log1p(-u)) = log1p(-u) (-snr), exactly
                np.negative(ug, out=ug)
                np.log1p(ug, out=ug)
                ug *= -self.snr
            else:
                ug = self._gain_of(ug)
                ug *= self.snr
            bits = self._rate(ug)
            bits *= self._n
        if ue is not None:
            np.copyto(bits, 0.0, where=ue < self.error_prob)
        return bits

    def bits(self, k0: int, k1: int, bandwidth: float | None = None) -> np.ndarray:
        """Bits served by frames ``[k0, k1)`` (float64 array; 0 for a decoding error)."""
        size = _length(k0, k1)
        if self.rate_model == "paper":
            return np.full(size, self.paper_frame_bits(bandwidth))
        if size == 0:
            return np.empty(0)
        ug = None if self._gain is None else self._gain.fresh(k0, size)
        ue = None if self._err is None else self._err.fresh(k0, size)
        return self._bits_of(ug, ue, size)

    def bits_at(self, frames: np.ndarray, bandwidth: float | None = None) -> np.ndarray:
        """Bits served by the given frames (any order, repeats allowed), as :meth:`bits` gives them.

        Only those frames are evaluated (runs of consecutive frames are cheapest; the
        words of a dense set come from its whole span, :func:`joint_words_at`).
        """
        fr = np.asarray(frames, dtype=np.int64).ravel()
        if fr.size and int(fr.min()) < 0:
            raise ValueError("frame indices must be >= 0")
        if self.rate_model == "paper":
            return np.full(fr.size, self.paper_frame_bits(bandwidth))
        if fr.size == 0:
            return np.empty(0)
        streams = [st for st in (self._gain, self._err) if st is not None]
        if not streams:
            return self._bits_of(None, None, fr.size)
        u = uniforms_of(joint_words_at(streams, fr))  # one row per stream, contiguous
        ug = None if self._gain is None else u[0]
        ue = None if self._err is None else u[-1]
        return self._bits_of(ug, ue, fr.size)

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

    def serves(self, bandwidth: float | None = None) -> bool:
        """False when no frame can ever serve a bit (zero rate), so a search would not end."""
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth) > 0.0
        if self._gain is None:
            return self._awgn_bits > 0.0
        # A gain above 50 has probability below 1e-10 under both fading laws (m >= 0.5).
        return float(self._rate(np.array([self.snr * 50.0]))[0]) > 0.0

    def _open_window(self, k0: int, frames: int, bandwidth: float | None) -> memoryview:
        """Make frames ``[k0, k0 + frames)`` the search window; its inclusive cumulative bits.

        A memoryview of the float64 sums: indexing it gives Python floats, so the
        search bisects it directly and no frame pays for a conversion to a list.
        """
        self._w0 = k0
        if self.bandwidth_dependent:
            self._wbw = bandwidth
            bits = self.bits(k0, k0 + frames, bandwidth)
        else:
            bits = self._bits_of(None if self._gain is None else self._gain.fresh(k0, frames),
                                 None if self._err is None else self._err.fresh(k0, frames),
                                 frames)
        self._wcum = cum = memoryview(bits.cumsum())
        return cum

    def finish_frame(
        self, k_start: int, need: float, bandwidth: float | None = None
    ) -> tuple[int, float]:
        """Where ``need`` bits served from the start of frame ``k_start`` on are complete.

        Returns ``(k, left)``: ``k`` is the first frame >= ``k_start`` with
        ``sum(S_j, j = k_start..k) >= need - BIT_TOL`` and ``left`` (>= 0) the
        bits of frame ``k`` still unused after them; ``(NEVER, 0.0)`` if no
        frame ever serves a bit. Only frames from ``k_start`` on are drawn, in
        a window of about 1.25 times the mean frames ``need`` takes; the next
        search reuses it if it starts inside it; a search that runs past its
        end, or starts right at its end (a busy period going on), opens the
        following window twice as long.
        """
        cum = self._wcum
        j = k_start - self._w0
        if not (0 <= j < len(cum)) or (self.bandwidth_dependent and bandwidth != self._wbw):
            frames = self._window_frames(need, bandwidth)
            if j == len(cum) and cum:  # the busy period goes on: grow the window
                frames = max(frames, min(2 * len(cum), WINDOW_BUSY))
            cum = self._open_window(k_start, frames, bandwidth)
            j = 0
        target = (cum[j - 1] if j else 0.0) + need
        while True:
            x, n = target - BIT_TOL, len(cum)
            if cum[j] >= x:  # about half the packets finish in their first frame
                i = j
            else:  # most of the others within a few frames
                near = j + _NEAR if j + _NEAR < n else n
                i = bisect_left(cum, x, j + 1, near)
                if i == near < n:
                    i = bisect_left(cum, x, near, n)
            if i < n:
                left = cum[i] - target
                return self._w0 + i, (left if left > 0.0 else 0.0)
            if cum[-1] == (cum[j - 1] if j else 0.0) and not self.serves(bandwidth):
                return NEVER, 0.0
            target -= cum[-1]
            k_next = self._w0 + len(cum)
            cum = self._open_window(k_next, min(2 * len(cum), WINDOW_MAX), bandwidth)
            j = 0

    def _window_frames(self, need: float, bandwidth: float | None) -> int:
        """Frames of a fresh search window for ``need`` bits: 1.25 times the mean need, plus 2."""
        if self._mean is None or self.bandwidth_dependent:
            self._mean = self.mean_bits(bandwidth)
        est = 1.25 * need / self._mean if self._mean > 0.0 else 0.0
        return 2 + self.lookahead + (math.ceil(est) if est < WINDOW_MAX else WINDOW_MAX)

    # -- summaries ---------------------------------------------------------------------------

    def rough_mean_bits(self, bandwidth: float | None = None) -> float:
        """E[S] [bits per frame] on a 64-point quantile grid of the gain law (about 0.1 ms).

        A cost-tuning estimate (how many frames to evaluate at once), never a result:
        :meth:`mean_bits` integrates properly.
        """
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth)
        ok = (1.0 - self.error_prob) if self.rate_model == "fbl" else 1.0
        if self._gain is None:
            return ok * self._awgn_bits
        grid = (np.arange(64) + 0.5) / 64.0
        return ok * float(self._bits_of(grid, None, 64).mean())

    def mean_bits(self, bandwidth: float | None = None) -> float:
        """Expected bits per frame E[S] (numerical integration over the gain law).

        A pure function of the link's parameters, so the integral (about 16 ms) is
        kept per process for the next link with the same ones (each replication of
        a Monte Carlo worker, each run of a benchmark): the same float either way.
        """
        if self.rate_model == "paper":
            return self.paper_frame_bits(bandwidth)
        ok = (1.0 - self.error_prob) if self.rate_model == "fbl" else 1.0
        if self.fading == "awgn":
            return ok * self._awgn_bits
        key = (self.rate_model, self.fading, self.nakagami_m, self.snr, self._n,
               self.error_prob)
        val = _MEAN_BITS.get(key)
        if val is None:
            if len(_MEAN_BITS) >= 1024:
                _MEAN_BITS.clear()
            val = _MEAN_BITS[key] = self._integrate_mean_bits(ok)
        return val

    def _integrate_mean_bits(self, ok: float) -> float:
        """:meth:`mean_bits` of a fading link, integrated (quad over the gain's pdf)."""
        if self.fading == "rayleigh":
            pdf = lambda g: math.exp(-g)  # noqa: E731
        else:
            m = self.nakagami_m
            c = m**m / math.gamma(m)
            pdf = lambda g: c * g ** (m - 1.0) * math.exp(-m * g)  # noqa: E731
        f = lambda g: self._n * float(self._rate(np.array([self.snr * g]))[0]) * pdf(g)  # noqa: E731
        val, _ = integrate.quad(f, 0.0, np.inf, limit=200)
        return ok * val


_MEAN_BITS: dict[tuple[Any, ...], float] = {}
"""E[S] of fading links already integrated in this process, by their parameters."""


def _length(k0: int, k1: int) -> int:
    if k0 < 0 or k1 < k0:
        raise ValueError(f"need 0 <= k0 <= k1, got [{k0}, {k1})")
    return int(k1) - int(k0)


def server_stream(kind: str, mu: float | None, rate: float | None,
                  seed: np.random.SeedSequence | int | None,
                  block_size: int = DEFAULT_BLOCK) -> CounterStream | None:
    """Checked parameters and service-time stream of a verification server.

    ``"exponential"`` (``mu`` packets/s): Exp(1) draws indexed by packet
    ``seq`` (divide by mu; ``block_size`` is ignored); ``"deterministic"``
    (``rate`` bit/s): no stream.
    """
    if kind == "exponential":
        if mu is None or not (mu > 0 and math.isfinite(mu)):
            raise ValueError("service 'exponential' needs mu > 0 (packets/s)")
        return CounterStream(as_seed_sequence(seed, "seed"), exponential)
    if kind == "deterministic":
        if rate is None or not (rate > 0 and math.isfinite(rate)):
            raise ValueError("service 'deterministic' needs rate > 0 (bit/s)")
        return None
    raise ValueError(f"server kind must be 'exponential' or 'deterministic', got {kind!r}")
