"""The counter-based streams: Philox4x64-10 in numpy against numpy's Philox, random access."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.special import gammainc

from cosim.network.counter import CounterStream, exponential, philox_word0, uniforms_of
from cosim.network.service import FrameService


def numpy_word(key: np.ndarray, k: int) -> int:
    """Word 0 of Philox4x64-10 at counter (k, 0, 0, 0), from numpy (which pre-increments)."""
    return int(np.random.Philox(key=key, counter=(k - 1) % 2**256).random_raw())


def test_known_answer():
    # Random123's known-answer vector for Philox4x64-10: counter 0, key 0.
    assert int(philox_word0(np.array([0], dtype=np.uint64), np.zeros(2, np.uint64))[0]) == \
        0x16554D9ECA36314C


@pytest.mark.parametrize("seed", [0, 5, 2**63 + 11])
def test_vectorised_philox_is_numpys(seed):
    key = np.random.SeedSequence(seed).generate_state(2, np.uint64)
    rng = np.random.default_rng(seed % 2**32)
    ks = np.concatenate([np.arange(50), rng.integers(0, 2**63, 200, dtype=np.int64),
                         [2**63 - 1, 2**32 - 1, 2**32]]).astype(np.uint64)
    got = philox_word0(ks, key)
    assert [int(w) for w in got] == [numpy_word(key, int(k)) for k in ks]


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
