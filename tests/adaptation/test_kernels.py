import numpy as np
import pytest

from llampc.adaptation import (
    ModelBank,
    available_backends,
    c_available,
    make_kernel,
    resolve_backend,
    sample_bank,
)
from llampc.errors import LlampcInputError
from llampc.vehicle import ORCA, get_model, rk4
from llampc.vehicle.dynamics import V_SLIP_MIN

needs_c = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")
UNIT = np.ones(6)


def brute_force_errors(bank, x_prev, u, x_obs, w, dt=0.02, substeps=1):
    """Oracle: rk4 of each model on its own, from the unshifted state, float64."""
    out = np.empty(bank.n)
    for j in range(bank.n):
        f = get_model(bank.structure_name(j)).numpy
        r = rk4(f, x_prev, u, bank.theta[j], bank.consts, dt, substeps) - x_obs
        out[j] = np.sum(w * r * r)
    return out


def random_cases(rng, n, low_speed=False):
    """States on a 10 m track incl. standstill, reversing creep and low speed; observations nearby."""
    vx = rng.uniform(-0.05, 2 * V_SLIP_MIN, n) if low_speed else rng.uniform(0.0, 3.5, n)
    x = np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-60, 60, n), vx,
                         rng.uniform(-0.8, 0.8, n), rng.uniform(-6, 6, n)])
    u = np.column_stack([rng.uniform(-0.1, 1, n), rng.uniform(-0.35, 0.35, n)])
    dx = rng.normal(0, 1, (n, 6)) * [0.05, 0.05, 0.05, 0.1, 0.1, 0.5]
    return x, u, x + dx


def test_numpy64_equals_per_model_rk4_oracle():
    rng = np.random.default_rng(0)
    bank = sample_bank(40, None, rng, structures=("dynamic", "kinematic"))
    w = rng.uniform(0.1, 2, 6)
    for x, u, xo in zip(*random_cases(rng, 4), strict=True):
        for sub in (1, 3):
            e = make_kernel(bank, w, "numpy64", substeps=sub).step(x, u, xo, 0.02)
            np.testing.assert_allclose(e, brute_force_errors(bank, x, u, xo, w, 0.02, sub), rtol=1e-9, atol=1e-15)


def _agree(e, ref, tol):
    # |sqrt(e) - sqrt(ref)| <= ||pred - pred_ref||_W (triangle inequality): bounds the float32 prediction error
    d = np.abs(np.sqrt(e.astype(np.float64)) - np.sqrt(ref))
    assert np.max(d) < tol, np.max(d)


@pytest.mark.parametrize("backend", ["numpy32", pytest.param("c", marks=needs_c)])
@pytest.mark.parametrize("low_speed", [False, True])
@pytest.mark.parametrize("substeps", [1, 2])
def test_float32_backends_agree_with_float64(backend, low_speed, substeps):
    rng = np.random.default_rng(1 + low_speed + 2 * substeps)
    bank = sample_bank(3000, None, rng)  # > 2 chunks of the C kernel: threads and the tail loop run
    ref_k = make_kernel(bank, UNIT, "numpy64", substeps=substeps)
    k = make_kernel(bank, UNIT, backend, substeps=substeps)
    assert k.dtype == np.float32
    for x, u, xo in zip(*random_cases(rng, 6, low_speed), strict=True):
        _agree(k.step(x, u, xo, 0.02), ref_k.step(x, u, xo, 0.02), 1e-5)


@needs_c
def test_c_kernel_mixed_structures_agree_with_float64():
    rng = np.random.default_rng(5)
    bank = sample_bank(2500, None, rng, structures={"dynamic": 0.6, "kinematic": 0.4})
    perm = rng.permutation(bank.n)  # interleaved structures: the scatter path
    bank2 = ModelBank(bank.theta[perm], bank.structure[perm], bank.structures, bank.consts)
    for b in (bank, bank2):
        k = make_kernel(b, UNIT, "c")
        assert k.name == "c-float32+numpy-float32"
        ref = make_kernel(b, UNIT, "numpy64")
        for x, u, xo in zip(*random_cases(rng, 3), strict=True):
            _agree(k.step(x, u, xo, 0.02), ref.step(x, u, xo, 0.02), 1e-5)


@pytest.mark.parametrize("backend", ["numpy32", pytest.param("c", marks=needs_c)])
def test_float32_keeps_submicrometre_resolution_far_from_origin(backend):
    # observed state = exact float64 prediction of model 0, 10 m from the origin after many laps
    bank = sample_bank(64, None, np.random.default_rng(2), include=ORCA.theta)
    x = np.array([10.3, -9.7, 40.0, 2.5, 0.2, 3.0])
    u = np.array([0.7, 0.2])
    xo = rk4(get_model("dynamic").numpy, x, u, ORCA.theta, ORCA.fixed, 0.02)
    w = np.array([1, 1, 1, 0, 0, 0.0])  # positions and heading only
    e = make_kernel(bank, w, backend).step(x, u, xo, 0.02)
    assert np.sqrt(e[0]) < 1e-6  # < 1 um / 1 urad; a float32 absolute position would be ~1e-6 m coarse
    assert np.argmin(e) == 0


@pytest.mark.parametrize("backend", ["numpy32", pytest.param("c", marks=needs_c)])
def test_parameters_that_overflow_float32_give_inf(backend):
    theta = np.array([ORCA.theta, ORCA.theta])
    theta[1, 4] = 1e39
    e = make_kernel(ModelBank(theta, 0), UNIT, backend).step(np.array([0, 0, 0, 1, 0, 0.0]), [0.5, 0.1],
                                                            np.array([0.02, 0, 0, 1, 0, 0.0]), 0.02)
    assert np.isfinite(e[0]) and e[1] == np.inf


def test_auto_backend_says_which():
    bank = sample_bank(5, None, np.random.default_rng(0))
    k = make_kernel(bank, UNIT, "auto")
    assert k.name == ("c-float32" if c_available() else "numpy-float32")
    assert resolve_backend("auto") in available_backends()


def test_kernel_input_errors():
    bank = sample_bank(5, None, np.random.default_rng(0))
    with pytest.raises(LlampcInputError, match="unknown bank backend"):
        make_kernel(bank, UNIT, "cuda")
    with pytest.raises(LlampcInputError, match="weights"):
        make_kernel(bank, np.zeros(6))
    k = make_kernel(bank, UNIT, "numpy32")
    with pytest.raises(LlampcInputError, match="x_prev"):
        k.step(np.zeros(5), np.zeros(2), np.zeros(6), 0.02)
    with pytest.raises(LlampcInputError, match="dt"):
        k.step(np.zeros(6), np.zeros(2), np.zeros(6), 0.0)


@pytest.mark.parametrize("backend", ["numpy64", "numpy32", pytest.param("c", marks=needs_c)])
def test_heading_wrapped_by_the_observer_changes_nothing(backend):
    bank = sample_bank(200, None, np.random.default_rng(9))
    k = make_kernel(bank, UNIT, backend)
    x = np.array([1.0, 2.0, np.pi - 0.01, 2.0, 0.1, 2.0])
    u = np.array([0.5, 0.1])
    xo = rk4(get_model("dynamic").numpy, x, u, ORCA.theta, ORCA.fixed, 0.02, 10)
    wrapped = xo.copy()
    wrapped[2] -= 2 * np.pi  # observer reports psi in [-pi, pi)
    np.testing.assert_allclose(k.step(x, u, wrapped, 0.02), k.step(x, u, xo, 0.02), rtol=1e-6, atol=1e-12)


def test_without_the_compiled_module_auto_falls_back_to_numpy32(monkeypatch):
    import llampc.adaptation.kernels as kernels

    monkeypatch.setattr(kernels, "_bank_c", None)
    bank = sample_bank(5, None, np.random.default_rng(0))
    assert make_kernel(bank, UNIT, "auto").name == "numpy-float32"
    assert "c" not in available_backends()
    with pytest.raises(LlampcInputError, match="not available"):
        make_kernel(bank, UNIT, "c")


@needs_c
@pytest.mark.parametrize("substeps", [1, 2])
def test_c_kernel_results_do_not_depend_on_the_thread_count(substeps):
    # 5 chunks of 1024 models, the last one partial: every pass (errors, prediction, window with top-K)
    # splits them over 1, 2 or 3 threads; each chunk's result is its own, so the bytes are the same,
    # and equal window sums in different chunks still give the lowest index first
    from llampc.adaptation.kernels import CKernel

    rng = np.random.default_rng(11)
    bank = sample_bank(4500, None, rng)
    x, u, xo = (v[0] for v in random_cases(rng, 1))
    best = int(np.argmin(CKernel(bank.theta, "dynamic", bank.consts, UNIT, substeps, 1).step(x, u, xo, 0.02)))
    ties = sorted((best + 1024 * i) % bank.n for i in range(4))  # the best model in four chunks
    theta = bank.theta.copy()
    theta[ties] = theta[best]
    got = []
    for threads in (1, 2, 3):
        k = CKernel(theta, "dynamic", bank.consts, UNIT, substeps, threads)
        pred = k.prediction_buffer()
        k.predict(x, u, 0.02, pred)
        row, wsum, bad = np.full(bank.n, 0.5, np.float32), np.ones(bank.n), np.zeros(bank.n, np.int32)
        row[::9] = np.inf
        bad[::9] = 1
        row[ties], bad[ties] = 0.5, 0
        top = np.empty(40, np.int64)
        r = k.window_step(x, u, xo, 0.02, row, wsum, bad, True, top)
        written = np.concatenate([pred[:-1].ravel(), pred[-1, :, : bank.n % 1024].ravel()])
        got.append((k.step(x, u, xo, 0.02), written, r, row, wsum, bad, top))
    assert got[0][2] == (ties[0], 0, 40)  # ties: the lowest index
    assert list(got[0][6][:4]) == ties
    for other in got[1:]:
        for a, b in zip(got[0], other, strict=True):
            assert np.array_equal(np.asarray(a), np.asarray(b))


@needs_c
def test_c_kernel_buffers_of_the_wrong_size_raise_naming_the_entry_point():
    from llampc.adaptation.kernels import CKernel

    bank = sample_bank(1500, None, np.random.default_rng(4))
    k = CKernel(bank.theta, "dynamic", bank.consts, UNIT)
    x, u, xo = np.array([0, 0, 0.1, 2.0, 0, 0.5]), np.array([0.5, 0.1]), np.array([0.04, 0, 0.11, 2.0, 0, 0.5])
    n = bank.n
    with pytest.raises(ValueError, match="predict_dynamic: theta must hold 8[*]n float32, pred"):
        k.predict(x, u, 0.02, np.empty((1, 6, 1024), np.float32))
    with pytest.raises(ValueError, match="lookback_dynamic: row must hold n float32"):
        k.window_step(x, u, xo, 0.02, np.zeros(n - 1, np.float32), np.zeros(n), np.zeros(n, np.int32), False)
    with pytest.raises(ValueError, match="lookback_dynamic: .*topk_out 1..n int64"):
        k.window_step(x, u, xo, 0.02, np.zeros(n, np.float32), np.zeros(n), np.zeros(n, np.int32), False,
                      np.zeros(n + 1, np.int64))
    with pytest.raises(ValueError, match="window_pred_dynamic: pred must hold"):
        k.window_from_prediction(np.zeros((1, 6, 1024), np.float32), x, xo, np.zeros(n, np.float32), np.zeros(n),
                                 np.zeros(n, np.int32), False)
    with pytest.raises(ValueError, match="window_pred_dynamic: row must hold"):
        k.window_from_prediction(k.prediction_buffer(), x, xo, np.zeros(n, np.float32), np.zeros(n),
                                 np.zeros(n, np.int16), False)
