"""The compiled frame queue (``_cosim_frames``) against numpy: frame bits and queue outcomes.

Truths: :meth:`FrameService.bits_at` (numpy) for the frame bits, float for
float; the numpy frame queue (:class:`FrameQueue` with ``compiled=False``,
itself held to the SimPy link packet by packet in tests/test_vector.py) for
the outcomes of every packet, on random packet streams with bursts, packets
put exactly on frame starts, exact ties (integer frame bits), zero and
infinite deadlines, and a run cut at its end.
"""

from __future__ import annotations

import math
import shutil
import sysconfig

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.network import frame_kernel
from cosim.network.frame_kernel import FrameKernel
from cosim.network.lindley import FrameQueue
from cosim.network.service import FrameService

SERVICES = {
    "rayleigh-fbl": dict(snr=10.0, blocklength=100, error_prob=0.1, fading="rayleigh"),
    "rayleigh-shannon": dict(snr=3.0, blocklength=100, fading="rayleigh", rate_model="shannon"),
    "awgn-fbl": dict(snr=10.0, blocklength=100, error_prob=0.3, fading="awgn"),
    # 200 bits per frame exactly: packets of whole hundreds end exactly on frame ends
    "awgn-shannon-ties": dict(snr=3.0, blocklength=100, fading="awgn", rate_model="shannon"),
    "paper": dict(snr=10.0, blocklength=100, error_prob=1e-3, fading="awgn",
                  rate_model="paper"),
}


def service(kind: str) -> FrameService:
    return FrameService(**SERVICES[kind], fading_seed=3, error_seed=4)


needs_kernel = pytest.mark.skipif(
    frame_kernel.frame_kernel(service("rayleigh-fbl"), 1e4) is None,
    reason="no compiled frame queue here: _cosim_frames is not built (no C compiler at "
           "install), or numpy's log1p and log2 are not the C library's")


def test_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the vector engine uses the numpy queue")
    assert frame_kernel.built(), "setup.py did not build _cosim_frames"


@needs_kernel
@pytest.mark.parametrize("kind", list(SERVICES))
def test_frame_bits_are_the_services_float_for_float(kind):
    svc = service(kind)
    w = 1e4
    kernel = frame_kernel.frame_kernel(svc, w)
    assert kernel is not None
    rng = np.random.default_rng(7)
    scattered = rng.integers(0, 1 << 44, 50_000)
    runs = (rng.integers(0, 1 << 30, 300)[:, None] + np.arange(300)[None, :]).ravel()
    repeats = np.repeat(rng.integers(0, 1000, 50), 3)
    for fr in (np.arange(100_000), scattered, runs, repeats):
        assert np.array_equal(kernel.bits(fr), svc.bits_at(fr, w)), kind
    if kind == "rayleigh-fbl":  # the cases that matter are there: errors, and rates cut to 0
        b = kernel.bits(np.arange(100_000))
        lost = svc.uniforms(0, 100_000) < svc.error_prob
        assert lost.mean() > 0.09 and (b[lost] == 0).all()
        assert ((b == 0) & ~lost).sum() > 100 and b.max() > 2 * b.mean()


def test_no_kernel_for_nakagami_fading():
    svc = FrameService(10.0, 100, 1e-3, fading="nakagami", nakagami_m=2.0, fading_seed=1,
                       error_seed=2)
    assert frame_kernel.frame_kernel(svc, 1e4) is None
    assert FrameQueue(svc, 1e4, 0.1, t_end=1.0).kernel is None
    with pytest.raises(ValueError, match="Nakagami"):
        FrameKernel(svc, 1e4)


@needs_kernel
def test_no_kernel_where_its_bits_differ_from_numpys(monkeypatch):
    """The check the kernel passes before it is used: one frame's bits off by one ulp."""
    svc = service("rayleigh-fbl")
    assert frame_kernel.frame_kernel(svc, 1e4) is not None
    bits_at = FrameService.bits_at

    def off_by_an_ulp(self, frames, bandwidth=None):
        b = bits_at(self, frames, bandwidth)
        i = int(np.argmax(b))
        b[i] = np.nextafter(b[i], np.inf)
        return b

    monkeypatch.setattr(FrameService, "bits_at", off_by_an_ulp)
    monkeypatch.setattr(frame_kernel, "_CHECKED", {})  # not the outcome kept from above
    assert frame_kernel.frame_kernel(svc, 1e4) is None
    assert FrameQueue(svc, 1e4, 0.1, t_end=1.0).kernel is None


@needs_kernel
def test_mostly_lost_frames_are_checked_on_more_rates(monkeypatch):
    """With e = 0.97 few of the 4096 check frames serve bits: 65536 more are compared."""
    svc = FrameService(10.0, 100, 0.97, fading_seed=3, error_seed=4)
    assert frame_kernel.frame_kernel(svc, 1e4) is not None
    bits_at = FrameService.bits_at

    def off_far_out(self, frames, bandwidth=None):
        b = bits_at(self, frames, bandwidth)
        far = np.flatnonzero((np.asarray(frames) >= 1 << 41) & (b > 0))
        if far.size:
            b[far[0]] = np.nextafter(b[far[0]], np.inf)
        return b

    monkeypatch.setattr(FrameService, "bits_at", off_far_out)
    monkeypatch.setattr(frame_kernel, "_CHECKED", {})
    assert frame_kernel.frame_kernel(svc, 1e4) is None
    ok = FrameService(10.0, 100, 1e-3, fading_seed=3, error_seed=4)  # not checked out there
    assert frame_kernel.frame_kernel(ok, 1e4) is not None
    # the outcome is kept by the service's parameters: a check is made once per process
    calls = []
    monkeypatch.setattr(FrameService, "bits_at",
                        lambda self, fr, bw=None: calls.append(1) or bits_at(self, fr, bw))
    other_seed = FrameService(10.0, 100, 1e-3, fading_seed=5, error_seed=6)
    assert frame_kernel.frame_kernel(other_seed, 1e4) is not None and not calls


def _outcomes(q: FrameQueue, t: np.ndarray, b: np.ndarray, cuts: list[int]):
    parts = [q.run(t[a:e], b[a:e]) for a, e in zip([0, *cuts], [*cuts, t.size], strict=True)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


@needs_kernel
@pytest.mark.parametrize("kind", list(SERVICES))
@settings(max_examples=40)
@given(
    gaps=st.lists(st.sampled_from([0.0, 0.0, 0.0, 0.25, 0.5, 1.0, 1.0, 2.0, 3.7, 40.0, 900.0]),
                  min_size=1, max_size=120),
    sizes=st.lists(st.integers(1, 30), min_size=120, max_size=120),
    deadline=st.sampled_from([0.0, 0.5, 1.0, 3.0, 7.5, 40.0, math.inf]),
    end=st.floats(0.05, 1.2),
    cuts=st.lists(st.integers(0, 120), max_size=3),
)
def test_compiled_queue_is_the_numpy_queue(kind, gaps, sizes, deadline, end, cuts):
    """Packet for packet, with the state carried over several calls (gaps and deadlines in
    frames; gaps of whole frames put packets exactly on frame starts)."""
    svc = service(kind)
    w = 1e4
    tf = svc.blocklength / w
    t = np.cumsum(gaps) * tf
    b = np.array(sizes[:t.size], dtype=float) * 100.0  # whole hundreds: exact ties under "ties"
    t_end = float(t[-1] + 10 * tf) * end
    cuts = sorted(c for c in cuts if c <= t.size)
    d = deadline * tf
    compiled = FrameQueue(svc, w, d, t_end=t_end)
    numpy_q = FrameQueue(svc, w, d, t_end=t_end, compiled=False)
    assert compiled.kernel is not None and numpy_q.kernel is None
    t1, d1 = _outcomes(compiled, t, b, cuts)
    t2, d2 = _outcomes(numpy_q, t, b, cuts)
    assert np.array_equal(t1, t2, equal_nan=True)
    assert np.array_equal(d1, d2)
    assert compiled.censored == numpy_q.censored
    done = ~np.isnan(t1)
    assert not done[np.argmin(done):].any() or done.all()  # queued: a suffix (FIFO, the end)
    assert np.all(t1[done] >= t[done] - 1e-12)


@needs_kernel
@pytest.mark.parametrize("compiled", [True, False])
def test_exact_ties_by_hand(compiled):
    """200 bits in every frame: a packet whose bits end on a frame's end leaves with it and
    leaves nothing to the next; one ending inside a frame leaves the rest to a packet queued
    at that frame's start. Frame boundaries of the departures, worked out by hand."""
    svc = service("awgn-shannon-ties")
    w = 1e4
    tf = svc.blocklength / w
    t = np.array([0.0, 0.0, 0.0, 5 * tf, 5 * tf, 5.5 * tf])
    b = np.array([200.0, 300.0, 100.0, 200.0, 100.0, 100.0])
    # frame 0: packet 0 exactly; frames 1-2: packet 1 (300) and packet 2 from the leftover;
    # frame 5: packet 3 exactly; frame 6: packet 4 (from frame 6 on: nothing was left in 5),
    # and packet 5 (queued at frame 6's start) from its leftover
    q = FrameQueue(svc, w, math.inf, t_end=1.0, compiled=compiled)
    t_out, dropped = q.run(t, b)
    assert (q.kernel is not None) == compiled
    assert np.array_equal(t_out, np.array([1, 3, 3, 6, 7, 7]) * tf) and not dropped.any()
    # a deadline of 1.5 frames: packet 1 (frames 1 and 2) would end at 3 > 1.5, so it is
    # dropped at the start of frame 1, and packet 2 (deadline in frame 1) with it; packet 4
    # (deadline 6.5, in frame 6) is dropped at 6, as frame 5 went to packet 3 whole; packet 5
    # (deadline 7) takes frame 6
    q = FrameQueue(svc, w, 1.5 * tf, t_end=1.0, compiled=compiled)
    t_out, dropped = q.run(t, b)
    assert np.array_equal(t_out, np.array([1, 1, 1, 6, 6, 7]) * tf)
    assert dropped.tolist() == [False, True, True, False, True, False]


@needs_kernel
def test_idle_frames_are_not_drawn():
    """Isolated packets 10 000 frames apart: only the frames serving them are computed."""
    svc = service("rayleigh-fbl")
    w = 1e4
    tf = svc.blocklength / w
    t = np.arange(2000) * 10_000.5 * tf
    b = np.full(t.size, 800.0)
    q = FrameQueue(svc, w, math.inf, t_end=float(t[-1] + 1.0))
    assert q.kernel is not None
    t_out, dropped = q.run(t, b)
    ref = FrameQueue(svc, w, math.inf, t_end=float(t[-1] + 1.0), compiled=False).run(t, b)
    assert np.array_equal(t_out, ref[0], equal_nan=True) and np.array_equal(dropped, ref[1])
    served = np.round((t_out - t) / tf)  # frames each packet spent
    assert q.frames_evaluated <= 1.5 * served.sum() + t.size
    assert q.frames_evaluated < 1e-3 * (t[-1] / tf)


@needs_kernel
def test_bad_arguments_are_refused():
    kernel = frame_kernel.frame_kernel(service("rayleigh-fbl"), 1e4)
    t, b = np.array([0.0, 1.0]), np.array([100.0, 100.0])
    with pytest.raises(ValueError, match="finite and >= 0"):
        kernel.queue(np.array([0.0, math.nan]), b, 0.01, 0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match="finite and >= 0"):
        kernel.queue(np.array([-1.0, 0.0]), b, 0.01, 0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match="tf > 0"):
        kernel.queue(t, b, 0.0, 0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match="deadline >= 0"):
        kernel.queue(t, b, 0.01, -0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match="-1 <= kc"):
        kernel.queue(t, b, 0.01, 0.1, -2, 0.0, 100)
    with pytest.raises(ValueError, match="last <= 2"):  # frame indices far from int64's end
        kernel.queue(t, b, 0.01, 0.1, -1, 0.0, 2**63 - 1)
    with pytest.raises(ValueError, match="1 / tf finite"):  # a subnormal frame duration
        kernel.queue(t, b, 5e-324, 0.1, -1, 0.0, 100)
    for bad in (0.0, -1.0, math.inf, -math.inf, math.nan):
        with pytest.raises(ValueError, match="finite and > 0 bit"):
            kernel.queue(t, np.array([100.0, bad]), 0.01, 0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match="equally long"):
        kernel.queue(t, b[:1], 0.01, 0.1, -1, 0.0, 100)
    with pytest.raises(ValueError, match=">= 0"):
        kernel.bits(np.array([3, -1]))
    with pytest.raises(ValueError, match="<= 2"):
        kernel.bits(np.array([3, 2**63 - 1]))
    import _cosim_frames as c
    with pytest.raises(TypeError, match="frames"):
        c.bits(np.zeros(2), kernel._keys, kernel._par, np.empty(2))
    with pytest.raises(ValueError, match="10 numbers"):
        c.bits(np.zeros(2, dtype=np.int64), kernel._keys, kernel._par[:5], np.empty(2))
    with pytest.raises(ValueError, match="one key"):
        c.bits(np.zeros(2, dtype=np.int64), kernel._keys[:2], kernel._par, np.empty(2))
    with pytest.raises(ValueError, match="one float per frame"):
        c.bits(np.zeros(2, dtype=np.int64), kernel._keys, kernel._par, np.empty(3))
