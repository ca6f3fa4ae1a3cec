"""The counter-based streams: Philox4x64-10 (compiled, and in numpy) against numpy's Philox,
random access."""

from __future__ import annotations

import shutil
import sysconfig

import numpy as np
import pytest
from scipy import stats
from scipy.special import gammainc

from cosim.network import counter
from cosim.network.counter import (
    CounterStream,
    exponential,
    joint_words_at,
    philox4x64,
    stream_words,
    uniforms_of,
)
from cosim.network.service import FrameService


def numpy_word(key: np.ndarray, k: int) -> int:
    """Output k of numpy's Philox(key=key) from its start: block k // 4 (counter k // 4 + 1)."""
    return int(np.random.Philox(key=key, counter=k >> 2).random_raw(4)[k & 3])


def test_known_answer():
    # Random123's known-answer vector for Philox4x64-10: counter 0, key 0.
    got = philox4x64(np.array([0], dtype=np.uint64), np.zeros(2, np.uint64))[:, 0]
    assert [int(w) for w in got] == [0x16554D9ECA36314C, 0xDB20FE9D672D0FDC,
                                     0xD7E772CEE186176B, 0x7E68B68AEC7BA23B]


@pytest.fixture(params=["compiled", "numpy"])
def evaluator(request, monkeypatch):
    """Each evaluator of words at arbitrary indices in turn (the compiled one where built)."""
    if request.param == "numpy":
        monkeypatch.setattr(counter, "_c_words", None)
    elif counter._c_words is None:
        pytest.skip("_cosim_philox is not built (no C compiler at install)")
    return request.param


def test_the_compiled_evaluator_is_built_where_a_compiler_is():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}): the install uses numpy's evaluator")
    assert counter._c_words is not None, "setup.py did not build _cosim_philox"


def test_the_compiled_evaluator_refuses_bad_buffers():
    if counter._c_words is None:
        pytest.skip("_cosim_philox is not built")
    idx, key = np.arange(4, dtype=np.uint64), np.zeros(2, dtype=np.uint64)
    with pytest.raises(TypeError, match="idx"):
        counter._c_words(idx.astype(np.float64), key, np.empty(4, dtype=np.uint64))
    with pytest.raises(ValueError, match="contiguous"):  # numpy's own refusal
        counter._c_words(idx, key, np.empty(8, dtype=np.uint64)[::2])
    with pytest.raises(BufferError):  # read-only
        counter._c_words(idx, key, b"\0" * 32)
    with pytest.raises(ValueError, match="out"):
        counter._c_words(idx, key, np.empty(3, dtype=np.uint64))
    with pytest.raises(ValueError, match="pairs"):
        counter._c_words(idx, np.zeros(3, dtype=np.uint64), np.empty(4, dtype=np.uint64))


@pytest.mark.parametrize("seed", [0, 5, 2**63 + 11])
def test_vectorised_philox_is_numpys(seed, evaluator):
    key = np.random.SeedSequence(seed).generate_state(2, np.uint64)
    rng = np.random.default_rng(seed % 2**32)
    ks = np.concatenate([np.arange(50), rng.integers(0, 2**63, 200, dtype=np.int64),
                         [2**63 - 1, 2**32 - 1, 2**32]]).astype(np.uint64)
    expect = [numpy_word(key, int(k)) for k in ks]
    assert [int(w) for w in stream_words(ks, key)] == expect  # unsorted: one block per index
    order = np.argsort(ks)
    assert [int(w) for w in stream_words(ks[order], key)] == [expect[i] for i in order]
    start = np.random.Generator(np.random.Philox(key=key)).random(1000)  # the stream itself
    assert np.array_equal(uniforms_of(stream_words(np.arange(1000), key)), start)


def test_several_keys_share_one_pass(evaluator):
    keys = np.stack([np.random.SeedSequence(s).generate_state(2, np.uint64) for s in (1, 2, 3)])
    ctr = np.random.default_rng(6).integers(0, 2**62, 9000).astype(np.uint64)  # 3 passes
    blocks = philox4x64(ctr, keys)
    assert blocks.shape == (3, 4, 9000)
    for key, got in zip(keys, blocks, strict=True):
        for i in (0, 4095, 4096, 8999):
            ref = np.random.Philox(key=key, counter=int(ctr[i]) - 1).random_raw(4)
            assert got[:, i].tolist() == ref.tolist()
    streams = [CounterStream(np.random.SeedSequence(s)) for s in (4, 5)]
    whole = [st.words(0, 3_000_000) for st in streams]
    rng = np.random.default_rng(7)
    for idx in (np.sort(rng.choice(3_000_000, 3000, replace=False)),  # sparse: one pass
                np.sort(rng.choice(30_000, 3000, replace=False)),  # dense: the whole span
                rng.permutation(30_000)[:3000],  # the same, unsorted
                np.arange(10, 20_000), rng.permutation(30_000)[:50]):  # numpy's, run by run
        got = joint_words_at(streams, idx)
        assert all(np.array_equal(g, w[idx]) for g, w in zip(got, whole, strict=True))


def test_dense_draws_stay_within_their_span_limit():
    """Indices dense enough for a whole-span draw (the cost model's: one in 40 of the span,
    isolated), but over a span past _SPAN_MAX, are drawn without the span (memory bounded by
    the indices: about 15 MB here against 38 MB drawn whole), and stay numpy's words."""
    import tracemalloc

    from cosim.network.counter import _SPAN_MAX

    streams = [CounterStream(np.random.SeedSequence(s)) for s in (8, 9)]
    span = 2 * _SPAN_MAX
    idx = np.sort(np.random.default_rng(10).choice(span, 115_000, replace=False))
    tracemalloc.start()
    try:
        got = joint_words_at(streams, idx)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 0.75 * span * 8  # a whole-span draw holds span words of 8 bytes
    for g, st in zip(got, streams, strict=True):
        for i in (0, 1, 57_000, 114_999):
            assert int(g[i]) == int(st.words(int(idx[i]), int(idx[i]) + 1)[0])


def test_range_and_random_access_agree():
    s = CounterStream(np.random.SeedSequence(3), exponential)
    whole = s.values(0, 20_000)
    rng = np.random.default_rng(4)
    sparse = np.sort(rng.choice(20_000, 700, replace=False))  # many short runs: vectorised
    assert np.array_equal(s.at(sparse), whole[sparse])
    runs = np.concatenate([np.arange(100, 900), np.arange(5000, 9000)])  # long runs: numpy's
    assert np.array_equal(s.at(runs), whole[runs])
    shuffled = rng.permutation(20_000)[:5000]
    assert np.array_equal(s.at(shuffled), whole[shuffled])
    assert [s.value(int(k)) for k in (19_999, 0, 7)] == whole[[19_999, 0, 7]].tolist()
    w = s.words(0, 100)
    assert np.array_equal(uniforms_of(w), (w >> np.uint64(11)) * 2.0**-53)


def test_uniforms_are_uniform_and_gains_follow_their_laws():
    n = 200_000
    u = CounterStream(np.random.SeedSequence(8)).values(0, n)
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    for kw, law in [({"fading": "rayleigh"}, stats.expon()),
                    ({"fading": "nakagami", "nakagami_m": 2.0}, stats.gamma(2.0, scale=0.5)),
                    ({"fading": "nakagami", "nakagami_m": 0.7}, stats.gamma(0.7, scale=1 / 0.7))]:
        svc = FrameService(20.0, 200, 1e-3, fading_seed=9, error_seed=10, **kw)
        g = svc.gains(0, n)
        assert stats.kstest(g, law.cdf).pvalue > 1e-3, kw
        assert np.array_equal(svc.gains(1000, 1100), g[1000:1100])


def test_nakagami_inversion_is_exact():
    svc = FrameService(20.0, 200, 1e-3, fading="nakagami", nakagami_m=2.0, fading_seed=1,
                       error_seed=2)
    g = svc.gains(0, 1000)
    u = uniforms_of(CounterStream(np.random.SeedSequence(1)).words(0, 1000))
    assert np.allclose(gammainc(2.0, 2.0 * g), u, rtol=0, atol=1e-13)


@pytest.mark.parametrize("lookahead", [0, 7, 300])
def test_search_does_not_depend_on_the_window(lookahead, monkeypatch):
    def searches(look):
        monkeypatch.setattr(FrameService, "lookahead", look)
        svc = FrameService(20.0, 200, 0.05, fading="rayleigh", fading_seed=1, error_seed=2)
        rng = np.random.default_rng(0)
        k, out = 0, []
        for _ in range(300):  # busy stretches and idle gaps, forward and backward
            k = max(0, k + int(rng.choice([-40, 0, 1, 2, 50, 900])))
            out.append(svc.finish_frame(k, float(rng.uniform(1.0, 5000.0))))
        return out

    ref = searches(0)
    got = searches(lookahead)
    assert [k for k, _ in got] == [k for k, _ in ref]
    assert np.allclose([x for _, x in got], [x for _, x in ref], rtol=0, atol=1e-6)
