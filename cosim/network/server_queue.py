"""Vectorised verification server: a single FIFO server with deadlines (numpy).

Units: time in s, data in bit, ``mu`` in packets/s, ``rate`` in bit/s.
:class:`ServerQueue` is the numpy counterpart of
:class:`cosim.network.server.ServerLink` for a fixed relative deadline ``D``
(open-loop mode): it reproduces the same per-packet outcomes, exponential
service times drawn by packet ``seq`` from the same counter stream
(:func:`~cosim.network.service.server_stream`), without a per-packet Python
loop. See docs/model.md section 3.

The algorithm
-------------
``"exponential"`` and ``"deterministic"``: the head starts at ``h_p =
max(a_p, r_{p-1})`` and completes at ``c_p = h_p + s_p`` unless its deadline
is earlier, in which case it is dropped at ``h_p`` without service. Without
drops ``r = S + maximum.accumulate(a - S_prev)`` (``S`` the cumulative
service times). A drop costs nothing, so the recursion is not monotone;
instead each pass runs the drop-free recursion from an exact state to the
first drop, which is then exact, and restarts after it (windows adapt to the
gaps between drops; where drops are dense the next packets are stepped
through with the link's own arithmetic instead). Deterministic service uses
the link's own expression ``busy_start + (busy_bits + bits) / rate`` per busy
period, so its times are the link's to the last bit; exponential times agree
to rounding (about 1e-12 s).
"""

from __future__ import annotations

import math

import numpy as np

from cosim.network.counter import DEFAULT_BLOCK
from cosim.network.service import check_deadline, server_stream

INF = math.inf

__all__ = ["ServerQueue"]


class ServerQueue:
    """Single FIFO server (``"exponential"``: Exp(``mu``) per packet seq; ``"deterministic"``).

    Same rules as :class:`cosim.network.server.ServerLink`: a head whose
    deadline precedes its completion is dropped when it reaches the head.
    ``mu`` in packets/s, ``rate`` in bit/s, ``deadline`` relative (s, ``>= 0``
    or inf; negative or NaN: ValueError), ``t_end`` (s) the last instant at
    which events happen.
    """

    def __init__(
        self,
        kind: str,
        *,
        mu: float | None = None,
        rate: float | None = None,
        seed: np.random.SeedSequence | int | None = None,
        deadline: float = INF,
        t_end: float,
        block_size: int = DEFAULT_BLOCK,
    ) -> None:
        self._stream = server_stream(kind, mu, rate, seed, block_size)
        deadline = check_deadline(deadline)
        self.kind = kind
        self.mu = mu
        self.rate = rate
        self.deadline = deadline
        self.t_end = float(t_end)
        self._seq = 0
        self._r = -INF  # time the last packet left (departure or drop)
        self._t0 = 0.0  # deterministic: start of the current busy period ...
        self._busy = 0.0  # ... and the bits served in it
        self.censored = False

    def run(self, t_enq: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outcomes ``(t_out, dropped)`` of packets put at ``t_enq`` [s] (NaN: still queued)."""
        t_enq = np.asarray(t_enq, dtype=float)
        bits = np.asarray(bits, dtype=float)
        n = t_enq.size
        t_out = np.full(n, np.nan)
        drop = np.zeros(n, dtype=bool)
        seq0 = self._seq
        self._seq += n
        if n == 0 or self.censored:
            return t_out, drop
        if self._stream is not None:
            s = self._stream.values(seq0, seq0 + n) / self.mu
        else:
            s = bits / self.rate
        dl = t_enq + self.deadline
        i, w = 0, 4096
        while i < n:
            j = min(n, i + w)
            f = self._pass(t_enq[i:j], s[i:j], bits[i:j], dl[i:j], t_out[i:j], drop[i:j])
            if self.censored:
                break
            if f < 0:
                i = j
                w = min(w * 2, 1 << 16)
            elif f < 32:  # drops are dense here: step through the next packets one by one
                i += f + 1
                k = min(n, i + 512)
                self._sequential(t_enq[i:k], s[i:k], bits[i:k], dl[i:k], t_out[i:k],
                                 drop[i:k])
                i = k
                w = 256
            else:
                i += f + 1
                w = max(64, min(4 * (f + 1), 1 << 16))
        return t_out, drop

    def _sequential(self, a, s, bits, dl, t_out, drop) -> None:
        """The link's own recursion, packet by packet (exact to the last bit)."""
        r, t0, busy, rate = self._r, self._t0, self._busy, self.rate
        det = self.kind == "deterministic"
        t_end = self.t_end
        out, dr = t_out.tolist(), drop.tolist()
        for p, (ap, sp, bp, dp) in enumerate(zip(a.tolist(), s.tolist(), bits.tolist(),
                                                 dl.tolist(), strict=True)):
            new = ap >= r
            h = ap if new else r
            if det:
                if new:
                    t0, busy = ap, 0.0
                c = t0 + (busy + bp) / rate
            else:
                c = h + sp
            if dp < c:
                if h > t_end:
                    self.censored = True
                    break
                out[p], dr[p], r = h, True, h
            else:
                if c > t_end:
                    self.censored = True
                    break
                if det:
                    busy += bp
                out[p], r = c, c
        t_out[:] = out
        drop[:] = dr
        self._r, self._t0, self._busy = r, t0, busy

    def _pass(self, a, s, bits, dl, t_out, drop) -> int:
        """Drop-free recursion from the exact state; commit up to and including the first drop.

        Returns the window index of that drop, or -1 if none.
        """
        n = a.size
        r0 = self._r
        if self.kind == "exponential":
            csum = np.cumsum(s)
            m = np.maximum(np.maximum.accumulate(a - (csum - s)), r0)
            r = csum + m
            rp = np.concatenate(([r0], r[:-1]))
            h = np.maximum(a, rp)
            c = h + s
            new = a >= rp
        else:
            c, h, new = self._deterministic(a, bits, r0)
        late = dl < c
        f = int(np.argmax(late)) if late.any() else -1
        upto = n if f < 0 else f
        out = c[:upto]
        if upto and out[-1] > self.t_end:  # departures are in order: cut at t_end
            k = int(np.argmax(out > self.t_end))
            t_out[:k] = out[:k]
            self._commit(k, c, h, new, bits, dropped_at=None)
            self.censored = True
            return -1
        t_out[:upto] = out
        if f < 0:
            self._commit(n, c, h, new, bits, dropped_at=None)
            return -1
        if h[f] > self.t_end:
            self._commit(f, c, h, new, bits, dropped_at=None)
            self.censored = True
            return -1
        t_out[f] = h[f]
        drop[f] = True
        self._commit(f, c, h, new, bits, dropped_at=f)
        return f

    def _deterministic(self, a, bits, r0):
        """Departure times under no drops with the link's busy-period expression."""
        n = a.size
        s = bits / self.rate
        csum = np.cumsum(s)
        r = csum + np.maximum(np.maximum.accumulate(a - (csum - s)), r0)
        for _ in range(4):
            rp = np.concatenate(([r0], r[:-1]))
            new = a >= rp
            starts = np.flatnonzero(new)
            t0 = np.full(n, self._t0)
            b0 = np.full(n, self._busy)
            if starts.size:
                seg = np.cumsum(new)  # 0 before the first start
                idx = np.where(seg > 0, starts[np.maximum(seg - 1, 0)], 0)
                t0 = np.where(seg > 0, a[idx], t0)
                b0 = np.where(seg > 0, 0.0, b0)
                bc = np.cumsum(bits)
                base = np.where(seg > 0, (bc - bits)[idx], 0.0)
                busy = b0 + (bc - base)
            else:
                busy = b0 + np.cumsum(bits)
            c = t0 + busy / self.rate
            if np.array_equal(c, r):
                break
            r = c
        rp = np.concatenate(([r0], c[:-1]))
        new = a >= rp
        h = np.where(new, a, rp)
        self._dc_t0, self._dc_busy = t0, busy
        return c, h, new

    def _commit(self, k, c, h, new, bits, dropped_at: int | None) -> None:
        """Set the state after the first ``k`` packets delivered (and packet ``k`` dropped)."""
        if dropped_at is None:
            if k == 0:
                return
            self._r = float(c[k - 1])
            if self.kind == "deterministic":
                self._t0 = float(self._dc_t0[k - 1])
                self._busy = float(self._dc_busy[k - 1])
            return
        f = dropped_at
        self._r = float(h[f])
        if self.kind == "deterministic":
            if new[f]:  # dropped at the start of a new busy period: nothing served in it
                self._t0 = float(h[f])
                self._busy = 0.0
            else:
                self._t0 = float(self._dc_t0[f])
                self._busy = float(self._dc_busy[f] - bits[f])
