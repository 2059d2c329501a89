"""The C kernel's inline float32 approximations (atan, sin) and its sign(vx) shortcut for tanh."""

import numpy as np
import pytest

from llampc.adaptation import c_available, make_kernel, sample_bank
from llampc.vehicle.dynamics import V_SLIP_MIN

pytestmark = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")


def _approx(which, x):
    from llampc.adaptation.kernels import _bank_c

    x = np.ascontiguousarray(x, np.float32)
    y = np.empty_like(x)
    _bank_c.approx(which, x, y)
    return y


def test_atan_matches_float64_to_a_few_ulp_incl_large_arguments():
    x = np.concatenate([np.linspace(-4, 4, 400_001), np.geomspace(1e-30, 1e30, 200_001),
                        -np.geomspace(1e-30, 1e30, 2001), [0.0, 1.0, -1.0]]).astype(np.float32)
    ref = np.arctan(x.astype(np.float64))
    rel = np.abs(_approx(0, x) - ref) / np.maximum(np.abs(ref), 1e-38)
    assert rel.max() < 2.5e-7, rel.max()  # measured 1.5e-7
    y = _approx(0, np.array([np.inf, -np.inf, np.nan], np.float32))
    assert y[0] == np.float32(np.pi / 2) and y[1] == -np.float32(np.pi / 2) and np.isnan(y[2])


def test_sin_matches_float64_in_absolute_terms_after_range_reduction():
    # |x| <= 8 covers the kernel's arguments (psi wrapped to [-pi, pi] plus the stage increments and the
    # pi/2 of cos; C atan(.) with C < 5): measured 1.8e-7
    x = np.linspace(-8, 8, 2_000_001).astype(np.float32)
    err = np.abs(_approx(1, x) - np.sin(x.astype(np.float64)))
    assert err.max() < 2.5e-7, err.max()
    # beyond, the 2 pi of the reduction (float32) costs ~2.7e-8 per period: measured 2.7e-6 at |x| = 100
    x = np.linspace(-100, 100, 2_000_001).astype(np.float32)
    err = np.abs(_approx(1, x) - np.sin(x.astype(np.float64)))
    assert np.all(err < 2.5e-7 + 3e-8 * np.abs(x)), np.max(err - 3e-8 * np.abs(x))
    small = np.geomspace(1e-30, 1.5, 10001).astype(np.float32)  # near 0: relative accuracy kept
    rel = np.abs(_approx(1, small) - np.sin(small.astype(np.float64))) / np.sin(small.astype(np.float64))
    assert rel.max() < 2.5e-7, rel.max()
    y = _approx(1, np.array([np.inf, -np.inf, np.nan], np.float32))
    assert not np.any(np.isfinite(y))  # a diverged model cannot come back finite


@pytest.mark.parametrize("substeps", [1, 2])
@pytest.mark.parametrize("vx", [3.0, 0.3, 0.12, 0.1, 0.05, 0.0, -0.02])
def test_sign_shortcut_for_tanh_is_exact(vx, substeps):
    # the kernel's step replaces tanh(vx / V_ROLL) by sign(vx) and falls back per chunk where |vx| < 0.1:
    # bit-identical to the compiled module's forced exact tanhf path (step_dynamic(..., exact_tanh=True))
    from llampc.adaptation.kernels import _bank_c

    rng = np.random.default_rng(3)
    bank = sample_bank(2500, None, rng)
    x = np.array([1.0, -2.0, 0.7, vx, 0.05, 1.5])
    u = np.array([0.3 if vx > V_SLIP_MIN else 0.0, 0.2])
    x_obs = x + np.array([0.02 * vx, 0.001, 0.03, 0.01, 0.0, 0.02])
    fast = make_kernel(bank, np.ones(6), "c", substeps=substeps).step(x, u, x_obs, 0.02)
    exact = np.empty(bank.n, np.float32)
    _bank_c.step_dynamic(np.ascontiguousarray(bank.theta.T, np.float32), bank.n, tuple(bank.consts.tolist()),
                         tuple(x[2:].tolist()), tuple(u.tolist()), tuple((x_obs - x).tolist()), (1.0,) * 6, 0.02,
                         substeps, 2, exact, True)
    assert np.all(np.isfinite(fast))
    np.testing.assert_array_equal(fast, exact)


def test_diverging_models_stay_non_finite():
    theta = sample_bank(2, None, np.random.default_rng(0)).theta.copy()
    theta[1, 4] = 1e38  # Df: finite in float32, the forces overflow
    from llampc.adaptation import ModelBank

    e = make_kernel(ModelBank(theta, 0), np.ones(6), "c").step(np.array([0, 0, 0.3, 2.0, 0.3, 2.0]),
                                                               [0.5, 0.3], np.array([0.04, 0, 0.3, 2, 0.3, 2.0]),
                                                               0.02)
    assert np.isfinite(e[0]) and not np.isfinite(e[1])


def _approx2(y, x):
    from llampc.adaptation.kernels import _bank_c

    y = np.ascontiguousarray(y, np.float32)
    x = np.ascontiguousarray(x, np.float32)
    out = np.empty_like(y)
    _bank_c.approx(2, y, out, x)
    return out


def test_slip_angle_atan_of_a_ratio_with_one_division():
    # atan(y / x), x = max(vx, V_SLIP_MIN) > 0, y = omega * l +- vy: every octant, ratios 1e-30..1e30, |y| = x
    rng = np.random.default_rng(5)
    x = np.concatenate([np.full(200_001, 0.1), rng.uniform(0.1, 5, 200_001), np.geomspace(1e-15, 1e15, 200_001)])
    y = np.concatenate([np.linspace(-5, 5, 200_001), rng.uniform(-1, 1, 200_001) * rng.choice([1e-3, 1, 1e3], 200_001),
                        np.geomspace(1e15, 1e-15, 200_001) * rng.choice([-1, 1], 200_001)])
    x, y = x.astype(np.float32), y.astype(np.float32)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    got = _approx2(y, x)
    rel = np.abs(got - ref) / np.maximum(np.abs(ref), 1e-38)
    assert rel.max() < 2.5e-7, rel.max()  # measured 1.6e-7 (one rounding of the ratio + the polynomial's 1.5e-7)
    eq = _approx2(np.float32([0.3, -0.3, 0.0, -0.0]), np.float32([0.3, 0.3, 0.1, 0.1]))
    assert abs(eq[0] - np.pi / 4) < 1e-7 and abs(eq[1] + np.pi / 4) < 1e-7 and eq[2] == 0 and eq[3] == 0
    inf = _approx2(np.float32([np.inf, -np.inf]), np.float32([0.1, 0.1]))
    assert inf[0] == np.float32(np.pi / 2) and inf[1] == -np.float32(np.pi / 2)


def test_small_angle_sin_cos_on_the_range_the_kernel_relies_on():
    # the heading of RK4 stages 2-4 by angle addition: sin/cos of d = c h omega for |d| <= D_MAX = 0.5
    from llampc.adaptation.kernels import _bank_c

    d = np.concatenate([np.linspace(-0.5, 0.5, 1_000_001), np.geomspace(1e-30, 0.5, 10001)]).astype(np.float32)
    s, c = np.empty_like(d), np.empty_like(d)
    _bank_c.approx(3, d, s)
    _bank_c.approx(4, d, c)
    d64 = d.astype(np.float64)
    assert np.max(np.abs(s - np.sin(d64))) < 6e-8 and np.max(np.abs(c - np.cos(d64))) < 6e-8
    nz = d64 != 0
    assert np.max(np.abs(s[nz] - np.sin(d64[nz])) / np.abs(np.sin(d64[nz]))) < 2.5e-7  # relative near 0 too


@pytest.mark.parametrize("substeps", [1, 2])
@pytest.mark.parametrize("omega", [6.0, 24.0, 25.5, 40.0, -120.0])
def test_heading_by_angle_addition_and_its_fallback_agree_with_float64(omega, substeps):
    # |d| = h omega at the last stage crosses D_MAX = 0.5 near |omega| = 25 (dt 0.02, one substep): counted
    # with an instrumented build, 6 and 24 take the angle addition at every stage, 25.5 and 40 fall back
    # to sin/cos of psi directly at the last stage (one substep), -120 at every stage (one substep) and in
    # the first substep's stages 3-4 (two)
    rng = np.random.default_rng(int(abs(omega)) + substeps)
    bank = sample_bank(2500, None, rng)
    ref_k = make_kernel(bank, np.ones(6), "numpy64", substeps=substeps)
    k = make_kernel(bank, np.ones(6), "c", substeps=substeps)
    for psi in (0.3, -3.1, 2.9):
        x = np.array([4.0, -3.0, psi, 2.5, 0.3, omega])
        u = np.array([0.5, 0.2])
        xo = x + np.array([0.05, 0.01, 0.02 * omega, 0.02, -0.01, 0.3])
        ref = ref_k.step(x, u, xo, 0.02)
        got = k.step(x, u, xo, 0.02)
        fin = np.isfinite(ref)
        assert np.array_equal(fin, np.isfinite(got))
        d = np.abs(np.sqrt(got[fin].astype(np.float64)) - np.sqrt(ref[fin]))  # bounds the prediction error
        assert np.max(d) < 2e-5 * max(1.0, abs(omega) / 10), np.max(d)
