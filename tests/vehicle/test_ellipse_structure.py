"""The friction-ellipse bicycle (structure "ellipse", issue 16 remark 2)."""

import numpy as np
import pytest

from llampc.vehicle import ORCA, get_model, rk4
from llampc.vehicle.dynamics import G
from llampc.vehicle.presets import FULLSIZE

ELL, DYN = get_model("ellipse"), get_model("dynamic")
X = np.array([1.0, 2.0, 0.3, 25.0, 0.4, 0.25])


def _same_stiffness(p):
    """``p``'s theta with the ellipse's B (stiffness per axle load) equal to the dynamic model's."""
    th = np.array(p.theta, float)
    L = p.lf + p.lr
    th[0] *= th[4] / (p.m * G * p.lr / L)
    th[1] *= th[5] / (p.m * G * p.lf / L)
    return th


def test_without_longitudinal_force_it_is_the_dynamic_model():
    th = _same_stiffness(FULLSIZE)
    th[6:8] = 0.0  # no resistance: d = 0 is no longitudinal force
    np.testing.assert_allclose(ELL.numpy(X, [0.0, 0.05], th, FULLSIZE.fixed),
                               DYN.numpy(X, [0.0, 0.05], np.r_[FULLSIZE.theta[:6], 0.0, 0.0], FULLSIZE.fixed),
                               rtol=1e-10)


def test_braking_takes_lateral_grip_the_dynamic_model_keeps():
    u_coast, u_brake = [0.0, 0.04], [-1.0, 0.04]
    for model, shrinks in ((ELL, True), (DYN, False)):
        ay = [model.numpy(X, u, FULLSIZE.theta, FULLSIZE.fixed)[4] + X[3] * X[5] for u in (u_coast, u_brake)]
        assert bool(abs(ay[1]) < 0.9 * abs(ay[0])) is shrinks


def test_lower_friction_keeps_the_cornering_stiffness():
    small = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    th_low = FULLSIZE.scaled(Df=0.5, Dr=0.5).theta
    for model, kept in ((ELL, True), (DYN, False)):
        a, b = (model.numpy(small, [0.0, 0.0005], th, FULLSIZE.fixed)[5] for th in (FULLSIZE.theta, th_low))
        assert bool(b == pytest.approx(a, rel=2e-3)) is kept


def test_bank_batch_and_rk4_broadcast():
    th = np.stack([ORCA.theta, ORCA.scaled(Df=0.6, Dr=0.6).theta])
    out = rk4(ELL.numpy, np.tile([0, 0, 0, 1.5, 0.0, 0.5], (2, 1)), [0.3, 0.1], th, ORCA.fixed, 0.02, 1)
    assert out.shape == (2, 6) and np.all(np.isfinite(out)) and not np.allclose(out[0], out[1])
