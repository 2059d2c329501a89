"""The drop response of the fit under noise (issue 15): while a detection of the peak-force drop test
is held the NMPC's model drops with the planner's mu (``[refine] peak_model``); optionally the fit's own
``Df, Dr`` drop by the test's factor, the shape held (``[refine] peak_refit``)."""

import numpy as np
import pytest

from llampc.adaptation import BankBounds
from llampc.adaptation.fit import WindowFit
from llampc.adaptation.refine import Posterior, RefineSettings
from llampc.control.controllers import LLAController, Observation
from llampc.control.factory import build_controller
from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings
from llampc.planning import plan_track
from llampc.settings import from_mapping
from llampc.simulation import Simulator, start_state
from llampc.tracks import load_track
from llampc.vehicle import ORCA, ORCA_LIMITS, get_model, rk4

F = get_model("dynamic").numpy
SHAPE = [0, 1, 2, 3, 6, 7]


def samples(steps, true, switch=None):
    """Closed-loop-like samples (x_prev, u, x_obs) of a plant ``true`` (from ``switch[0]`` on ``switch[1]``)."""
    x = np.array([0.0, 0.0, 0.3, 1.5, 0.0, 0.0])
    out = []
    for k in range(steps):
        if switch is not None and k == switch[0]:
            true = switch[1]
        u = np.array([0.5 + 0.3 * np.sin(0.15 * k), 0.3 * np.sin(0.25 * k + 0.1 * np.sin(0.7 * k))])
        xn = rk4(F, x, u, true, ORCA.fixed, 0.02, 10)
        out.append((x, u, xn))
        x = xn
    return out


def fitted(data, true):
    fit = WindowFit(RefineSettings(enabled=True), BankBounds(prior="paper").box(), ORCA.fixed, np.ones(6), 0.02)
    for x, u, xo in data:
        fit.add(x, u, xo)
        fit.step(true)
    return fit


def test_rescale_peaks_scales_df_dr_and_then_fits_them_alone():
    a, b = ORCA.scaled(Df=0.8, Dr=0.8), ORCA.scaled(Df=0.5, Dr=0.5)
    data = samples(230, a.theta, switch=(200, b.theta))
    fit = fitted(data[:200], a.theta)
    before = fit.posterior
    assert abs(before.mu - a.mu) < 0.01
    fit.rescale_peaks(0.6)
    post = fit.posterior
    assert post.mu == pytest.approx(0.6 * before.mu, rel=1e-12)
    np.testing.assert_allclose(post.theta[[4, 5]], 0.6 * before.theta[[4, 5]], rtol=1e-12)
    np.testing.assert_array_equal(post.theta[SHAPE], before.theta[SHAPE])
    for x, u, xo in data[200:]:  # the drop to 0.5: Df, Dr alone move, from 0.48 towards 0.5
        fit.add(x, u, xo)
        post = fit.step(None)
        np.testing.assert_array_equal(post.theta[SHAPE], before.theta[SHAPE])
    assert abs(post.mu - b.mu) < 0.02


@pytest.mark.parametrize("c", [1.0, 1.2, 0.0])
def test_rescale_peaks_ignores_factors_outside_0_1(c):
    a = ORCA.scaled(Df=0.8, Dr=0.8)
    fit = fitted(samples(80, a.theta), a.theta)
    before = fit.posterior
    fit.rescale_peaks(c)
    assert fit.posterior is before


def test_peak_scale_is_remembered():
    a = ORCA.scaled(Df=0.8, Dr=0.8)
    fit = fitted(samples(80, a.theta), a.theta)
    assert fit.last_peak_scale is None
    c = fit.peak_scale(5, np.array([0.5, 1.0, 1.2]))
    assert c == fit.last_peak_scale == 1.0  # the fit's own peaks predict the plant that made the samples


LOADED = (np.array([0.0, 0.0, 0.0, 2.0, 0.0, 3.0]), np.zeros(2), np.zeros(6))
"""A sample in a left turn whose lateral load is high: the residual test counts it."""


class ScriptedFit:
    """A refiner with the fit's interface whose trust and peak-drop factor the test sets. Its residual on
    the newest sample (the peak test's confirmation under noise, ``[refine] peak_confirm``) alternates
    about 0, and while the factor is below 1 it says the car turns less than predicted (a drop), unless
    ``turning = False`` (a false alarm's factor)."""

    def __init__(self, settings):
        self.settings = settings
        self.scale, self.rescaled, self.turning = 1.0, [], True
        self.reset()

    def reset(self):
        self.ready, self.posterior, self.last_peak_scale = True, TRUSTED, None
        self.last_residual, self.last_sample = None, LOADED
        self._sign = 1.0

    def observe(self, look, x_prev, u_prev, x_obs):
        pass

    def peak_scale(self, m, factors):
        self.last_peak_scale = self.scale
        self._sign = -self._sign  # a scatter of +-1 RMS, alternating: its CUSUM stays below 1 (k 0.5, z +-1.41)
        self.last_residual = np.zeros(6)
        self.last_residual[4:] = 0.01 * self._sign - (0.05 if self.scale < 1 and self.turning else 0)
        return self.scale

    def rescale_peaks(self, c):
        self.rescaled.append(c)
        theta = self.posterior.theta.copy()
        theta[[4, 5]] *= c
        self.posterior = Posterior(self.posterior.mu * c, self.posterior.mu_std, theta)


TRUSTED = Posterior(0.7, 0.01, ORCA.scaled(Df=0.77, Dr=0.77).theta)
MODEL_MU = ORCA.scaled(Df=0.77, Dr=0.77).mu
"""The friction of the trusted model's peaks (0.7 to 4 digits)."""


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


def drive(planned, refine, noisy, scale, steps=140, posterior=None, turning=True):
    """Closed loop on the oval with the scripted fit (``[refine]`` table ``refine``), its peak test
    finding ``scale(k, rescaled)`` x its peaks at step ``k`` (and its estimate ``posterior(k)``, else
    the trusted one; ``turning``: its residual says a drop while the factor is below 1); per step the
    NMPC's model and the planner's mu, and the factors the controller rescaled the fit by."""
    track, rl, lib = planned
    tables = {"bank": {"prior": "paper"}, "refine": {"enabled": True, **refine}}
    built = build_controller(RaceSettings(controller="lla", bank_size=2000, seed=1), tables, track, rl, lib)
    fake = ScriptedFit(from_mapping(RefineSettings, tables["refine"]))
    fake.turning = turning
    ctrl = LLAController(built.nmpc, built.planner, built.lookback, built.estimator, refiner=fake)
    if noisy:
        ctrl.expect_noise()
    sim = Simulator(ORCA, ORCA_LIMITS, track=track, dt=0.02)
    x0 = start_state(track)
    x, u_prev = sim.reset(x0), np.zeros(2)
    ctrl.reset(x0)
    models, mus = [], []
    for k in range(steps):
        fake.scale = scale(k, fake.rescaled)
        if posterior is not None:
            fake.posterior = posterior(k)
        u = ctrl.step(Observation(t=sim.t, x=x.copy(), u_prev=u_prev))
        models.append(ctrl.model_theta.copy())
        mus.append(ctrl.diagnostics.mu_est)
        ctrl.prepare_next()
        res = sim.step(u)
        x, u_prev = res.x, res.u_applied
    return models, mus, fake.rescaled


def drop_once(k, rescaled):
    return 0.5 if k >= 100 and not rescaled else 1.0


@pytest.mark.parametrize("mode, noisy, refit", [("always", False, True), ("noisy", True, True),
                                                ("noisy", False, False), ("never", True, False)])
def test_a_detection_drops_the_fit_and_the_nmpc_model(planned, mode, noisy, refit):
    models, _, rescaled = drive(planned, {"peak_refit": mode, "peak_model": "never"}, noisy, drop_once)
    np.testing.assert_array_equal(models[99], TRUSTED.theta)
    if refit:
        assert rescaled == [0.5]
        np.testing.assert_allclose(models[-1][[4, 5]], 0.5 * TRUSTED.theta[[4, 5]])
        np.testing.assert_array_equal(models[-1][SHAPE], TRUSTED.theta[SHAPE])
    else:  # only the planner's mu is held: the model stays the fit's
        assert rescaled == []
        np.testing.assert_array_equal(models[-1], TRUSTED.theta)


@pytest.mark.parametrize("mode, noisy, scaled", [("always", False, True), ("noisy", True, True),
                                                 ("noisy", False, False), ("never", True, False)])
def test_while_a_detection_is_held_the_nmpc_model_has_the_held_friction(planned, mode, noisy, scaled):
    def drop_for_20(k, rescaled):
        return 0.5 if 100 <= k < 120 else 1.0

    models, mus, _ = drive(planned, {"peak_model": mode}, noisy, drop_for_20, steps=170)
    np.testing.assert_array_equal(models[99], TRUSTED.theta)
    k = 110
    assert mus[k] < 0.45  # held near 0.5 x 0.7 + the RMS of the gaps
    if scaled:
        np.testing.assert_allclose(models[k][[4, 5]], TRUSTED.theta[[4, 5]] * mus[k] / MODEL_MU, rtol=1e-9)
        np.testing.assert_array_equal(models[k][SHAPE], TRUSTED.theta[SHAPE])
    else:
        np.testing.assert_array_equal(models[k], TRUSTED.theta)
    assert mus[-1] == pytest.approx(TRUSTED.mu, abs=1e-3)  # the detection is over: the fit's model again
    np.testing.assert_array_equal(models[-1], TRUSTED.theta)


def test_peak_refit_is_checked():
    with pytest.raises(ConfigError):
        from_mapping(RefineSettings, {"peak_refit": "sometimes"})
    with pytest.raises(ConfigError):
        from_mapping(RefineSettings, {"peak_model": "sometimes"})
    assert RefineSettings().peak_refit == "never" and RefineSettings().peak_model == "noisy"


@pytest.mark.parametrize("hold, noisy, by_estimate", [("estimate", True, True), ("estimate", False, False),
                                                       ("fit", True, False)])
def test_peak_hold_estimate_scales_the_estimate_before_the_detection_in_noisy_races(planned, hold, noisy,
                                                                                    by_estimate):
    def drop_for_20(k, rescaled):
        return 0.5 if 100 <= k < 120 else 1.0

    def rising(k):  # the fit's mu rises across the drop (the wide prior's fit bends its shape)
        return TRUSTED if k < 100 else Posterior(1.0, 0.01, TRUSTED.theta)

    _, mus, _ = drive(planned, {"peak_hold": hold}, noisy, drop_for_20, steps=125, posterior=rising)
    assert mus[99] == pytest.approx(TRUSTED.mu, abs=1e-3)
    if by_estimate:  # 0.5 x the estimate before the detection (0.7) + the gaps' RMS
        assert 0.35 <= mus[110] < 0.45
    else:  # 0.5 x the fit's risen mu (1.0) + the RMS
        assert mus[110] >= 0.5


@pytest.mark.parametrize("lead, noisy, led", [(1.0, True, True), (1.0, False, False), (0.0, True, False)])
def test_peak_lead_leads_the_factor_s_fall_in_noisy_races(planned, lead, noisy, led):
    def falling(k, rescaled):  # detected at 0.9, then the factor falls on to 0.7
        return 0.9 if 100 <= k < 105 else 0.7 if 105 <= k < 120 else 1.0

    base = {"peak_hold": "fit", "peak_model": "never"}  # the lead alone (the noisy defaults set both)
    _, mus, _ = drive(planned, {**base, "peak_lead": lead}, noisy, falling, steps=125)
    _, plain, _ = drive(planned, {**base, "peak_lead": 0.0}, noisy, falling, steps=125)
    held = 0.7 - lead * 0.2 if led else 0.7  # the factor held: c - lead (c0 - c)
    assert held * TRUSTED.mu <= mus[110] <= plain[110]
    if led:
        assert mus[110] < plain[110] - 0.1
    else:
        assert mus[110] == plain[110]


def test_peak_hold_and_lead_are_checked():
    with pytest.raises(ConfigError):
        from_mapping(RefineSettings, {"peak_hold": "bank"})
    with pytest.raises(ConfigError):
        from_mapping(RefineSettings, {"peak_lead": -1.0})
    assert RefineSettings().peak_hold == "estimate" and RefineSettings().peak_lead == 1.0  # noisy races only
    assert (RefineSettings().peak_noise_k, RefineSettings().peak_noise_h) == (0.5, 2.0)
    for bad in ({"peak_noise_k": -0.1}, {"peak_noise_h": float("nan")}, {"peak_noise_h": 0.0}):
        with pytest.raises(ConfigError):
            from_mapping(RefineSettings, bad)


def test_the_peak_test_takes_its_noisy_settings_only_in_noisy_races(planned):
    """Noise-free: the look-back's drop_noise_k / h, no early release, the fit's mu, no lead (the races of
    before the noisy defaults); expect_noise: [refine] peak_noise_k / h, [lookback] drop_release, peak_hold,
    peak_lead."""
    track, rl, lib = planned
    tables = {"bank": {"prior": "paper"}, "refine": {"enabled": True}, "lookback": {"drop_noise_k": 1.5}}
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=500, seed=1), tables, track, rl, lib)
    test = ctrl.peak_drop
    assert (test._cusum.k, test._cusum.h, test.release, test.reference, test.lead) == (1.5, 3.0, 0, "fit", 0.0)
    ctrl.expect_noise()
    assert ctrl.peak_drop is test
    assert (test._cusum.k, test._cusum.h, test.release, test.reference, test.lead) == (0.5, 2.0, 2, "estimate", 1.0)


@pytest.mark.parametrize("confirm, noisy, turning, detected", [
    (True, True, True, True),     # a drop: the car turns less than the fit predicts
    (True, True, False, False),   # the factor's dip alone (a false alarm's): not confirmed
    (False, True, False, True),   # without the confirmation the dip is a detection
    (True, False, False, True),   # noise-free races never confirm
])
def test_peak_confirm_needs_the_fit_s_residual_in_noisy_races(planned, confirm, noisy, turning, detected):
    def drop_for_20(k, rescaled):
        return 0.5 if 100 <= k < 120 else 1.0

    _, mus, _ = drive(planned, {"peak_confirm": confirm}, noisy, drop_for_20, steps=125, turning=turning)
    assert mus[99] == pytest.approx(TRUSTED.mu, abs=1e-3)
    if detected:
        assert mus[110] < 0.45  # held near 0.5 x 0.7 + the RMS of the gaps
    else:
        assert mus[110] == pytest.approx(TRUSTED.mu, abs=1e-3)


def test_peak_confirm_is_checked_and_takes_the_residual_test_s_settings(planned):
    track, rl, lib = planned
    assert RefineSettings().peak_confirm is True and RefineSettings().peak_confirm_level == 1.0
    for bad in ({"peak_confirm_level": -0.5}, {"peak_confirm_level": float("nan")}, {"peak_confirm": "yes"}):
        with pytest.raises(ConfigError):
            from_mapping(RefineSettings, bad)
    tables = {"bank": {"prior": "paper"}, "refine": {"enabled": True, "peak_confirm_level": 2.0},
              "lookback": {"drop_residual_k": 0.25, "drop_residual_h": 3.0, "drop_residual_load": 0.5}}
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=500, seed=1), tables, track, rl, lib)
    assert ctrl.peak_drop.confirm is None  # noise-free
    ctrl.expect_noise()
    c = ctrl.peak_drop.confirm
    assert (c.k, c.h, c.load, ctrl.peak_drop.confirm_level) == (0.25, 3.0, 0.5, 2.0)
    tables["lookback"]["drop_residual_h"] = 0.0  # the residual test off: no confirmation either
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=500, seed=1), tables, track, rl, lib)
    ctrl.expect_noise()
    assert ctrl.peak_drop.confirm is None
