"""What LLA-MPC uses once the refiner's start is over and a step's estimate is not trusted
(``[refine] untrusted``, issue 15: under a wide prior the bank's top-K estimate is biased high)."""

import numpy as np
import pytest

from llampc.adaptation.refine import Posterior, RefineSettings
from llampc.control.controllers import LLAController, Observation
from llampc.control.factory import build_controller
from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings
from llampc.planning import plan_track
from llampc.settings import from_mapping
from llampc.simulation import Simulator, start_state
from llampc.tracks import load_track
from llampc.vehicle import ORCA, ORCA_LIMITS


class ScriptedRefiner:
    """A refiner whose trust, estimate and peak-drop answer the test sets between steps."""

    def __init__(self, settings):
        self.settings = settings
        self.ready, self.posterior, self.scale = False, None, 1.0

    def observe(self, look, x_prev, u_prev, x_obs):
        pass

    def reset(self):
        self.ready, self.posterior = False, None

    def peak_scale(self, m, factors):
        return self.scale


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


def controller(planned, untrusted):
    track, rl, lib = planned
    settings = RaceSettings(controller="lla", bank_size=2000, seed=1)
    tables = {"bank": {"prior": "paper"}, "refine": {"enabled": True, "untrusted": untrusted}}
    built = build_controller(settings, tables, track, rl, lib)
    fake = ScriptedRefiner(from_mapping(RefineSettings, tables["refine"]))
    return LLAController(built.nmpc, built.planner, built.lookback, built.estimator, refiner=fake), fake


def drive(planned, ctrl, script):
    """Closed loop on the oval; ``script(k, refiner)`` sets the refiner before step ``k``; per step the
    NMPC's model and the planner's mu."""
    track = planned[0]
    sim = Simulator(ORCA, ORCA_LIMITS, track=track, dt=0.02)
    x0 = start_state(track)
    x, u_prev = sim.reset(x0), np.zeros(2)
    ctrl.reset(x0)
    out = []
    for k in range(len(script)):
        script[k](ctrl.refiner)
        u = ctrl.step(Observation(t=sim.t, x=x.copy(), u_prev=u_prev))
        out.append((ctrl.model_theta.copy(), ctrl.diagnostics.mu_est))
        ctrl.prepare_next()
        res = sim.step(u)
        x, u_prev = res.x, res.u_applied
    return out


TRUSTED = Posterior(0.7, 0.01, ORCA.scaled(Df=0.77, Dr=0.77).theta)
WRONG = Posterior(1.3, 0.5, ORCA.scaled(Br=0.4, Cr=0.4, Df=1.4, Dr=1.4).theta)


def trusted(r):
    r.ready, r.posterior = True, TRUSTED


def untrusted(r):
    r.ready, r.posterior = False, WRONG


@pytest.mark.parametrize("mode", ["hold", "bank"])
def test_an_untrusted_step_holds_the_last_trusted_model_or_takes_the_banks(planned, mode):
    ctrl, fake = controller(planned, mode)
    n = fake.settings.start_samples
    out = drive(planned, ctrl, [trusted] * (n + 30) + [untrusted] * 20)
    theta_t, mu_t = out[n + 29]
    np.testing.assert_array_equal(theta_t, TRUSTED.theta)
    assert abs(mu_t - 0.7) < 0.02  # the estimator has converged on the trusted estimate
    for theta, mu in out[n + 31:]:
        if mode == "hold":  # the last trusted model and mu, not the untrusted estimate
            np.testing.assert_array_equal(theta, TRUSTED.theta)
            assert mu == mu_t
        else:  # the bank's model: neither the trusted nor the untrusted estimate
            assert not np.array_equal(theta, TRUSTED.theta) and not np.array_equal(theta, WRONG.theta)
    if mode == "bank":
        assert any(abs(mu - mu_t) > 1e-6 for _, mu in out[n + 31:])


def test_the_peak_drop_test_runs_while_held(planned):
    ctrl, fake = controller(planned, "hold")
    n = fake.settings.start_samples

    def held_drop(r):
        untrusted(r)
        r.scale = 0.3  # the fit's model (mu 1.3) with 0.3 x its peak forces predicts the last samples best

    out = drive(planned, ctrl, [trusted] * (n + 80) + [held_drop] * 40)
    mu_t = out[n + 79][1]  # the test's warm-up is over: its RMS is that of no gap
    assert mu_t > 0.69 and min(mu for _, mu in out[n + 80:]) < 0.45  # caught while held: 0.3 x 1.3 + its RMS
    assert all(np.array_equal(theta, TRUSTED.theta) for theta, _ in out[n + 80:])


def test_untrusted_is_checked():
    with pytest.raises(ConfigError):
        from_mapping(RefineSettings, {"untrusted": "argmin"})
    assert RefineSettings().untrusted == "hold"
