"""The friction-fall margin of noisy races: while the friction estimate falls fast the planner plans on
the estimate less its fall; it is strict about its settings and absent from noise-free races."""

import dataclasses
import math
import re

import numpy as np
import pytest

from llampc.control.estimation import EstimatorSettings, FallMarginPlanner
from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings, run_race
from llampc.settings import from_mapping

NOISE = [0.002, 0.002, math.radians(1.0), 0.05, 0.05, 0.02]
DROP = {"kind": "sudden", "onset": "t>=0.6"}          # x (1 - 1/22) per step for 10 steps: 0.909 -> 0.57
RACE = RaceSettings(track="oval", laps=1, scenario="constant", max_time=1.5, controller="oracle")


class Recorder:
    """A planner that records the friction (and spread) it is asked to plan on."""

    settings = "the planner's settings"

    def __init__(self):
        self.calls, self.resets = [], 0

    def reference(self, x, mu, *spread):
        self.calls.append((mu, *spread))
        return len(self.calls)

    def reset(self):
        self.resets += 1


def planned(mus, window=10, threshold=0.09, cap=0.15):
    """(the friction planned on, whether lowered) per step of the estimates ``mus``."""
    p = FallMarginPlanner(Recorder(), window, threshold, cap)
    active = []
    for mu in mus:
        p.reference(np.zeros(6), mu)
        active.append(p.active)
    return np.array([c[0] for c in p.planner.calls]), np.array(active), p


def test_a_slow_or_small_change_is_planned_as_estimated():
    mus = np.concatenate([np.full(20, 0.9), 0.9 - 0.008 * np.arange(1, 30), 0.9 + 0.04 * np.sin(np.arange(40))])
    got, active, _ = planned(mus)
    np.testing.assert_array_equal(got, mus)
    assert not active.any()


def test_a_fast_fall_is_planned_on_the_estimate_less_the_fall():
    mus = [0.9] * 12 + [0.86, 0.8, 0.7, 0.6, 0.4] + [0.4] * 12
    got, active, _ = planned(mus)
    np.testing.assert_array_equal(got[:13], mus[:13])          # a fall of 0.04: as estimated
    assert got[13] == pytest.approx(0.8 - 0.1)                 # a fall of 0.10 > 0.09: 0.70
    assert got[14] == pytest.approx(0.7 - 0.15)                # a fall of 0.2, capped at 0.15
    assert got[16] == pytest.approx(0.4 - 0.15)
    assert active[13:25].all()
    # once the values before the fall have left the 10-step window: planned on the estimate again
    np.testing.assert_array_equal(got[25:], mus[25:])
    assert not active[25:].any()


def test_the_spread_reset_and_attributes_go_to_the_wrapped_planner():
    p = FallMarginPlanner(Recorder(), 5, 0.09, 0.15)
    assert p.reference(np.zeros(6), 0.9, 0.01) == 1 and p.planner.calls[-1] == (0.9, 0.01)
    p.reference(np.zeros(6), 0.5)
    assert p.active and p.planner.calls[-1] == (pytest.approx(0.35),)
    assert p.settings == "the planner's settings"
    p.reset()
    assert p.planner.resets == 1 and not p.active
    p.reference(np.zeros(6), 0.5)                              # the fall before the reset is forgotten
    assert p.planner.calls[-1] == (0.5,)


def test_a_noisy_race_plans_through_a_sudden_drop_on_less_friction():
    s = dataclasses.replace(RACE, state_noise=NOISE)
    tables = {"scenario": DROP}
    on = run_race(s, {**tables, "estimator": {"fall_window": 10}})
    off = run_race(s, {**tables, "estimator": {"fall_window": 0}})
    default = run_race(s, tables)                                    # off by default
    np.testing.assert_array_equal(default.trace["v_ref"], off.trace["v_ref"])
    t, ref_on, ref_off = on.trace["t"], on.trace["v_ref"], off.trace["v_ref"]
    before = t < 0.6
    np.testing.assert_array_equal(ref_on[before], ref_off[before])   # nothing changes before the drop
    assert np.all(on.trace["mu_est"] == on.trace["mu_true"])         # the Oracle: the estimate is unchanged
    during = (t > 0.7) & (t < 0.9)
    assert np.mean(ref_on[during]) < np.mean(ref_off[during]) - 0.02


def test_no_noise_no_margin():
    s = dataclasses.replace(RACE, max_time=1.0)
    tables = {"scenario": DROP}
    a, b = run_race(s, tables), run_race(s, {**tables, "estimator": {"fall_window": 10}})
    for c in ("x", "y", "vx", "d", "delta", "v_ref"):
        np.testing.assert_array_equal(a.trace[c], b.trace[c])


@pytest.mark.parametrize("table,phrase", [
    ({"fall_window": -1}, "fall_window = -1"),
    ({"fall_window": 2.5}, "fall_window"),
    ({"fall_threshold": 0.0}, "fall_threshold = 0.0: must be in (0, 1)"),
    ({"fall_cap": 1.0}, "fall_cap = 1.0: must be in (0, 1)"),
])
def test_bad_fall_settings_are_refused(table, phrase):
    with pytest.raises(ConfigError, match=re.escape(phrase)):
        from_mapping(EstimatorSettings, table, where="[estimator]")
