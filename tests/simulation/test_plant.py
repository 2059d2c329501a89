import numpy as np
import pytest
from scipy.integrate import solve_ivp

from llampc.errors import LlampcInputError
from llampc.simulation import (
    FrictionSchedule,
    SimulationError,
    Simulator,
    make_stepper,
    scenario_from_name,
    start_state,
)
from llampc.vehicle import ORCA, ORCA_LIMITS, get_model, rk4

DT = 0.02


def aggressive_inputs(n=100):
    """2 s: full throttle, bang-bang steering at the bound (rate-limited), a braking phase."""
    t = np.arange(n) * DT
    d = np.where((t >= 1.2) & (t < 1.6), -0.1, 1.0)
    delta = 0.35 * np.sign(np.sin(2 * np.pi * t / 0.8))
    return np.column_stack([d, delta])


@pytest.fixture(scope="module")
def reference():
    """Fine reference: DOP853 at rtol 1e-11 over each ZOH interval of the applied inputs."""
    x0 = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0])
    sim = Simulator()
    sim.reset(x0)
    us = [sim.step(u).u_applied for u in aggressive_inputs()]
    f = get_model("dynamic").numpy
    xs, x = [x0], x0
    for u in us:
        sol = solve_ivp(lambda t, z, u=u: f(z, u, ORCA.theta, ORCA.fixed), (0, DT), x, method="DOP853",
                        rtol=1e-11, atol=1e-12)
        x = sol.y[:, -1]
        xs.append(x)
    return x0, np.array(us), np.array(xs)


def run(sim, x0, us):
    sim.reset(x0)
    return np.array([x0] + [sim.step(u).x for u in us])


def test_integration_error_against_fine_reference(reference):
    x0, us, ref = reference
    assert np.max(np.abs(ref[:, 5])) > 5.0 and np.max(np.abs(ref[:, 4])) > 0.5  # it is aggressive
    errors = {}
    for n in (1, 2, 5, 10):
        xs = run(Simulator(substeps=n), x0, us)
        errors[n] = np.max(np.hypot(*(xs[:, :2] - ref[:, :2]).T))
    print("position error over 2 s [m] by substeps:", {k: f"{v:.2e}" for k, v in errors.items()})
    assert errors[Simulator().substeps] < 1e-6  # the default meets the accuracy target
    assert errors[1] > 1e-5 and errors[1] > errors[2] > errors[5] > errors[10]
    assert errors[5] / errors[10] > 8  # fourth order: halving h divides the error by ~16


def test_numpy_and_casadi_backends_agree(reference):
    x0, us, _ = reference
    a = run(Simulator(backend="casadi", schedule=scenario_from_name("gradual")), x0, us)
    b = run(Simulator(backend="numpy", schedule=scenario_from_name("gradual")), x0, us)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-11)
    x, u = np.array([0.1, 0.2, 0.3, 2.0, 0.1, 1.0]), np.array([0.5, -0.2])
    np.testing.assert_allclose(make_stepper(backend="casadi")(x, u, ORCA.theta),
                               rk4(get_model("dynamic").numpy, x, u, ORCA.theta, ORCA.fixed, DT, 10),
                               rtol=0, atol=1e-13)


def test_kinematic_model_plant():
    sim = Simulator(model="kinematic")
    sim.reset([0, 0, 0, 1.0, 0, 0])
    x = sim.step([0.2, 0.1]).x
    np.testing.assert_allclose(x, rk4(get_model("kinematic").numpy, np.array([0, 0, 0, 1.0, 0, 0]),
                                      np.array([0.2, 0.1]), ORCA.theta, ORCA.fixed, DT, 10), atol=1e-12)


def test_input_box_and_steering_rate_clipping():
    sim = Simulator()
    sim.reset([0, 0, 0, 1.0, 0, 0])
    r = sim.step([2.0, 0.35])
    np.testing.assert_allclose(r.u_applied, [1.0, 0.1])  # box on d, 5 rad/s * 0.02 s on delta
    deltas = [sim.step([-3.0, 0.35]).u_applied for _ in range(4)]
    np.testing.assert_allclose([d[1] for d in deltas], [0.2, 0.3, 0.35, 0.35])
    assert all(d[0] == ORCA_LIMITS.d_min for d in deltas)
    r = sim.step([0.5, -0.35])
    np.testing.assert_allclose(r.u_applied, [0.5, 0.25])
    # the applied input is what was integrated
    x_prev = sim.x
    r = sim.step([0.5, -0.35])
    np.testing.assert_allclose(r.x, make_stepper()(x_prev, r.u_applied, ORCA.theta), atol=1e-14)
    with pytest.raises(LlampcInputError):
        sim.step([np.nan, 0.0])
    with pytest.raises(LlampcInputError):
        sim.step([0.1])


def test_determinism(circle):
    rng = np.random.default_rng(7)
    us = np.column_stack([rng.uniform(0, 1, 200), rng.uniform(-0.35, 0.35, 200)])
    outs = []
    for _ in range(2):
        sim = Simulator(track=circle, schedule=scenario_from_name("sudden"))
        sim.reset(start_state(circle, 1.0))
        outs.append([(r.x, r.s, r.lap, r.mu_true, r.on_track) for r in map(sim.step, us)])
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]


def test_coasting_on_a_straight_matches_analytic_solution():
    # m dv/dt = -(Cr0 + Cr2 v^2): v(t) = a tan(atan(v0/a) - a Cr2 t/m), a = sqrt(Cr0/Cr2)
    p, v0, psi = ORCA, 2.0, 0.4
    sim = Simulator()
    sim.reset([1.0, -1.0, psi, v0, 0, 0])
    for _ in range(50):
        r = sim.step([0.0, 0.0])
    T = 1.0
    a = np.sqrt(p.Cr0 / p.Cr2)
    phi0 = np.arctan(v0 / a)
    v = a * np.tan(phi0 - a * p.Cr2 * T / p.m)
    dist = (p.m / p.Cr2) * np.log(np.cos(phi0 - a * p.Cr2 * T / p.m) / np.cos(phi0))
    assert r.t == pytest.approx(T, abs=1e-12)
    assert r.x[3] == pytest.approx(v, rel=1e-10)
    np.testing.assert_allclose(r.x[:2], [1.0 + dist * np.cos(psi), -1.0 + dist * np.sin(psi)], rtol=1e-10)
    np.testing.assert_allclose(r.x[[2, 4, 5]], [psi, 0, 0], atol=1e-12)
    assert r.s == pytest.approx(dist, rel=1e-10)  # no track: progress is the odometer


def test_schedule_drives_true_parameters(circle):
    sim = Simulator(track=circle, schedule=FrictionSchedule(kind="sudden", onset="t>=0.1"))
    sim.reset(start_state(circle, 1.0))
    assert sim.true_mu() == pytest.approx(ORCA.mu)
    rs = [sim.step([0.2, 0.1]) for _ in range(30)]
    mus = np.array([r.mu_true for r in rs])
    np.testing.assert_allclose(mus[:6], ORCA.mu)  # steps starting at t <= 0.1 use nominal grip
    np.testing.assert_allclose(mus[15:], ORCA.mu * (21 / 22) ** 10, rtol=1e-9)
    assert sim.true_params().Df == pytest.approx(ORCA.Df * (21 / 22) ** 10)
    assert rs[-1].params.mu == pytest.approx(rs[-1].mu_true) and rs[-1].params.Bf == ORCA.Bf
    # the step used exactly those parameters
    sim2 = Simulator(track=circle, schedule=FrictionSchedule(kind="sudden", onset="t>=0.1"))
    sim2.reset(start_state(circle, 1.0))
    for r in rs[:10]:
        x_prev = sim2.x
        r2 = sim2.step(r.u_applied)
        np.testing.assert_allclose(r2.x, make_stepper()(x_prev, r.u_applied, r.theta), atol=1e-14)


def test_progress_laps_and_track_limits_on_a_circle(circle):
    sim = Simulator(track=circle, schedule=scenario_from_name("gradual"))
    x0 = start_state(circle, 1.0)
    np.testing.assert_allclose(x0, [circle.R, 0, np.pi / 2, 1.0, 0, 0], atol=1e-12)
    sim.reset(x0)
    # drive the circle kinematically: steer for radius R (understeer makes the car drift out slowly)
    res = []
    for _k in range(2500):
        r = sim.step([0.25, np.arctan(ORCA.wheelbase / circle.R) * 1.15])
        res.append(r)
        if r.lap >= 2:
            break
    s = np.array([r.s for r in res])
    laps = np.array([r.lap for r in res])
    assert laps[-1] == 2
    i1 = np.argmax(laps >= 1)
    assert s[i1 - 1] < circle.length <= s[i1]
    np.testing.assert_allclose(np.diff(np.r_[0.0, s]), [r.progress for r in res], atol=1e-12)
    # gradual onset at the step that completed lap 1
    mus = np.array([r.mu_true for r in res])
    assert np.all(mus[: i1 + 1] == pytest.approx(ORCA.mu)) and mus[i1 + 2] < ORCA.mu
    # leaving the track is reported
    sim.reset([circle.R, 0, 0.0, 2.0, 0, 0])  # heading straight out
    on = [sim.step([0.5, 0.0]).on_track for _ in range(20)]
    assert on[0] and not on[-1]


def test_non_finite_state_raises_simulation_error():
    sim = Simulator(dt=0.5, substeps=1)  # a wildly unstable integration
    sim.reset([0, 0, 0, 3.0, 0.5, 20.0])
    with pytest.raises(SimulationError, match="non-finite"):
        for _ in range(50):
            sim.step([1.0, 0.35])


def test_bad_arguments():
    with pytest.raises(LlampcInputError):
        Simulator(substeps=0)
    with pytest.raises(LlampcInputError):
        Simulator(backend="fortran")
    with pytest.raises(LlampcInputError):
        Simulator(model="unicycle")
    with pytest.raises(LlampcInputError):
        Simulator().reset([0, 0, 0])
    with pytest.raises(RuntimeError):
        Simulator().step([0, 0])


def test_friction_patch_in_the_plant(circle):
    sched = FrictionSchedule(patches=[{"s_start": 1.0, "s_end": 2.0, "factor": 0.5}])
    sim = Simulator(track=circle, schedule=sched)
    sim.reset(start_state(circle, 1.0))
    s_prev = 0.0
    for _ in range(400):
        r = sim.step([0.25, np.arctan(ORCA.wheelbase / circle.R) * 1.15])
        s_lap = s_prev % circle.length  # the step used the grip at its start
        expected = 0.5 if 1.0 <= s_lap <= 2.0 else 1.0
        assert r.mu_true == pytest.approx(expected * ORCA.mu)
        s_prev = r.s
    assert s_prev > 2.5
    with pytest.raises(Exception, match="length"):
        Simulator(schedule=sched).reset([0, 0, 0, 1.0, 0, 0])
