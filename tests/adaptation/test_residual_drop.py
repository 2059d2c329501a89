"""The noise test's residual test (``[lookback] drop_residual_*``): the selected model's one-step lateral
residual, signed with the turn, on loaded samples."""

import numpy as np
import pytest

from llampc.adaptation import (
    FrictionEstimator,
    LookBack,
    LookBackSettings,
    ModelBank,
    sample_bank,
)
from llampc.adaptation.friction import DropDetector, NoiseCusum, ResidualCusum
from llampc.errors import LlampcInputError
from llampc.vehicle import ORCA, get_model, rk4

STD = np.array([0.002, 0.002, 0.017, 0.05, 0.05, 0.02])
"""Scatter of the synthetic residuals (orca-level noise)."""


def _sample(omega=2.0, vx=3.0):
    """A sample ``(x_prev, u_prev, x_obs)`` turning at ``omega`` (|vx omega| = 6 m/s^2 by default)."""
    x = np.array([0.0, 0.0, 0.0, vx, 0.0, omega])
    return x, np.array([0.5, 0.1]), x


def _warm(test, rng, omega=2.0):
    """Past the warm-up on zero-mean residuals; returns the detections seen."""
    hits = 0
    for _ in range(ResidualCusum.WARMUP + 100):
        hits += test.update(STD * rng.standard_normal(6), _sample(omega), 0.9)
    return hits


def test_residual_cusum_detects_a_turn_signed_deficit_on_loaded_samples():
    rng = np.random.default_rng(0)
    test = ResidualCusum(k=0.5, h=4.0, load=0.3)
    assert _warm(test, rng) <= 2  # noise alone: (almost) never
    while test.value > 0:  # settle
        test.update(np.zeros(6), _sample(), 0.9)
    deficit = np.zeros(6)
    deficit[[4, 5]] = -1.5 * STD[[4, 5]]  # a left turn (omega > 0): less vy and yaw rate than predicted
    hits = [test.update(deficit, _sample(), 0.9) for _ in range(4)]
    # S grows by about 1.5 sqrt(2) - 0.5 = 1.6 a step: over 4 at the 3rd (not at the first)
    assert not hits[0] and all(hits[2:])
    test.reset()
    assert test.value == 0.0


def test_residual_cusum_ignores_the_other_sign_and_unloaded_samples():
    for omega, resid, mu in ((2.0, +1.5, 0.9),   # left turn, more turn than predicted: not a drop
                             (-2.0, -1.5, 0.9),  # right turn: the same residual is the car turning more
                             (0.3, -1.5, 0.9),   # |vx omega| = 0.9 m/s^2 < 0.3 mu g: tyres not loaded
                             (2.0, -1.5, 3.0)):  # 6 m/s^2 < 0.3 x 3 g: not loaded at that friction
        test = ResidualCusum(k=0.5, h=4.0, load=0.3)
        _warm(test, np.random.default_rng(1), omega)
        e = np.zeros(6)
        e[[4, 5]] = resid * STD[[4, 5]]
        assert not any(test.update(e, _sample(omega), mu) for _ in range(20)), (omega, resid, mu)
        assert test.value == 0.0
    right = ResidualCusum(k=0.5, h=4.0, load=0.3)  # a right turn's deficit is positive vy and yaw rate
    _warm(right, np.random.default_rng(1), -2.0)
    e = np.zeros(6)
    e[[4, 5]] = 1.5 * STD[[4, 5]]
    assert any(right.update(e, _sample(-2.0), 0.9) for _ in range(4))


def test_residual_cusum_skips_missing_values():
    test = ResidualCusum(k=0.5, h=0.5, load=0.0)
    assert not test.update(None, _sample(), 0.9) and not test.update(np.zeros(6), None, 0.9)
    assert not test.update(np.full(6, np.nan), _sample(), 0.9) and not test.update(np.zeros(6), _sample(), np.nan)
    e = np.zeros(6)
    e[[4, 5]] = -STD[[4, 5]]
    assert not any(test.update(e, _sample(), 0.9) for _ in range(ResidualCusum.WARMUP))  # still warming up
    assert test.update(e, _sample(), 0.9)  # the first after the warm-up (z = sqrt 2): the skipped ones did not count


def test_lookback_residual_is_the_models_signed_one_step_error():
    theta = np.array([ORCA.theta, ORCA.scaled(Df=0.6, Dr=0.6).theta])
    look = LookBack(ModelBank(theta, 0), window=2, backend="numpy64")
    assert look.residual(0) is None  # no sample yet
    f = get_model("dynamic").numpy
    x, u = np.array([0.0, 0.0, 0.0, 3.0, 0.1, 2.0]), np.array([0.6, 0.3])
    x_obs = rk4(f, x, u, theta[1], ORCA.fixed, 0.02, 1)  # the plant is the low-grip model
    look.update(x, u, x_obs)
    np.testing.assert_allclose(look.residual(1), 0.0, atol=1e-12)
    r0 = look.residual(0)
    np.testing.assert_allclose(r0, x_obs - rk4(f, x, u, theta[0], ORCA.fixed, 0.02, 1), atol=1e-15)
    assert r0[5] < 0  # the nominal model predicts more yaw rate than the low-grip plant gives (left turn)
    assert float(np.sum(look.weights * r0 ** 2)) == pytest.approx(float(look.newest_errors[0]), rel=1e-9)
    look.update(x, u, np.full(6, np.nan))  # a rejected sample: no residual
    assert look.residual(0) is None


def test_residual_settings_are_validated_and_on_in_noisy_races_by_default():
    bank = sample_bank(5, None, np.random.default_rng(0))
    d = DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4))  # the noisy default: h 4, step 0.1
    assert (d.residual.h, d.residual.k, d.residual.load, d.residual_step) == (4.0, 0.5, 0.3, 0.1)
    assert DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4, drop_residual_h=0.0)).residual is None
    d = DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4, drop_residual_h=4.0, drop_residual_k=0.7,
                                            drop_residual_load=0.4, drop_residual_step=0.1))
    assert isinstance(d.residual, ResidualCusum) and (d.residual.h, d.residual.k, d.residual.load) == (4.0, 0.7, 0.4)
    assert d.residual_step == 0.1
    for kw in (dict(drop_residual_h=-1.0), dict(drop_residual_k=-0.1), dict(drop_residual_load=-0.5),
               dict(drop_residual_h=float("nan")), dict(drop_residual_step=-0.1), dict(drop_residual_step=1.5)):
        with pytest.raises(LlampcInputError):
            LookBackSettings(**kw)
    with pytest.raises(LlampcInputError):
        DropDetector(window=2, threshold=0.04, hold=10, residual_h=-1.0)


class ResidualLook:
    """A look-back stand-in: its short window says ``mu_recent``, its selected model's newest residual
    is ``resid`` (what the drop detector reads)."""

    window, ready, best = 10, True, 0

    def __init__(self):
        self.mu_recent = 1.0
        self.bank = type("B", (), {})()
        self.bank.mu = np.array([1.0])
        self.resid = np.zeros(6)
        self.last_sample = _sample()

    def recent_best_k(self, k, m):
        self.bank.mu = np.array([self.mu_recent])
        return np.zeros(1, np.int64)

    def residual(self, j):
        assert j == self.best
        return self.resid


def _noisy(look, residual_h, rng, step=0.0):
    """A noise test past its warm-ups: the short window scatters +-0.08 about the estimate 0.9, the
    residuals at the orca scatter; then settled."""
    est = FrictionEstimator(gamma=1.0, mu0=0.9)
    drop = DropDetector(window=2, threshold=0.04, hold=10, noise_window=5, release=2, residual_h=residual_h,
                        residual_step=step)
    drop.expect_noise()
    for _ in range(DropDetector.WARMUP + NoiseCusum.WARMUP + 60):
        look.mu_recent, look.resid = 0.9 + 0.08 * rng.standard_normal(), STD * rng.standard_normal(6)
        est.update(0.9)
        drop.update(look, est)
    look.resid = np.zeros(6)
    while drop.active or drop.cusum > 0 or (drop.residual is not None and drop.residual.value > 0):
        look.mu_recent = 0.95
        est.update(0.9)
        drop.update(look, est)
    assert drop.noisy
    return drop, est


def test_noise_test_detects_from_the_residual_before_the_gap_shows():
    deficit = np.zeros(6)
    deficit[[4, 5]] = -2.0 * STD[[4, 5]]  # the car turns less than the selected model predicts
    outs = {}
    for h, step in ((0.0, 0.0), (4.0, 0.0), (4.0, 0.15)):  # off, on, on with a step
        look = ResidualLook()
        drop, est = _noisy(look, h, np.random.default_rng(3), step)
        before = drop.detections
        look.resid, look.mu_recent = deficit, 0.8  # the short window only starts to fall
        out = outs[h, step] = []
        for _ in range(4):
            est.update(0.9)
            out.append(drop.update(look, est))
        out.append(drop.detections - before)
    assert outs[0.0, 0.0] == [0.9] * 4 + [0]  # the gap alone (0.1, about 1.25 RMS): nothing yet
    # the residual test: detected, held at the short window plus the gap's RMS (about 0.08)
    on = outs[4.0, 0.0]
    assert on[-1] > 0 and 0.8 < on[3] < 0.9
    # with residual_step: at most the estimate before the detection less the step
    stepped = outs[4.0, 0.15]
    assert stepped[-1] == on[-1] and stepped[3] == pytest.approx(0.9 - 0.15)
    assert [a == 0.9 for a in stepped[:4]] == [a == 0.9 for a in on[:4]]  # detected at the same step


def test_residual_detection_is_released_like_the_gaps():
    look = ResidualLook()
    drop, est = _noisy(look, 4.0, np.random.default_rng(4))
    look.resid = np.zeros(6)
    look.resid[[4, 5]] = -2.0 * STD[[4, 5]]
    look.mu_recent = 0.85
    for _ in range(4):
        est.update(0.9)
        drop.update(look, est)
    assert drop.active
    look.resid, look.mu_recent = np.zeros(6), 0.9  # a false alarm: the residuals and the short window are back
    for _ in range(12):
        est.update(0.9)
        mu = drop.update(look, est)
        if not drop.active:
            break
    assert drop.releases == 1 and mu == 0.9  # released (the residual CUSUM fell below h), estimate restored


def test_lookback_residual_from_a_prepared_prediction_matches_the_integration():
    bank = sample_bank(3000, None, np.random.default_rng(2))
    prepared = LookBack(bank, backend="auto")
    if not prepared.can_prepare:
        pytest.skip("the C kernel is not built")
    plain = LookBack(bank, backend="auto", prepare_ahead=False)  # the same kernel, never prepared
    f = get_model("dynamic").numpy
    x, u = np.array([0.3, -0.2, 3.1, 3.0, 0.1, 2.0]), np.array([0.6, 0.3])
    x_obs = rk4(f, x, u, ORCA.scaled(Df=0.7, Dr=0.7).theta, ORCA.fixed, 0.02, 1) + [0, 0, 2 * np.pi, 0, 0, 0]
    assert prepared.prepare(x, u)
    prepared.update(x, u, x_obs)
    plain.update(x, u, x_obs)
    assert prepared.n_prepared == 1 and plain.n_prepared == 0
    for j in (0, 1023, 1024, 2999):  # across the C layout's blocks of 1024 models
        a, b = prepared.residual(j), plain.residual(j)
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-5)  # float32 increments against float64 rk4
        assert not np.array_equal(a, b)  # (so the stored increment was used)
        assert abs(a[2]) < 1.0  # the heading's residual wrapped (the observation is 2 pi further on)
    assert prepared.prepare(x_obs, u)  # the next step's prediction: the stored one is no longer this sample's
    np.testing.assert_array_equal(prepared.residual(5), plain.residual(5))  # both integrate now
