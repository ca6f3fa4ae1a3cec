"""Counter-based random streams: values indexed by a counter, drawn in Philox blocks.

Units: none of their own; a stream holds float64 values indexed by a
non-negative integer counter (a frame index for the links' gains and
decoding errors, a packet ``seq`` for exponential service times).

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
(:class:`cosim.network.server.ServerLink`): ``rng.standard_exponential(B)``
indexed by packet ``seq``. How frame bits follow from these draws is
:mod:`cosim.network.service`; see docs/model.md section 3.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["DEFAULT_BLOCK", "BlockRuns", "CounterStream", "Draw", "as_seed_sequence", "gather"]

DEFAULT_BLOCK = 4096
"""Frames (or packets) per counter block."""

Draw = Callable[[np.random.Generator, int], np.ndarray]
"""``draw(rng, size)``: ``size`` float64 values from ``rng`` (one block)."""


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
        return gather(self.block, self.block_size, k0, k1)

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
            out[order] = self._at_sorted(idx[order], BlockRuns(idx[order], self.block_size))
            return out
        return self._at_sorted(idx, BlockRuns(idx, self.block_size))

    def _at_sorted(self, idx: np.ndarray, runs: BlockRuns) -> np.ndarray:
        """Values at non-decreasing ``idx`` split into per-block ``runs``."""
        out = np.empty(idx.size)
        size = self.block_size
        for b, s, e in zip(runs.blocks, runs.starts, runs.ends, strict=True):
            out[s:e] = self.block(b)[idx[s:e] - b * size]
        return out


class BlockRuns:
    """Runs of non-decreasing indices that fall in one block: ``idx[starts[i]:ends[i]]``."""

    __slots__ = ("blocks", "starts", "ends")

    def __init__(self, idx: np.ndarray, size: int) -> None:
        blk = idx // size
        cut = np.flatnonzero(blk[1:] != blk[:-1]) + 1
        self.starts = [0, *cut.tolist()]
        self.ends = [*cut.tolist(), int(idx.size)]
        self.blocks = blk[self.starts].tolist()


def gather(block: Callable[[int], np.ndarray], size: int, k0: int, k1: int) -> np.ndarray:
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
