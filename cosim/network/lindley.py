"""Vectorised FIFO bit queue with deadlines served by frames: the frame-level Lindley recursion.

Units: time in s, data in bit, bandwidth in Hz, frame indices are integers.
This is the numpy counterpart of :class:`cosim.network.link.FrameLink` (docs/model.md
section 3.4) for a fixed bandwidth and a fixed relative deadline ``D`` (open-loop
mode, section 3.9); it reproduces the same per-packet outcomes from the same frame
bits (:class:`~cosim.network.service.FrameService` drawn by frame index) without a
per-packet Python loop. The verification servers' counterpart is
:class:`cosim.network.server_queue.ServerQueue`. The module is one concept, the
frame-level recursion (:class:`FrameQueue`); it rests on the link's frame grid
(:mod:`cosim.network.frame_grid`), the frame bits drawn where needed
(:mod:`cosim.network.frame_bits`) and the clamp scan (:mod:`cosim.network.scan`).

Where the install built it, :class:`FrameQueue` hands the packets to the compiled
queue instead (:mod:`cosim.network.frame_kernel`: the link's rules packet by packet
in C, frame bits computed as they are needed), which gives the same outcome for every
packet; the algorithm below is the numpy queue, run where the compiled one is not
built or would not give these very frame bits (``compiled=False`` forces it).

Frame link: the algorithm
-------------------------
Frame ``k`` starts at ``k T_f`` and serves ``S_k`` bits. Write ``F(k) =
S_0 + ... + S_{k-1}`` for the bits offered before frame ``k`` (a *position*
on the service axis). Packet ``p`` (FIFO order, ``b_p`` bits) is queued from
frame ``ka_p`` (the first frame start at or after its arrival) and its drop
frame is ``kd_p`` (the frame containing its deadline, or ``ka_p`` if later):
it is dropped at the start of ``kd_p`` unless a frame ``kf < kd_p`` serves its
last bit. With ``A_p = F(ka_p)`` and ``Delta_p = F(kd_p)``, the link state
after packet ``p`` is one position ``P_p``; the next packet starts at
``y_{p+1} = max(P_p, A_{p+1})`` and needs ``E_{p+1} = y_{p+1} + b_{p+1}``:

* delivered iff ``E_p <= Delta_p + BIT_TOL``; it finishes in the first frame
  ``kf`` with ``F(kf + 1) >= E_p - BIT_TOL`` (a ``searchsorted``), departs at
  ``(kf + 1) T_f``, and ``P_p = min(E_p, F(kf + 1))`` (its frame's leftover
  goes to packets queued at that frame's start, exactly the ``max`` above);
* dropped otherwise, at ``kd_p T_f``, and ``P_p = Delta_p``: a head dropped at
  the start of ``kd_p`` wasted the frames before it, and any packet dropped
  at the same instant has the same ``kd`` (deadlines ``t + D`` are monotone in
  FIFO order, so ``kd`` is too; a packet still queued behind a head at its
  drop frame is dropped with it, and drops happen in FIFO order).

Induction gives ``P_p <= Delta_p`` for every packet, so up to the sub-bit
tolerance the recursion is ``P_p = min(max(P_{p-1}, A_p) + b_p, Delta_p)``,
a Lindley recursion between two moving barriers. With the cumulative packet
bits ``C_p`` (exact: packet sizes are integers in practice) and ``x_p = P_p -
C_p`` it reads ``x_p = clamp(x_{p-1}, alpha_p, beta_p) = min(max(x_{p-1},
alpha_p), beta_p)``, ``alpha_p = A_p - C_{p-1}``, ``beta_p = Delta_p - C_p``.
All prefixes come from one :func:`~cosim.network.scan.clamp_scan`, which is
exactly the sequential recursion (only ``max`` and ``min``; see its docstring).
Decisions are then re-derived from the scanned ``P`` with the link's own
rules above. The clamp differs from those rules only when a packet ends
within ``BIT_TOL`` (1e-6 bit) of a frame boundary or of its deadline
position, and then by less than ``BIT_TOL`` in the state. The frames, their
indices and the times ``k T_f`` are the link's to the bit; positions are
sums taken in another order than the link's, so the engines round
differently (by about 1e-8 bit). A decision can therefore differ only if a
packet ends within that rounding of a boundary: of order 1e-11 per packet
under fading, and never with exact arithmetic (integer frame bits, where
ties are real and both engines resolve them alike). No difference has been
seen (tests/test_vector.py compares every packet with the SimPy engine).

Frames are only evaluated where packets need them. Packets of a window are
split into *clusters* where the gap between arrival frames exceeds ``gap``
frames; a cluster is evaluated on frames ``[first arrival, last arrival +
margin)`` (by default also on at least 1.25 times the mean frames its bits
take, so that a busy cluster or a carried backlog is solved in one pass) and
clusters are laid end to end on one compressed service axis (idle frames
between them never enter a cumulative sum). A cluster is assumed to start on
an empty link; that is checked (the previous cluster must be resolved by the
next one's first arrival frame), and a cluster whose last packet is unresolved
within its frames is extended. Failing checks merge the two clusters; the
rounds repeat on the changed clusters only. Windows bound memory
(``window_packets`` packets, ``window_span`` frames); the state carried from
one window to the next is SimPy's own: the frame ``kc`` that served the last
packet and the bits ``left`` unused in it.

Floating point: positions are relative to the window's first frame, so their
magnitudes (and rounding, about 1e-8 bit) stay bounded however long the run;
frame times are ``k * T_f`` exactly as the link computes them.
"""

from __future__ import annotations

import math

import numpy as np

from cosim.network.frame_bits import FrameBits
from cosim.network.frame_grid import drop_frames, first_frames, last_boundary
from cosim.network.frame_kernel import frame_kernel
from cosim.network.scan import clamp_scan
from cosim.network.service import BIT_TOL, FrameService, check_deadline

INF = math.inf

__all__ = ["FrameQueue"]


# -- the finishing frames: a guessed search ------------------------------------------------------


_SAMPLE = 256
"""_search: packets whose guesses are checked before trusting the others."""


def _search(c: np.ndarray, x: np.ndarray, guess: np.ndarray) -> np.ndarray:
    """``numpy.searchsorted(c, x, "left")`` for ``c`` non-decreasing, tried at ``guess`` first.

    Where ``c[guess - 1] < x <= c[guess]`` the answer is ``guess`` (checked, so
    exact whatever the guess); the others are searched. The guesses are used
    only if most of a sample of them holds (packets ending in their first
    frame, on a lightly loaded link); otherwise everything is searched.
    """
    head = slice(0, _SAMPLE)
    if not (x[head] <= c[guess[head]]).mean() > 0.5:
        return np.searchsorted(c, x, "left")
    hit = x <= c[guess]
    hit &= c[guess - 1] < x
    miss = ~hit
    idx = guess
    if miss.any():
        idx[miss] = np.searchsorted(c, x[miss], "left")
    return idx


# -- the frame link --------------------------------------------------------------------------------

_DELIVERED, _DROPPED, _UNRESOLVED = 0, 1, 2


class FrameQueue:
    """FIFO bit queue served by the frames of ``frames`` at ``bandwidth`` Hz, deadline ``D`` s.

    ``deadline`` (s, relative to enqueueing) is ``D >= 0`` or inf (none);
    ``D = 0`` drops every packet at its first frame start (negative or NaN:
    ValueError, as for every link). Frame bits come from
    ``frames.bits_at``. Tuning (results do
    not depend on it): ``gap`` (frames) splits clusters, ``margin`` (frames
    evaluated past a cluster's last arrival; default about 1.5 packets' worth
    at the SNR without fading; left unset, each cluster is also evaluated on
    at least 1.25 times the mean frames its bits take), ``window_packets`` and ``window_span``
    (frames) bound one window, ``compiled`` (default True) uses the compiled queue where
    :func:`~cosim.network.frame_kernel.frame_kernel` gives one (:attr:`kernel`; the numpy
    queue otherwise).

    Call :meth:`run` with packets in arrival order (times never decreasing
    across calls); events after ``t_end`` (s) do not happen, so packets not
    resolved by then stay queued. See the module docstring for the algorithm.
    """

    def __init__(
        self,
        frames: FrameService,
        bandwidth: float,
        deadline: float = INF,
        *,
        t_end: float,
        gap: int = 64,
        margin: int | None = None,
        window_packets: int = 1 << 16,
        window_span: int = 1 << 20,
        compiled: bool = True,
    ) -> None:
        if not (bandwidth > 0 and math.isfinite(bandwidth)):
            raise ValueError(f"bandwidth must be a finite bandwidth > 0 Hz, got {bandwidth!r}")
        deadline = check_deadline(deadline)
        if margin is not None and not 1 <= margin <= gap:
            raise ValueError("need 1 <= margin <= gap (frames)")
        self.frames = frames
        self.bandwidth = float(bandwidth)
        self.deadline = deadline
        self.tf = float(frames.blocklength) / self.bandwidth
        self.t_end = float(t_end)
        self.last = last_boundary(self.t_end, self.tf)  # H: last frame boundary that counts
        self.bits = FrameBits(frames, self.bandwidth)
        self.gap = int(gap)
        self.margin = None if margin is None else int(margin)
        self.window_packets, self.window_span = int(window_packets), int(window_span)
        self.kc = -1  # frame that served the last resolved packet ...
        self.left = 0.0  # ... and its unused bits
        self.censored = False  # a packet stayed queued past t_end: so do all later ones
        self.frames_evaluated = 0
        # the compiled queue, where it gives these very frame bits (frame_kernel); not for a
        # service that never serves a bit (_never_serves drops packets without a search)
        self.kernel = frame_kernel(frames, self.bandwidth, self.bits.mean) \
            if compiled and self.bits.serves else None

    # -- public -----------------------------------------------------------------------------

    def run(self, t_enq: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outcomes of packets put at ``t_enq`` [s] with ``bits`` [bit], after all earlier ones.

        Returns ``(t_out, dropped)``: departure or drop time [s] (NaN if still
        queued at ``t_end``) and whether it was dropped.
        """
        t_enq = np.asarray(t_enq, dtype=float)
        bits = np.asarray(bits, dtype=float)
        n = t_enq.size
        if n and not self.censored and self.kernel is not None:
            t_out, drop, done, self.kc, self.left, drawn = self.kernel.queue(
                t_enq, bits, self.tf, self.deadline, self.kc, self.left, self.last)
            self.frames_evaluated += drawn
            self.censored = done < n
            return t_out, drop
        kres = np.full(n, -1, dtype=np.int64)
        drop = np.zeros(n, dtype=bool)
        if n and not self.censored:
            last = self.last
            ka = first_frames(t_enq, self.tf)
            if math.isfinite(self.deadline):
                kd = drop_frames(t_enq + self.deadline, ka, self.tf, last + 1)
            else:
                kd = np.full(n, last + 1, dtype=np.int64)
            if not self.bits.serves:
                self._never_serves(ka, kd, kres, drop)
            else:
                i = 0
                while i < n and not self.censored:
                    if ka[i] > last:
                        self.censored = True
                        break
                    i = self._window(ka, kd, bits, i, kres, drop)
        t_out = np.where(kres >= 0, kres * self.tf, np.nan)
        return t_out, drop

    # -- machinery ----------------------------------------------------------------------------

    def _never_serves(self, ka, kd, kres, drop) -> None:
        """No frame ever serves a bit: each packet is dropped at its drop frame (if it counts)."""
        ok = kd <= self.last
        stop = int(np.argmin(ok)) if not ok.all() else ok.size
        kres[:stop] = kd[:stop]
        drop[:stop] = True
        if stop < ok.size:
            self.censored = True
        elif stop:
            self.kc, self.left = int(kd[stop - 1]) - 1, 0.0

    def _window(self, ka, kd, bits, i, kres, drop) -> int:
        """Resolve packets from ``i`` on (one window); returns the index of the next one."""
        last, gap, margin = self.last, self.gap, self.margin
        if margin is None:  # frames evaluated past a cluster's last arrival, before extending
            typ = self.bits.typical
            need = 1.5 * float(bits[i:i + 64].max()) / typ if typ > 0 else gap
            margin = int(min(gap, max(2, 1 + math.ceil(need))))
        carried = self.kc + 1 > ka[i]
        anchor = self.kc + 1 if carried else int(ka[i])
        p0 = -self.left if carried else -INF
        stop = min(ka.size, i + self.window_packets)
        j = i + int(np.searchsorted(ka[i:stop], min(last, anchor + self.window_span), "right"))
        wka = np.maximum(ka[i:j], anchor)
        pre = ka[i:j] < anchor  # queued before the window's first frame (carried backlog)
        wkd = kd[i:j]
        wb = bits[i:j]
        nw = j - i

        brk = np.flatnonzero(wka[1:] > wka[:-1] + gap) + 1
        cs = np.concatenate(([0], brk))
        ce = np.concatenate((brk, [nw]))
        lo = wka[cs].copy()
        lo[0] = anchor
        hi = np.minimum(np.maximum(wka[ce - 1], lo) + margin, last)
        if self.margin is None and self.bits.mean > 0.0:
            hi = self._demand(hi, lo, cs, wb)

        status = np.full(nw, _UNRESOLVED, dtype=np.int8)
        wres = np.full(nw, -1, dtype=np.int64)
        wE = np.zeros(nw)
        wnext = np.zeros(nw)
        active = np.ones(cs.size, dtype=bool)
        while active.any():
            self._solve(np.flatnonzero(active), cs, ce, lo, hi, wka, wkd, wb, pre, p0, carried,
                        status, wres, wE, wnext)
            nc = cs.size
            unres = status == _UNRESOLVED
            cu = np.zeros(unres.size + 1, dtype=np.int64)
            np.cumsum(unres, out=cu[1:])
            has_u = cu[ce] > cu[cs]
            active = np.zeros(nc, dtype=bool)
            merge = np.zeros(nc, dtype=bool)  # merge[c]: cluster c joins cluster c - 1
            if nc > 1:
                # a resolved cluster must be done by the first arrival frame of the next one
                merge[1:] |= ~has_u[:-1] & (wres[ce[:-1] - 1] > lo[1:])
                # an unresolved cluster before the last: extend it, or merge the next one in
                inner = has_u[:-1]
                full = inner & (hi[:-1] >= lo[1:])
                merge[1:] |= full
                ext = np.flatnonzero(inner & ~full)
                if ext.size:
                    grow = np.maximum(margin, hi[ext] - lo[ext])
                    hi[ext] = np.minimum(np.minimum(lo[ext + 1], hi[ext] + grow), last)
                    active[ext] = True
            c = nc - 1
            if has_u[c] and not merge[c]:
                u = int(cs[c] + np.argmax(unres[cs[c]:ce[c]]))
                if u > 0:  # cut the window before its first unresolved packet
                    nw = u
                    ce[c] = u
                    if u == cs[c]:
                        cs, ce, lo, hi = cs[:c], ce[:c], lo[:c], hi[:c]
                        active, merge = active[:c], merge[:c]
                elif hi[c] < last:  # the window's first packet needs more frames
                    hi[c] = min(last, hi[c] + max(margin, hi[c] - lo[c]))
                    active[c] = True
                else:  # it cannot leave by t_end: neither can any later packet
                    self.censored = True
                    return i
            if merge.any():
                keep = ~merge
                gid = np.cumsum(keep) - 1
                first = np.flatnonzero(keep)
                lastm = np.concatenate((first[1:] - 1, [keep.size - 1]))
                grown = np.zeros(first.size, dtype=bool)
                np.logical_or.at(grown, gid, merge | active)
                cs, ce = cs[first], ce[lastm]
                lo, hi = lo[first], np.maximum.reduceat(hi, first)
                active = grown

        st = status[:nw]
        kres[i:i + nw] = wres[:nw]
        drop[i:i + nw] = st == _DROPPED
        q = nw - 1
        self.kc = int(wres[q]) - 1  # delivered: the frame that served it; dropped: kd - 1
        left = wnext[q] - wE[q] if st[q] == _DELIVERED else 0.0
        self.left = left if left > 0.0 else 0.0
        return i + nw

    def _demand(self, hi, lo, cs, wb) -> np.ndarray:
        """Cluster ends ``hi`` raised to 1.25 times the mean frames of each cluster's bits.

        So a busy cluster, or a carried backlog, is evaluated far enough in one pass
        instead of being extended (or cut into small windows) packet by packet; never
        past the next cluster's first frame (or the last frame that counts).
        """
        need = np.ceil(np.add.reduceat(wb, cs) * (1.25 / self.bits.mean)).astype(np.int64)
        cap = np.append(lo[1:], self.last)
        return np.maximum(hi, np.minimum(lo + need, cap))

    def _solve(self, act, cs, ce, lo, hi, wka, wkd, wb, pre, p0, carried,
               status, wres, wE, wnext) -> None:
        """Evaluate clusters ``act`` (sorted) on one compressed frame axis; write results."""
        clo, chi = lo[act], hi[act]
        flen = chi - clo
        foff = np.concatenate(([0], np.cumsum(flen)))
        nf = int(foff[-1])
        self.frames_evaluated += nf
        fcum = np.empty(nf + 1)
        fcum[0] = 0.0
        np.cumsum(self.bits.ranges(clo, chi, foff), out=fcum[1:])

        pcs, pce = cs[act], ce[act]
        plen = pce - pcs
        poff = np.concatenate(([0], np.cumsum(plen)))
        npk = int(poff[-1])
        whole = npk == wka.size  # every cluster, in order: packets are the window itself
        pc = slice(0, npk) if whole else \
            np.repeat(pcs - poff[:-1], plen) + np.arange(npk, dtype=np.int64)
        fp = poff[:-1]  # first packet of each cluster: a fresh start (y = A) ...
        first0 = carried and act[0] == 0  # ... except the window's first cluster, carried over
        if act.size == 1:
            base = np.int64(foff[0] - clo[0])  # frame boundary k -> fcum[base + k]
            hic = chi[0]
        else:
            cid = np.repeat(np.arange(act.size), plen)
            base = foff[:-1][cid] - clo[cid]
            hic = chi[cid]
        pka, pkd, pb = wka[pc], wkd[pc], wb[pc]
        a = fcum[base + pka]
        if first0:
            n0 = int(plen[0])
            a[:n0] = np.where(pre[pc][:n0], -INF, a[:n0])
        known = pkd <= hic
        any_known = bool(known.any())
        csum = np.cumsum(pb)
        alpha = csum - pb
        np.subtract(a, alpha, out=alpha)  # a - (csum - pb)
        if any_known:
            delta = np.where(known, fcum[base + np.minimum(pkd, hic)], INF)
            beta = delta - csum
        else:
            beta = np.full(npk, INF)
        v = np.minimum(alpha[fp], beta[fp])
        start0 = -INF
        if first0:
            start0 = p0
            v[0] = min(max(p0 - (csum[0] - pb[0]), alpha[0]), beta[0])
        alpha[fp] = v
        beta[fp] = v
        x = clamp_scan(alpha, beta, overwrite=True)
        y = np.empty(npk)
        np.add(x[:-1], csum[:-1], out=y[1:])  # the state after the previous packet
        y[fp] = -INF
        y[0] = start0
        np.maximum(y, a, out=y)
        e = y + pb
        etol = np.subtract(e, BIT_TOL, out=y)
        end = fcum[base + hic]
        if any_known:
            ok = np.where(known, etol <= delta, etol <= end)
            unres = ~(known | ok)
        else:
            ok = etol <= end
            unres = ~ok
        if unres.any():  # after the first unresolved packet of a cluster nothing is known
            cu = np.cumsum(unres)
            before = (cu - unres)[fp]
            unres = (cu - (before[cid] if act.size > 1 else before[0])) > 0
        guess = base + pka  # a packet ending in its arrival frame ka ends at boundary ka + 1
        guess += 1
        idx = _search(fcum, etol, np.minimum(guess, nf, out=guess))
        np.minimum(idx, nf, out=idx)
        if whole:
            np.take(fcum, idx, out=wnext[:npk])
        else:
            wnext[pc] = fcum[idx]
        st = np.full(npk, _DELIVERED, dtype=np.int8)
        res = np.subtract(idx, base, out=idx)  # delivered: the end of frame kf = idx - 1 - base
        if any_known:
            dropped = ~ok
            st[dropped] = _DROPPED
            res[dropped] = pkd[dropped]
        st[unres] = _UNRESOLVED
        res[unres] = -1
        status[pc] = st
        wres[pc] = res
        wE[pc] = e
