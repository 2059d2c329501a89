"""The plant interface, the linear friction kind, the full-size preset and the commonroad-mb plant."""

import numpy as np
import pytest

from llampc.errors import ConfigError, LlampcInputError
from llampc.simulation import (
    FrictionSchedule,
    Simulator,
    scenario_from_config,
    scenario_from_name,
)
from llampc.simulation.interface import PLANTS, Plant, make_plant, plant_vehicle
from llampc.vehicle import ORCA
from llampc.vehicle.presets import FULLSIZE, get_preset


def _history(v=10.0, length=200.0, T=100.0):
    t = np.arange(0.0, T, 0.1)
    s = v * t
    return t, s, np.floor(s / length)


def test_linear_decay_falls_over_the_next_lap_then_stays():
    sc = scenario_from_name("linear-decay")
    t, s, lap = _history()
    f = sc.factors(t, s, lap, 200.0)[:, 4]
    assert np.all(f[s < 200.0] == 1.0)
    mid = np.argmin(np.abs(s - 300.0))
    assert f[mid] == pytest.approx(0.8, abs=1e-9)
    assert np.all(f[s >= 400.0] == pytest.approx(0.6))
    assert np.all(np.diff(f) <= 1e-15)


def test_linear_incremental_equals_batch():
    for cfg in ({"kind": "linear", "duration": 3.0, "onset": "t>=2"},
                {"kind": "linear", "distance": 150.0, "factor": 0.5},
                {"kind": "linear", "distance_laps": 0.5, "onset": "s>=50"}):
        sc = scenario_from_config(cfg)
        t, s, lap = _history()
        batch = sc.factors(t, s, lap, 200.0)
        st, inc = sc.start(), []
        for a, b, c in zip(t, s, lap, strict=True):
            st, f = sc.advance(st, a, b, c, 200.0)
            inc.append(f)
        np.testing.assert_array_equal(np.array(inc), batch)
        assert scenario_from_config(sc.to_config()) == sc


def test_linear_over_a_duration():
    sc = FrictionSchedule(kind="linear", onset="t>=1", duration=2.0, factor=0.7)
    f = sc.factors(np.array([0.5, 1.0, 2.0, 3.0, 9.0]), np.zeros(5), np.zeros(5))[:, 5]
    np.testing.assert_allclose(f, [1.0, 1.0, 0.85, 0.7, 0.7])


@pytest.mark.parametrize("cfg, words", [
    ({"kind": "linear"}, "exactly one of"),
    ({"kind": "linear", "duration": 1.0, "distance": 5.0}, "exactly one of"),
    ({"kind": "gradual", "distance": 5.0}, "only the kind 'linear'"),
    ({"kind": "linear", "duration": 1.0, "factor": 1.5}, "must be <= 1"),
])
def test_linear_bad_settings_are_refused(cfg, words):
    with pytest.raises(ConfigError, match=words):
        scenario_from_config(cfg)


def test_distance_laps_needs_a_length():
    sc = scenario_from_name("linear-decay")
    with pytest.raises(ConfigError, match="track length"):
        sc.factors(*_history())


def test_presets_and_plant_registry():
    assert PLANTS == ("orca", "commonroad-mb")
    assert plant_vehicle("orca").params is ORCA
    full = plant_vehicle("commonroad-mb")
    assert full.params is FULLSIZE and full.half_width == pytest.approx(0.805)
    assert 1.0 < FULLSIZE.mu < 1.1  # the tyre's peak friction p_dy1 = 1.0489
    lo, hi = full.bank_bounds().box(FULLSIZE)
    assert np.all(lo[4:6] == pytest.approx(0.3 * FULLSIZE.theta[4:6]))
    assert np.all(hi[4:6] == pytest.approx(1.2 * FULLSIZE.theta[4:6]))
    with pytest.raises(LlampcInputError, match="unknown vehicle preset"):
        get_preset("truck")
    with pytest.raises(LlampcInputError, match="unknown plant"):
        make_plant("carla")


def test_orca_plant_from_the_registry_is_the_simulator():
    sim = make_plant("orca", dt=0.02, substeps=10)
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    ref = Simulator(dt=0.02, substeps=10)
    sim.reset(x0), ref.reset(x0)
    assert isinstance(sim, Simulator) and isinstance(sim, Plant)
    np.testing.assert_array_equal(sim.step([0.5, 0.1]).x, ref.step([0.5, 0.1]).x)


def test_race_settings_plant_is_checked():
    from llampc.experiments.runner import RaceSettings

    assert RaceSettings().plant == "orca"
    with pytest.raises(ConfigError, match="plant"):
        RaceSettings(plant="carla")


# -- the multibody plant (optional extra) ---------------------------------------------------
def test_multibody_plant_drives_brakes_and_reports_truth():
    pytest.importorskip("vehiclemodels")
    from llampc.simulation.commonroad import CommonRoadPlant, oracle_theta

    sched = FrictionSchedule(kind="linear", onset="t>=0.5", duration=1.0, factor=0.6)
    plant = make_plant("commonroad-mb", schedule=sched, dt=0.02, substeps=4)
    plant.reset([0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    assert isinstance(plant, CommonRoadPlant) and isinstance(plant, Plant)
    assert plant.true_mu() == pytest.approx(FULLSIZE.mu)
    v = [plant.step([1.0, 0.0]).x[3] for _ in range(25)]
    assert v[-1] > 20.5  # drives forward
    for _ in range(60):
        r = plant.step([-1.0, 0.0])
    assert r.x[3] < v[-1] - 5.0  # brakes (ABS-limited, several m/s^2)
    assert r.mu_true == pytest.approx(0.6 * FULLSIZE.mu)
    np.testing.assert_allclose(plant.true_theta(), oracle_theta(FULLSIZE, 0.6))
    assert abs(r.x[1]) < 1.0 and abs(r.x[2]) < 0.2  # straight on


def test_multibody_plant_limits_the_steering_rate():
    pytest.importorskip("vehiclemodels")
    plant = make_plant("commonroad-mb", dt=0.02, substeps=4)
    plant.reset([0.0, 0.0, 0.0, 15.0, 0.0, 0.0])
    r = plant.step([0.0, 0.3])
    assert r.u_applied[1] == pytest.approx(0.4 * 0.02)  # 0.4 rad/s of the car
    assert plant.mb_state[2] == pytest.approx(0.4 * 0.02)
    with pytest.raises(LlampcInputError):
        plant.step([np.nan, 0.0])


def test_multibody_plant_refuses_factors_it_cannot_apply():
    pytest.importorskip("vehiclemodels")
    with pytest.raises(LlampcInputError, match="only Df and Dr"):
        make_plant("commonroad-mb", schedule=FrictionSchedule(kind="gradual", applies_to=["Bf"]))


def test_fullsize_race_tables_fill_the_cars_defaults_only():
    from llampc.experiments.highfidelity import MPC_WEIGHTS, SPEED_SCALE, vehicle_tables

    full = get_preset("fullsize")
    t = vehicle_tables({"planner": {"boundary_margin": 0.5}, "mpc": {"q": 3.0}}, full)
    assert t["planner"]["half_width"] == full.half_width
    assert t["planner"]["boundary_margin"] == 0.5  # the user's value is kept
    assert t["planner"]["speed_scale"] == SPEED_SCALE and t["planner"]["reference"] == "min-curvature"
    assert t["mpc"]["q"] == 3.0 and t["mpc"]["r_delta"] == MPC_WEIGHTS["r_delta"]
    assert "speed_scale" not in vehicle_tables({}, full, speed_scale=0.9)["planner"]
    orca = {"mpc": {"q": 1.0}}
    assert vehicle_tables(orca, get_preset("orca")) is orca


def test_fullsize_planning_settings_are_full_scale():
    from llampc.experiments.highfidelity import LINE_ALLOWANCE, planning_settings

    ps = planning_settings(get_preset("fullsize"))
    assert ps.raceline.step == 2.0 and ps.raceline.trust == 2.0 and ps.raceline.length_weight == 0.0
    assert ps.raceline.margin == pytest.approx(0.805 + LINE_ALLOWANCE)
    assert 40.0 <= ps.speed.v_max <= 50.8  # the planned speeds stay below the car's top speed


def test_fullsize_lla_configuration():
    from llampc.experiments.highfidelity import (
        LLA_BANK_SIZE,
        LLA_SPEED_SCALE,
        SPEED_SCALE,
        race_settings,
        vehicle_tables,
    )

    full = get_preset("fullsize")
    assert vehicle_tables({}, full)["mpc"]["friction_scaled"] is True
    assert vehicle_tables({"mpc": {"friction_scaled": False}}, full)["mpc"]["friction_scaled"] is False
    b = full.bank_bounds()
    assert b.structures == {"ellipse": 1.0} and b.Df == (0.3, 1.2) and b.Bf == (0.9, 1.1)
    assert get_preset("orca").bank_bounds().structures == {"dynamic": 1.0}
    lla, oracle = (race_settings("x.csv", c) for c in ("lla", "oracle"))
    assert lla.speed_scale == LLA_SPEED_SCALE and lla.bank_size == LLA_BANK_SIZE
    assert oracle.speed_scale == 1.0  # the car's SPEED_SCALE applies (vehicle_tables)
    assert vehicle_tables({}, full, oracle.speed_scale)["planner"]["speed_scale"] == SPEED_SCALE
    assert "speed_scale" not in vehicle_tables({}, full, lla.speed_scale)["planner"]
    assert race_settings("x.csv", "lla", speed_scale=0.9).speed_scale == 0.9
