"""The state estimator in front of the controller: it reduces the observation error against the true
plant state, its settings are strict, it is deterministic, and it is off in noise-free races."""

import dataclasses
import math
import re

import numpy as np
import pytest

from llampc.control.estimation import EstimatorSettings, StateEstimator, build_estimator
from llampc.errors import ConfigError
from llampc.experiments.runner import RaceSettings, load_config, run_race
from llampc.settings import from_mapping
from llampc.vehicle import ORCA

NOISE = [0.01, 0.01, math.radians(1.0), 0.05, 0.05, 0.1]
FAST = RaceSettings(track="oval", laps=1, bank_size=1000, scenario="constant", max_time=3.0, controller="oracle")
COLS = ("x", "y", "psi", "vx", "vy", "omega")


def recorded_race(settings, tables=None):
    """(observations before the estimator, true plant states, inputs applied) of a race."""
    seen = []
    res = run_race(settings, tables, observe=lambda k, x: seen.append(x.copy()) or x)
    return np.array(seen), np.column_stack([res.trace[c] for c in COLS]), np.column_stack(
        [res.trace["d"], res.trace["delta"]]), res


@pytest.fixture(scope="module")
def noisy_race():
    return recorded_race(dataclasses.replace(FAST, state_noise=NOISE), {"estimator": {"mode": "off"}})


@pytest.mark.parametrize("model", ["dynamic", "kinematic"])
def test_the_estimate_is_closer_to_the_plant_than_the_observation(noisy_race, model):
    obs, x_true, u, _ = noisy_race
    est = StateEstimator(EstimatorSettings(model=model), NOISE, FAST.dt)
    est.reset(obs[0])
    # observation k >= 1 is of the plant state after step k - 1, with the input of step k - 1
    x_est = np.array([est.update(obs[k], u[k - 1]) for k in range(1, len(x_true))])
    truth, raw = x_true[:-1], obs[1:len(x_true)]
    rms_raw = np.sqrt(np.mean((raw - truth) ** 2, axis=0))
    rms_est = np.sqrt(np.mean((x_est - truth) ** 2, axis=0))
    ratio = rms_est / rms_raw
    assert np.all(ratio[:2] < 0.6), ratio           # position: integrated velocities
    if model == "dynamic":                            # heading and velocities need the tyre model
        assert ratio[2] < 0.7 and np.all(ratio[3:5] < 0.9) and ratio[5] < 1.05, ratio
    else:                                             # the kinematic model only helps the position
        assert np.all(ratio[2:] < 1.15), ratio


def test_the_dynamic_model_predicts_with_the_controllers_parameters(noisy_race):
    obs, x_true, u, _ = noisy_race
    wrong = ORCA.theta.copy()
    wrong[4:6] *= 0.5                                 # half the peak tyre forces

    def rms(settings, theta):
        est = StateEstimator(settings, NOISE, FAST.dt)
        est.reset(obs[0])
        x = np.array([est.update(obs[k], u[k - 1], theta) for k in range(1, len(x_true))])
        return np.sqrt(np.mean((x - x_true[:-1]) ** 2, axis=0))

    fixed = EstimatorSettings(adapt_steps=0)           # a fixed process noise
    right = rms(fixed, ORCA.theta)                    # the plant's (constant, nominal) parameters
    np.testing.assert_array_equal(right, rms(fixed, None))
    assert np.sum(rms(fixed, wrong)[3:] / right[3:]) > 6   # a wrong model: worse velocities
    np.testing.assert_array_equal(right, rms(dataclasses.replace(fixed, theta="nominal"), wrong))  # ignored
    # the innovation matching opens the filter to the observations when the model is wrong
    assert np.all(rms(EstimatorSettings(), wrong)[4:] < 0.8 * rms(fixed, wrong)[4:])


def test_non_finite_components_are_not_used_and_stay_missing():
    est = StateEstimator(EstimatorSettings(), NOISE, 0.02)
    est.reset([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    z = np.array([0.02, 0.0, 0.0, np.nan, 0.0, np.inf])
    x = est.update(z, [0.2, 0.0])
    assert np.isnan(x[3]) and np.isinf(x[5]) and np.all(np.isfinite(x[[0, 1, 2, 4]]))
    x2 = est.update([0.04, 0.0, 0.0, 1.0, 0.0, 0.0], [0.2, 0.0])   # the filter itself kept going
    assert np.all(np.isfinite(x2)) and 0.5 < x2[3] < 1.5


def test_the_heading_stays_on_the_observation_branch():
    est = StateEstimator(EstimatorSettings(), NOISE, 0.02)
    est.reset([0.0, 0.0, math.pi - 0.001, 1.0, 0.0, 0.0])
    x = est.update([0.0, 0.0, -math.pi + 0.001 + 2 * math.pi * 3, 1.0, 0.0, 0.0], [0.0, 0.0])
    assert abs(x[2] - (math.pi + 0.001 + 2 * math.pi * 2)) < 0.01


def test_race_with_the_estimator_is_deterministic_and_uses_it(noisy_race):
    s = dataclasses.replace(FAST, state_noise=NOISE)
    a = run_race(s)                                   # mode "auto": on, because there is noise
    b = run_race(s, {"estimator": {"mode": "on"}})
    off = noisy_race[3]
    assert a.summary["controller_info"]["estimator"] == "dynamic"
    assert "estimator" not in off.summary["controller_info"]
    for c in COLS + ("d", "delta"):
        np.testing.assert_array_equal(a.trace[c], b.trace[c])
    assert not np.array_equal(a.trace["delta"], off.trace["delta"])
    # the controller drives from the estimate: in the same time the car gets further than on raw
    # observations, and its progress is closer to the noise-free race's
    clean = run_race(FAST)
    assert a.trace["s"][-1] > off.trace["s"][-1]
    assert abs(a.trace["s"][-1] - clean.trace["s"][-1]) < abs(off.trace["s"][-1] - clean.trace["s"][-1])


def test_noisy_races_get_the_nmpc_rear_slip_bound_unless_the_mpc_table_sets_one():
    from llampc.control.estimation import noisy_mpc_tables

    s = dataclasses.replace(FAST, state_noise=NOISE, max_time=1.0)
    est = EstimatorSettings()
    auto = run_race(s)
    explicit = run_race(s, {"mpc": {"rear_slip_max": est.rear_slip_max, "stability_from_stage": est.rear_slip_from_stage}})
    none, mpc_off = run_race(s, {"estimator": {"rear_slip_max": 0}}), run_race(s, {"mpc": {"rear_slip_max": 0}})
    for c in COLS + ("d", "delta"):
        np.testing.assert_array_equal(auto.trace[c], explicit.trace[c])
        np.testing.assert_array_equal(none.trace[c], mpc_off.trace[c])
    assert noisy_mpc_tables({}, est, "lla") == {"mpc": {"rear_slip_max": 0.75, "stability_from_stage": 10}}
    assert noisy_mpc_tables({"mpc": {"stability_from_stage": 3}}, est, "lla") == {
        "mpc": {"rear_slip_max": 0.75, "stability_from_stage": 3}}     # the table's first stage stays
    tables = {"mpc": {"rear_slip_max": 0.5, "horizon": 20}}
    assert noisy_mpc_tables(tables, est, "oracle") is tables                 # the user's value stays
    assert noisy_mpc_tables({}, est, "apacrace") == {}                       # no tyre model to bound
    assert noisy_mpc_tables({}, EstimatorSettings(rear_slip_max=0.0), "lla") == {}


def test_noisy_races_race_the_estimators_path_unless_the_planner_table_sets_one():
    from llampc.control.estimation import noisy_planner_tables

    est = EstimatorSettings()  # the noisy default: the per-mu paths, planned with a slip bound, a wide hysteresis
    assert noisy_planner_tables({}, est) == {"planner": {"path": "per-mu", "max_slip": 0.45, "path_hysteresis": 0.2}}
    fixed = EstimatorSettings(path="fixed", max_slip=0.0, path_hysteresis=0.0)
    assert noisy_planner_tables({}, fixed) == {"planner": {"path": "fixed"}}
    assert noisy_planner_tables({"planner": {"allowance": 0.02}}, fixed) == {
        "planner": {"allowance": 0.02, "path": "fixed"}}
    tables = {"planner": {"path": "per-mu"}}
    assert noisy_planner_tables(tables, fixed) is tables                    # the user's value stays
    with pytest.raises(ConfigError, match="path"):
        EstimatorSettings(path="fast")
    # at constant low grip the two paths differ: the noisy race drives the estimator's
    s = dataclasses.replace(FAST, state_noise=NOISE, max_time=2.0)
    low = {"scenario": {"kind": "sudden", "onset": "t>=0", "factor": 0.6, "duration": 0.03}}
    est_fixed = {"estimator": {"path": "fixed", "max_slip": 0.0, "path_hysteresis": 0.0}}
    auto = run_race(s, {**low, **est_fixed})
    fixed, per_mu = (run_race(s, {**low, **est_fixed, "planner": {"path": p}}) for p in ("fixed", "per-mu"))
    np.testing.assert_array_equal(auto.trace["x"], fixed.trace["x"])
    assert np.max(np.abs(auto.trace["x"] - per_mu.trace["x"])) > 1e-3


def test_noisy_races_plan_on_the_estimators_slip_bound_unless_the_planner_table_sets_one():
    from llampc.control.estimation import noisy_planner_tables

    est = EstimatorSettings(path="per-mu", max_slip=0.45, path_hysteresis=0.0)
    assert noisy_planner_tables({}, est) == {"planner": {"path": "per-mu", "max_slip": 0.45}}
    tables = {"planner": {"path": "fixed", "max_slip": 0.3}}
    assert noisy_planner_tables(tables, est) is tables                      # the user's values stay
    assert noisy_planner_tables({"planner": {"max_slip": 0.3}}, est) == {
        "planner": {"max_slip": 0.3, "path": "per-mu"}}
    fixed = dict(path="fixed", max_slip=0.0, path_hysteresis=0.0)
    assert noisy_planner_tables({}, EstimatorSettings(**fixed)) == {"planner": {"path": "fixed"}}  # 0: the planner's
    assert noisy_planner_tables({"planner": {"path_hysteresis": 0.1}},
                                EstimatorSettings(**{**fixed, "path_hysteresis": 0.2})) == {
        "planner": {"path_hysteresis": 0.1, "path": "fixed"}}
    assert noisy_planner_tables({}, EstimatorSettings(**{**fixed, "path_hysteresis": 0.2})) == {
        "planner": {"path": "fixed", "path_hysteresis": 0.2}}
    for bad in (0.01, 2.0, -0.1):
        with pytest.raises(ConfigError, match="max_slip"):
            EstimatorSettings(max_slip=bad)
    # the noisy race plans its laps with the bound: the same as the [planner] table's, not the unbounded
    s = dataclasses.replace(FAST, state_noise=NOISE, max_time=1.0)
    low = {"scenario": {"kind": "sudden", "onset": "t>=0", "factor": 0.6, "duration": 0.03}}
    grid = {"mu_factors": [1.0, 0.6]}  # two laps to plan, not the default grid's seven
    ours = run_race(s, {**low, "planner": grid,
                        "estimator": {"path": "per-mu", "max_slip": 0.2, "path_hysteresis": 0.2}})
    table = run_race(s, {**low, "planner": {**grid, "path": "per-mu", "max_slip": 0.2, "path_hysteresis": 0.2}})
    free = run_race(s, {**low, "planner": grid, "estimator": {"path": "per-mu", "max_slip": 0.0}})
    np.testing.assert_array_equal(ours.trace["x"], table.trace["x"])
    assert np.max(np.abs(ours.trace["x"] - free.trace["x"])) > 1e-3


def test_no_noise_no_estimator():
    s = dataclasses.replace(FAST, max_time=0.6)
    a, b = run_race(s), run_race(s, {"estimator": {"mode": "off", "model": "kinematic"}})
    assert "estimator" not in a.summary["controller_info"]
    for c in COLS + ("d", "delta"):
        np.testing.assert_array_equal(a.trace[c], b.trace[c])
    with pytest.raises(ConfigError, match=r"\[estimator\] mode = 'on' needs measurement_std"):
        run_race(s, {"estimator": {"mode": "on"}})
    # with an assumed measurement noise it runs on exact observations too
    on = run_race(s, {"estimator": {"mode": "on", "measurement_std": NOISE}})
    assert on.summary["controller_info"]["estimator"] == "dynamic"


@pytest.mark.parametrize("table,phrase", [
    ({"mode": "always"}, "mode = 'always': must be one of"),
    ({"model": "ekf"}, "model = 'ekf': must be one of"),
    ({"theta": "true"}, "theta = 'true': must be one of"),
    ({"adapt_steps": 0.5}, "adapt_steps = 0.5: must be 0 (off) or >= 1"),
    ({"process_std": [0.1] * 5}, "process_std"),
    ({"measurement_std": [0.1, 0.1, 0.1, 0.1, 0.1, -0.1]}, "measurement_std"),
    ({"measurement_std": [0.1, 0.1, 0.1, 0.1, 0.1, float("nan")]}, "measurement_std"),
    ({"rear_slip_from_stage": 0}, "rear_slip_from_stage = 0: must be an integer >= 1"),
    ({"max_slip": 3.0}, "max_slip = 3.0: must be 0 (off) or in [0.05, pi / 2]"),
    ({"path_hysteresis": -0.1}, "path_hysteresis = -0.1"),
    ({"gain": 1.0}, "unknown key 'gain'"),
])
def test_bad_settings_are_refused(table, phrase):
    with pytest.raises(ConfigError, match=re.escape(phrase)):
        from_mapping(EstimatorSettings, table, where="[estimator]")


def test_config_file_table(tmp_path):
    f = tmp_path / "race.toml"
    f.write_text('[estimator]\nmode = "on"\nprocss_std = [0.1]\n')
    with pytest.raises(ConfigError, match="unknown key 'procss_std' \\(did you mean 'process_std'\\?\\)"):
        load_config(f)
    f.write_text('state_noise = [0.01, 0.01, 0.01, 0.05, 0.05, 0.1]\n[estimator]\nmodel = "kinematic"\n')
    settings, tables = load_config(f)
    est = build_estimator(from_mapping(EstimatorSettings, tables["estimator"]), settings.state_noise, settings.dt)
    assert est is not None and est.settings.model == "kinematic"
    assert build_estimator(EstimatorSettings(), None, 0.02) is None


def _two_lap_planner(v_low=1.0, **settings):
    """A planner on the oval over two laps: mu 0.5 on the centre line (speeds ``v_low``), mu 1.0 10 mm left
    of it (2 m/s)."""
    from llampc.planning.mintime import MinTimeLibrary, raceline_of
    from llampc.planning.reference import Planner, PlannerSettings
    from llampc.tracks import load_track

    track = load_track("oval")
    K = 200
    s = np.arange(K) * track.length / K
    centre = track.interpolate(s)[0]
    lib = MinTimeLibrary(s=s, centre=centre, normal=track.normal(s), length=track.length, mus=[0.5, 1.0],
                         n=np.stack([np.zeros(K), np.full(K, 0.01)]), v=np.stack([np.broadcast_to(v_low, K), np.full(K, 2.0)]),
                         lap_times=[10.0, 5.0])
    pl = Planner(raceline_of(lib, 1.0), lib, track, horizon=10, dt=0.02,
                 settings=PlannerSettings(path_lock=0.4, path_start_hold=0.0, **settings))
    return pl, track, np.array([*lib.centre[20], 0.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize("window", [0, 5])
def test_path_window_moves_a_path_left_at_a_plunges_bottom_to_the_settled_estimate(window):
    """With a large path_hysteresis a path that moved at the bottom of a plunge of the estimate stays
    there (the estimate comes back by less than the hysteresis); path_window moves it to the median of
    the estimates since that move once there are path_window of them."""
    pl, track, x = _two_lap_planner(path_hysteresis=0.3, path_window=window)
    pl.reference(x, 1.0)
    pl.reference(x, 0.6)                                  # the plunge: past the hysteresis, the path moves
    low = pl.xy.copy()
    for k in range(1, 8):
        ref = pl.reference(x, 0.85 + 0.01 * (k % 2))      # back near 0.85: within the hysteresis of 0.6
        if k < window or window == 0:                     # the path stays, the speeds are the estimate's
            np.testing.assert_array_equal(pl.xy, low)
            np.testing.assert_allclose(ref.v, 2.0 * (0.85 + 0.01 * (k % 2)), rtol=1e-9)
        else:                                             # the 5th: their median (0.86) moves it
            assert not np.array_equal(pl.xy, low)
    if window:
        for k in range(60):                               # drive on: the held stretch is handed over
            pl.reference(np.array([*pl.library.centre[(20 + 5 * k) % 200], 0.0, 1.0, 0.0, 0.0]), 0.85)
        n = track.project(pl.xy)[1]
        np.testing.assert_allclose(n, 0.01 * (0.86 - 0.5) / 0.5, atol=2e-4)  # the 0.86 lap's line
    else:
        np.testing.assert_array_equal(pl.xy, low)
    with pytest.raises(Exception, match="path_window"):
        from llampc.planning.reference import PlannerSettings
        PlannerSettings(path_window=-1)


def test_noisy_races_take_the_estimators_path_window_scaled_speeds_and_model_detection():
    from llampc.control.estimation import for_noisy_race, noisy_planner_tables

    fixed = dict(path="fixed", max_slip=0.0, path_hysteresis=0.0)
    assert noisy_planner_tables({}, EstimatorSettings(**fixed, path_window=50)) == {
        "planner": {"path": "fixed", "path_window": 50}}
    assert noisy_planner_tables({"planner": {"path_window": 10}}, EstimatorSettings(**fixed, path_window=50)) == {
        "planner": {"path_window": 10, "path": "fixed"}}
    assert noisy_planner_tables({}, EstimatorSettings(**fixed, path_scaled_speeds=True)) == {
        "planner": {"path": "fixed", "path_scaled_speeds": True}}
    with pytest.raises(ConfigError, match="model_detection"):
        EstimatorSettings(model_detection="fast")

    class Lla:
        model_holds_detection = True

    c = Lla()
    for_noisy_race(c, EstimatorSettings())
    assert c.model_holds_detection
    for_noisy_race(c, EstimatorSettings(model_detection="smoothed"))
    assert not c.model_holds_detection


@pytest.mark.parametrize("scaled", [False, True])
def test_path_scaled_speeds_drive_a_path_that_stayed_at_its_own_laps_speeds_time_scaled(scaled):
    """Within the hysteresis the path stays the 1.0 lap's; its speeds are the lap's at the estimate (here
    faster on some nodes: the low lap takes another line there) or, with path_scaled_speeds, at most the
    1.0 lap's time-scaled, 2 sqrt(0.8), where that is lower."""
    v_low = np.where((np.arange(200) >= 20) & (np.arange(200) < 60), 1.9, 1.0)
    pl, track, x = _two_lap_planner(v_low, path_hysteresis=0.3, path_scaled_speeds=scaled)
    pl.reference(x, 1.0)
    xy = pl.xy.copy()
    ref = pl.reference(x, 0.8)
    np.testing.assert_array_equal(pl.xy, xy)                      # the path stays
    at_mu = 0.4 * 1.9 + 0.6 * 2.0                                 # the laps' speed at 0.8 on nodes 20-59
    np.testing.assert_allclose(ref.v, min(at_mu, 2.0 * np.sqrt(0.8)) if scaled else at_mu, rtol=1e-9)
    ref = pl.reference(x, 1.0)                                    # at the path's friction: its own lap
    np.testing.assert_allclose(ref.v, 2.0, rtol=1e-12)
