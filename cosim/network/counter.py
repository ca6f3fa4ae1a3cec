"""Counter-based random streams: value k is a pure function of (stream key, k), random access.

Units: none of their own; a stream holds float64 values indexed by a
non-negative integer counter (a frame index for the links' gains and
decoding errors, a packet ``seq`` for exponential service times).

Stream definition (the contract a second engine follows to regenerate the very
same values; docs/model.md section 3.4). A stream is a
:class:`numpy.random.SeedSequence` ``s`` and a transform. Its Philox key is
``key = s.generate_state(2, numpy.uint64)``. Index ``k``'s 64-bit word ``w_k``
is output ``k`` of ``numpy.random.Philox(key=key)`` read from its start: word
``k mod 4`` of Philox4x64-10 at counter ``(k // 4 + 1, 0, 0, 0)`` (numpy
increments its counter, from 0, before each block of four words). Its uniform
is ``u_k = (w_k >> 11) * 2**-53`` in [0, 1), so ``u_0, u_1, ...`` is
``numpy.random.Generator(numpy.random.Philox(key=key)).random(...)`` read at
random positions. Its value is ``transform(u_k)``: fading ``"rayleigh"``:
``g = -log1p(-u)`` (Exp(1) by inversion); ``"nakagami"``: ``g =
gammaincinv(m, u) / m`` (Gamma(m, 1/m) by inversion, ``scipy.special``);
``"awgn"``: no stream (g = 1); decoding errors: ``u`` itself (frame lost iff
``u < e``); exponential service times
(:class:`cosim.network.server.ServerLink`): ``-log1p(-u)`` indexed by packet
``seq``. How frame bits follow from these draws is :mod:`cosim.network.service`.

Three evaluators give the same words (tests check each against numpy's Philox
and the known-answer vector): numpy's own Philox for contiguous index ranges
(C speed, repositioned in about 0.1 us; also for index sets filling much of
their span, read from the whole span); for arbitrary index sets
(:func:`stream_words`; :func:`joint_words_at` draws several streams at the
same indices in one call), the compiled ``_cosim_philox`` (``cosim/network/_philox.c``; about 13 ns
a block of four words per stream) where the install built it, else
:func:`philox4x64`, Philox4x64-10 written vectorised in numpy uint64
arithmetic (about 10x slower). Integer arithmetic only: which evaluator ran
never changes a word. Nothing is drawn for indices never asked for beyond the
rest of their block of four, or of a span drawn whole.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence

import numpy as np

try:  # the compiled evaluator (setup.py builds it where a C compiler is found)
    from _cosim_philox import words as _c_words
except ImportError:  # pragma: no cover - an install without a C compiler: numpy's words
    _c_words = None

__all__ = ["DEFAULT_BLOCK", "CounterStream", "Transform", "as_seed_sequence", "philox4x64",
           "joint_words_at", "numpy_stream_words", "stream_words", "uniforms_of", "exponential",
           "identity"]

DEFAULT_BLOCK = 4096
"""Kept for signatures: the streams have no blocks any more (the argument is ignored)."""

Transform = Callable[[np.ndarray], np.ndarray]
"""``transform(u)``: float64 values of uniforms ``u`` in [0, 1) (elementwise, may work in place)."""

_M0, _M1 = 0xD2E7470EE14C6C93, 0xCA5A826395121157  # Philox4x64 multipliers
_W0, _W1 = 0x9E3779B97F4A7C15, 0xBB67AE8584CAA73B  # Weyl key increments
_ROUNDS = 10
_MASK64 = (1 << 64) - 1
_LO32 = np.uint64(0xFFFFFFFF)
_S32 = np.uint64(32)
_S11 = np.uint64(11)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53
_CHUNK = 4096  # counters per vectorised pass (the scratch arrays stay in cache)
READ_AHEAD = 256
"""Indices drawn at once by :meth:`CounterStream.value`."""
_CONVERT_MAX = 16384
"""Words up to which a range's uniforms are converted in numpy (one pass each, faster than
``Generator.random``'s per-word conversion while the arrays stay in cache; same floats)."""
_RUN_COST, _CALL_COST = 40, 6000  # in units of ~35 ns: see joint_words_at
_C_CALL_COST = 60  # the same: a call of the compiled evaluator (~2 us with its arrays)
_SPAN_WORDS = 8
"""Words numpy's Philox draws in one unit of ~35 ns (:func:`joint_words_at`'s cost model)."""
_SPAN_MAX = 1 << 21
"""Longest span :func:`joint_words_at` draws whole (16 MiB of words per stream): beyond it
the index set is drawn by run or vectorised, whatever the cost model says, so that memory
stays bounded by the indices asked for."""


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


def identity(u: np.ndarray) -> np.ndarray:
    """The uniforms themselves (decoding-error draws)."""
    return u


def exponential(u: np.ndarray) -> np.ndarray:
    """Exp(1) by inversion: ``-log1p(-u)`` (in place)."""
    np.negative(u, out=u)
    np.log1p(u, out=u)
    np.negative(u, out=u)
    return u


def _mulhilo(x: np.ndarray, mul: tuple[np.ndarray, np.ndarray, np.ndarray], hi: np.ndarray,
             lo: np.ndarray, t1: np.ndarray, t2: np.ndarray, t3: np.ndarray) -> None:
    """``hi``, ``lo`` <- high and low 64-bit words of ``x * m``; ``x`` is overwritten.

    ``mul = (m, m & 0xFFFFFFFF, m >> 32)`` (uint64, broadcasting against ``x``);
    ``t1, t2, t3``: scratch of ``x``'s shape. 64-bit products split in 32-bit
    halves (no partial sum overflows), 15 passes, no allocation.
    """
    m, ml, mh = mul
    np.multiply(x, m, out=lo)
    np.bitwise_and(x, _LO32, out=t1)  # xl
    np.right_shift(x, _S32, out=t2)  # xh
    np.multiply(t1, ml, out=t3)
    np.right_shift(t3, _S32, out=t3)
    np.multiply(t2, ml, out=x)
    x += t3  # u = xh ml + (xl ml >> 32)
    np.multiply(t1, mh, out=t1)
    np.bitwise_and(x, _LO32, out=t3)
    t1 += t3  # w = xl mh + (u & LO)
    np.right_shift(x, _S32, out=x)
    np.right_shift(t1, _S32, out=t1)
    x += t1
    np.multiply(t2, mh, out=t2)
    np.add(x, t2, out=hi)  # xh mh + (u >> 32) + (w >> 32)


def _parts(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return m, m & _LO32, m >> _S32


_MUL0 = _parts(np.array(_M0, dtype=np.uint64))
_MUL1 = _parts(np.array(_M1, dtype=np.uint64))
_MUL = _parts(np.array([_M0, _M1], dtype=np.uint64).reshape(2, 1, 1))  # rows c0, c2


def philox4x64(ctr: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Philox4x64-10 at counters ``(c, 0, 0, 0)``, c in ``ctr``: a (4, n) uint64 array of words.

    ``key``: two uint64 words, or an (s, 2) array of s keys (then an (s, 4, n)
    array: the s streams share the passes over the counters). Vectorised in
    numpy (64-bit products split in 32-bit halves); numpy's Philox computes
    the same blocks. The state is kept as rows ``(c0, c2)`` (the words
    multiplied) and ``(c3, c1)``, so a round is one :func:`_mulhilo` of both
    rows and two XORs; the first two rounds, where ``c1 = c3 = 0`` and then
    ``c0`` is the key, are done on what is not constant only.
    """
    cs = np.asarray(ctr, dtype=np.uint64).ravel()
    keys = np.asarray(key, dtype=np.uint64)
    single = keys.ndim == 1
    kl = [(int(a), int(b)) for a, b in keys.reshape(-1, 2)]
    s, n = len(kl), cs.size
    out = np.empty((s, 4, n), dtype=np.uint64)
    # Round keys, by round: rows (k0, k1), one column per stream.
    rk = np.array([[[(a + r * _W0) & _MASK64 for a, _ in kl], [(b + r * _W1) & _MASK64
                    for _, b in kl]] for r in range(_ROUNDS)], dtype=np.uint64)[..., None]
    # Round 2 multiplies c0 = k0 (round 1's key) by M0: a constant per stream.
    prod = [a * _M0 for a, _ in kl]
    c3_2 = np.array([p & _MASK64 for p in prod], dtype=np.uint64)[:, None]
    x2 = np.array([p >> 64 for p in prod], dtype=np.uint64)[:, None] ^ rk[1, 1]
    parts = -(-n // _CHUNK)
    for st, e in zip(range(parts), range(1, parts + 1), strict=True):
        st, e = st * n // parts, e * n // parts  # equal chunks: contiguous scratch, no tail
        x, h, lo, cc, t1, t2, t3 = (np.empty((2, s, e - st), dtype=np.uint64) for _ in range(7))
        # Round 1 on (ctr, 0, 0, 0): c0 = k0, c1 = 0, c2 = hi(ctr M0) ^ k1, c3 = lo(ctr M0).
        x[0, 0] = cs[st:e]
        _mulhilo(x[0, 0], _MUL0, h[0, 0], lo[0, 0], t1[0, 0], t2[0, 0], t3[0, 0])
        # Round 2: c0 = hi(c2 M1) ^ k0, c1 = lo(c2 M1), c2 = c3 ^ hi(k0 M0) ^ k1, c3 = lo(k0 M0).
        np.bitwise_xor(h[0, 0], rk[0, 1], out=x[1])
        _mulhilo(x[1], _MUL1, h[1], cc[1], t1[1], t2[1], t3[1])
        np.bitwise_xor(h[1], rk[1, 0], out=x[0])
        np.bitwise_xor(lo[0, 0], x2, out=x[1])
        cc[0] = c3_2
        for r in range(2, _ROUNDS):
            _mulhilo(x, _MUL, h, lo, t1, t2, t3)
            h ^= cc
            np.bitwise_xor(h[::-1], rk[r], out=x)  # c0 = hi1 ^ c1 ^ k0, c2 = hi0 ^ c3 ^ k1
            cc, lo = lo, cc  # (c3, c1) = (lo0, lo1)
        out[:, 0, st:e], out[:, 1, st:e] = x[0], cc[1]
        out[:, 2, st:e], out[:, 3, st:e] = x[1], cc[0]
    return out[0] if single else out


def stream_words(idx: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Words ``w_k`` of a stream with Philox ``key`` at indices ``idx`` (any order), vectorised.

    Word ``k mod 4`` of Philox4x64-10 at counter ``k // 4 + 1``; a block
    shared by neighbouring indices is computed once when ``idx`` is sorted.
    ``key`` may be an (s, 2) array of s keys: then an (s, n) array, one row per key.
    The compiled evaluator where it is built, else :func:`numpy_stream_words`.
    """
    if _c_words is None:
        return numpy_stream_words(idx, key)
    ks = np.ascontiguousarray(idx, dtype=np.uint64).ravel()
    keys = np.ascontiguousarray(key, dtype=np.uint64)
    out = np.empty(keys.shape[:-1] + (ks.size,), dtype=np.uint64)
    _c_words(ks, keys, out)
    return out


def numpy_stream_words(idx: np.ndarray, key: np.ndarray) -> np.ndarray:
    """:func:`stream_words` by :func:`philox4x64` (numpy only; the fallback, and the
    second implementation the tests hold the compiled one to)."""
    ks = np.asarray(idx, dtype=np.uint64).ravel()
    if ks.size == 0:
        return np.empty(np.asarray(key).shape[:-1] + (0,), dtype=np.uint64)
    ctr = (ks >> np.uint64(2)) + np.uint64(1)
    lane = (ks & np.uint64(3)).astype(np.intp)
    if ks.size > 1 and bool((ctr[1:] >= ctr[:-1]).all()):
        new = np.empty(ks.size, dtype=bool)
        new[0] = True
        np.not_equal(ctr[1:], ctr[:-1], out=new[1:])
        blocks = philox4x64(ctr[new], key)
        return blocks[..., lane, np.cumsum(new) - 1]
    return philox4x64(ctr, key)[..., lane, np.arange(ks.size)]


def uniforms_of(words: np.ndarray) -> np.ndarray:
    """Uniforms in [0, 1) of 64-bit words: ``(w >> 11) * 2**-53`` (float64)."""
    u = (words >> _S11).astype(np.float64)
    u *= _TO_UNIT
    return u


def _counter_view(bitgen: np.random.Philox, key: np.ndarray) -> np.ndarray | None:
    """The 4-word counter of numpy's Philox ``bitgen`` as a writable uint64 view, or None.

    numpy's Philox state (``bitgen.ctypes.state_address``) starts with a
    pointer to its counter. Writing the counter there repositions the
    generator in about 0.1 us instead of the 2 us of the ``state`` setter
    (which a window of a few frames would pay per draw). The view is used
    only if it checks out here: the counter read through it must follow
    draws, and a draw after writing it must equal numpy's draw from the
    same counter set through the official ``state`` setter.
    """
    try:
        addr = ctypes.c_void_p.from_address(bitgen.ctypes.state_address).value
        if not addr:
            return None
        view = np.ctypeslib.as_array((ctypes.c_uint64 * 4).from_address(addr))
        view.flags.writeable = True
        probe = np.random.Philox(key=key, counter=12345)
        ref = probe.random_raw(8)
        bitgen.random_raw(4)
        before = view.copy()
        bitgen.random_raw(4)
        if int(view[0]) != int(before[0]) + 1:
            return None
        view[:] = (12345, 0, 0, 0)
        if not np.array_equal(bitgen.random_raw(8), ref):
            return None
        view[:] = (0, 0, 0, 0)
        return view
    except (AttributeError, TypeError, ValueError, OSError):  # pragma: no cover
        return None


class CounterStream:
    """Values indexed by a counter k = 0, 1, ...: ``transform(u_k)``, ``u_k`` from Philox at k.

    See the module docstring for the exact construction. Any set of indices
    can be read (:meth:`at`, :meth:`values`, :meth:`value`); a value depends
    only on its index, never on the order or grouping of the reads. Only the
    indices read are transformed; their words are drawn alone, or within their
    whole span where they fill much of it and it is at most ``_SPAN_MAX`` long
    (:func:`joint_words_at`).
    """

    __slots__ = ("_key", "_transform", "_bitgen", "_gen", "_state", "_next", "_ctr", "_v0",
                 "_vals")

    def __init__(self, seed: np.random.SeedSequence | int, transform: Transform = identity,
                 block_size: int = DEFAULT_BLOCK) -> None:
        if int(block_size) != block_size or block_size < 1:
            raise ValueError("block_size must be a positive integer")
        self._key = as_seed_sequence(seed, "seed").generate_state(2, np.uint64)
        self._key.setflags(write=False)
        self._transform = transform
        self._bitgen = np.random.Philox(key=self._key)
        self._gen = np.random.Generator(self._bitgen)
        self._next = -1  # the block (index // 4) the bitgen draws next (-1: unknown)
        self._state = {"bit_generator": "Philox",
                       "state": {"counter": np.zeros(4, dtype=np.uint64), "key": self._key},
                       "buffer": np.zeros(4, dtype=np.uint64), "buffer_pos": 4,
                       "has_uint32": 0, "uinteger": 0}
        self._ctr = _counter_view(self._bitgen, self._key)
        self._v0 = 0
        self._vals: list[float] = []  # :meth:`value`'s read-ahead: values of _v0, _v0 + 1, ...

    @property
    def key(self) -> np.ndarray:
        """The Philox key (two uint64 words, read-only) derived from the seed."""
        return self._key

    def _range(self, k0: int, n: int, raw: bool) -> np.ndarray:
        """Words (``raw``) or uniforms of indices ``[k0, k0 + n)``, ``n >= 1``, from numpy's Philox.

        Draws whole blocks of four from block ``k0 // 4`` on, so numpy's buffer
        is always empty between draws.
        """
        b, r = k0 >> 2, k0 & 3
        m = (r + n + 3) & ~3
        if b != self._next:  # position: counter b (numpy increments it before a block)
            c = self._ctr
            if c is not None:
                c[0] = b  # the other counter words stay 0 (b < 2**62)
            elif b > self._next >= 0:
                self._bitgen.advance(b - self._next)  # relative; it also empties the buffer
            else:
                self._state["state"]["counter"][0] = b
                self._bitgen.state = self._state
        self._next = b + (m >> 2)
        if raw:
            return self._bitgen.random_raw(m)[r:r + n]
        if m > _CONVERT_MAX:
            return self._gen.random(m)[r:r + n]
        return uniforms_of(self._bitgen.random_raw(m)[r:r + n])

    def uniforms(self, k0: int, k1: int) -> np.ndarray:
        """Uniforms ``u_k`` of indices ``[k0, k1)`` (numpy's ``random()`` on the same words).

        A new contiguous float64 array (contiguous, so that numpy's vectorised
        loops, the ones :meth:`uniforms_at` meets, transform it).
        """
        k0, k1 = int(k0), int(k1)
        if k0 < 0 or k1 < k0 or k1 >= 1 << 64:
            raise ValueError(f"need 0 <= k0 <= k1 < 2**64, got [{k0}, {k1})")
        if k1 == k0:
            return np.empty(0)
        return self._range(k0, k1 - k0, False)

    def fresh(self, k0: int, n: int) -> np.ndarray:
        """:meth:`uniforms` of ``[k0, k0 + n)``, ``n >= 1``, unchecked (the SimPy link's path)."""
        return self._range(k0, n, False)

    def uniforms_at(self, indices: np.ndarray) -> np.ndarray:
        """Uniforms of the given indices (any order, repeats allowed), contiguous float64."""
        return uniforms_of(self.words_at(indices))

    def words(self, k0: int, k1: int) -> np.ndarray:
        """64-bit words of indices ``[k0, k1)`` (uint64 array)."""
        k0, k1 = int(k0), int(k1)
        if k0 < 0 or k1 < k0:
            raise ValueError(f"need 0 <= k0 <= k1, got [{k0}, {k1})")
        if k1 >= 1 << 64:
            raise ValueError("indices must be below 2**64")
        return self._range(k0, k1 - k0, True) if k1 > k0 else np.empty(0, dtype=np.uint64)

    def words_at(self, indices: np.ndarray) -> np.ndarray:
        """64-bit words of the given indices (any order, repeats allowed)."""
        return joint_words_at((self,), indices)[0]

    def values(self, k0: int, k1: int) -> np.ndarray:
        """Values of indices ``[k0, k1)`` as a new float64 array."""
        return self._transform(self.uniforms(k0, k1))

    def value(self, k: int) -> float:
        """Value of index ``k`` as a Python float.

        Reads ahead: indices ``k .. k + READ_AHEAD - 1`` are drawn together and
        kept, for callers that read consecutive indices one by one (packet seqs).
        """
        j = k - self._v0
        if not 0 <= j < len(self._vals):
            self._v0, j = int(k), 0
            self._vals = self.values(k, k + READ_AHEAD).tolist()
        return self._vals[j]

    def at(self, indices: np.ndarray) -> np.ndarray:
        """Values of the given indices (any order, repeats allowed) as a new float64 array.

        Identical to reading them one by one with :meth:`value`.
        """
        return self._transform(self.uniforms_at(indices))


def joint_words_at(streams: Sequence[CounterStream], indices: np.ndarray) -> np.ndarray:
    """64-bit words of several streams at the same indices: an (s, n) uint64 array.

    Row i is ``streams[i].words_at(indices)`` (any order, repeats allowed).
    Indices filling much of their span are read from the whole span drawn by
    numpy's Philox, few runs of consecutive indices are drawn run by run, any
    other set all streams at once by :func:`stream_words` (one pass over the
    counters for every key): whichever the cost model below finds cheapest.
    """
    idx = np.asarray(indices, dtype=np.int64).ravel()
    out = np.empty((len(streams), idx.size), dtype=np.uint64)
    if idx.size == 0:
        return out
    lo = int(idx.min())
    if lo < 0:
        raise ValueError("indices must be >= 0")
    brk = np.flatnonzero(idx[1:] != idx[:-1] + 1) + 1
    # Cost model (measured, per stream, in units of ~35 ns): numpy's Philox ~1.3 us per
    # run + 4.5 ns per index of the run; for about n / 4 + 3 runs / 4 blocks of four (n
    # indices in runs of consecutive ones), the compiled evaluator ~2 us per call + 13 ns
    # per block, the vectorised numpy Philox ~200 us per call (both shared by the streams)
    # + 150-200 ns per block.
    span = int(idx.max()) - lo + 1
    runs = brk.size + 1
    by_run = _RUN_COST * runs
    if _c_words is not None:
        vectorised = (idx.size + 3 * runs) // 11 + _C_CALL_COST // len(streams)
    else:
        vectorised = (5 * idx.size + 15 * runs) // 4 + _CALL_COST // len(streams)
    if span <= _SPAN_MAX and _RUN_COST + span // _SPAN_WORDS < min(by_run, vectorised):
        off = idx - lo  # dense: read from the whole span
        for row, st in zip(out, streams, strict=True):
            np.take(st._range(lo, span, True), off, out=row)
        return out
    if by_run < vectorised:
        starts = [0, *brk.tolist()]
        ends = [*brk.tolist(), idx.size]
        for row, st in zip(out, streams, strict=True):
            for s, e in zip(starts, ends, strict=True):
                row[s:e] = st._range(int(idx[s]), e - s, True)
        return out
    return stream_words(idx, np.stack([st.key for st in streams]))
