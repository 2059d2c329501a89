"""The gated family friction estimate (``[lookback] mu_family``, FamilyFrictionEstimator)."""

import numpy as np
import pytest

from llampc.adaptation import (
    FamilyFrictionEstimator,
    LookBack,
    LookBackSettings,
    sample_bank,
)
from llampc.errors import LlampcInputError
from llampc.settings import from_mapping
from llampc.vehicle import get_model, rk4
from llampc.vehicle.presets import FULLSIZE

G_TRUE = 0.7


def _plant_step(x, u, g=G_TRUE, structure="stiffness"):
    th = np.array(FULLSIZE.theta, float)
    th[[4, 5]] *= g
    return rk4(get_model(structure).numpy, x[None, :], u[None, :], th[None, :], FULLSIZE.fixed, 0.02, 1)[0]


def _drive(est, d, omega=0.3, steps=60, g=G_TRUE, structure="stiffness"):
    """Feed ``steps`` samples of a turn at 20 m/s with drive command ``d`` through a look-back."""
    lb = LookBack(sample_bank(1, None, np.random.default_rng(0), nominal=FULLSIZE), window=est.settings.window)
    rng = np.random.default_rng(1)
    for _ in range(steps):
        x = np.array([0.0, 0.0, 0.0, 20.0, rng.uniform(0.5, 1.5), omega])
        u = np.array([d, rng.uniform(0.05, 0.12)])
        lb.update(x, u, _plant_step(x, u, g, structure))
        est.update_from(lb)
    return est


def test_recovers_the_family_friction_on_part_throttle_turns_and_gives_its_model():
    est = _drive(FamilyFrictionEstimator(FULLSIZE, "stiffness", window=10), d=0.1)
    assert est.n_gated == 60 - 9  # the window's commands are known from its 10th sample on
    assert est.mu == pytest.approx(G_TRUE * FULLSIZE.mu, abs=0.005)
    th = est.model_theta
    g = est.mu / FULLSIZE.mu
    np.testing.assert_allclose(th[[4, 5]], FULLSIZE.theta[[4, 5]] * g)
    np.testing.assert_allclose(th[[0, 1]], FULLSIZE.theta[[0, 1]] / g)  # the Oracle's rule for the MPC


@pytest.mark.parametrize("d, omega", [(-0.5, 0.3), (0.8, 0.3), (0.1, 0.0)])
def test_holds_mu0_on_braking_full_throttle_and_straight_samples(d, omega):
    est = _drive(FamilyFrictionEstimator(FULLSIZE, "stiffness", window=10, mu0=1.0), d=d, omega=omega)
    assert est.n_gated == 0 and est.mu == 1.0 and est.model_theta is None and est.mu_bar is None


def test_holds_between_gated_samples_and_reset_forgets():
    est = _drive(FamilyFrictionEstimator(FULLSIZE, "stiffness", window=10), d=0.1)
    mu = est.mu
    _drive(est, d=-0.5, g=1.2)  # braking windows at another friction: not used
    assert est.mu == mu
    est.reset()
    assert est.mu == 1.0 and est.n_gated == 0 and est.model_theta is None


def test_each_sample_counts_once():
    est = _drive(FamilyFrictionEstimator(FULLSIZE, "stiffness", window=10), d=0.1, steps=20)
    lb = LookBack(sample_bank(1, None, np.random.default_rng(0), nominal=FULLSIZE), window=10)
    x, u = np.array([0.0, 0.0, 0.0, 20.0, 1.0, 0.3]), np.array([0.1, 0.1])
    lb.update(x, u, _plant_step(x, u))
    n = est.n_gated
    est.update_from(lb)
    est.update_from(lb)  # no new sample: not counted again
    assert est.n_gated == n + 1


def test_forgets_with_its_memory():
    est = FamilyFrictionEstimator(FULLSIZE, "stiffness", memory=0.2, window=10)
    _drive(est, d=0.1, steps=60, g=1.0)
    _drive(est, d=0.1, steps=100, g=0.6)  # 2 s at the new friction, 10 time constants
    assert est.mu == pytest.approx(0.6 * FULLSIZE.mu, abs=0.01)


def test_from_lookback_reads_the_settings_and_rejected_samples_change_nothing():
    lb = LookBack.from_settings(sample_bank(1, None, np.random.default_rng(0), nominal=FULLSIZE),
                                LookBackSettings(window=5, mu_family="ellipse", mu_memory=2.0, mu_gate=[0.1, -0.2, 0.4]))
    est = FamilyFrictionEstimator.from_lookback(lb, FULLSIZE)
    assert est.settings.mu_family == "ellipse" and est.settings.mu_gate == (0.1, -0.2, 0.4)
    assert est.settings.window == 5 and est.settings.mu_memory == 2.0
    x = np.array([0.0, 0.0, 0.0, 20.0, 1.0, 0.3])
    lb.update(x, np.array([0.1, 0.1]), np.full(6, np.nan))
    assert lb.last_rejected and lb.last_sample is None
    assert est.update_from(lb) == 1.0 and est.n_gated == 0


@pytest.mark.parametrize("table", [{"mu_family": "bicycle"}, {"mu_family": 1}, {"mu_gate": [0.2, 0.3]},
                                   {"mu_gate": [0.2, 0.3, -0.1]}, {"mu_gate": [-0.1, -0.1, 0.3]},
                                   {"mu_gate": "x"}, {"mu_memory": 0.0}])
def test_bad_settings_give_a_clear_error(table):
    with pytest.raises(LlampcInputError):
        from_mapping(LookBackSettings, table, where="[lookback]")


def test_default_is_off_and_the_bank_estimate_stays():
    s = LookBackSettings()
    assert s.mu_family == "off" and s.mu_gate == (0.25, -0.1, 0.3) and s.mu_memory == 10.0


def test_lla_controller_with_mu_family_plans_and_predicts_with_the_family(drive_recording_nmpc):
    """``[lookback] mu_family``: the factory gives LLA-MPC the family estimator (no drop detector), and
    once it has fitted, the NMPC predicts with the family's model at its estimate."""
    from llampc.control.factory import build_controller
    from llampc.experiments.runner import RaceSettings
    from llampc.planning import plan_track
    from llampc.tracks import load_track

    track = load_track("oval")
    rl, lib = plan_track(track)
    tables = {"lookback": {"mu_family": "dynamic", "mu_gate": [0.0, -1.1, 1.1]}}  # every window gated
    ctrl = build_controller(RaceSettings(controller="lla", bank_size=50, window=5), tables, track, rl, lib)
    assert isinstance(ctrl.estimator, FamilyFrictionEstimator) and ctrl.drop is None
    used = drive_recording_nmpc(ctrl, track)
    assert ctrl.estimator.n_gated > 0 and ctrl.estimator.mu != 1.0
    np.testing.assert_array_equal(used[-1], ctrl.estimator.model_theta)


def test_the_full_size_car_uses_the_stiffness_family_and_orca_the_bank():
    from llampc.experiments.highfidelity import MU_FAMILY, vehicle_tables
    from llampc.vehicle.presets import get_preset

    full = get_preset("fullsize")
    assert MU_FAMILY == "stiffness" and vehicle_tables({}, full)["lookback"]["mu_family"] == "stiffness"
    assert vehicle_tables({"lookback": {"mu_family": "off"}}, full)["lookback"]["mu_family"] == "off"
    assert "lookback" not in vehicle_tables({}, get_preset("orca"))
