"""The NMPC's soft stability bounds: ``[mpc] yaw_ratio_max`` and ``rear_slip_max``."""

import numpy as np
import pytest

from llampc.control import NMPC, MPCSettings, PredictionModel
from llampc.errors import ConfigError, LlampcInputError
from llampc.vehicle import ORCA

H, TS = 20, 0.02
LR, M = ORCA.fixed[1], ORCA.fixed[2]
R, V = 0.5, 2.5                      # a circle asking 12.5 m/s^2, beyond the tyres' 8.9 m/s^2
X0 = np.array([R, 0.0, np.pi / 2, V, 0.0, 0.0])
LOW_GRIP = ORCA.theta * np.r_[1, 1, 1, 1, 0.5, 0.5, 1, 1]


def circle_ref():
    ph = V / R * TS * np.arange(1, H + 1)
    return np.column_stack([R * np.cos(ph), R * np.sin(ph)])


def ratios(r, theta, first=1):
    """Largest |alpha_r| over the rear peak slip and |omega vx| m / (Df + Dr) of a plan's stages first..H."""
    X = r.x[first:]
    alpha_r = np.arctan2(X[:, 5] * LR - X[:, 4], np.maximum(X[:, 3], 0.1))
    peak = np.tan(np.pi / (2 * theta[3])) / theta[1]
    return (float(np.max(np.abs(alpha_r)) / peak),
            float(np.max(np.abs(X[:, 5] * X[:, 3])) * M / (theta[4] + theta[5])))


def plan(theta=ORCA.theta, **kw):
    nmpc = NMPC(MPCSettings(solver="sqp", **kw))
    r = nmpc.solve(X0, np.zeros(2), circle_ref(), None, theta)
    assert r.success, r.status
    return nmpc, r


def test_bounds_off_leave_the_problem_and_its_solution_unchanged():
    base, r0 = plan()
    other, r1 = plan(stability_scale=0.7)            # only read when a bound is on
    assert base.ng == other.ng == H * 10             # 8 dynamics + 2 boundary rows per stage
    np.testing.assert_array_equal(r1.u, r0.u)
    np.testing.assert_array_equal(r1.x, r0.x)
    on, _ = plan(yaw_ratio_max=1.0, rear_slip_max=0.5)
    assert on.ng == H * 14                           # two rows per bound and stage


@pytest.mark.parametrize("theta", [ORCA.theta, LOW_GRIP], ids=["nominal", "half grip"])
def test_rear_slip_bound_holds_the_plan_at_the_bound_up_to_its_slack(theta):
    _, free = plan(theta)
    assert ratios(free, theta)[0] > 0.4                          # the free plan slides more
    _, r = plan(theta, rear_slip_max=0.2, stability_scale=1.0)
    slip = ratios(r, theta)[0]
    assert slip <= 0.2 + np.max(r.slack) / 1.0 + 1e-6            # excess = slack / scale
    assert slip == pytest.approx(0.2, abs=0.02)


@pytest.mark.parametrize("theta", [ORCA.theta, LOW_GRIP], ids=["nominal", "half grip"])
def test_yaw_bound_scales_with_the_friction_of_the_predicted_model(theta):
    _, free = plan(theta)
    assert ratios(free, theta)[1] > 1.25
    _, r = plan(theta, yaw_ratio_max=1.0, stability_scale=1.0)
    rho = ratios(r, theta)[1]
    assert rho <= 1.0 + np.max(r.slack) + 1e-6
    assert rho == pytest.approx(1.0, abs=0.02)
    omega_vx = np.max(np.abs(r.x[1:, 5] * r.x[1:, 3]))          # the bound on omega vx itself halves
    assert omega_vx == pytest.approx((theta[4] + theta[5]) / M, rel=0.02)


def test_a_later_first_stage_bounds_only_the_end_of_the_plan():
    _, everywhere = plan(rear_slip_max=0.2, stability_scale=1.0)
    late, r = plan(rear_slip_max=0.2, stability_scale=1.0, stability_from_stage=15)
    assert late.ng == H * 12                                     # the same layout: stages 1..14 get free rows
    assert ratios(r, ORCA.theta, 15)[0] <= 0.2 + np.max(r.slack[14:]) + 1e-6
    assert ratios(r, ORCA.theta, 15)[0] == pytest.approx(0.2, abs=0.02)
    assert ratios(r, ORCA.theta)[0] > 0.3 > ratios(everywhere, ORCA.theta)[0]   # the drift before is free
    _, first = plan(rear_slip_max=0.2, stability_scale=1.0, stability_from_stage=1)
    np.testing.assert_array_equal(first.u, everywhere.u)          # 1 = every stage, the default
    _, past = plan(rear_slip_max=0.2, stability_scale=1.0, stability_from_stage=99)
    _, last = plan(rear_slip_max=0.2, stability_scale=1.0, stability_from_stage=H)
    np.testing.assert_array_equal(past.u, last.u)                 # past the horizon: its last stage


def test_a_rear_tyre_without_a_peak_is_not_bound():
    no_peak = ORCA.theta.copy()
    no_peak[3] = 0.9                                             # Cr <= 1: the force never peaks
    _, free = plan(no_peak)
    _, r = plan(no_peak, rear_slip_max=0.2, stability_scale=1.0)
    np.testing.assert_allclose(r.u, free.u, atol=1e-4)
    assert np.max(r.slack) < 1e-6


def test_default_scale_is_soft_but_still_pulls_the_slip_down():
    _, free = plan()
    _, r = plan(rear_slip_max=0.2)
    assert 0.2 < ratios(r, ORCA.theta)[0] < ratios(free, ORCA.theta)[0]


def test_bad_bounds_and_models_without_constants_are_clear_errors():
    for bad in ({"yaw_ratio_max": -1.0}, {"rear_slip_max": -0.1}, {"stability_scale": 0.0},
                {"stability_from_stage": 0}, {"stability_from_stage": 2.5}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            MPCSettings(**bad)
    own = PredictionModel.from_casadi("own", lambda x, u, p: x * p[0], 1, p_nominal=[1.0])
    with pytest.raises(LlampcInputError, match="vehicle-structure model"):
        NMPC(MPCSettings(rear_slip_max=0.5), own)
    assert PredictionModel.from_structure("dynamic").consts.tolist() == ORCA.fixed.tolist()
