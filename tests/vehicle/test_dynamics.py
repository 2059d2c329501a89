import casadi as ca
import numpy as np
import pytest
from scipy.optimize import fsolve

from llampc.vehicle import MODELS, ORCA, G, get_model, rk4
from llampc.vehicle.dynamics import NUMPY_OPS, V_SLIP_MIN, casadi_ops
from llampc.vehicle.presets import FULLSIZE


def random_batch(rng, n):
    x = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.0, 4.0, n), rng.uniform(-1, 1, n), rng.uniform(-8, 8, n)])
    u = np.column_stack([rng.uniform(-0.1, 1, n), rng.uniform(-0.35, 0.35, n)])
    theta = ORCA.theta * rng.uniform(0.3, 2.0, (n, 8))
    return x, u, theta


def test_every_structure_is_registered():
    assert set(MODELS) == {"dynamic", "kinematic", "ellipse", "stiffness"}


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("car", [ORCA, FULLSIZE], ids=["orca", "fullsize"])
def test_numpy_and_casadi_agree(name, car):
    rng = np.random.default_rng(0)
    model = get_model(name)
    f = model.casadi_function(car.fixed)
    x, u, theta = random_batch(rng, 200)
    if car is FULLSIZE:  # the full-size car's speeds and parameters
        x[:, 3:5] *= 10.0
        theta = theta / np.asarray(ORCA.theta) * np.asarray(FULLSIZE.theta)
    batch = model.numpy(x, u, theta, car.fixed)
    sym = np.array(f.map(200)(x.T, u.T, theta.T)).T
    assert np.max(np.abs(batch - sym) / (1 + np.abs(batch))) < 1e-9
    for i in range(5):  # single-state calls broadcast the same way
        np.testing.assert_allclose(model.numpy(x[i], u[i], theta[i], car.fixed), batch[i], rtol=0,
                                   atol=1e-12 * (1 + np.abs(batch[i]).max()))


def test_bank_broadcast_one_state_many_models():
    rng = np.random.default_rng(1)
    x, u, theta = random_batch(rng, 50)
    out = get_model("dynamic").numpy(x[0], u[0], theta, ORCA.fixed)
    assert out.shape == (50, 6)
    np.testing.assert_allclose(out[7], get_model("dynamic").numpy(x[0], u[0], theta[7], ORCA.fixed))


def test_straight_line_coasting_matches_hand_derivation():
    p = ORCA
    v, psi = 2.0, 0.7
    xdot = get_model("dynamic").numpy([0, 0, psi, v, 0, 0], [0, 0], p.theta, p.fixed)
    expected = [v * np.cos(psi), v * np.sin(psi), 0.0, -(p.Cr0 + p.Cr2 * v**2) / p.m, 0.0, 0.0]
    np.testing.assert_allclose(xdot, expected, atol=1e-12)
    # full throttle: (Cm1 - Cm2 v) d - Cr0 - Cr2 v^2
    xdot = get_model("dynamic").numpy([0, 0, psi, v, 0, 0], [1.0, 0], p.theta, p.fixed)
    assert xdot[3] == pytest.approx((p.Cm1 - p.Cm2 * v - p.Cr0 - p.Cr2 * v**2) / p.m, abs=1e-12)


def test_coasting_trajectory_matches_analytic_solution():
    # m dv/dt = -(Cr0 + Cr2 v^2)  =>  v(t) = a tan(atan(v0/a) - a Cr2 t / m), a = sqrt(Cr0/Cr2)
    p, v0, T = ORCA, 2.0, 0.5
    a = np.sqrt(p.Cr0 / p.Cr2)
    x = np.array([0, 0, 0, v0, 0, 0.0])
    for _ in range(25):
        x = rk4(get_model("dynamic").numpy, x, np.zeros(2), p.theta, p.fixed, 0.02, 2)
    v_exact = a * np.tan(np.arctan(v0 / a) - a * p.Cr2 * T / p.m)
    assert x[3] == pytest.approx(v_exact, rel=1e-8)
    s_exact = (p.m / p.Cr2) * np.log(np.cos(np.arctan(v0 / a) - a * p.Cr2 * T / p.m) / np.cos(np.arctan(v0 / a)))
    assert x[0] == pytest.approx(s_exact, rel=1e-7)


def _steady_state(vx, delta, p=ORCA):
    """Solve vydot = omegadot = 0 and vxdot = 0 (for the throttle) at given vx and steering."""
    model = get_model("dynamic")

    def res(z):
        vy, omega, d = z
        xd = model.numpy([0, 0, 0, vx, vy, omega], [d, delta], p.theta, p.fixed)
        return [xd[3], xd[4], xd[5]]

    z, info, ok, msg = fsolve(res, [0.0, vx * delta / p.wheelbase, 0.2], full_output=True, xtol=1e-13)
    assert ok == 1, msg
    return z


def test_steady_cornering_low_speed_is_kinematic():
    # At low lateral acceleration the yaw rate is the kinematic vx tan(delta)/L (understeer ~ 0).
    vx, delta = 0.3, 0.05
    vy, omega, d = _steady_state(vx, delta)
    assert omega == pytest.approx(vx * np.tan(delta) / ORCA.wheelbase, rel=0.02)


def test_steady_cornering_force_balance_and_circle():
    p, vx, delta = ORCA, 1.5, 0.08
    vy, omega, d = _steady_state(vx, delta)
    # lateral force balance: Fry + Ffy cos(delta) = m vx omega, with hand-computed slip angles
    af = delta - np.arctan((omega * p.lf + vy) / vx)
    ar = np.arctan((omega * p.lr - vy) / vx)
    Ffy = p.Df * np.sin(p.Cf * np.arctan(p.Bf * af))
    Fry = p.Dr * np.sin(p.Cr * np.arctan(p.Br * ar))
    assert Fry + Ffy * np.cos(delta) == pytest.approx(p.m * vx * omega, rel=1e-8)
    assert Ffy * p.lf * np.cos(delta) == pytest.approx(Fry * p.lr, rel=1e-8)
    # the car then drives a circle of radius V / omega about a fixed centre
    x = np.array([0, 0, 0, vx, vy, omega])
    pts = []
    for _ in range(100):
        x = rk4(get_model("dynamic").numpy, x, np.array([d, delta]), p.theta, p.fixed, 0.02, 4)
        pts.append(x[:2])
    pts = np.array(pts)
    R = np.hypot(vx, vy) / omega
    heading0 = np.arctan2(vy, vx)  # velocity direction at t=0
    centre = np.array([-R * np.sin(heading0), R * np.cos(heading0)])
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), R, rtol=1e-6)
    np.testing.assert_allclose(x[3:], [vx, vy, omega], rtol=1e-6)


def test_standstill_is_finite_and_stays_at_rest():
    p = ORCA
    model = get_model("dynamic")
    x = np.zeros(6)
    for _ in range(50):
        x = rk4(model.numpy, x, np.array([0.0, 0.2]), p.theta, p.fixed, 0.02, 10)
    assert np.all(np.isfinite(x)) and np.allclose(x, 0, atol=1e-9)
    # small lateral velocity at standstill decays instead of blowing up
    x = np.array([0, 0, 0, 0, 0.05, 0.5])
    for _ in range(50):
        x = rk4(model.numpy, x, np.zeros(2), p.theta, p.fixed, 0.02, 10)
        assert np.all(np.isfinite(x))
    assert abs(x[4]) < 1e-3 and abs(x[5]) < 1e-2
    xdot = model.numpy(np.zeros(6), np.array([0.0, 0.3]), p.theta, p.fixed)
    assert np.all(np.isfinite(xdot))


def paper_rhs(x, u, p=ORCA):
    """The paper's equations written out by hand, with no low-speed handling."""
    X, Y, psi, vx, vy, w = x
    d, delta = u
    af = delta - np.arctan2(w * p.lf + vy, vx)
    ar = np.arctan2(w * p.lr - vy, vx)
    Ffy = p.Df * np.sin(p.Cf * np.arctan(p.Bf * af))
    Fry = p.Dr * np.sin(p.Cr * np.arctan(p.Br * ar))
    Frx = (p.Cm1 - p.Cm2 * vx) * d - p.Cr0 - p.Cr2 * vx**2
    return np.array([vx * np.cos(psi) - vy * np.sin(psi), vx * np.sin(psi) + vy * np.cos(psi), w,
                     (Frx - Ffy * np.sin(delta)) / p.m + vy * w, (Fry + Ffy * np.cos(delta)) / p.m - vx * w,
                     (Ffy * p.lf * np.cos(delta) - Fry * p.lr) / p.Iz])


def test_equals_paper_equations_above_low_speed_floor():
    rng = np.random.default_rng(3)
    x, u, _ = random_batch(rng, 300)
    x[:, 3] = rng.uniform(0.2, 4.0, 300)
    for xi, ui in zip(x, u, strict=True):
        np.testing.assert_allclose(get_model("dynamic").numpy(xi, ui, ORCA.theta, ORCA.fixed),
                                   paper_rhs(xi, ui), rtol=1e-12, atol=1e-9)
    assert V_SLIP_MIN <= 0.2


def test_friction_coefficient_definition():
    assert ORCA.mu == pytest.approx((0.192 + 0.1737) / (0.041 * G))
    assert ORCA.mu == pytest.approx(0.909, abs=5e-4)
    assert ORCA.scaled(Df=0.5, Dr=0.5).mu == pytest.approx(ORCA.mu / 2)


def test_params_validation_and_theta_roundtrip():
    theta = ORCA.theta * np.linspace(0.5, 1.5, 8)
    assert np.allclose(ORCA.with_theta(theta).theta, theta)
    bank = ORCA.with_theta(np.tile(theta, (4, 1)))
    assert bank.theta.shape == (4, 8) and bank.mu.shape == (4,)
    with pytest.raises(ValueError):
        ORCA.with_theta(np.ones(7))
    with pytest.raises(ValueError):
        type(ORCA)(m=-1.0)
    with pytest.raises(KeyError):
        ORCA.scaled(mass=2)


def test_casadi_gradients_are_finite_at_standstill():
    f = get_model("dynamic").casadi_function(ORCA.fixed)
    x, u = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    J = ca.Function("J", [x, u], [ca.jacobian(f(x, u, ORCA.theta), ca.vertcat(x, u))])
    assert np.all(np.isfinite(np.array(J(np.zeros(6), np.zeros(2)))))


def test_the_two_math_namespaces_have_the_same_functions():
    # a model written against one namespace runs on the other: the same names, both callable
    ops = casadi_ops()
    assert sorted(vars(ops)) == sorted(vars(NUMPY_OPS))
    x = ca.SX.sym("x")
    for name in ("sin", "cos", "tan", "atan", "tanh", "fabs"):
        f = ca.Function("f", [x], [getattr(ops, name)(x)])
        assert float(f(0.3)) == pytest.approx(float(getattr(NUMPY_OPS, name)(0.3)), rel=1e-15)
