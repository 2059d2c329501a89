"""The dynamic bicycle with stiffness per axle load (structure "stiffness", issue 16)."""

import numpy as np
import pytest

from llampc.vehicle import get_model
from llampc.vehicle.dynamics import G
from llampc.vehicle.presets import FULLSIZE

STF, DYN, ELL = get_model("stiffness"), get_model("dynamic"), get_model("ellipse")
X = np.array([1.0, 2.0, 0.3, 25.0, 0.4, 0.25])


def _dynamic_theta(p):
    """``p``'s theta with the dynamic model's ``B`` (per peak force) equal to the stiffness model's."""
    th = np.array(p.theta, float)
    L = p.lf + p.lr
    th[0] *= (p.m * G * p.lr / L) / th[4]
    th[1] *= (p.m * G * p.lf / L) / th[5]
    return th


@pytest.mark.parametrize("friction", [1.0, 0.6])
def test_it_is_the_dynamic_model_with_b_per_axle_load(friction):
    p = FULLSIZE.scaled(Df=friction, Dr=friction)
    for u in ([1.0, 0.05], [-0.6, -0.02], [0.0, 0.1]):
        np.testing.assert_allclose(STF.numpy(X, u, p.theta, p.fixed), DYN.numpy(X, u, _dynamic_theta(p), p.fixed),
                                   rtol=1e-12)


def test_lower_friction_keeps_the_stiffness_and_lowers_the_peak():
    small, big = (np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0]), [0.0, 0.0005]), (X, [0.0, 0.2])
    low = FULLSIZE.scaled(Df=0.5, Dr=0.5).theta
    yaw = {k: [STF.numpy(x, u, th, FULLSIZE.fixed)[5] for th in (FULLSIZE.theta, low)] for k, (x, u) in
           {"small": small, "big": big}.items()}
    assert yaw["small"][1] == pytest.approx(yaw["small"][0], rel=2e-3)  # linear range: the same car
    assert abs(yaw["big"][1]) < 0.8 * abs(yaw["big"][0])  # near the limit: half the grip shows


def test_drive_takes_no_lateral_grip_unlike_the_ellipse():
    th = np.r_[FULLSIZE.theta[:6], 0.0, 0.0]
    for model, kept in ((STF, True), (ELL, False)):
        ay = [model.numpy(X, u, th, FULLSIZE.fixed)[4] + X[3] * X[5] for u in ([0.0, 0.04], [1.0, 0.04])]
        assert bool(ay[1] == pytest.approx(ay[0], rel=1e-9)) is kept


def test_a_stiffness_bank_selects_the_model_that_made_the_data():
    import dataclasses

    from llampc.adaptation import LookBack, sample_bank
    from llampc.vehicle import rk4
    from llampc.vehicle.presets import get_preset

    bounds = dataclasses.replace(get_preset("fullsize").bank_bounds(), structures={"stiffness": 1.0})
    bank = sample_bank(200, bounds, np.random.default_rng(0), nominal=FULLSIZE)
    assert bank.structures == ("stiffness",)
    true = 17
    lb = LookBack(bank, window=10)
    x = X.copy()
    for k in range(30):
        u = np.array([0.3 * np.sin(0.3 * k), 0.05 * np.cos(0.2 * k)])
        x_next = rk4(STF.numpy, x, u, bank.theta[true], FULLSIZE.fixed, 0.02, 1)
        best = lb.update(x, u, x_next)
        x = x_next
    assert best == true
