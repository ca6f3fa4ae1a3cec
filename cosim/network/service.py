"""Per-frame service of one link, reproducible by frame index (counter-based draws).

Units: bits per frame; a frame is ``n = blocklength`` channel uses and lasts
``T_f = n / W`` seconds at bandwidth ``W`` Hz; ``snr`` is linear.

Stream definition (the contract a second engine follows to regenerate the very
same frames). A stream is a :class:`numpy.random.SeedSequence` ``s`` and a
block size ``B`` (default :data:`DEFAULT_BLOCK`). Its Philox key is
``s.generate_state(2, numpy.uint64)``. Block ``b`` holds the values of
indices ``[b*B, (b+1)*B)`` and is drawn, in one call, by::

    rng = numpy.random.Generator(numpy.random.Philox(key=key, counter=b << 128))
    values = draw(rng, B)

The block index sits in the upper 128 bits of Philox's 256-bit counter, which
it increments from the low word as it draws, so blocks never overlap. The
draws are: fading ``"rayleigh"``: ``rng.standard_exponential(B)`` (g ~
Exp(1)); ``"nakagami"``: ``rng.gamma(m, 1/m, B)``; ``"awgn"``: none (g = 1);
decoding errors: ``rng.random(B)`` (u ~ U[0, 1)); exponential service times
(:class:`cosim.network.link.ServerLink`): ``rng.standard_exponential(B)``
indexed by packet ``seq``.

Bits served by frame ``k`` (gain ``g_k``, uniform ``u_k``):

- ``"fbl"``: ``S_k = n fbl_rate(snr g_k, n, e)`` if ``u_k >= e`` else 0
  (decoding error: the frame is lost and the bits stay queued);
- ``"shannon"``: ``S_k = n log2(1 + snr g_k)``, no decoding errors;
- ``"paper"``: ``S = paper_rate(W, snr, n, e) * n / W`` for every frame
  (the paper's eq. 6 times ``T_f``; fading and errors ignored), so it needs
  the bandwidth ``W``.

This module is the one implementation of the contract: the SimPy link reads
frames by range and bisection (:meth:`FrameService.finish_frame`), the vector
queues read chosen frames (:meth:`FrameService.bits_at`), and a frame's bits
depend only on its index, never on how it was read. See ``docs/model.md``.
The module is one concept, that contract (its streams, the bits they give
and the deadline domain of the links that consume them), hence its length.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Callable

import numpy as np
from scipy import integrate

from cosim.theory.capacity import FADINGS, RATE_MODELS
from cosim.theory.fbl import fbl_rate, paper_rate, shannon_rate

DEFAULT_BLOCK = 4096
"""Frames (or packets) per counter block."""

BIT_TOL = 1e-6
"""Bits: a packet needing at most this many more bits than a frame offers
finishes in that frame (absorbs float rounding of cumulative sums)."""

NEVER = -1
"""Returned by :meth:`FrameService.finish_frame` when no frame ever serves a bit."""

Draw = Callable[[np.random.Generator, int], np.ndarray]


def as_seed_sequence(
    seed: np.random.SeedSequence | int | None, what: str
) -> np.random.SeedSequence:
    """``seed`` as a SeedSequence (an int is its entropy); ValueError if None."""
    if seed is None:
        raise ValueError(f"{what} is required (a numpy SeedSequence or an int)")
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        return np.random.SeedSequence(int(seed))
    raise ValueError(f"{what} must be a numpy SeedSequence or an int, got {seed!r}")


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


class CounterStream:
    """Values indexed by a counter k = 0, 1, ..., drawn in Philox blocks keyed by block index.

    ``draw(rng, size)`` returns ``size`` float64 values; see the module
    docstring for the exact block construction. Any set of indices can be
    read (:meth:`at`, :meth:`values`, :meth:`value`); a value depends only on
    its index, never on the order or grouping of the reads.
    """

    __slots__ = ("_key", "_draw", "block_size", "_cache", "_cache_max", "_bitgen", "_gen")

    def __init__(
        self,
        seed: np.random.SeedSequence | int,
        draw: Draw,
        block_size: int = DEFAULT_BLOCK,
        cache_blocks: int = 8,
    ) -> None:
        if int(block_size) != block_size or block_size < 1:
            raise ValueError("block_size must be a positive integer")
        self._key = as_seed_sequence(seed, "seed").generate_state(2, np.uint64)
        self._key.setflags(write=False)
        self._draw = draw
        self.block_size = int(block_size)
        self._cache: dict[int, np.ndarray] = {}
        self._cache_max = max(1, int(cache_blocks))
        # One Philox repositioned per block (cheaper than building one); same draws as generator(b).
        self._bitgen = np.random.Philox(key=self._key)
        self._gen = np.random.Generator(self._bitgen)

    @property
    def key(self) -> np.ndarray:
        """The Philox key (two uint64 words, read-only) derived from the seed."""
        return self._key

    def generator(self, b: int) -> np.random.Generator:
        """The generator of block ``b`` (fresh, positioned at the block's first draw)."""
        return np.random.Generator(np.random.Philox(key=self._key, counter=int(b) << 128))

    def block(self, b: int) -> np.ndarray:
        """Values of indices ``[b*B, (b+1)*B)`` (read-only array, cached)."""
        vals = self._cache.get(b)
        if vals is None:
            b = int(b)
            if b < 0:
                raise ValueError("block index must be >= 0")
            # The state of Philox(key, counter=b << 128) before its first draw.
            self._bitgen.state = {
                "bit_generator": "Philox",
                "state": {"counter": np.array([0, 0, b & 0xFFFFFFFFFFFFFFFF, b >> 64],
                                              dtype=np.uint64), "key": self._key},
                "buffer": np.zeros(4, dtype=np.uint64), "buffer_pos": 4,
                "has_uint32": 0, "uinteger": 0}
            vals = np.asarray(self._draw(self._gen, self.block_size), dtype=float)
            vals.setflags(write=False)
            if len(self._cache) >= self._cache_max:
                self._cache.pop(next(iter(self._cache)))
            self._cache[b] = vals
        return vals

    def values(self, k0: int, k1: int) -> np.ndarray:
        """Values of indices ``[k0, k1)`` as a new float64 array."""
        return _gather(self.block, self.block_size, k0, k1)

    def value(self, k: int) -> float:
        """Value of index ``k`` as a Python float."""
        b, j = divmod(k, self.block_size)
        return float(self.block(b)[j])

    def at(self, indices: np.ndarray) -> np.ndarray:
        """Values of the given indices (any order, repeats allowed) as a new float64 array.

        Identical to reading them one by one with :meth:`value`; cheapest when
        ``indices`` is non-decreasing (one slice per block touched).
        """
        idx = np.asarray(indices, dtype=np.int64).ravel()
        if idx.size == 0:
            return np.empty(0)
        if int(idx.min()) < 0:
            raise ValueError("indices must be >= 0")
        if idx.size > 1 and bool((idx[1:] < idx[:-1]).any()):
            order = np.argsort(idx, kind="stable")
            out = np.empty(idx.size)
            out[order] = self._at_sorted(idx[order], _BlockRuns(idx[order], self.block_size))
            return out
        return self._at_sorted(idx, _BlockRuns(idx, self.block_size))

    def _at_sorted(self, idx: np.ndarray, runs: _BlockRuns) -> np.ndarray:
        """Values at non-decreasing ``idx`` split into per-block ``runs``."""
        out = np.empty(idx.size)
        size = self.block_size
        for b, s, e in zip(runs.blocks, runs.starts, runs.ends, strict=True):
            out[s:e] = self.block(b)[idx[s:e] - b * size]
        return out


class _BlockRuns:
    """Runs of non-decreasing indices that fall in one block: ``idx[starts[i]:ends[i]]``."""

    __slots__ = ("blocks", "starts", "ends")

    def __init__(self, idx: np.ndarray, size: int) -> None:
        blk = idx // size
        cut = np.flatnonzero(blk[1:] != blk[:-1]) + 1
        self.starts = [0, *cut.tolist()]
        self.ends = [*cut.tolist(), int(idx.size)]
        self.blocks = blk[self.starts].tolist()


def _gather(block: Callable[[int], np.ndarray], size: int, k0: int, k1: int) -> np.ndarray:
    """Concatenate ``block(b)`` slices covering indices ``[k0, k1)``."""
    k0, k1 = int(k0), int(k1)
    if k0 < 0 or k1 < k0:
        raise ValueError(f"need 0 <= k0 <= k1, got [{k0}, {k1})")
    out = np.empty(k1 - k0)
    pos = k0
    while pos < k1:
        b, j = divmod(pos, size)
        take = min(size - j, k1 - pos)
        out[pos - k0 : pos - k0 + take] = block(b)[j : j + take]
        pos += take
    return out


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
        return _gather(lambda b: self._block_bits(b, bandwidth), self.block_size, k0, k1)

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
        runs = _BlockRuns(fr, self.block_size)  # the streams share the block size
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

    def check_seeds(
        self,
        fading_seed: np.random.SeedSequence | int | None = None,
        error_seed: np.random.SeedSequence | int | None = None,
    ) -> None:
        """ValueError unless each seed given is the one its stream was built with.

        A seed of a stream this service does not draw (or None) is not checked.
        """
        for what, seed, stream in (("fading_seed", fading_seed, self._gain),
                                   ("error_seed", error_seed, self._err)):
            if seed is None or stream is None:
                continue
            key = as_seed_sequence(seed, what).generate_state(2, np.uint64)
            if not np.array_equal(key, stream.key):
                raise ValueError(f"{what} is not the seed this FrameService was built with")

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
