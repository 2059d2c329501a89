import dataclasses

import casadi as ca
import numpy as np
import pytest

from llampc.control import NMPC, Boundary, MPCSettings, PredictionModel
from llampc.errors import ConfigError, LlampcInputError
from llampc.vehicle import ORCA, ORCA_LIMITS, get_model, rk4

H, TS = 20, 0.02
RATE = ORCA_LIMITS.delta_rate_max * TS
DYN = get_model("dynamic")


def plant(x, u, theta=ORCA.theta):
    """The true plant: RK4 with 10 sub-steps on the ORCA dynamic model."""
    return rk4(DYN.numpy, x, u, theta, ORCA.fixed, TS, 10)


@pytest.fixture(scope="module")
def rti():
    return NMPC(MPCSettings(solver="rti"), PredictionModel.from_structure("dynamic"), ORCA_LIMITS)


@pytest.fixture(scope="module")
def sqp():
    return NMPC(MPCSettings(solver="sqp"), PredictionModel.from_structure("dynamic"), ORCA_LIMITS)


def assert_inputs_feasible(u_prev, U):
    lo, hi = ORCA_LIMITS.lower, ORCA_LIMITS.upper
    assert np.all(U >= lo - 1e-7) and np.all(U <= hi + 1e-7)
    steer = np.concatenate([[u_prev[1]], U[:, 1]])
    assert np.max(np.abs(np.diff(steer))) <= RATE + 1e-7


def closed_loop(nmpc, x, ref_fn, steps, boundary_fn=None, theta=ORCA.theta, p=None):
    """Run the loop on the true plant; returns states (steps+1, 6) and the results."""
    nmpc.reset()
    u = np.zeros(2)
    xs, results = [x], []
    for t in range(steps):
        ref = ref_fn(t)
        res = nmpc.solve(x, u, ref, boundary_fn(t) if boundary_fn else None, theta if p is None else p)
        assert res.success, res.status
        assert res.fallback == "none"
        assert_inputs_feasible(u, res.u)
        u = res.u[0]
        x = plant(x, u, theta)
        xs.append(x)
        results.append(res)
    return np.array(xs), results


# -- closed loops -----------------------------------------------------------------------------
def circle_ref(R, v, phi0=0.0):
    w = v / R

    def ref(t):  # time-parametrised: point k of step t is where the car should be at (t + k) Ts
        ph = phi0 + w * TS * (t + np.arange(1, H + 1))
        return np.column_stack([R * np.cos(ph), R * np.sin(ph)])

    return ref


def test_circle_follows_reference_points(rti):
    R, v = 0.8, 1.5
    x0 = np.array([R + 0.03, 0.0, np.pi / 2, v, 0.0, 0.0])  # 3 cm outside, on the right heading
    xs, _ = closed_loop(rti, x0, circle_ref(R, v), 150)
    ref_now = circle_ref(R, v, phi0=-v / R * TS)           # point k=1 of step t-1 = target of step t
    target = np.array([ref_now(t)[0] for t in range(151)])
    err = np.hypot(*(xs[:, :2] - target).T)
    assert err[0] > 0.025
    assert np.max(err[50:]) < 2e-3                           # after 1 s: within 2 mm of the point
    assert np.max(np.abs(np.hypot(xs[50:, 0], xs[50:, 1]) - R)) < 2e-3
    assert np.mean(xs[50:, 3]) == pytest.approx(v, abs=0.02)


def test_circle_with_model_mismatch_stays_close(rti):
    # plant has 20 % less grip than the model; the race line deviation must stay ~1-2 cm
    R, v = 0.8, 2.0
    theta = ORCA.scaled(Df=0.8, Dr=0.8).theta
    x0 = np.array([R, 0.0, np.pi / 2, v, 0.0, 0.0])
    nmpc = rti
    nmpc.reset()
    u, x, dev = np.zeros(2), x0, []
    ref = circle_ref(R, v)
    for t in range(150):
        res = nmpc.solve(x, u, ref(t), None, ORCA.theta)
        assert res.success
        u = res.u[0]
        x = plant(x, u, theta)
        dev.append(abs(np.hypot(x[0], x[1]) - R))
    assert np.max(dev[50:]) < 0.02


def test_straight_converges_to_line(rti):
    v = 1.0
    x0 = np.array([0.0, 0.05, 0.0, v, 0.0, 0.0])           # 5 cm beside the line

    def ref(t):
        return np.column_stack([v * TS * (t + np.arange(1, H + 1)), np.zeros(H)])

    xs, res = closed_loop(rti, x0, ref, 100)
    assert np.max(np.abs(xs[50:, 1])) < 1e-3
    assert np.max(np.abs(xs[50:, 0] - v * TS * np.arange(50, 101))) < 2e-3
    assert np.max(np.abs(xs[50:, 2])) < 0.01


# -- RTI/SQP against IPOPT ----------------------------------------------------------------------
def fixed_problem(h=H):
    """Start 2 cm outside a circle, whose corridor is 1.5 cm wide outwards, for horizon ``h``."""
    R, v = 0.8, 1.5
    x0 = np.array([R + 0.02, -0.01, np.pi / 2 + 0.05, 1.3, 0.02, 0.5])
    u_prev = np.array([0.2, 0.05])
    ref = circle_ref(R, v)(0)[:h]
    ph = v / R * TS * np.arange(1, h + 1)
    c = np.column_stack([R * np.cos(ph), R * np.sin(ph)])
    n = -c / R                                               # normal pointing to the centre (left)
    bnd = Boundary(c, n, -0.015 * np.ones(h), 0.1 * np.ones(h))
    return x0, u_prev, ref, bnd


def test_sqp_converged_matches_ipopt():
    # a fixed problem, r_delta = 1 (the weight the 1e-5 agreement was measured with; the lighter default
    # 0.3 leaves the late states less determined, and IPOPT's own tolerance then shows at ~1e-5)
    ipopt = NMPC(MPCSettings(solver="ipopt", r_delta=1.0), PredictionModel.from_structure("dynamic"), ORCA_LIMITS)
    sqp = NMPC(MPCSettings(solver="sqp", r_delta=1.0), PredictionModel.from_structure("dynamic"), ORCA_LIMITS)
    accurate = NMPC(MPCSettings(solver="sqp", hpipm_mode="balance", r_delta=1.0))
    x0, u_prev, ref, bnd = fixed_problem()
    b = ipopt.solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert b.success and b.iterations > 3
    for nmpc, tol_x in ((sqp, 5e-4), (accurate, 1e-5)):
        nmpc.reset()
        a = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)
        assert a.success and a.status == "converged" and a.iterations > 3
        np.testing.assert_allclose(a.u[0], b.u[0], atol=1e-5)    # the applied input
        np.testing.assert_allclose(a.x, b.x, atol=tol_x)
        assert a.cost == pytest.approx(b.cost, rel=1e-6)
        assert nmpc.nw == 8 * (H + 1) + 3 * H                     # z = [x, u_prev], v = [du, s]
        if nmpc is accurate:
            np.testing.assert_allclose(a.u, b.u, atol=1e-4)       # the late, weakly weighted inputs
        # the boundary binds (the start is 2 cm outside a 1.5 cm bound): slacks are used, equally
        assert np.max(a.slack) > 1e-3
        np.testing.assert_allclose(a.slack, b.slack, atol=1e-5)
    # one RTI step from the cold start is already close to the converged first input
    r = NMPC(MPCSettings(solver="rti")).solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert np.max(np.abs(r.u[0] - b.u[0])) < 0.05


# -- parameters without rebuilding ------------------------------------------------------------
def _no_casadi_builds(monkeypatch):
    """Any CasADi function or solver built from now on fails the test (a solve must build nothing)."""
    def build(*_a, **_k):
        raise AssertionError("a CasADi function was built while solving")

    for name in ("Function", "conic", "qpsol", "nlpsol", "external"):
        monkeypatch.setattr(ca, name, build)


def test_changing_parameters_changes_prediction_without_rebuild(sqp, monkeypatch):
    x0 = np.array([0.8, 0.0, np.pi / 2, 1.5, 0.0, 1.8])
    u_prev, ref, bnd = np.array([0.2, 0.08]), circle_ref(0.8, 1.5)(0), None
    _no_casadi_builds(monkeypatch)
    preds = []
    for theta in (ORCA.theta, ORCA.scaled(Df=0.6, Dr=0.6).theta, ORCA.scaled(Bf=1.5, Cr0=2.0).theta):
        sqp.reset()
        r = sqp.solve(x0, u_prev, ref, bnd, theta)
        assert r.success and r.status == "converged", r.status
        # the prediction is the RK4 of the model with *these* parameters under the planned inputs
        for k in range(H):
            np.testing.assert_allclose(r.x[k + 1], rk4(DYN.numpy, r.x[k], r.u[k], theta, ORCA.fixed, TS, 1),
                                       atol=1e-8)
        preds.append(r.x)
    monkeypatch.undo()
    assert np.max(np.abs(preds[0] - preds[1])) > 1e-2
    assert np.max(np.abs(preds[0] - preds[2])) > 1e-3


def test_custom_casadi_model_with_own_parameters():
    # a "learned" model: the dynamic bicycle plus p-weighted features of the state (n_p = 12)
    def rhs(x, u, p):
        base = DYN.casadi(x, u, ca.DM(ORCA.theta), ca.DM(ORCA.fixed))
        feats = ca.vertcat(ca.tanh(x[3]), ca.tanh(x[4]), ca.sin(x[5]), u[1])
        W = ca.reshape(p, 4, 3)                               # W[i, j] = p[i + 4 j] (column-major)
        return base + ca.vertcat(0, 0, 0, ca.mtimes(W.T, feats))

    model = PredictionModel.from_casadi("elm", rhs, n_p=12, p_nominal=np.zeros(12))
    nmpc = NMPC(MPCSettings(solver="sqp"), model, ORCA_LIMITS)
    x0 = np.array([0.8, 0.0, np.pi / 2, 1.5, 0.0, 1.8])
    u_prev, ref, bnd = np.array([0.2, 0.08]), circle_ref(0.8, 1.5)(0), None
    p = np.random.default_rng(3).normal(0, 0.2, 12)
    r = nmpc.solve(x0, u_prev, ref, bnd, p)
    assert r.success and r.status == "converged"
    M = p.reshape(3, 4)                                       # M[j, i] = p[4 j + i]

    def f_np(x, u, _th, _c):
        extra = M @ np.array([np.tanh(x[3]), np.tanh(x[4]), np.sin(x[5]), u[1]])
        return DYN.numpy(x, u, ORCA.theta, ORCA.fixed) + np.concatenate([np.zeros(3), extra])

    for k in range(H):
        np.testing.assert_allclose(r.x[k + 1], rk4(f_np, r.x[k], r.u[k], None, None, TS, 1), atol=1e-8)


def test_prediction_model_discretisation_equals_vehicle_rk4():
    model = PredictionModel.from_structure("kinematic", substeps=3)
    rng = np.random.default_rng(0)
    x = np.array([0.1, -0.2, 0.3, 1.2, 0.05, 0.4])
    U = rng.uniform([-0.1, -0.3], [1.0, 0.3], (5, 2))
    th = ORCA.theta * rng.uniform(0.5, 1.5, 8)
    X = model.simulate(x, U, th, TS)
    ref = [x]
    for u in U:
        ref.append(rk4(get_model("kinematic").numpy, ref[-1], u, th, ORCA.fixed, TS, 3))
    np.testing.assert_allclose(X, np.array(ref), atol=1e-12)


# -- boundary -----------------------------------------------------------------------------------
def test_boundary_keeps_car_in_narrow_corridor_when_reference_is_outside(rti):
    v, half = 1.0, 0.02

    def ref(t):  # reference 10 cm to the left, outside the +-2 cm corridor
        return np.column_stack([v * TS * (t + np.arange(1, H + 1)), 0.10 * np.ones(H)])

    def bnd(t):
        xs = v * TS * (t + np.arange(1, H + 1))
        return Boundary(np.column_stack([xs, np.zeros(H)]), np.tile([0.0, 1.0], (H, 1)),
                        -half * np.ones(H), half * np.ones(H))

    x0 = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    xs, res = closed_loop(rti, x0, ref, 100, bnd)
    assert np.max(xs[:, 1]) < half + 1e-3                    # the car stays in the corridor
    assert np.max(xs[:, 1]) > half - 3e-3                    # and rides along the bound
    for r in res:
        assert np.max(r.x[1:, 1]) < half + 1e-3              # every prediction too
        assert np.max(r.slack) < 1e-3
    # without the boundary the same reference is followed
    xs_free, _ = closed_loop(rti, x0, ref, 100)
    assert xs_free[-1, 1] == pytest.approx(0.10, abs=2e-3)


# -- bounds -----------------------------------------------------------------------------------
def test_input_and_rate_bounds_hold_on_an_aggressive_reference(rti):
    # ask for a hairpin tighter than the steering allows (R < L / tan(delta_max) = 0.17 m)
    R, v = 0.12, 0.5
    x0 = np.array([R, -0.3, np.pi / 2, v, 0.0, 0.0])

    def ref(t):
        k = t + np.arange(1, H + 1)
        ph = v / R * TS * k
        return np.column_stack([R * np.cos(ph), R * np.sin(ph)])

    xs, res = closed_loop(rti, x0, ref, 60)                  # asserts the bounds at every step
    U = np.array([r.u[0] for r in res])
    assert np.max(np.abs(U[:, 1])) > ORCA_LIMITS.delta_max - 1e-3           # steering saturated
    steer = np.concatenate([[0.0], U[:, 1]])
    assert np.max(np.abs(np.diff(steer))) > RATE - 1e-3                       # rate bound active


# -- failures ---------------------------------------------------------------------------------
def _raise_injected(*_a, **_k):
    raise RuntimeError("injected")


def test_fallback_shifted_then_brake_and_counted(monkeypatch):
    nmpc = NMPC(MPCSettings(solver="rti", jit=False))
    x0, u_prev, ref, bnd = fixed_problem()
    ok = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert ok.success and ok.fallback == "none"
    bad = x0.copy()
    bad[2] = np.nan
    r1 = nmpc.solve(bad, ok.u[0], ref, bnd, ORCA.theta)      # NaN state: failure, never raises
    assert not r1.success and r1.fallback == "shifted"
    np.testing.assert_allclose(r1.u[0], ok.u[1])
    np.testing.assert_allclose(r1.x[0], ok.x[1])
    # every CasADi evaluation (QP builders, HPIPM, both call paths) raises from now on
    monkeypatch.setattr(ca.Function, "call", _raise_injected)
    monkeypatch.setattr(ca.Function, "buffer", _raise_injected)
    fb, u_applied = [r1.fallback], r1.u[0]
    for k in range(2, H + 2):
        r = nmpc.solve(x0, u_applied, ref, bnd, ORCA.theta)
        u_applied = r.u[0]
        assert not r.success and "injected" in r.status
        fb.append(r.fallback)
        if r.fallback == "shifted":
            np.testing.assert_allclose(r.u[0], ok.u[k])
    assert fb == ["shifted"] * (H - 1) + ["brake"] * 2     # the plan runs out after H-1 shifts
    assert r.u[0, 1] == ok.u[-1, 1]                         # steering held
    assert r.u[0, 0] == ORCA_LIMITS.d_min                   # brakes (vx > 0.5 m/s)
    assert nmpc.failures == H + 1
    monkeypatch.undo()
    again = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)    # recovers from a forward simulation
    assert again.success
    np.testing.assert_allclose(again.u[0], ok.u[0], atol=1e-6)


def test_brake_without_previous_plan():
    nmpc = NMPC(MPCSettings(solver="rti"))
    x0 = np.array([0.0, 0.0, 0.0, 0.2, 0.0, np.inf])
    r = nmpc.solve(x0, [0.3, -0.1], np.zeros((H, 2)), None, ORCA.theta)
    assert r.fallback == "brake" and nmpc.failures == 1
    np.testing.assert_allclose(r.u, np.tile([0.0, -0.1], (H, 1)))   # slow: d = 0, steering held


# -- input validation -------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors(rti):
    x0, u_prev, ref, bnd = fixed_problem()
    with pytest.raises(LlampcInputError, match="ref_xy"):
        rti.solve(x0, u_prev, ref[:5], bnd, ORCA.theta)
    with pytest.raises(LlampcInputError, match="p must"):
        rti.solve(x0, u_prev, ref, bnd, ORCA.theta[:4])
    with pytest.raises(LlampcInputError, match="x0"):
        rti.solve(x0[:4], u_prev, ref, bnd, ORCA.theta)
    with pytest.raises(LlampcInputError, match="Boundary"):
        Boundary(np.zeros((H, 2)), np.zeros((H, 3)), np.zeros(H), np.ones(H))
    with pytest.raises(ConfigError, match="solver"):
        MPCSettings(solver="acados")
    with pytest.raises(ConfigError, match="horizon"):
        MPCSettings(horizon=0)
    with pytest.raises(LlampcInputError, match="unknown model structure"):
        PredictionModel.from_structure("unicycle")


# -- warm start, tolerances, removed options -----------------------------------------------------
def test_removed_options_are_config_errors_that_say_so():
    from llampc.settings import from_mapping

    for key, value in (("qp_layout", "stacked"), ("qp_solver", "osqp")):
        with pytest.raises(ConfigError, match=rf"\[mpc\] in race.toml: '{key}' was removed: .*git history"):
            from_mapping(MPCSettings, {"horizon": 10, key: value}, where="[mpc] in race.toml")
    with pytest.raises(ConfigError, match="unknown key 'qp_layot'"):     # a typo is still a typo
        from_mapping(MPCSettings, {"qp_layot": "increments"}, where="[mpc]")


def _rti_loop_iterations(settings, steps=80):
    nmpc = NMPC(settings)
    R, v = 0.8, 1.5
    x, u = np.array([R + 0.03, 0.0, np.pi / 2, v, 0.0, 0.0]), np.zeros(2)
    ref = circle_ref(R, v)
    its, xs = [], []
    for t in range(steps):
        r = nmpc.solve(x, u, ref(t), None, ORCA.theta)
        assert r.success
        its.append(nmpc.qp_iterations)
        u = r.u[0]
        x = plant(x, u)
        xs.append(x)
    return np.array(its), np.array(xs)


def test_rti_warm_start_saves_interior_point_iterations_not_accuracy():
    it_ws, xs_ws = _rti_loop_iterations(MPCSettings(solver="rti", hpipm_warm_start=True))
    it_cold, xs_cold = _rti_loop_iterations(MPCSettings(solver="rti", hpipm_warm_start=False))
    assert np.mean(it_ws[10:]) < 0.85 * np.mean(it_cold[10:])
    # the same closed loop to well under a millimetre
    assert np.max(np.abs(xs_ws[:, :2] - xs_cold[:, :2])) < 5e-4


def test_default_hpipm_tolerance_keeps_the_applied_input_and_the_predicted_path():
    """hpipm_tol = 1e-5 stops the interior point early: the input that is applied (u_0) and the
    predicted positions must stay those of the tight QP; only weakly weighted late duty cycles move."""
    x0, u_prev, ref, bnd = fixed_problem()
    loose = NMPC(MPCSettings(solver="rti"))
    tight = NMPC(MPCSettings(solver="rti", hpipm_tol=0))
    assert loose.settings.hpipm_tol == 1e-5
    a = loose.solve(x0, u_prev, ref, bnd, ORCA.theta)
    b = tight.solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert loose.qp_iterations < tight.qp_iterations
    np.testing.assert_allclose(a.u[0], b.u[0], rtol=0, atol=1e-4)
    np.testing.assert_allclose(a.x[:, :2], b.x[:, :2], rtol=0, atol=5e-4)
    assert a.cost == pytest.approx(b.cost, rel=2e-3)


# -- JIT-compiled QP builder --------------------------------------------------------------------
def objective(s: MPCSettings, u_prev, ref, r) -> float:
    """The objective of the module docstring at the plan of result ``r`` (numpy)."""
    q = np.full(len(ref), s.q)
    q[-1] += s.q_terminal
    e = r.x[1:, :2] - ref
    du = np.diff(np.vstack([u_prev, r.u]), axis=0)
    return float(q @ np.sum(e * e, axis=1) + np.sum(du ** 2 * [s.r_d, s.r_delta])
                 + s.w_slack2 * r.slack @ r.slack + s.w_slack1 * np.sum(r.slack))


def test_jit_gives_the_same_rti_step_and_cost_as_the_interpreted_builder():
    x0, u_prev, ref, bnd = fixed_problem()
    a, b = NMPC(MPCSettings(solver="rti", jit=True)), NMPC(MPCSettings(solver="rti", jit=False))
    assert b.jit_status == "off"
    for k in range(4):                                   # the later steps use the (compiled) shift
        if k == 2:
            assert a.wait_jit() in ("compiled", "cached")
        ra, rb = a.solve(x0, u_prev, ref, bnd, ORCA.theta), b.solve(x0, u_prev, ref, bnd, ORCA.theta)
        np.testing.assert_array_equal(ra.u, rb.u)
        np.testing.assert_array_equal(ra.x, rb.x)
        assert ra.cost == rb.cost
        assert ra.cost == pytest.approx(objective(a.settings, u_prev, ref, ra), rel=1e-9)
    assert NMPC(MPCSettings(solver="rti", jit=True)).jit_status == "cached"   # a second build loads it


def test_jit_compiles_in_the_background_and_swaps_in_mid_race(tmp_path, monkeypatch):
    """Empty cache: the constructor returns at once with the interpreted builder, the compile runs
    on the JIT thread, and the compiled builder replaces it without changing any result (a short
    horizon keeps the compile short)."""
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path))
    h = 4
    x0, u_prev, ref, bnd = fixed_problem(h)
    a = NMPC(MPCSettings(horizon=h, solver="rti", jit=True))
    b = NMPC(MPCSettings(horizon=h, solver="rti", jit=False))
    assert a.jit_status == "compiling"
    statuses = []
    for k in range(6):
        if k == 3:
            assert a.wait_jit(timeout=300) == "compiled"
        ra, rb = a.solve(x0, u_prev, ref, bnd, ORCA.theta), b.solve(x0, u_prev, ref, bnd, ORCA.theta)
        statuses.append(a.jit_status)
        assert ra.success
        np.testing.assert_array_equal(ra.u, rb.u)
        np.testing.assert_array_equal(ra.x, rb.x)
        assert ra.cost == rb.cost
    assert statuses[0] == "compiling" and statuses[-1] == "compiled"
    assert len(list((tmp_path / "jit").glob("qp_data-*.so"))) == 1   # the adaptive RTI: one builder, at any w
    c = NMPC(MPCSettings(horizon=h, solver="rti", jit=True, jit_background=False))
    assert c.jit_status == "cached"


def test_jit_falls_back_without_a_compiler(monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    nmpc = NMPC(MPCSettings(solver="rti", jit=True))
    assert nmpc.jit_status == "no C compiler"
    x0, u_prev, ref, bnd = fixed_problem()
    assert nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta).success


def _circle_steps(nmpc, steps, hook=None):
    R, v = 0.8, 1.5
    x, u = np.array([R + 0.03, 0.0, np.pi / 2, v, 0.0, 0.0]), np.zeros(2)
    ref = circle_ref(R, v)
    out = []
    for t in range(steps):
        if hook is not None:
            hook(nmpc, x, u, ref(t))
        r = nmpc.solve(x, u, ref(t), None, ORCA.theta)
        out.append(r)
        u = r.u[0]
        x = plant(x, u)
    return out


def test_rti_buffers_give_the_call_path_solution_step_after_step():
    """The warm-started RTI step runs on numpy buffers bound to the QP builder and HPIPM; it must
    return exactly what CasADi's DM ``call`` path returns on the same data, every step (a reused
    HPIPM buffer once kept work memory between solves and drifted from the second step on).
    It compares two internal paths, so it has to use the private builder and solver: no public
    way gives the DM ``call`` path's result."""
    expected = []

    def hook(nmpc, x, u, ref):
        if nmpc._prev_w is None:
            expected.append(None)
            return
        P = nmpc._pack(ref, Boundary.free(nmpc.H), ORCA.theta)
        w, g, A, lba, uba, lbx, ubx = nmpc._qp_shift.call([nmpc._prev_w, np.concatenate([x, u]), P])
        xn = nmpc._conic.call([nmpc._H, g, A, lba, uba, lbx, ubx, w, *nmpc._lam0])[0]
        expected.append(np.asarray(xn.full()).reshape(-1))

    nmpc = NMPC(MPCSettings(solver="rti", rti_max_iter=1))   # the first step only
    results = _circle_steps(nmpc, 25, hook)
    assert expected[0] is None and all(e is not None for e in expected[1:])
    for r, e in zip(results[1:], expected[1:], strict=True):
        assert r.success
        U, X, _ = nmpc._unpack(e)
        np.testing.assert_array_equal(r.x, X)
        np.testing.assert_array_equal(r.u, U)


def test_rti_fast_qp_failure_is_retried_in_robust_mode_on_the_buffer_path():
    """With one interior-point iteration allowed the fast QP solve fails every step; the robust
    retry must then give what HPIPM's robust mode gives as the fast solver (same data, fresh memory)."""
    weak = NMPC(MPCSettings(solver="rti", hpipm_iter_max=1, rti_max_iter=1))
    robust = NMPC(MPCSettings(solver="rti", rti_max_iter=1, hpipm_mode="robust", hpipm_iter_max=200, hpipm_warm_start=False,
                              hpipm_tol=0))
    a = _circle_steps(weak, 6)
    b = []   # `robust` driven along exactly the states `weak` saw
    R, v = 0.8, 1.5
    x, u = np.array([R + 0.03, 0.0, np.pi / 2, v, 0.0, 0.0]), np.zeros(2)
    ref = circle_ref(R, v)
    for t in range(6):
        b.append(robust.solve(x, u, ref(t), None, ORCA.theta))
        u = a[t].u[0]
        x = plant(x, u)
    assert weak.qp_retries == 6 and weak.failures == 0
    for ra, rb in zip(a, b, strict=True):
        assert ra.success and rb.success
        np.testing.assert_allclose(ra.u, rb.u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ra.x, rb.x, rtol=0, atol=1e-12)


def test_friction_scaled_predicts_with_the_nominal_shape_at_the_given_friction():
    from llampc.control.mpc import friction_scaled
    from llampc.simulation.commonroad import oracle_theta

    np.testing.assert_allclose(friction_scaled(ORCA.theta, oracle_theta(ORCA, 0.6)), oracle_theta(ORCA, 0.6),
                               rtol=1e-12)
    x0 = np.array([0.8, 0.0, np.pi / 2, 1.5, 0.0, 1.8])
    u_prev, ref = np.array([0.2, 0.08]), circle_ref(0.8, 1.5)(0)
    model = dataclasses.replace(PredictionModel.from_structure("dynamic"), p_nominal=ORCA.theta.copy())
    scaled = NMPC(MPCSettings(solver="sqp", friction_scaled=True), model, ORCA_LIMITS)
    plain = NMPC(MPCSettings(solver="sqp"), model, ORCA_LIMITS)
    odd_shape = ORCA.scaled(Df=0.6, Dr=0.6, Bf=0.7, Cr=1.2).theta  # the friction of 0.6, another shape
    a = scaled.solve(x0, u_prev, ref, None, odd_shape)
    b = plain.solve(x0, u_prev, ref, None, oracle_theta(ORCA, 0.6))
    c = plain.solve(x0, u_prev, ref, None, odd_shape)
    np.testing.assert_allclose(a.x, b.x, atol=1e-9)
    assert np.max(np.abs(a.x - c.x)) > 1e-3
    with pytest.raises(LlampcInputError, match="friction_scaled"):
        friction_scaled(None, ORCA.theta)


# -- adaptive real-time iteration (rti_max_iter) -------------------------------------------------
def test_adaptive_rti_options_are_validated():
    for bad in ({"rti_max_iter": 0}, {"rti_reiterate_tol": -0.1}, {"rti_step": "quarter"},
                {"rti_reiterate_on": "cost"}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            MPCSettings(**bad)
    s = MPCSettings()
    assert (s.rti_max_iter, s.rti_reiterate_tol, s.rti_step) == (3, 0.05, "half")   # the adaptive RTI


def test_one_rti_iteration_or_a_trigger_that_never_fires_is_the_classic_step_exactly():
    base = _circle_steps(NMPC(MPCSettings(solver="rti", rti_max_iter=1)), 12)
    one = _circle_steps(NMPC(MPCSettings(solver="rti", rti_max_iter=1, rti_step="half", rti_reiterate_tol=0.5)), 12)
    never = _circle_steps(NMPC(MPCSettings(solver="rti", rti_max_iter=3, rti_reiterate_tol=1e9)), 12)
    for a, b, c in zip(base, one, never, strict=True):
        for r in (b, c):
            np.testing.assert_array_equal(r.u, a.u)
            np.testing.assert_array_equal(r.x, a.x)
            assert r.cost == a.cost and r.iterations == 1


def _distance_to_converged(settings, x0, u_prev, ref, bnd, converged, warm=False):
    """How far ``settings``' plan is from ``converged``: its objective's distance (a Gauss-Newton
    iterate off the dynamics' manifold has a lower one); ``warm``: the second solve of the same
    data (the warm-started step on the buffers, from the first solution shifted)."""
    nmpc = NMPC(settings)
    r = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)
    if warm:
        r = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert r.success
    return abs(r.cost - converged.cost), r


@pytest.mark.parametrize("step", ["full", "half", "merit"])
def test_more_rti_iterations_move_the_plan_towards_the_converged_solution(step):
    """From the shifted first solution (a warm step) one Gauss-Newton step is far from the converged
    solution (IPOPT's); every further step of the same sample must bring the plan closer to it."""
    warm = True
    h = 8
    x0, u_prev, ref, bnd = fixed_problem(h)
    conv = NMPC(MPCSettings(horizon=h, solver="ipopt")).solve(x0, u_prev, ref, bnd, ORCA.theta)
    assert conv.success
    errs, iters = [], []
    for n in (1, 2, 3):
        e, r = _distance_to_converged(MPCSettings(horizon=h, solver="rti", hpipm_tol=0, rti_max_iter=n, rti_reiterate_tol=0,
                                                  rti_step=step), x0, u_prev, ref, bnd, conv, warm)
        errs.append(e)
        iters.append(r.iterations)
    assert iters == [1, 2, 3]
    assert errs[0] > 1e-3                                   # the single step is not converged here
    if step != "merit":   # the line search may stop short of the full and half steps' progress
        assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs
    assert errs[-1] < 0.5 * errs[0], errs


def test_adaptive_rti_reiterates_only_where_the_first_step_moved_the_input():
    """The trigger: with a tolerance between the small moves of a settled circle and the large
    ones of the start, only the first steps take a second iteration."""
    rs = _circle_steps(NMPC(MPCSettings(solver="rti", rti_max_iter=2, rti_reiterate_tol=0.01)), 40)
    iters = np.array([r.iterations for r in rs])
    assert iters[0] == 1 and iters[1] == 2 and np.all(iters[-10:] == 1)   # the first step is cold: one step
    step = _circle_steps(NMPC(MPCSettings(solver="rti", rti_max_iter=2, rti_reiterate_tol=1e-12,
                                          rti_reiterate_on="step")), 5)
    assert step[0].iterations == 1 and all(r.iterations == 2 for r in step[1:])


class _FailingAfterFirst:
    """The fast HPIPM solver whose fresh buffers (one per QP solve, :meth:`NMPC._bind_qp`) report
    failure from the second on: the first, warm-started step succeeds, every step after it fails."""

    def __init__(self, conic):
        self.conic, self.buffers = conic, 0

    def buffer(self):
        fb, run = self.conic.buffer()
        self.buffers += 1
        return (fb if self.buffers == 1 else _FailedStats(fb)), run

    def __getattr__(self, name):
        return getattr(self.conic, name)


class _FailedStats:
    def __init__(self, fb):
        self.fb = fb

    def stats(self):
        return {**self.fb.stats(), "success": False}

    def __getattr__(self, name):
        return getattr(self.fb, name)


def test_a_failed_extra_rti_iteration_keeps_the_first_steps_solution():
    """Only the QPs after the first may fail: no public way makes them fail alone, so the private
    solver is wrapped (and the warm start copied, so that both controllers solve the same QP)."""
    x0, u_prev, ref, bnd = fixed_problem()
    a = NMPC(MPCSettings(solver="rti", rti_max_iter=1))
    b = NMPC(MPCSettings(solver="rti", rti_max_iter=3))
    ra0 = a.solve(x0, u_prev, ref, bnd, ORCA.theta)
    b.solve(x0, u_prev, ref, bnd, ORCA.theta)
    b._prev_w = np.asarray(a._prev_w).copy()
    b._conic = _FailingAfterFirst(b._conic)
    b._in_shift = None                              # rebind the buffers to the wrapped solver
    ra = a.solve(ra0.x[1], ra0.u[0], ref, bnd, ORCA.theta)
    rb = b.solve(ra0.x[1], ra0.u[0], ref, bnd, ORCA.theta)
    assert b._conic.buffers == 2                    # the first step, then one failed extra step
    assert rb.success and rb.fallback == "none" and rb.iterations == 1
    assert b.rti_extra_failures == 1 and b.failures == 0
    np.testing.assert_array_equal(rb.u, ra.u)
    np.testing.assert_array_equal(rb.x, ra.x)
    assert rb.cost == ra.cost


def test_the_first_step_from_the_forward_simulation_is_one_gauss_newton_step():
    """Further steps from the forward simulation made the next warm QP fail at a standing start: the
    cold step stays a single step; the warm steps after it take the adaptive RTI's."""
    x0, u_prev, ref, bnd = fixed_problem()
    nmpc = NMPC(MPCSettings(solver="rti", rti_max_iter=3, rti_reiterate_tol=0))
    first = nmpc.solve(x0, u_prev, ref, bnd, ORCA.theta)
    second = nmpc.solve(first.x[1], first.u[0], ref, bnd, ORCA.theta)
    assert first.success and second.success and nmpc.failures == 0
    assert (first.iterations, second.iterations) == (1, 3)


@pytest.mark.parametrize("rti_max_iter", [1, 3])
def test_prepared_qp_buffer_gives_the_same_plans(rti_max_iter):
    """NMPC.prepare (the preparation phase: the next warm step's QP-solver buffer made ahead) changes
    no result: plans and costs equal those of an NMPC that makes the buffer in the solve, every step
    (the classic and the adaptive RTI, whose further steps make their own)."""
    a = NMPC(MPCSettings(solver="rti", rti_max_iter=rti_max_iter))
    b = NMPC(MPCSettings(solver="rti", rti_max_iter=rti_max_iter))
    ra = _circle_steps(a, 25, lambda nmpc, x, u, ref: nmpc.prepare())
    rb = _circle_steps(b, 25)
    for p, q in zip(ra, rb, strict=True):
        assert p.success and q.success
        np.testing.assert_array_equal(p.u, q.u)
        np.testing.assert_array_equal(p.x, q.x)
        assert p.cost == q.cost


# -- friction-following steering-increment weight (r_delta_friction) -----------------------------
def _low_grip_circle(nmpc, theta, steps=15):
    """A closed loop on a circle at the friction of ``theta`` (plant and prediction alike)."""
    x = np.array([0.83, 0.0, np.pi / 2, 1.2, 0.0, 0.0])
    return closed_loop(nmpc, x, circle_ref(0.8, 1.2), steps, theta=theta)


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_r_delta_friction_is_the_plain_weight_scaled_by_the_friction_ratio(solver):
    """At friction ratio f of the parameters the weight is r_delta f^e: the same closed loop as an
    NMPC built with that weight; at the nominal friction the same as without the option."""
    from llampc.simulation.commonroad import oracle_theta

    model = dataclasses.replace(PredictionModel.from_structure("dynamic"), p_nominal=ORCA.theta.copy())
    low = oracle_theta(ORCA, 0.6)
    # r_delta = 1 (not the default 0.3): at the lighter weights sqp's stopping tolerance shows at 2e-5
    follow = NMPC(MPCSettings(solver=solver, r_delta=1.0, r_delta_friction=2.0, jit=False), model, ORCA_LIMITS)
    plain = NMPC(MPCSettings(solver=solver, r_delta=0.6 ** 2, jit=False), model, ORCA_LIMITS)
    default = NMPC(MPCSettings(solver=solver, r_delta=1.0, jit=False), model, ORCA_LIMITS)
    xs_f, res_f = _low_grip_circle(follow, low)
    xs_p, res_p = _low_grip_circle(plain, low)
    np.testing.assert_allclose(xs_f, xs_p, atol=1e-8)
    np.testing.assert_allclose([r.u for r in res_f], [r.u for r in res_p], atol=1e-8)
    xs_d, _ = _low_grip_circle(default, low)
    assert np.max(np.abs(xs_d - xs_f)) > 1e-4          # the weight does change the low-grip loop
    xs_n, _ = _low_grip_circle(follow, ORCA.theta)     # back at nominal grip: exactly the default
    xs_dn, _ = _low_grip_circle(default, ORCA.theta)
    np.testing.assert_array_equal(xs_n, xs_dn)


def test_r_delta_friction_needs_a_gauss_newton_solver_and_a_nominal_model():
    with pytest.raises(ConfigError, match="r_delta_friction"):
        MPCSettings(r_delta_friction=-1.0)
    with pytest.raises(ConfigError, match="r_delta_friction.*ipopt"):
        MPCSettings(solver="ipopt", r_delta_friction=2.0)
    no_nominal = dataclasses.replace(PredictionModel.from_structure("dynamic"), p_nominal=None)
    with pytest.raises(LlampcInputError, match="r_delta_friction"):
        NMPC(MPCSettings(r_delta_friction=2.0, jit=False), no_nominal, ORCA_LIMITS)
    assert MPCSettings().r_delta_friction == 0.0
