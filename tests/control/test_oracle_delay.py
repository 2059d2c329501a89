"""The Oracle with a delayed truth (``[oracle] truth_delay``): what a friction estimator with a detection
lag of that many steps could do at best."""

import numpy as np
import pytest

from llampc.control.controllers import (
    Observation,
    OracleController,
    OracleSettings,
    Truth,
)
from llampc.control.factory import build_controller
from llampc.errors import ConfigError, LlampcInputError
from llampc.experiments.runner import RaceSettings, run_race, validate_tables
from llampc.planning import plan_track
from llampc.settings import from_mapping
from llampc.tracks import load_track
from llampc.vehicle import ORCA


@pytest.fixture(scope="module")
def planned():
    track = load_track("oval")
    return (track,) + tuple(plan_track(track))


def truths(n):
    """The truth of step k: the peaks scaled by 1 - 0.01 k (a friction falling step by step)."""
    return [Truth(ORCA.scaled(Df=1 - 0.01 * k, Dr=1 - 0.01 * k).theta, ORCA.mu * (1 - 0.01 * k)) for k in range(n)]


class _Stub(OracleController):
    def __init__(self, delay):  # the adaptation only: no NMPC, no planner
        super().__init__(None, None, delay)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_the_oracle_plans_with_the_truth_of_delay_steps_before(delay):
    ctrl = _Stub(delay)
    ts = truths(8)
    for k, t in enumerate(ts):
        theta, mu, index = ctrl.adapt(Observation(t=0.02 * k, x=np.zeros(6), u_prev=np.zeros(2), truth=t), None)
        old = ts[max(k - delay, 0)]  # the first truth until the delay has passed
        np.testing.assert_array_equal(theta, old.theta)
        assert mu == old.mu and index == -1


class _Resettable:
    def reset(self):
        pass


def test_a_reset_forgets_the_delayed_truths():
    ctrl = OracleController(_Resettable(), _Resettable(), 2)
    ts = truths(4)
    for k, t in enumerate(ts):
        ctrl.adapt(Observation(t=0.02 * k, x=np.zeros(6), u_prev=np.zeros(2), truth=t), None)
    ctrl.reset(np.zeros(6))
    theta, mu, _ = ctrl.adapt(Observation(t=0.0, x=np.zeros(6), u_prev=np.zeros(2), truth=ts[3]), None)
    assert mu == ts[3].mu  # the new race's first truth, not the last one's of two steps before


def test_truth_delay_is_checked_and_built_from_the_oracle_table(planned):
    track, rl, lib = planned
    assert OracleSettings().truth_delay == 0
    for bad in ({"truth_delay": -1}, {"truth_delay": 1.5}, {"truth_delay": True}, {"delay": 2}):
        with pytest.raises(ConfigError):
            from_mapping(OracleSettings, bad)
    with pytest.raises(LlampcInputError):
        OracleController(None, None, -2)
    validate_tables({"oracle": {"truth_delay": 3}})
    ctrl = build_controller(RaceSettings(controller="oracle"), {"oracle": {"truth_delay": 4}}, track, rl, lib)
    assert isinstance(ctrl, OracleController) and ctrl.truth_delay == 4
    assert build_controller(RaceSettings(controller="oracle"), {}, track, rl, lib).truth_delay == 0


def test_a_late_oracle_plans_with_the_friction_of_delay_steps_before_in_a_race():
    """On the oval with the sudden drop after lap 1 the Oracle that learns it 10 steps late plans with the
    old friction for those steps; with no delay the table changes nothing."""
    base = dict(track="oval", controller="oracle", scenario="paper-exp2", laps=2)
    plain = run_race(RaceSettings(**base)).trace
    zero = run_race(RaceSettings(**base), {"oracle": {"truth_delay": 0}}).trace
    late = run_race(RaceSettings(**base), {"oracle": {"truth_delay": 10}}).trace
    np.testing.assert_array_equal(plain["x"], zero["x"])
    np.testing.assert_array_equal(plain["mu_est"], plain["mu_true"])  # the Oracle's own step's truth
    mu_true, mu_late = np.asarray(late["mu_true"]), np.asarray(late["mu_est"])
    k = int(np.flatnonzero(np.diff(mu_true) < -0.01)[0]) + 1  # the first step of the drop
    assert mu_late[k] > mu_true[k] + 0.01  # still the friction before the drop
    np.testing.assert_array_equal(mu_late[10:], mu_true[:-10])
    np.testing.assert_array_equal(mu_late[:10], mu_true[0])
