"""The look-back's preparation phase: predict ahead, compare later, bit-identical."""

import numpy as np
import pytest

from llampc.adaptation import LookBack, ModelBank, c_available, sample_bank
from llampc.adaptation.kernels import CKernel
from llampc.errors import LlampcInputError
from llampc.vehicle import ORCA, get_model, rk4

needs_c = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")
F = get_model("dynamic").numpy


def bank_with_outliers(n, seed):
    """A sampled bank with a few absurd models (their predictions blow up: non-finite errors)."""
    rng = np.random.default_rng(seed)
    theta = sample_bank(n, None, rng).theta.copy()
    theta[rng.choice(n, 5, replace=False), 4] = 1e30  # Df: the force overflows float32
    return ModelBank(theta, 0)


def closed_loop(steps, seed, slow_start=False):
    """Samples (x_prev, u, x_obs) of the true plant plus observation noise, incl. a low-speed part
    (|vx| < 0.1: the kernel's exact tanh branch) and a psi that wraps."""
    rng = np.random.default_rng(seed)
    true = ORCA.scaled(Df=0.7, Dr=0.65).theta
    x = np.array([3.0, -2.0, 3.1, 0.05 if slow_start else 1.5, 0.0, 0.0])
    out = []
    for k in range(steps):
        u = np.array([0.5 + 0.3 * np.sin(0.15 * k), 0.3 * np.sin(0.25 * k + rng.uniform(0, 0.2))])
        xn = rk4(F, x, u, true, ORCA.fixed, 0.02, 10)
        x_obs = xn + rng.normal(0, 1e-3, 6)
        out.append((x, u, x_obs))
        x = x_obs
    return out


@needs_c
@pytest.mark.parametrize("n, weights, substeps, threads, compare_threads", [
    (5000, (1, 1, 1, 1, 1, 1), 1, 2, 2),      # 5 chunks, the last one partial, two OpenMP threads
    (5000, (1, 1, 1, 1, 1, 1), 1, 2, None),   # the comparison on one thread (the default at this size)
    (5000, (0, 0, 0.5, 1, 1, 0.01), 2, 2, 2),  # x, y not integrated (zero weights), two substeps
    (700, (1, 2, 1, 1, 1, 1), 1, 1, None),     # one partial chunk
])
def test_predict_then_window_is_bit_identical_to_fused_pass(n, weights, substeps, threads, compare_threads):
    bank = bank_with_outliers(n, n + substeps)
    kern = CKernel(bank.theta, "dynamic", bank.consts, weights, substeps, threads)
    if compare_threads is not None:
        kern.compare_threads = compare_threads
    assert kern.compare_threads == (compare_threads or 1)
    ref_k = CKernel(bank.theta, "dynamic", bank.consts, weights, substeps, threads)
    W, k = 4, 7
    fused = [np.zeros((W, n), np.float32), np.zeros(n), np.zeros(n, np.int32)]
    split = [np.zeros((W, n), np.float32), np.zeros(n), np.zeros(n, np.int32)]
    pred = kern.prediction_buffer()
    assert pred.dtype == np.float32 and pred.size >= 6 * n
    saw_bad = False
    for step, (x, u, xo) in enumerate(closed_loop(25, n, slow_start=substeps == 2)):
        slot, sub = step % W, step >= W
        tk_f, tk_s = np.empty(k, np.int64), np.empty(k, np.int64)
        rf = ref_k.window_step(x, u, xo, 0.02, fused[0][slot], fused[1], fused[2], sub, tk_f)
        pred[...] = np.nan  # whatever was there before must not matter
        kern.predict(x, u, 0.02, pred)
        rs = kern.window_from_prediction(pred, x, xo, split[0][slot], split[1], split[2], sub, tk_s)
        assert rf == rs
        assert np.array_equal(tk_f[: rf[2]], tk_s[: rs[2]])
        for a, b in zip(fused, split, strict=True):
            assert a.tobytes() == b.tobytes()
        # the same errors as the plain kernel step (the oracle of the fused path's own tests)
        e = ref_k.step(x, u, xo, 0.02)
        e[~np.isfinite(e)] = np.inf
        assert e.tobytes() == split[0][slot].tobytes()
        saw_bad |= rf[1] > 0
    assert saw_bad  # the outliers exercised the non-finite bookkeeping


def lookback(bank, **kw):
    return LookBack(bank, window=5, backend="c", resync_every=7, **kw)


def assert_same_state(a: LookBack, b: LookBack):
    assert a.best == b.best and a.count == b.count and a.n_rejected == b.n_rejected
    assert a.window_errors.tobytes() == b.window_errors.tobytes()  # the sums and the excluded models


@needs_c
def test_prepared_closed_loop_equals_fused_loop():
    bank = bank_with_outliers(3000, 1)
    ref, prep = lookback(bank), lookback(bank)
    samples = closed_loop(30, 2)
    for i, (x, u, xo) in enumerate(samples):
        bi = prep.update(x, u, xo)
        assert bi == ref.update(x, u, xo)
        assert_same_state(ref, prep)
        if ref.ready:  # best_k: the first call arms the fused top-k, later ones return it
            assert np.array_equal(ref.best_k(9), prep.best_k(9))
        if i + 1 < len(samples):  # prepare the next sample, as the controller does after its step
            assert prep.prepare(*samples[i + 1][:2])
    assert prep.n_prepared == len(samples) - 1 and ref.n_prepared == 0


@needs_c
def test_stale_prediction_falls_back_to_fused_path():
    bank = sample_bank(2500, None, np.random.default_rng(4))
    samples = closed_loop(12, 5)
    ref, prep = lookback(bank), lookback(bank)
    for x, u, xo in samples:
        ref.update(x, u, xo)
        # prepared with another input, or an x one ulp away: must not be used
        prep.prepare(x, u + np.array([0.0, 1e-3]))
        prep.update(x, u, xo)
        prep.prepare(np.nextafter(x, np.inf), u)
        prep.update(x, u, xo)
        ref.update(x, u, xo)
        assert_same_state(ref, prep)
    assert prep.n_prepared == 0


@needs_c
def test_failed_prediction_leaves_nothing_prepared(monkeypatch):
    bank = sample_bank(2500, None, np.random.default_rng(6))
    ref, prep = lookback(bank), lookback(bank)

    def broken(x_prev, u_prev, dt, pred):
        pred[...] = 0.0  # garbage in the buffer, then a failure
        raise RuntimeError("boom")

    (_, kernel), = prep.kernel.parts  # the C kernel of the whole bank
    monkeypatch.setattr(kernel, "predict", broken)
    for x, u, xo in closed_loop(8, 7):
        with pytest.raises(RuntimeError, match="boom"):
            prep.prepare(x, u)
        assert prep.update(x, u, xo) == ref.update(x, u, xo)
        assert prep.n_prepared == 0  # nothing was marked prepared: the update took the fused path
        assert_same_state(ref, prep)


@needs_c
def test_rejected_sample_during_pending_prepare():
    bank = sample_bank(2500, None, np.random.default_rng(8))
    samples = closed_loop(10, 9)
    ref, prep = lookback(bank), lookback(bank)
    for x, u, xo in samples[:6]:
        ref.update(x, u, xo)
        prep.update(x, u, xo)
    x, u, xo = samples[6]
    assert prep.prepare(x, u)
    bad_obs = xo.copy()
    bad_obs[3] = np.nan
    best = prep.best
    assert prep.update(x, u, bad_obs) == best and prep.last_rejected and prep.n_rejected == 1
    ref.update(x, u, bad_obs)
    assert_same_state(ref, prep)
    for x, u, xo in samples[6:]:  # the chain goes on (fused, then prepared) exactly as the reference
        assert prep.update(x, u, xo) == ref.update(x, u, xo)
        assert_same_state(ref, prep)
    # the prediction was consumed by the rejected update, not kept for samples[6] (the same x, u)
    assert prep.n_prepared == 0
    assert not prep.prepare(np.full(6, np.nan), u)  # nothing to prepare from a non-finite state


@needs_c
def test_reset_drops_the_prepared_prediction():
    bank = sample_bank(2100, None, np.random.default_rng(10))
    look, ref = lookback(bank), lookback(bank)
    x, u, xo = closed_loop(1, 11)[0]
    assert look.prepare(x, u)
    look.reset()
    assert look.update(x, u, xo) == ref.update(x, u, xo)
    assert look.n_prepared == 0 and look.count == 1
    assert look.prepare(x, u) and look.prepare(x, u)  # a second prepare replaces the first
    look.update(x, u, xo)
    ref.update(x, u, xo)
    assert look.n_prepared == 1
    assert_same_state(ref, look)


def test_prepare_without_fused_kernel_is_a_no_op():
    bank = sample_bank(50, None, np.random.default_rng(12))
    look = LookBack(bank, window=3, backend="numpy32")
    assert not look.can_prepare
    x, u, xo = closed_loop(1, 13)[0]
    assert not look.prepare(x, u)
    assert look.update(x, u, xo) is None and look.count == 1
    assert look.n_prepared == 0


def test_prepare_ahead_is_a_bool_or_auto():
    bank = sample_bank(10, None, np.random.default_rng(0))
    with pytest.raises(LlampcInputError, match="prepare_ahead"):
        LookBack(bank, prepare_ahead="yes")
    assert LookBack(bank).prepare_ahead is c_available()   # "auto": whenever the C kernel runs the bank
    assert LookBack(bank, prepare_ahead=True).prepare_ahead is True
    assert LookBack(bank, prepare_ahead=False).prepare_ahead is False
    assert LookBack(bank, backend="numpy32").prepare_ahead is False   # nothing to prepare without C
