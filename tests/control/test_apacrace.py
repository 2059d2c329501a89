"""APACRace baseline controller: phases, the two NMPCs, closed loop on the true plant."""

import functools
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from llampc.adaptation.elm import OnlineELM
from llampc.control.apacrace import APACRaceController, build_apacrace
from llampc.control.controllers import Observation
from llampc.control.mpc import MPCResult, MPCSettings
from llampc.errors import ConfigError
from llampc.planning.reference import Boundary, Reference
from llampc.vehicle import ORCA, ORCA_LIMITS, G, get_model, rk4

DT, H, R = 0.02, 20, 1.0


@functools.lru_cache(maxsize=None)
def plant_step():
    """True plant: RK4, 10 substeps over Ts, nominal ORCA (as a fast CasADi function)."""
    x, u, th = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("th", 8)
    return ca.Function("plant", [x, u, th],
                       [rk4(get_model("dynamic").casadi, x, u, th, ca.DM(ORCA.fixed), DT, 10)])


class CirclePlanner:
    """Counter-clockwise circle of radius R about the origin at speed sqrt(frac mu g R)."""

    def __init__(self, frac=0.6):
        self.frac, self.mus = frac, []

    def reset(self):
        self.mus = []

    def reference(self, x, mu):
        self.mus.append(mu)
        v = np.sqrt(self.frac * mu * G * R)
        phi = np.arctan2(x[1], x[0]) + v * DT * np.arange(1, H + 1) / R
        xy = np.column_stack([R * np.cos(phi), R * np.sin(phi)])
        corridor = Boundary(xy, -xy / R, -0.1 * np.ones(H), 0.1 * np.ones(H))
        return Reference(xy, phi * R, np.full(H, v), phi[0] * R, float(R - np.hypot(*x[:2])), corridor)


class FakeNMPC:
    """Records the parameter vectors it is asked to solve with; plans a scripted slalom."""

    def __init__(self, n_p):
        self.n_p, self.calls, self.resets, self.k = n_p, [], 0, 0

    def reset(self):
        self.resets += 1

    def solve(self, x0, u_prev, ref_xy, boundary, p):
        self.calls.append(np.array(p))
        t = self.k * DT
        self.k += 1
        u = np.tile([0.3 + 0.5 * (2.2 - x0[3]), 0.35 * np.sin(2 * np.pi * 0.8 * t)], (H, 1))
        return MPCResult(True, "ok", 0.0, u, np.zeros((H + 1, 6)), 1, 0.0)


def drive(ctrl, x, steps, t0=0.0):
    u = np.zeros(2)
    out = []
    for k in range(steps):
        u_cmd = ctrl.step(Observation(t0 + k * DT, x, u))
        u = ORCA_LIMITS.clip(u_cmd, u, DT)
        x = np.array(plant_step()(x, u, ORCA.theta)).ravel()
        out.append((x, ctrl.diagnostics))
    return x, out


def test_phases_parameters_and_mu_fed_to_the_planner():
    learner = OnlineELM()
    kin, elm = FakeNMPC(8), FakeNMPC(learner.n_p)
    planner = CirclePlanner()
    ctrl = APACRaceController(kin, elm, planner, learner, collect_mu=0.7)
    x0 = np.array([0, 0, 0, 2.2, 0, 0.0])
    ctrl.reset(x0)
    assert ctrl.phase == "collect" and kin.resets == 1 and elm.resets == 1
    x, out = drive(ctrl, x0, 399)  # 398 transitions seen: < 8 s of data
    assert len(kin.calls) == 399 and not elm.calls
    assert all(np.array_equal(p, ORCA.theta) for p in kin.calls)
    assert planner.mus == [0.7] * 399  # collect_mu during collection
    assert {d.model_index for _, d in out} == {-1}
    assert learner.trained  # trains from 12 samples on, even while collecting
    x, out = drive(ctrl, x, 2, t0=399 * DT)  # the 400th transition ends the collection phase
    assert len(kin.calls) == 399 + 1 and len(elm.calls) == 1
    assert ctrl.phase == "learned" and out[-1][1].model_index == 0
    np.testing.assert_array_equal(elm.calls[-1], learner.params_vector())
    assert planner.mus[-1] == learner.mu_estimate() != 0.7
    assert out[-1][1].mu_est == planner.mus[-1]
    ctrl.reset(x0)  # a new race forgets the data and goes back to the kinematic model
    assert ctrl.phase == "collect" and learner.n_samples == 0 and ctrl.nmpc is kin


@pytest.fixture(scope="module")
def built():
    settings = SimpleNamespace(seed=0, dt=DT)
    return build_apacrace(settings, {"apacrace": {"collect_mu": 1.0}}, CirclePlanner(), MPCSettings(horizon=H))


def test_two_solvers_built_once(built):
    ctrl = built
    assert ctrl.nmpc_kinematic.model.name == "kinematic" and ctrl.nmpc_kinematic.n_p == 8
    assert ctrl.nmpc_elm.model.name == "elm" and ctrl.nmpc_elm.n_p == ctrl.learner.n_p == 66
    assert ctrl.learner.settings.seed == 0 and ctrl.learner.settings.dt == DT
    assert ctrl.collect_mu == 1.0


def test_closed_loop_circle_learned_model_tracks_better_than_kinematic(built):
    """Circle R = 1 m at sqrt(0.6 mu g R) (2.4 m/s at mu = 1, lateral acceleration 0.6 mu g)."""
    ctrl = built
    solvers = (ctrl.nmpc_kinematic, ctrl.nmpc_elm)
    x0 = np.array([R, 0.0, np.pi / 2, 1.5, 0.0, 1.5 / R])
    ctrl.reset(x0)
    _, out = drive(ctrl, x0, 500)
    assert (ctrl.nmpc_kinematic, ctrl.nmpc_elm) == solvers  # no rebuild
    rad = np.array([np.hypot(*x[:2]) - R for x, _ in out])
    idx = np.array([d.model_index for _, d in out])
    mu = np.array([d.mu_est for _, d in out])
    assert all(d.mpc_success for _, d in out)
    assert np.all(idx[:399] == -1) and np.all(idx[400:] == 0)
    kin_err = np.mean(np.abs(rad[150:399]))  # settled, kinematic model
    elm_err = np.mean(np.abs(rad[420:]))     # 0.4 s after the switch, ELM model
    assert kin_err > 0.01                    # the kinematic model misses the circle by cm
    assert elm_err < 0.1 * kin_err
    # mu estimate after the switch: below the truth (slip seen < the Pacejka peaks), not wild
    assert np.all(mu[:399] == 1.0)
    assert np.all((mu[400:] > 0.7 * ORCA.mu) & (mu[400:] < 1.05 * ORCA.mu))


def test_settings_tables():
    s = SimpleNamespace(seed=3, dt=DT)
    with pytest.raises(ConfigError, match="n_hiden"):
        build_apacrace(s, {"apacrace": {"elm": {"n_hiden": 10}}}, CirclePlanner(), MPCSettings(horizon=5))
    with pytest.raises(ConfigError, match="substep"):
        build_apacrace(s, {"apacrace": {"substep": 2}}, CirclePlanner(), MPCSettings(horizon=5))
    ctrl = build_apacrace(s, {"apacrace": {"elm": {"n_hidden": 10, "window": 100}}}, CirclePlanner(),
                          MPCSettings(horizon=5))
    assert ctrl.learner.n_p == 26 and ctrl.nmpc_elm.n_p == 26
    assert ctrl.learner.settings.seed == 3 and ctrl.learner.settings.window == 100
    assert ctrl.collect_mu == 0.6  # default


def test_steering_increment_weight_is_the_baselines_own_unless_asked():
    """Both NMPCs race with ``[apacrace] r_delta`` (1, the weight the baseline was measured with),
    not ``[mpc] r_delta``, unless it is -1; other values below 0 are rejected."""
    s = SimpleNamespace(seed=0, dt=DT)
    mpc = MPCSettings(horizon=5, r_delta=0.3)
    own = build_apacrace(s, {}, CirclePlanner(), mpc)
    assert own.nmpc_kinematic.settings.r_delta == own.nmpc_elm.settings.r_delta == 1.0
    shared = build_apacrace(s, {"apacrace": {"r_delta": -1}}, CirclePlanner(), mpc)
    assert shared.nmpc_kinematic.settings.r_delta == shared.nmpc_elm.settings.r_delta == 0.3
    assert shared.nmpc_elm.settings.horizon == 5
    with pytest.raises(ConfigError, match="r_delta"):
        build_apacrace(s, {"apacrace": {"r_delta": -0.5}}, CirclePlanner(), mpc)
