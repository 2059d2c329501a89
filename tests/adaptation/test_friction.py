import numpy as np
import pytest

from llampc.adaptation import (
    DEFAULT_GAMMA,
    FrictionEstimator,
    LookBack,
    ModelBank,
    sample_bank,
)
from llampc.errors import LlampcInputError
from llampc.vehicle import ORCA


def test_stays_mu0_until_first_selection_then_follows_the_recurrence():
    est = FrictionEstimator(gamma=0.25, mu0=1.0)
    assert est.update(None) == 1.0 and est.update(float("nan")) == 1.0
    mu_bar = [0.9, 0.6, 0.6, 0.55]
    ref = 1.0
    for m in mu_bar:
        ref = 0.25 * m + 0.75 * ref
        assert est.update(m) == pytest.approx(ref, abs=1e-15)
    # constant input: closed form mu_k = c + (mu0 - c)(1 - gamma)^k
    est = FrictionEstimator(gamma=0.3, mu0=1.0)
    for _ in range(12):
        est.update(0.5)
    assert est.mu == pytest.approx(0.5 + 0.5 * 0.7**12, rel=1e-12)
    est.reset()
    assert est.mu == 1.0 and est.mu_bar is None and 0 < DEFAULT_GAMMA <= 1


def test_update_from_lookback_mean_of_k_best():
    scales = np.array([1.0, 0.8, 0.6, 0.5])
    bank = ModelBank(np.array([ORCA.scaled(Df=s, Dr=s).theta for s in scales]), 0)
    look = LookBack(bank, window=1, backend="numpy64")

    class Fixed:  # errors rank models 2 < 1 < 3 < 0
        dtype, name, weights = np.dtype(np.float64), "fixed", np.ones(6)

        def step(self, *a, out=None):
            out[...] = [4.0, 2.0, 1.0, 3.0]
            return out

    look.kernel = Fixed()
    est1, est2 = FrictionEstimator(gamma=1.0, K=1), FrictionEstimator(gamma=1.0, K=2)
    plain = FrictionEstimator(gamma=1.0, K=2, mean="arithmetic")
    assert est1.update_from(look) == 1.0  # not ready: mu0
    look.update(np.zeros(6), np.zeros(2), np.zeros(6))
    assert est1.update_from(look) == pytest.approx(0.6 * ORCA.mu)
    assert est2.update_from(look) == pytest.approx(np.sqrt(0.6 * 0.8) * ORCA.mu)  # default: geometric
    assert plain.update_from(look) == pytest.approx(0.7 * ORCA.mu)


def _ridge_bank(n=41):
    """Models along the ridge ``B C D = nominal`` on both axles: ``B, C`` within x 1.1^(+-1) (evenly in
    log), ``Df, Dr`` compensate."""
    g = np.geomspace(1 / 1.1, 1.1, n)
    b, c = (a.ravel() for a in np.meshgrid(g, g[::-1]))
    theta = np.tile(ORCA.theta, (n * n, 1))
    theta[:, [0, 1]] *= b[:, None]
    theta[:, [2, 3]] *= c[:, None]
    theta[:, [4, 5]] /= (b * c)[:, None]
    return ModelBank(theta, 0)


@pytest.mark.parametrize("mean", ["arithmetic", "geometric"])
def test_friction_of_models_along_a_stiffness_ridge(mean):
    """A window that pins down only the cornering stiffness B C D: the best models spread along it.
    The plain mean of their mu reads high (E[1/B] E[1/C] > 1: +0.32 % here); the geometric mean of the
    peaks reads the nominal friction, the friction of the MPC's (geometric) model."""
    from llampc.adaptation.friction import DropDetector

    bank = _ridge_bank()
    look = LookBack(bank, window=1, backend="numpy64", mu_mean=mean, model_mean="geometric")
    look.update(np.zeros(6), np.zeros(2), np.zeros(6))  # at rest: every model predicts the same
    est = FrictionEstimator(gamma=1.0, K=bank.n)  # mean=None: the look-back's mu_mean
    mu = est.update_from(look)
    theta = look.mean_model(bank.n)
    if mean == "geometric":
        assert mu == pytest.approx(ORCA.mu, rel=1e-12)
        assert mu == pytest.approx((theta[4] + theta[5]) / (ORCA.m * 9.81), rel=1e-12)
    else:
        assert mu == pytest.approx(bank.mu.mean(), rel=1e-12) and mu / ORCA.mu > 1.003
    assert est.mu_std == pytest.approx(bank.mu.std(), rel=1e-9)  # the plain spread either way
    assert DropDetector.from_lookback(LookBack(bank, mu_mean=mean)).mean == mean
    own = FrictionEstimator(gamma=1.0, K=bank.n, mean="arithmetic")  # its own average over the look-back's
    assert own.update_from(look) == pytest.approx(bank.mu.mean(), rel=1e-12)


def test_friction_average_is_checked():
    from llampc.adaptation.friction import DropDetector

    with pytest.raises(LlampcInputError, match=r"^FrictionEstimator mean = 'median': must be one of"):
        FrictionEstimator(mean="median")
    with pytest.raises(LlampcInputError, match=r"^DropDetector mean = 'log': must be one of"):
        DropDetector(2, 0.05, 10, mean="log")


@pytest.mark.parametrize("kw", [dict(gamma=0.0), dict(gamma=1.5), dict(mu0=-1.0), dict(K=0), dict(mu0=float("inf"))])
def test_rejects_bad_settings(kw):
    with pytest.raises(LlampcInputError):
        FrictionEstimator(**kw)


@pytest.mark.parametrize("K", [1, 2, 7, 8, 100, 129, 1000])
def test_update_from_gives_np_mean_bit_for_bit(K):
    """The arithmetic estimate is the mean mu of the K best models, computed as np.mean computes it."""
    from llampc.adaptation import sample_bank

    bank = sample_bank(3000, None, np.random.default_rng(K))
    look = LookBack(bank, window=2)
    rng = np.random.default_rng(0)
    est = FrictionEstimator(gamma=1.0, K=K, mean="arithmetic")  # no smoothing: mu is mu_bar
    for _ in range(6):
        x = np.r_[0, 0, rng.uniform(-3, 3), rng.uniform(0.5, 3), rng.normal(0, 0.2, 2)]
        u = np.r_[rng.uniform(-0.1, 1), rng.uniform(-0.3, 0.3)]
        look.update(x, u, x + rng.normal(0, 0.01, 6))
        if look.ready:
            idx = look.best_k(K)
            assert est.update_from(look) == float(np.mean(bank.mu[idx]))


# -- the friction-drop detector -------------------------------------------------------------------

def _open_loop_samples(look, grip, steps, seed, noise):
    """Open-loop racing inputs on the true plant with friction ``grip(t)``, fed to ``look`` step by
    step (observations under the orca-level noise times ``noise``); yields each step's time ``t``."""
    from llampc.vehicle import get_model, rk4

    F = get_model("dynamic").numpy
    rng = np.random.default_rng(seed + 100)
    x = prev = np.array([0, 0, 0, 1.0, 0, 0])  # the true state and the last observation
    for k in range(steps):
        t = 0.02 * k
        u = np.array([0.55 + 0.25 * np.sin(2 * np.pi * 0.3 * t + 1.0),
                      (0.2 + 0.1 * np.sin(2 * np.pi * 0.13 * t)) * np.sin(2 * np.pi * 0.7 * t)])
        xn = rk4(F, x, u, ORCA.scaled(Df=grip(t), Dr=grip(t)).theta, ORCA.fixed, 0.02, 10)
        obs = xn + noise * rng.standard_normal(6) * np.array([0.002, 0.002, 0.017, 0.05, 0.05, 0.02])
        look.update(prev, u, obs)
        yield t
        x, prev = xn, obs


def _drop_race(grip, steps, seed=0, noise=0.0, detector=True):
    """Open-loop racing inputs on the true plant with friction ``grip(t)``: mu error per step of the
    default look-back (without the noise test: see :func:`_drop_race_with`) and estimator, with or
    without the drop detector of the look-back's settings."""
    from llampc.adaptation.friction import DropDetector

    look = LookBack(sample_bank(20000, None, np.random.default_rng(seed)), drop_noise_samples=0)
    est = FrictionEstimator(gamma=0.6, K=100)  # the race's defaults
    drop = DropDetector.from_lookback(look, est.K) if detector else None
    err, mus = [], []
    for t in _open_loop_samples(look, grip, steps, seed, noise):
        mu = est.update_from(look)
        if drop is not None:
            mu = drop.update(look, est)
        mus.append(mu)
        err.append(mu - ORCA.mu * grip(t + 0.02))
    return np.array(err), np.array(mus), drop


def _sudden(t):  # grip 1.0 for 2 s, then x (1 - 1/22) per step for 10 steps (the 'sudden' law), then held
    return 1.0 if t < 2.0 else (1.0 - 1.0 / 22.0) ** min(10, int(round((t - 2.0) / 0.02)) + 1)


def test_drop_detector_takes_a_sudden_drop_faster_than_the_window():
    plain, _, _ = _drop_race(_sudden, 140, detector=False)
    fast, _, drop = _drop_race(_sudden, 140)
    assert drop is not None and drop.detections > 0
    during = slice(102, 118)  # the drop (steps 100-110) and the few steps after: where the window lags
    assert np.max(fast[during]) < 0.7 * np.max(plain[during])  # the overestimate is smaller
    assert np.mean(np.abs(fast[during])) < 0.7 * np.mean(np.abs(plain[during]))
    assert np.mean(np.abs(fast[125:])) < 0.05  # and it settles on the new grip


def test_drop_detector_changes_nothing_at_constant_grip():
    plain, mu_plain, _ = _drop_race(lambda t: 1.0, 120, detector=False)
    _, mu, drop = _drop_race(lambda t: 1.0, 120)
    assert drop.detections == 0 and not drop.active
    np.testing.assert_array_equal(mu, mu_plain)  # bit for bit: nothing changes without a detection


def test_drop_detector_threshold_grows_with_observation_noise():
    _, _, quiet = _drop_race(lambda t: 1.0, 150)
    _, _, noisy = _drop_race(lambda t: 1.0, 150, noise=1.0)
    assert quiet.gap_threshold == quiet.threshold  # noise-free: the floor
    assert noisy.gap_threshold > 2 * noisy.threshold  # the short window scatters: a higher bar
    assert noisy.detections == 0  # the bar is far above its floor: the noise-free test stands down


def test_drop_detector_holds_the_lowest_estimate_then_releases(short_look):
    from llampc.adaptation.friction import DropDetector

    look, est = short_look, FrictionEstimator(gamma=0.5, mu0=1.0)
    drop = DropDetector(window=2, threshold=0.05, hold=3, z=0.0)  # z = 0: the bar is the floor
    for _ in range(DropDetector.WARMUP + 1):  # steady grip while the bar settles; no detection
        est.update(1.0)
        assert drop.update(look, est) == 1.0 and drop.detections == 0 and not drop.active
    look.mu_recent = 0.6  # the short window sees the drop: taken at once, not smoothed
    est.update(1.0)
    assert drop.update(look, est) == 0.6 and drop.active and drop.detections == 1
    look.mu_recent = 0.99  # the short window jumps back, no detection: the estimate may not rise
    for _ in range(2):
        est.update(1.0)
        assert drop.update(look, est) == 0.6 and drop.active
    est.update(1.0)  # the hold is over: smoothing resumes from the held value
    assert drop.update(look, est) == pytest.approx(0.8) and not drop.active
    drop.reset()
    assert drop.detections == 0 and not drop.active


def test_drop_detector_settings():
    from llampc.adaptation.friction import DropDetector

    bank = sample_bank(5, None, np.random.default_rng(0))
    assert DropDetector.from_lookback(LookBack(bank, drop_samples=0)) is None  # off
    assert DropDetector.from_lookback(LookBack(bank, window=2, drop_samples=2)) is None  # not below W: off
    d = DropDetector.from_lookback(LookBack(bank, drop_samples=3, drop_threshold=0.1, drop_z=2.0, drop_hold=4), K=7)
    assert (d.window, d.threshold, d.z, d.hold, d.K) == (3, 0.1, 2.0, 4, 7)
    for kw in (dict(threshold=0.0), dict(threshold=float("nan")), dict(threshold=True), dict(z=-1.0), dict(hold=0),
               dict(window=-1)):
        with pytest.raises(LlampcInputError):
            DropDetector(**{**dict(window=2, threshold=0.05, hold=10), **kw})


# -- the drop tests under observation noise (issue 15) ----------------------------------------------

def test_noise_cusum_ignores_scatter_and_detects_a_persistent_gap():
    from llampc.adaptation.friction import NoiseCusum

    rng = np.random.default_rng(3)
    c = NoiseCusum(k=1.0, h=3.0)
    warm = [c.update(0.05 * g) for g in rng.standard_normal(NoiseCusum.WARMUP)]
    assert not any(warm) and c.value == 0.0  # no sum during the warm-up
    assert 0.03 < c.rms < 0.07  # the scatter's RMS is learned
    false = sum(c.update(0.05 * g) for g in rng.standard_normal(500))
    assert false < 10  # white scatter: the allowance k keeps the sum near 0 (< 2 % of the steps)
    while c.value > 0:  # let the sum settle at 0
        c.update(-0.05)
    rms = c.rms
    hits = [c.update(2 * rms) for _ in range(10)]  # a drop: gaps of 2 RMS on consecutive steps
    assert hits[:3] == [False] * 3 and all(hits[4:])  # S grows by 1 a step: detected at the 4th or 5th
    assert c.value == 2 * c.h  # capped: the detection ends soon after the gaps do
    assert [c.update(0.0) for _ in range(4)] == [True, True, False, False]  # S = 5, 4, 3, 2
    c.reset()
    assert c.value == 0.0 and np.isnan(c.rms)


def _drop_race_with(grip, steps, seed, noise_samples, noise=1.0, expect=True):
    """Like :func:`_drop_race`, under the orca-level noise (times ``noise``), with the noise test's window
    ``noise_samples`` (0: off) and the race's noise flag ``expect``; the mu error per step and the detector."""
    from llampc.adaptation.friction import DropDetector

    look = LookBack(sample_bank(20000, None, np.random.default_rng(seed)), drop_noise_samples=noise_samples)
    est = FrictionEstimator(gamma=0.6, K=100)
    drop = DropDetector.from_lookback(look, est.K)
    if expect:
        drop.expect_noise()
    err = []
    for t in _open_loop_samples(look, grip, steps, seed, noise):
        est.update_from(look)
        err.append(drop.update(look, est) - ORCA.mu * grip(t + 0.02))
    return np.array(err), drop


def test_noise_test_runs_only_under_noise():
    _, quiet = _drop_race_with(lambda t: 1.0, 150, 0, 5, noise=0.0)
    assert not quiet.noisy and np.isnan(quiet.mu_noise) and quiet.detections == 0  # noise-free: never runs
    _, unflagged = _drop_race_with(lambda t: 1.0, 150, 1, 5, expect=False)
    assert not unflagged.noise_expected and not unflagged.noisy  # a race not flagged noisy: never runs
    off, d_off = _drop_race_with(lambda t: 1.0, 150, 1, 0)
    on, d_on = _drop_race_with(lambda t: 1.0, 150, 1, 5)
    assert not d_off.noisy and d_on.noisy  # latched once the noise-free test's bar stood down
    np.testing.assert_array_equal(on[:100], off[:100])  # latched after ~50 gaps, then a warm-up of 50


def test_noise_test_detects_a_persistent_gap_and_holds_the_short_window(short_look):
    from llampc.adaptation.friction import DropDetector, NoiseCusum

    look, est = short_look, FrictionEstimator(gamma=1.0, mu0=0.9)
    drop = DropDetector(window=2, threshold=0.04, hold=10, noise_window=5)
    drop.expect_noise()
    rng = np.random.default_rng(1)
    for _ in range(DropDetector.WARMUP + NoiseCusum.WARMUP + 60):  # the short window scatters (+-0.08)
        look.mu_recent = 0.9 + 0.08 * rng.standard_normal()
        est.update(0.9)
        drop.update(look, est)
    assert drop.noisy and drop.gap_threshold > 2 * drop.threshold  # the noise-free test stands down
    before = drop.detections
    assert before <= 3  # the scatter alone: (almost) no detection
    while drop.active or drop.cusum > 0:  # settle
        look.mu_recent = 0.95
        est.update(0.9)
        drop.update(look, est)
    outs = []
    for _ in range(8):  # a drop: the short window 0.2 (about 2.5 RMS) lower on consecutive steps
        look.mu_recent = 0.7
        est.update(0.9)
        outs.append(drop.update(look, est))
    assert drop.detections > before and drop.active
    assert outs[0] == 0.9 and outs[-1] < 0.9 - 0.1  # not at the first step; then held near the short window
    assert outs[-1] >= 0.7  # the short window's estimate plus its scatter's RMS


def test_peak_drop_test_holds_the_scaled_estimate():
    from llampc.adaptation.friction import NoiseCusum, PeakDropTest

    class Fit:  # a refiner stand-in: the factor of Df, Dr that predicts the last samples best
        c = 1.0

        def peak_scale(self, m, factors):
            assert m == 5 and factors.min() < 0.6 and factors.max() > 1.1
            return self.c

    fit, est = Fit(), FrictionEstimator(gamma=1.0, mu0=0.9)
    test = PeakDropTest(samples=5, hold=3, k=1.0, h=3.0)
    rng = np.random.default_rng(0)
    for _ in range(NoiseCusum.WARMUP + 20):  # scatter of +-0.025 in c around 1
        fit.c = 1.0 + 0.025 * rng.integers(-1, 2)
        est.update(0.9)
        assert test.update(fit, 0.9, est) == 0.9 and not test.active
    fit.c = 0.7  # the fit's shape with 0.7 x the peak forces predicts the last samples best: a drop
    outs = []
    for _ in range(3):
        est.update(0.9)
        outs.append(test.update(fit, 0.9, est))
    assert test.active and test.detections >= 1 and outs[-1] < 0.7 * 0.9 + 0.05  # the scaled estimate
    fit.c = 1.0
    est.update(0.9)
    assert test.update(fit, 0.9, est) == outs[-1]  # held, cannot rise
    test.reset()
    assert test.detections == 0 and not test.active
    with pytest.raises(LlampcInputError):
        PeakDropTest(samples=0, hold=3, k=1.0, h=3.0)


def test_fit_peak_scale_finds_the_scaled_peak_forces():
    from llampc.adaptation import BankBounds
    from llampc.adaptation.fit import WindowFit
    from llampc.adaptation.friction import PEAK_FACTORS
    from llampc.adaptation.refine import RefineSettings
    from llampc.vehicle import get_model, rk4

    F = get_model("dynamic").numpy
    bounds = BankBounds(prior="paper")
    fit = WindowFit(RefineSettings(enabled=True), bounds.box(), ORCA.fixed, np.ones(6), 0.02)
    assert fit.peak_scale(5, PEAK_FACTORS) is None  # no estimate yet
    fit.log_theta = np.log(ORCA.theta)
    x = np.array([0.0, 0.0, 0.3, 1.5, 0.0, 0.0])
    for k in range(12):  # the plant's peak forces are 0.7 x those of the estimate
        u = np.array([0.6, 0.3 * np.sin(0.4 * k)])
        xn = rk4(F, x, u, ORCA.scaled(Df=0.7, Dr=0.7).theta, ORCA.fixed, 0.02, 1)
        fit.add(x, u, xn)
        x = xn
    assert fit.peak_scale(5, PEAK_FACTORS) == pytest.approx(0.7)
    x_prev, u_prev, x_obs = fit.last_sample  # the newest sample and the estimate's residual on it
    np.testing.assert_array_equal(x_obs, x)
    np.testing.assert_allclose(fit.last_residual, x - rk4(F, x_prev, u_prev, ORCA.theta, ORCA.fixed, 0.02, 1),
                               rtol=1e-9, atol=1e-12)
    assert fit.last_residual[5] * x_prev[5] < 0  # lower peaks than the estimate's: the car turns less
    assert fit.peak_scale(100, PEAK_FACTORS) is None  # fewer samples than asked


def test_noise_test_settings_are_validated():
    from llampc.adaptation import LookBackSettings
    from llampc.adaptation.friction import DropDetector

    bank = sample_bank(5, None, np.random.default_rng(0))
    d = DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4, drop_noise_k=0.5, drop_noise_h=2.0))
    assert (d.noise_window, d.noise_k, d.noise_h) == (4, 0.5, 2.0)
    assert DropDetector.from_lookback(LookBack(bank, drop_noise_samples=10)).noise_window == 0  # not below W: off
    for kw in (dict(drop_noise_samples=-1), dict(drop_noise_k=-0.1), dict(drop_noise_h=0.0)):
        with pytest.raises(LlampcInputError):
            LookBackSettings(**kw)


def test_controller_turns_the_noise_tests_on_only_when_told_of_noise():
    from llampc.adaptation import BankBounds
    from llampc.adaptation.fit import WindowFit
    from llampc.adaptation.friction import PeakDropTest
    from llampc.adaptation.refine import RefineSettings
    from llampc.control.controllers import LLAController
    from llampc.control.estimation import EstimatorSettings, for_noisy_race

    def controller(refine=False, **lookback):
        look = LookBack(sample_bank(50, None, np.random.default_rng(0)), backend="numpy32", **lookback)
        fit = (WindowFit(RefineSettings(enabled=True), BankBounds(prior="paper").box(), look.bank.consts,
                         look.weights, 0.02) if refine else None)
        return LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=7), refiner=fit)

    plain, refined = controller(), controller(refine=True)
    assert not plain.drop.noise_expected and plain.peak_drop is None  # as built: noise-free
    for_noisy_race(plain, EstimatorSettings())  # what the race runner does when its estimator runs
    assert plain.drop.noise_expected and plain.peak_drop is None  # no fit: no peak test
    refined.expect_noise()
    assert refined.drop.noise_expected and isinstance(refined.peak_drop, PeakDropTest)
    off = controller(refine=True, drop_noise_samples=0)
    off.expect_noise()
    assert not off.drop.noise_expected and off.peak_drop is None  # drop_noise_samples = 0: both off


def _noisy_detector(look, release, seed=1):
    """A noise test (``release``) past its warm-ups on a short window scattering +-0.08 about the
    estimate 0.9, then settled (no detection held, CUSUM at 0)."""
    from llampc.adaptation.friction import DropDetector, NoiseCusum

    est = FrictionEstimator(gamma=1.0, mu0=0.9)
    drop = DropDetector(window=2, threshold=0.04, hold=10, noise_window=5, release=release)
    drop.expect_noise()
    rng = np.random.default_rng(seed)
    for _ in range(DropDetector.WARMUP + NoiseCusum.WARMUP + 60):
        look.mu_recent = 0.9 + 0.08 * rng.standard_normal()
        est.update(0.9)
        drop.update(look, est)
    while drop.active or drop.cusum > 0:
        look.mu_recent = 0.95
        est.update(0.9)
        drop.update(look, est)
    assert drop.noisy
    return drop, est


def _run(drop, est, look, short_window):
    """The estimates after each step with the short window's mu ``short_window[i]`` (the full window 0.9)."""
    outs = []
    for mu in short_window:
        look.mu_recent = mu
        est.update(0.9)
        outs.append(drop.update(look, est))
    return np.array(outs)


def test_noise_test_release_ends_a_false_alarm_early_and_restores_the_estimate(short_look):
    look = short_look
    blip = [0.7] * 4 + [0.9] * 12  # a false alarm: the short window low for 4 samples, then back
    held = _run(*_noisy_detector(look, release=0), look, blip)
    drop, est = _noisy_detector(look, release=2)
    freed = _run(drop, est, look, blip)
    assert held.min() < 0.85 and freed.min() == pytest.approx(held.min())  # the same detection and hold value
    first_back = 4  # index of the first sample back at 0.9
    # without release the held value stays for the hold (10 steps after the last detection)
    assert np.all(held[first_back:first_back + 6] == held.min())
    # with release 2: the hold ends once the CUSUM no longer detects and 2 samples in a row are back,
    # and the estimate is the one before the detection again
    assert drop.releases == 1 and not drop.active and drop.since_detection == float("inf")
    assert freed[-1] == 0.9 and np.count_nonzero(freed < 0.9) < np.count_nonzero(held < 0.9) - 3


def test_noise_test_release_keeps_a_true_drop_held(short_look):
    look = short_look
    drop, est = _noisy_detector(look, release=2)
    outs = _run(drop, est, look, [0.7] * 14)  # a drop: the short window stays low
    assert drop.detections > 0 and drop.releases == 0 and drop.active
    assert outs[-1] < 0.8  # held near the short window: the release never fired
    drop.reset()
    assert drop.releases == 0


def test_noise_test_release_setting():
    from llampc.adaptation import LookBackSettings
    from llampc.adaptation.friction import DropDetector

    bank = sample_bank(5, None, np.random.default_rng(0))
    assert DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4)).release == 2  # the noisy default
    assert DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4, drop_release=0)).release == 0  # off
    assert DropDetector.from_lookback(LookBack(bank, drop_noise_samples=4, drop_release=3)).release == 3
    for bad in (-1, 1.5, True):
        with pytest.raises(LlampcInputError):
            LookBackSettings(drop_release=bad)
    with pytest.raises(LlampcInputError):
        DropDetector(window=2, threshold=0.04, hold=10, release=-1)


class _PeakFit:
    """A refiner stand-in for :class:`PeakDropTest`: ``c`` is the factor of Df, Dr that predicts the last
    samples best."""

    c = 1.0

    def peak_scale(self, m, factors):
        return self.c


def _warm_peak_test(**kw):
    """``(fit, estimator, test)``: a ``PeakDropTest(samples=5, hold=10, k=1, h=3, **kw)`` after its warm-up
    and 20 samples of a factor scattering by one step about 1 at mu 0.9."""
    from llampc.adaptation.friction import NoiseCusum, PeakDropTest

    fit, est = _PeakFit(), FrictionEstimator(gamma=1.0, mu0=0.9)
    test = PeakDropTest(samples=5, hold=10, k=1.0, h=3.0, **kw)
    rng = np.random.default_rng(0)
    for _ in range(NoiseCusum.WARMUP + 20):
        fit.c = 1.0 + 0.025 * rng.integers(-1, 2)
        est.update(0.9)
        test.update(fit, 0.9, est)
    return fit, est, test


def test_peak_drop_test_release_ends_a_false_alarm_early():
    def race(release):
        fit, est, test = _warm_peak_test(release=release)
        outs = []
        for c in [0.7] * 3 + [1.0] * 10:  # the peak factor low for 3 samples, then back: a false alarm
            fit.c = c
            est.update(0.9)
            outs.append(test.update(fit, 0.9, est))
        return np.array(outs), test

    held, _ = race(0)
    freed, test = race(2)
    assert held.min() < 0.7 and freed.min() == held.min()
    assert held[-1] == held.min() and freed[-1] == 0.9  # the full hold, against released and restored
    assert test.releases == 1 and not test.active


def test_peak_drop_test_reference_estimate_holds_c_times_the_estimate_before_the_detection():
    from llampc.adaptation.friction import PeakDropTest

    def race(reference):
        """The fit's mu rises 0.9 -> 1.2 across a drop while its factor c falls to 0.6 (the wide prior)."""
        fit, est, test = _warm_peak_test(reference=reference)
        outs = []
        for mu_fit, c in zip(np.linspace(0.95, 1.2, 6), np.linspace(0.9, 0.6, 6), strict=True):
            fit.c = c
            est.update(mu_fit)
            outs.append(test.update(fit, mu_fit, est))
        return np.array(outs), test

    by_fit, t_fit = race("fit")
    by_estimate, t_est = race("estimate")
    assert t_fit.active and t_est.active and t_fit.detections == t_est.detections  # the same detections
    assert by_fit[-1] > 0.6 * 1.2  # follows the fit's rise: c mu_fit + RMS
    assert 0.6 * 0.9 <= by_estimate[-1] < 0.6 * 0.9 + 0.05  # c times the estimate before the drop + RMS
    assert np.all(by_estimate <= by_fit)
    t_est.reset()
    assert not t_est.active and t_est.reference == "estimate"
    with pytest.raises(LlampcInputError):
        PeakDropTest(samples=5, hold=3, k=1.0, h=3.0, reference="bank")


def test_peak_drop_test_lead_leads_the_fall_of_the_factor_since_the_detection():
    from llampc.adaptation.friction import PEAK_FACTORS, PeakDropTest

    def race(lead, factors):
        fit, est, test = _warm_peak_test(reference="estimate", lead=lead)
        for c in factors:
            fit.c = c
            est.update(0.9)
            out = test.update(fit, 0.9, est)
            assert test.active  # detected from the first step on
        return out

    falling = [0.9, 0.9, 0.8, 0.7]  # a drop still going on: c falls after the detection
    plain, led = race(0.0, falling), race(1.0, falling)
    assert 0.7 * 0.9 <= plain < 0.7 * 0.9 + 0.05
    assert 0.5 * 0.9 <= led < 0.5 * 0.9 + 0.05  # c - (0.9 - c) = 0.5
    assert race(1.0, [0.8] * 4) == race(0.0, [0.8] * 4)  # a flat dip (a false alarm's): no lead
    assert race(4.0, falling) >= PEAK_FACTORS[0] * 0.9  # at least the least factor
    with pytest.raises(LlampcInputError):
        PeakDropTest(samples=5, hold=3, k=1.0, h=3.0, lead=-0.5)


def test_peak_drop_test_reference_estimate_follows_a_fit_that_followed_the_drop():
    fit, est, test = _warm_peak_test(release=2, reference="estimate")
    outs = []
    for mu_fit, c in [(0.9, 0.7)] * 3 + [(0.65, 1.0)] * 6:  # the fit follows the drop: c back at 1
        fit.c = c
        est.update(mu_fit)
        outs.append(test.update(fit, mu_fit, est))
    assert test.active and test.releases == 0  # c mu_fit stays low: not taken for a false alarm's return
    assert max(outs[3:]) <= 0.65


def test_peak_drop_test_confirmed_by_the_residual_counts_only_turning_less():
    from llampc.adaptation.friction import ResidualCusum

    x = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 3.0])  # a loaded left turn

    def race(e_omega, confirm):
        fit, est, test = _warm_peak_test()
        if confirm:
            test.confirm_with(ResidualCusum(0.5, 4.0, 0.3), level=1.0)
        rng = np.random.default_rng(1)
        fit.last_sample = (x, np.zeros(2), x)
        fit.c = 1.0
        fit.c = 1.0
        for k in range(ResidualCusum.WARMUP + 20):  # the residual test's warm-up: residuals scattering about 0
            fit.last_residual = np.r_[np.zeros(4), 0.01 * rng.standard_normal(2) * (k < ResidualCusum.WARMUP + 10)]
            est.update(0.9)
            test.update(fit, 0.9, est)
        assert not test.active and (test.confirm is None or test.confirm.value == 0.0)
        fit.c = 0.7  # the factor falls...
        for _ in range(4):  # ... with the car turning less than predicted (e_omega < 0) or as predicted
            fit.last_residual = np.r_[np.zeros(5), e_omega]
            est.update(0.9)
            test.update(fit, 0.9, est)
        return test

    assert race(-0.05, True).active and race(0.0, False).active
    assert not race(0.0, True).active and race(0.0, True).detections == 0  # the dip alone: not confirmed
    test = race(-0.05, True)
    assert test.confirm.value > test.confirm_level
    test.reset()
    assert test.confirm.value == 0.0 and not test.active
    with pytest.raises(LlampcInputError):
        test.confirm_with(None, level=-1.0)
    with pytest.raises(LlampcInputError, match="cap"):  # a level the capped CUSUM never reaches
        test.confirm_with(ResidualCusum(0.5, 4.0, 0.3), level=5.0)
