"""The local correction of the look-back's model (``[lookback] mu_correct``, :class:`PeakCorrection`;
benchmarks/README.md, "A local peak correction of the look-back's model")."""

import math

import numpy as np
import pytest

from llampc.adaptation import FrictionEstimator, LookBack, LookBackSettings, sample_bank
from llampc.adaptation.fit import PeakCorrection
from llampc.adaptation.lookback import PLAIN_ESTIMATE
from llampc.control.controllers import LLAController, Observation, StepDiagnostics
from llampc.errors import ConfigError, LlampcInputError
from llampc.experiments.runner import validate_tables
from llampc.vehicle import ORCA, friction_coefficient, get_model, rk4

F = get_model("dynamic").numpy


def _samples(theta, n=30, seed=0):
    """``n`` one-step samples of the plant ``theta`` from states with front and rear slip up to and
    beyond the tyres' peaks (random inputs)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = np.array([0.0, 0.0, 0.3, rng.uniform(1.0, 2.5), rng.uniform(-0.3, 0.3), rng.uniform(-4.0, 4.0)])
        u = np.array([rng.uniform(-0.2, 0.8), rng.uniform(-0.35, 0.35)])
        out.append((x, u, rk4(F, x, u, theta, ORCA.fixed, 0.02, 1)))
    return out


def _correction(mode, samples, iters=3):
    c = PeakCorrection(mode, len(samples), ORCA.fixed, np.ones(6), 0.02, 1, iters)
    for s in samples:
        c.add(*s)
    return c


def test_peak_recovers_a_common_factor_of_the_peaks():
    truth = ORCA.scaled(Df=0.6, Dr=0.6).theta
    c = _correction("peak", _samples(truth))
    start = np.array(truth, float)
    start[[4, 5]] *= 0.95  # the bank's mean 5 % low
    got = c.correct(start)
    np.testing.assert_allclose(got[[4, 5]], truth[[4, 5]], rtol=2e-3)
    np.testing.assert_array_equal(np.delete(got, [4, 5]), np.delete(start, [4, 5]))  # only the peaks move
    assert c.factors.shape == (1,) and c.factors[0] == pytest.approx(-math.log(0.95), rel=0.05)


def test_peak_stiffness_moves_the_stiffness_too():
    truth = ORCA.scaled(Df=0.6, Dr=0.6).theta
    start = np.array(truth, float)
    start[[4, 5]] *= 0.96
    start[[0, 1]] *= 1.04
    got = _correction("peak-stiffness", _samples(truth), iters=4).correct(start)
    np.testing.assert_allclose(got[[0, 1, 4, 5]], truth[[0, 1, 4, 5]], rtol=5e-3)
    err_peak = np.abs(_correction("peak", _samples(truth)).correct(start)[4] / truth[4] - 1.0)
    assert abs(got[4] / truth[4] - 1.0) < 0.5 * err_peak  # the peak alone absorbs the stiffness's error


def test_the_true_model_stays_and_too_few_samples_change_nothing():
    truth = ORCA.scaled(Df=0.8, Dr=0.8).theta
    c = _correction("peak-stiffness", _samples(truth))
    np.testing.assert_allclose(c.correct(truth), truth, rtol=1e-6)
    one = PeakCorrection("peak", 10, ORCA.fixed, np.ones(6), 0.02)
    one.add(*_samples(truth, n=1)[0])  # one sample in a buffer of ten
    start = np.array(truth) * 0.9
    np.testing.assert_array_equal(one.correct(start), start)
    assert one.factors[0] == 0.0
    one.reset()
    assert one.factors[0] == 0.0


def test_the_step_is_bounded_and_lowers_the_error():
    truth = ORCA.scaled(Df=0.5, Dr=0.5).theta
    samples = _samples(truth)
    start = np.array(truth, float)
    start[[4, 5]] *= 1.5
    c = _correction("peak", samples, iters=1)
    got = c.correct(start)
    assert c.factors[0] == pytest.approx(-0.1)  # max_step per step
    r = [np.sum((np.array([rk4(F, x, u, th, ORCA.fixed, 0.02, 1) for x, u, _ in samples])
                 - np.array([o for _, _, o in samples])) ** 2) for th in (start, got)]
    assert r[1] < r[0]


def test_settings_are_checked():
    validate_tables({"lookback": {"mu_correct": "peak-stiffness", "mu_correct_samples": 20, "mu_correct_iters": 2}})
    for key, bad in (("mu_correct", "fit"), ("mu_correct_samples", -1), ("mu_correct_iters", 0),
                     ("mu_correct_iters", 1.5)):
        with pytest.raises(ConfigError, match=key):
            validate_tables({"lookback": {key: bad}})
    with pytest.raises(ConfigError, match="mu_corect"):
        validate_tables({"lookback": {"mu_corect": "peak"}})
    assert LookBackSettings().mu_correct == "peak-stiffness"  # the default since helper peakfit's measurements
    with pytest.raises(LlampcInputError, match="mode"):
        PeakCorrection("off", 10, ORCA.fixed, np.ones(6), 0.02)
    with pytest.raises(LlampcInputError, match="samples >= 2"):
        PeakCorrection("peak", 1, ORCA.fixed, np.ones(6), 0.02)


def _race(grip, steps, **lookback):
    """Open-loop racing inputs on the plant with friction ``grip(t)`` x ORCA's through
    :meth:`LLAController.adapt` (N = 20000, K = 100, the race's gamma 0.6, the plain estimate):
    the raw estimate's error, the smoothed one's, the MPC model and whether the raw estimate was
    corrected, per step, and the controller."""
    look = LookBack(sample_bank(20000, None, np.random.default_rng(3)), drop_noise_samples=0,
                    **{**PLAIN_ESTIMATE, **lookback})
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=100), model_top_k=100)
    x, u = np.array([0, 0, 0, 1.0, 0, 0]), np.zeros(2)
    raw, est, thetas, corrected = [], [], [], []
    for k in range(steps):
        t = 0.02 * k
        theta, mu, _ = ctrl.adapt(Observation(t, x, u), StepDiagnostics())
        e = ctrl.estimator
        raw.append(np.nan if e.mu_bar is None else e.mu_bar - ORCA.mu * grip(t))
        est.append(mu - ORCA.mu * grip(t))
        thetas.append(np.array(theta, float))
        corrected.append(e.mu_bar is not None and e.mu_bar != e.mu_bar_bank)
        u = np.array([0.6 + 0.3 * np.sin(2 * np.pi * 0.3 * t + 1.0),
                      (0.25 + 0.1 * np.sin(2 * np.pi * 0.13 * t)) * np.sin(2 * np.pi * 0.9 * t)])
        x = rk4(F, x, u, ORCA.scaled(Df=grip(t), Dr=grip(t)).theta, ORCA.fixed, 0.02, 10)
    return np.array(raw), np.array(est), thetas, np.array(corrected), ctrl


def _constant(t):
    return 0.6


def _sudden(t):  # grip 1.0 for 2 s, then x (1 - 1/22) per step for 10 steps, then held
    return 1.0 if t < 2.0 else (1.0 - 1.0 / 22.0) ** min(10, int(round((t - 2.0) / 0.02)) + 1)


def test_the_controller_corrects_the_model_and_the_raw_estimate_not_the_drop_reference():
    raw_off, _, _, _, c_off = _race(_constant, 200)
    raw_on, _, th_on, corrected, c_on = _race(_constant, 200, mu_correct="peak-stiffness")
    assert corrected[10:].all()  # every step once the window is full (no drop detected here)
    assert c_off.correction is None and c_on.correction is not None
    late = slice(50, 200)
    assert np.mean(np.abs(raw_on[late])) < np.mean(np.abs(raw_off[late]))  # (open loop: a weak test)
    est, (a, b) = c_on.estimator, c_on.correction.factors
    assert a != 0.0 and b != 0.0
    assert est.mu_bar_bank != est.mu_bar  # the drop detector's reference is the bank's own
    assert est.mu_bar == pytest.approx(est.mu_bar_bank * math.exp(a), rel=1e-12)
    g = c_on.lookback.bank.consts[2]
    th, mean = th_on[-1], c_on.lookback.mean_model(100)
    # model_friction "window": the corrected mean model, whose friction is the raw estimate
    assert float(friction_coefficient(th[4], th[5], g)) == pytest.approx(est.mu_bar, rel=1e-9)
    np.testing.assert_allclose(th[[0, 1]], mean[[0, 1]] * math.exp(b), rtol=1e-12)
    np.testing.assert_array_equal(th[[2, 3, 6, 7]], mean[[2, 3, 6, 7]])


def test_off_and_with_a_refiner_nothing_changes():
    _, est_off, th_off, _, _ = _race(_constant, 40)
    _, est, th, corrected, _ = _race(_constant, 40, mu_correct="off")
    assert not corrected.any()
    np.testing.assert_array_equal(est, est_off)
    np.testing.assert_array_equal(np.array(th), np.array(th_off))
    look = LookBack(sample_bank(200, None, np.random.default_rng(3)), mu_correct="peak")
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=10), model_top_k=10, refiner=object())
    assert ctrl.correction is None  # the fit refines the model itself


def test_after_a_detected_drop_the_banks_own_estimate_and_model():
    _, _, _, corrected, ctrl = _race(_sudden, 160, mu_correct="peak")
    assert ctrl.drop.detections > 0
    fast = 10 + 10  # drop_hold + W steps after the last detection: not corrected
    _, _, _, corrected2, ctrl2 = _race(_sudden, 160, mu_correct="peak", drop_samples=0)
    assert ctrl2.drop is None and corrected2[10:].all()  # without the detector: corrected throughout
    k0 = 100  # the drop starts at step 100; the detector needs a step or two
    gaps = np.nonzero(~corrected[k0:])[0]
    assert gaps.size >= fast and gaps[0] <= 4
    assert corrected[k0 + gaps[-1] + 1:].all() and gaps[-1] < 60  # then corrected again
    assert corrected[10:k0].all()


def test_noisy_races_stop_the_correction_unless_asked():
    look = LookBack(sample_bank(200, None, np.random.default_rng(3)), mu_correct="peak")
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=10), model_top_k=10)
    assert ctrl.correction is not None
    ctrl.expect_noise()
    assert ctrl.correction is None
    look = LookBack(sample_bank(200, None, np.random.default_rng(3)), mu_correct="peak", mu_correct_noisy=True)
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=10), model_top_k=10)
    ctrl.expect_noise()
    assert ctrl.correction is not None
    with pytest.raises(ConfigError, match="mu_correct_noisy"):
        validate_tables({"lookback": {"mu_correct_noisy": "yes"}})


def test_the_normal_equations_match_a_numpy_finite_difference():
    """The compiled Gauss-Newton terms against numpy's RK4 (rk4 of the package) and a central difference."""
    truth = ORCA.scaled(Df=0.7, Dr=0.7).theta
    samples = _samples(truth, n=7, seed=1)  # fewer than the buffer's 10: the masked columns count nothing
    start = np.array(truth, float)
    start[[4, 5]] *= 0.93
    start[[0, 1]] *= 1.05
    c = PeakCorrection("peak-stiffness", 10, ORCA.fixed, np.ones(6), 0.02, 1, 1, damping=0.0, max_step=1.0)
    for s in samples:
        c.add(*s)

    def residuals(v):
        th = start.copy()
        th[[4, 5]] *= math.exp(v[0])
        th[[0, 1]] *= math.exp(v[1])
        return np.concatenate([rk4(F, x, u, th, ORCA.fixed, 0.02, 1) - x1 for x, u, x1 in samples])

    h = 1e-6
    r = residuals(np.zeros(2))
    J = np.stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    got = c.correct(start)
    step = -np.linalg.solve(J.T @ J, J.T @ r)  # the undamped Gauss-Newton step
    np.testing.assert_allclose(c.factors, step, rtol=1e-5)
    assert np.all(np.abs(np.log(got[[4, 0]] / start[[4, 0]]) - c.factors) < 1e-12)


def test_a_bank_of_another_structure_is_not_corrected():
    from llampc.adaptation import BankBounds

    bank = sample_bank(200, BankBounds(structures={"dynamic": 0.5, "kinematic": 0.5}), np.random.default_rng(3))
    look = LookBack(bank, mu_correct="peak")
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=0.6, K=10), model_top_k=10)
    assert ctrl.correction is None


def test_a_non_finite_buffer_leaves_the_model_as_it_is():
    truth = ORCA.scaled(Df=0.6, Dr=0.6).theta
    c = _correction("peak-stiffness", _samples(truth, n=5))
    x, u, x1 = _samples(truth, n=1, seed=4)[0]
    c.add(x, u, np.full(6, np.nan))  # the controller stores accepted samples only: a guard, not a path
    start = np.array(truth, float) * 1.02
    np.testing.assert_array_equal(c.correct(start), start)
    assert np.all(c.factors == 0.0)


def _random_window(c, rng, n):
    """``n`` random samples (states and inputs beyond the tyres' peaks, noisy increments) into ``c``."""
    for _ in range(n):
        x = np.array([0.0, 0.0, rng.normal(), rng.uniform(0.3, 3.3), rng.normal(0.0, 0.5), rng.normal(0.0, 4.0)])
        u = np.array([rng.uniform(-0.1, 1.0), rng.uniform(-0.35, 0.35)])
        c.add(x, u, x + rng.normal(0.0, 0.05, 6))


@pytest.mark.parametrize("mode", ["peak", "peak-stiffness"])
def test_compiled_correction_gives_the_interpreted_results_bitwise(mode, tmp_path, monkeypatch):
    """With ``jit`` the Gauss-Newton function is compiled to C (background thread, cached) and swapped
    in; every correction, factor and model, is then bitwise the interpreted one's (the swap may
    happen mid-race: it must not change a result). Random windows, models 0.3-2.5 x nominal."""
    import shutil

    if not (shutil.which("gcc") or shutil.which("cc")):
        pytest.skip("no C compiler")
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    a = PeakCorrection(mode, 10, ORCA.fixed, np.ones(6), 0.02, 1, 3)
    b = PeakCorrection(mode, 10, ORCA.fixed, np.ones(6), 0.02, 1, 3, jit=True)
    assert a.jit_status == "off" and b.jit_status == "compiling"
    assert b.wait_jit(300) == "compiled"
    assert PeakCorrection(mode, 10, ORCA.fixed, np.ones(6), 0.02, 1, 3, jit=True).wait_jit(60) == "cached"
    rng = np.random.default_rng(5)
    moved = 0
    for trial in range(300):
        if trial % 6 == 0:
            a.reset()
            b.reset()
        state = rng.bit_generator.state
        _random_window(a, rng, 2)
        rng.bit_generator.state = state
        _random_window(b, rng, 2)
        theta = ORCA.theta * rng.uniform(0.3, 2.5, 8)
        ta, tb = a.correct(theta), b.correct(theta)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(a.factors, b.factors)
        moved += bool(np.any(a.factors != 0.0))
    assert moved > 200  # the corrections did something


def test_correction_without_a_compiler_runs_interpreted(monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    c = PeakCorrection("peak", 10, ORCA.fixed, np.ones(6), 0.02, 1, 1, jit=True)
    assert c.wait_jit(10) == "no C compiler"
    _random_window(c, np.random.default_rng(0), 5)
    assert np.all(np.isfinite(c.correct(ORCA.theta)))


def test_the_look_backs_correction_compiles_unless_told_not_to():
    bank = sample_bank(50, None, np.random.default_rng(0))
    assert PeakCorrection.from_lookback(LookBack(bank, window=10)).jit_status != "off"
    assert PeakCorrection.from_lookback(LookBack(bank, window=10, mu_correct_jit=False)).jit_status == "off"
