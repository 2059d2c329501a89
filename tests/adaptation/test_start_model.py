"""The MPC's model before the refiner's estimate is first trusted (``[refine] start_model``, issue 15)."""

import numpy as np
import pytest

from llampc.adaptation.refine import RefineSettings
from llampc.control.controllers import Observation
from llampc.control.factory import build_controller
from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings
from llampc.planning import plan_track
from llampc.settings import from_mapping
from llampc.simulation import Simulator, start_state
from llampc.tracks import load_track
from llampc.vehicle import ORCA, ORCA_LIMITS


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


def drive(planned, start_model, steps=150, true=None, noisy=False, refine=None):
    """A closed loop under the paper prior with the fit (``noisy``: the controller told of observation
    noise, :meth:`LLAController.expect_noise`, the observations still exact); per step: the NMPC's model,
    whether the fit's estimate was used, that estimate's theta and the planner's mu."""
    track, rl, lib = planned
    settings = RaceSettings(controller="lla", bank_size=2000, seed=1)
    tables = {"bank": {"prior": "paper"}, "refine": {"enabled": True, "start_model": start_model, **(refine or {})}}
    ctrl = build_controller(settings, tables, track, rl, lib)
    if noisy:
        ctrl.expect_noise()
    sim = Simulator(true or ORCA, ORCA_LIMITS, track=track, dt=settings.dt, substeps=settings.plant_substeps)
    x0 = start_state(track)
    x, u_prev = sim.reset(x0), np.zeros(2)
    ctrl.reset(x0)
    out = []
    for _ in range(steps):
        u = ctrl.step(Observation(t=sim.t, x=x.copy(), u_prev=u_prev))
        fit = ctrl.refiner
        out.append((ctrl.model_theta.copy(), fit.ready, None if fit.posterior is None else fit.posterior.theta.copy(),
                    ctrl.diagnostics.mu_est))
        ctrl.prepare_next()
        res = sim.step(u)
        x, u_prev = res.x, res.u_applied
    return ctrl, out


def start_end(out, n: int) -> int:
    """The step that ends the start: the ``n``-th of ``n`` consecutive steps with the fit trusted."""
    run = 0
    for i, (_, ready, *_) in enumerate(out):
        run = run + 1 if ready else 0
        if run == n:
            return i
    raise AssertionError("the fit was never trusted long enough: the test drives too short")


def test_nominal_start_model_until_the_fit_is_trusted_on_start_samples_steps(planned):
    ctrl, out = drive(planned, "nominal")
    n = ctrl.refiner.settings.start_samples
    k = start_end(out, n)
    assert n > 1 and k > 20  # the warm-up: the bank's selection exists long before
    for theta, _, _, mu in out[:k]:  # also on trusted steps before the n-th in a row
        np.testing.assert_array_equal(theta, ORCA.theta)
        assert mu == ctrl.estimator.mu0  # and the planner on the nominal friction
    for theta, ready, fit, _ in out[k:]:
        if ready:  # then the fit's model, never again the start model
            np.testing.assert_array_equal(theta, fit)
    assert not np.array_equal(out[k][0], ORCA.theta)


@pytest.mark.parametrize("noisy, refine, n", [(False, {}, 50), (True, {}, 25),
                                               (True, {"start_samples_noisy": 40}, 40),
                                               (False, {"start_samples_noisy": 40}, 50)])
def test_the_start_takes_start_samples_noisy_in_noisy_races(planned, noisy, refine, n):
    ctrl, out = drive(planned, "nominal", noisy=noisy, refine=refine)
    k = start_end(out, n)
    assert all(mu == ctrl.estimator.mu0 for *_, mu in out[:k])  # the start: the nominal friction
    assert out[k][3] != ctrl.estimator.mu0 and not np.array_equal(out[k][0], ORCA.theta)  # then the fit's
    if n < 50:
        assert k < start_end(out, 50)  # shorter than a noise-free race's


def test_nominal_start_model_is_the_vehicles_not_the_plants(planned):
    """The start model is the controller's nominal vehicle, whatever the plant's truth."""
    _, out = drive(planned, "nominal", steps=15, true=ORCA.scaled(Df=0.7, Dr=0.7))
    for theta, *_ in out:
        np.testing.assert_array_equal(theta, ORCA.theta)


def test_bank_start_model_uses_the_banks_top_k_models(planned):
    ctrl, out = drive(planned, "bank", steps=40)
    w = ctrl.lookback.window
    before = [theta for theta, ready, *_ in out[w:] if not ready]
    assert before, "the fit was trusted at once: nothing to compare"
    assert all(not np.array_equal(theta, ORCA.theta) for theta in before)
    # the bank's models lie in the paper prior around nominal, not on it
    rel = np.array(before) / ORCA.theta
    assert np.all((rel >= 0.1) & (rel <= 2.5))


def test_start_model_is_checked():
    assert RefineSettings().start_model == "nominal"
    with pytest.raises(ConfigError, match="start_model"):
        from_mapping(RefineSettings, {"start_model": "truth"}, where="[refine]")
    with pytest.raises(ConfigError, match="start_samples"):
        from_mapping(RefineSettings, {"start_samples": 0}, where="[refine]")
    assert RefineSettings().start_samples_noisy == 25
    with pytest.raises(ConfigError, match="start_samples_noisy"):
        from_mapping(RefineSettings, {"start_samples_noisy": 0}, where="[refine]")
