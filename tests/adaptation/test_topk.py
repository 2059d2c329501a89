"""Top-K of the look-back window: the compiled bounded-heap top-K equals the numpy reference exactly,
and both equal a full sort by (error, index) (the brute-force oracle)."""

import numpy as np
import pytest

from llampc.adaptation import LookBack, ModelBank, c_available, sample_bank
from llampc.adaptation.kernels import topk, topk_numpy
from llampc.errors import LlampcInputError

needs_c = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")


def brute_force(e, k, bad=None):
    """Full sort by (key, index), excluded and non-finite models dropped, the first k."""
    key = e if bad is None else np.where(bad != 0, np.inf, e)
    order = np.lexsort((np.arange(e.size), key))
    return np.array([j for j in order if np.isfinite(key[j])][:k], np.int64)


def random_case(rng):
    n = int(rng.choice([1, 2, 3, 7, int(rng.integers(1, 200)), int(rng.integers(1000, 6000))]))
    kind = rng.integers(4)
    if kind == 0:  # many ties
        e = rng.integers(0, 3, n).astype(np.float64)
    elif kind == 1:  # all equal
        e = np.full(n, 0.25)
    elif kind == 2:
        e = rng.exponential(1.0, n)
    else:  # float32 window sums with some ties and zeros
        e = np.round(rng.exponential(1.0, n), 2).astype(np.float32).astype(np.float64)
    e[rng.random(n) < rng.choice([0.0, 0.1, 0.6, 1.0])] = np.inf
    bad = None
    if rng.random() < 0.5:
        bad = (rng.random(n) < rng.choice([0.0, 0.2, 1.0])).astype(np.int32) * int(rng.integers(1, 4))
    k = int(rng.choice([1, 2, 100, n, n + 5, int(rng.integers(1, n + 1))]))
    return e, k, bad


def test_numpy_topk_equals_brute_force_over_random_cases():
    rng = np.random.default_rng(7)
    for _ in range(400):
        e, k, bad = random_case(rng)
        key = e if bad is None else np.where(bad != 0, np.inf, e)
        np.testing.assert_array_equal(topk_numpy(key, k), brute_force(e, k, bad))


@needs_c
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_c_topk_equals_numpy_over_random_cases(threads):
    rng = np.random.default_rng(threads)
    for _ in range(400):
        e, k, bad = random_case(rng)
        key = e if bad is None else np.where(bad != 0, np.inf, e)
        got = topk(e, k, bad, threads)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, topk_numpy(key, k))


@needs_c
def test_c_topk_ties_across_thread_chunks_keep_the_lowest_indices():
    e = np.ones(50_000)  # every chunk holds the same value: the answer is 0..k-1
    e[[10, 30_000]] = 0.5
    np.testing.assert_array_equal(topk(e, 5, None, 4), [10, 30_000, 0, 1, 2])
    e[:] = np.inf
    assert topk(e, 100, None, 2).size == 0


def test_topk_rejects_bad_input():
    with pytest.raises(LlampcInputError, match="topk: k = .*: must be an integer >= 1"):
        topk(np.zeros(3), 0)
    with pytest.raises(LlampcInputError, match="float64"):
        topk(np.zeros(3, np.float32), 1)
    with pytest.raises(LlampcInputError, match="int32"):
        topk(np.zeros(3), 1, np.zeros(3, np.int64))


@needs_c
@pytest.mark.parametrize("nan_rows", [False, True])
def test_lookback_best_k_c_equals_numpy_path(nan_rows):
    rng = np.random.default_rng(3)
    n = 3000
    theta = sample_bank(n, None, rng).theta.copy()
    theta[::7] = theta[0]  # duplicated models: equal window errors, ties everywhere
    bank = ModelBank(theta, 0)
    look = LookBack(bank, window=3, backend="c")
    assert look.kernel.backend == "c"  # best_k runs the compiled top-K
    x = np.array([0.0, 0.0, 0.1, 1.5, 0.05, 0.3])
    u = np.array([0.3, 0.1])
    for step in range(6):
        x_obs = x + rng.normal(0, 1e-3, 6)
        if nan_rows and step == 3:
            x_obs[3] = 1e30  # huge errors: the float32 ring stores +inf, those models are excluded
        look.update(x, u, x_obs)
        for k in (1, 5, 100, n, n + 1):
            expect = topk_numpy(look.window_errors, k) if look.ready else np.zeros(0, np.int64)
            np.testing.assert_array_equal(look.best_k(k), expect)
        if look.ready and look.best is not None:
            assert look.best_k(1)[0] == look.best
    if nan_rows:
        assert np.isinf(look.window_errors).any()  # the excluded path was exercised


@needs_c
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("k", [1, 100, 2999, 3000])
def test_lookback_best_k_fused_into_the_window_pass_equals_numpy(threads, k):
    rng = np.random.default_rng(4)
    n = 3000
    theta = sample_bank(n, None, rng).theta.copy()
    theta[::5] = theta[1]  # ties across chunks and threads
    look = LookBack(ModelBank(theta, 0), window=3, backend="c", threads=threads, resync_every=7)
    x = np.array([0.0, 0.0, 0.1, 1.5, 0.05, 0.3])
    u = np.array([0.3, 0.1])
    fused = 0
    for step in range(16):
        x_obs = x + rng.normal(0, 1e-3, 6)
        if step == 5:
            x_obs[3] = 1e30  # a row of +inf: every model excluded for 3 steps
        if step == 9:
            x_obs[4] = 3.0  # some models diverge less than others
        look.update(x, u, x_obs)
        fused += look._topk_cache is not None
        expect = topk_numpy(look.window_errors, k) if look.ready else np.zeros(0, np.int64)
        np.testing.assert_array_equal(look.best_k(k), expect)
    assert fused >= 10  # the fused path ran (not after a resync, nor before the first call)


@needs_c
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("prepare", [False, True])
def test_fused_recent_top_k_equals_the_top_k_of_the_recent_errors(threads, prepare):
    """The drop detector's short-window top-K, computed inside the fused window pass after a first
    call, is exactly the top-K of :meth:`LookBack.recent_errors` at every step (several chunks of
    models, both threads' heaps merged, the window filling up, a sample whose errors are all
    non-finite, and a second (k, m) that is computed as before)."""
    rng = np.random.default_rng(threads)
    bank = sample_bank(5000, None, rng)
    look = LookBack(bank, window=6, backend="c", threads=threads)
    assert look.recent_best_k(50, 2).size == 0            # no sample yet; the call sets the hint
    x = np.array([0.0, 0.0, 0.3, 2.0, 0.1, 0.5])
    for step in range(30):
        u = np.array([0.2 + 0.1 * np.sin(step), 0.2 * np.cos(step)])
        x_obs = x + rng.normal(0, [0.01, 0.01, 0.01, 0.05, 0.05, 0.2])
        if step == 12:
            x_obs[3] = 1e39                               # float32 overflow: every error non-finite
        if prepare:
            assert look.prepare(x, u)
        look.update(x, u, x_obs)
        for k, m in ((50, 2), (7, 3)):
            got = look.recent_best_k(k, m)
            np.testing.assert_array_equal(got, topk_numpy(look.recent_errors(m), k))
        if step in (12, 13):
            assert look.recent_best_k(50, 2).size == 0    # the non-finite sample is in the short window
        x = x_obs if step != 12 else x
    assert look._recent_cache is not None                  # the fused path ran (not only the fallback)
