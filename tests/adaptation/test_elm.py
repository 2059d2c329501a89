"""ELM tire model and its online training (APACRace baseline learner).

Oracles: the true Pacejka curves of ORCA, the true plant (RK4, 10 substeps), ``dynamic_bicycle``.
"""

import functools

import casadi as ca
import numpy as np
import pytest

from llampc.adaptation.elm import (
    ELMSettings,
    ELMTireModel,
    OnlineELM,
    bicycle_rhs_from_forces,
)
from llampc.errors import ConfigError, LlampcInputError
from llampc.vehicle import ORCA, get_model, rk4
from llampc.vehicle.dynamics import dynamic_bicycle_forces

DT = 0.02
DYN = get_model("dynamic").numpy


@functools.lru_cache(maxsize=None)
def plant_step():
    """The true plant step (RK4, 10 substeps over Ts) as a CasADi function: fast single steps."""
    x, u, th = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("th", 8)
    model = get_model("dynamic")
    return ca.Function("plant", [x, u, th], [rk4(model.casadi, x, u, th, ca.DM(ORCA.fixed), DT, 10)])


def pacejka(alpha, tire, p=ORCA):
    if tire == 0:
        return p.Df * np.sin(p.Cf * np.arctan(p.Bf * alpha))
    return p.Dr * np.sin(p.Cr * np.arctan(p.Br * alpha))


@functools.lru_cache(maxsize=None)
def slalom(T, seed=0, v=2.2, amp=0.35, freq=0.8, drop_at=None, factor=0.6, p=ORCA):
    """Closed-loop-free slalom on the true plant: sinusoidal steering, P speed control, dither.

    Df, Dr are multiplied by ``factor`` from ``drop_at`` [s] on. Returns ``x0, u, x1`` (n, .).
    """
    rng = np.random.default_rng(seed)
    x = np.array([0.0, 0.0, 0.0, v, 0.0, 0.0])
    low = p.scaled(Df=factor, Dr=factor).theta
    X0, U, X1 = [], [], []
    for k in range(int(round(T / DT))):
        t = k * DT
        theta = low if (drop_at is not None and t >= drop_at) else p.theta
        delta = np.clip(amp * np.sin(2 * np.pi * freq * t) + 0.05 * rng.standard_normal(), -0.35, 0.35)
        d = np.clip(0.3 + 0.5 * (v - x[3]) + 0.05 * rng.standard_normal(), -0.1, 1.0)
        u = np.array([d, delta])
        x1 = np.array(plant_step()(x, u, theta)).ravel()
        X0.append(x), U.append(u), X1.append(x1)
        x = x1
    out = np.array(X0), np.array(U), np.array(X1)
    for a in out:
        a.flags.writeable = False  # cached: shared between tests
    return out


def one_step_rms(elm, X0, U, X1):
    """RMS error of (vx, vy, omega) after one Ts, learned model integrated by RK4 (4 substeps)."""
    f = lambda x, u, p, c: elm.model.predict(x, u, p)  # noqa: E731
    pred = rk4(f, X0, U, elm.params_vector(), None, DT, 4)
    return np.sqrt(np.mean((pred[:, 3:] - X1[:, 3:]) ** 2, axis=0))


def curve_error_over_seen_range(elm, p_true=ORCA):
    """RMS error [N] of each learned curve vs the true one over the slip range the window covers."""
    p = elm.params_vector()
    out = []
    for tire in (0, 1):
        grid = np.linspace(p[elm.model.n_w + 2 * tire], p[elm.model.n_w + 2 * tire + 1], 201)
        err = elm.model.lateral_force(grid, p, tire) - pacejka(grid, tire, p_true)
        out.append(float(np.sqrt(np.mean(err**2))))
    return out


# -- structure -----------------------------------------------------------------------------------
def test_plant_step_is_rk4_of_dynamic_bicycle():
    x, u = np.array([0.1, 0.2, 0.3, 2.0, 0.1, 1.5]), np.array([0.4, 0.2])
    np.testing.assert_allclose(np.array(plant_step()(x, u, ORCA.theta)).ravel(),
                               rk4(DYN, x, u, ORCA.theta, ORCA.fixed, DT, 10), rtol=1e-12, atol=1e-12)


def test_bicycle_equations_are_those_of_dynamic_bicycle():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-1, 1, (50, 3)), rng.uniform(0, 3, 50), rng.uniform(-1, 1, 50),
                         rng.uniform(-6, 6, 50)])
    u = np.column_stack([rng.uniform(-0.1, 1, 50), rng.uniform(-0.35, 0.35, 50)])
    Frx, Ffy, Fry, _, _ = dynamic_bicycle_forces(x, u, ORCA.theta, ORCA.fixed)
    np.testing.assert_allclose(bicycle_rhs_from_forces(x, u, Frx, Ffy, Fry, ORCA.fixed),
                               DYN(x, u, ORCA.theta, ORCA.fixed), rtol=0, atol=1e-12)
    model = ELMTireModel.from_settings()
    af, ar = model.slip_angles(x, u)
    _, _, _, af_ref, ar_ref = dynamic_bicycle_forces(x, u, ORCA.theta, ORCA.fixed)
    np.testing.assert_array_equal(af, af_ref)
    np.testing.assert_array_equal(ar, ar_ref)


@pytest.mark.parametrize("activation", ["tanh", "sigmoid"])
def test_symmetric_features_give_odd_curves(activation):
    model = ELMTireModel.from_settings(ELMSettings(activation=activation))
    rng = np.random.default_rng(1)
    p = np.concatenate([rng.normal(size=model.n_w), [-9, 9, -9, 9]])
    a = np.linspace(-1.2, 1.2, 41)
    for tire in (0, 1):
        np.testing.assert_allclose(model.lateral_force(-a, p, tire), -model.lateral_force(a, p, tire),
                                   atol=1e-14)
        assert model.lateral_force(0.0, p, tire) == pytest.approx(0.0, abs=1e-15)
    asym = ELMTireModel.from_settings(ELMSettings(activation=activation, symmetric=False))
    assert abs(asym.lateral_force(0.3, p, 0) + asym.lateral_force(-0.3, p, 0)) > 1e-3


@pytest.mark.parametrize("symmetric", [True, False])
def test_numpy_and_casadi_agree(symmetric):
    model = ELMTireModel.from_settings(ELMSettings(symmetric=symmetric, activation="sigmoid"
                                                   if not symmetric else "tanh"))
    rng = np.random.default_rng(2)
    n = 300
    x = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.0, 4.0, n), rng.uniform(-1, 1, n), rng.uniform(-8, 8, n)])
    u = np.column_stack([rng.uniform(-0.1, 1, n), rng.uniform(-0.35, 0.35, n)])
    # output weights random; clip ranges narrow enough that many samples are clipped
    p = np.column_stack([rng.normal(0, 0.05, (n, model.n_w - 2)), rng.uniform(0, 0.1, n),
                         rng.uniform(0, 1e-3, n), -rng.uniform(0.05, 0.5, n), rng.uniform(0.05, 0.5, n),
                         -rng.uniform(0.05, 0.5, n), rng.uniform(0.05, 0.5, n)])
    batch = model.predict(x, u, p)
    f = model.casadi_function()
    sym = np.array(f.map(n)(x.T, u.T, p.T)).T
    assert np.max(np.abs(batch - sym) / (1 + np.abs(batch))) < 1e-9
    np.testing.assert_allclose(model.predict(x[3], u[3], p[3]), batch[3], atol=1e-12)
    # the clip is active for a good share of the samples (so the test covers it)
    af, _ = model.slip_angles(x, u)
    assert np.mean((af < p[:, -4]) | (af > p[:, -3])) > 0.3
    # also through MX symbols (as an NLP may build them)
    xm, um, pm = ca.MX.sym("x", 6), ca.MX.sym("u", 2), ca.MX.sym("p", model.n_p)
    fm = ca.Function("fm", [xm, um, pm], [model.casadi_rhs(xm, um, pm)])
    np.testing.assert_allclose(np.array(fm(x[5], u[5], p[5])).ravel(), batch[5], rtol=1e-9, atol=1e-12)


# -- learning ------------------------------------------------------------------------------------
def test_recovers_orca_pacejka_curves_from_noisy_synthetic_data():
    """Random states with rear slip in [-1.2, 1.2] rad (front reaches +-1.5): both Pacejka peaks
    (front 1.45, rear 0.85 rad) inside; true plant, short steps, noisy measured velocities."""
    rng = np.random.default_rng(3)
    n, dt = 3000, 0.002
    vx, omega = rng.uniform(0.8, 3.0, n), rng.uniform(-8.0, 8.0, n)
    vy = omega * ORCA.lr - vx * np.tan(rng.uniform(-1.2, 1.2, n))  # rear slip uniform
    delta = rng.uniform(-0.35, 0.35, n)
    x0 = np.column_stack([np.zeros((n, 3)), vx, vy, omega])
    u = np.column_stack([rng.uniform(-0.1, 1.0, n), delta])
    x1 = rk4(DYN, x0, u, ORCA.theta, ORCA.fixed, dt, 10)
    sig_v, sig_w = 1e-3, 0.04  # force noise m sig_v / dt, Iz sig_w / (lf dt): 10 % of Df each
    x1[:, 3:5] += sig_v * rng.standard_normal((n, 2))
    x1[:, 5] += sig_w * rng.standard_normal(n)
    elm = OnlineELM(ELMSettings(dt=dt, window=n, mu_slip_floor=0.0, mu_slip_cap=2.0))
    assert elm.update(x0, u, x1)
    p = elm.params_vector()
    rng_f, rng_r = p[-3], p[-1]
    assert rng_f > 1.45 and rng_r > 1.1  # slip range covered by the data
    for tire, D, a_max in ((0, ORCA.Df, 1.45), (1, ORCA.Dr, 1.0)):
        grid = np.linspace(-a_max, a_max, 401)
        err = elm.model.lateral_force(grid, p, tire) - pacejka(grid, tire)
        assert np.sqrt(np.mean(err**2)) < 0.02 * D, tire  # RMS < 2 % of the peak force
    Df_hat, Dr_hat = elm.peak_forces()
    assert Df_hat == pytest.approx(ORCA.Df, rel=0.02)
    assert Dr_hat == pytest.approx(ORCA.Dr, rel=0.02)
    assert elm.mu_estimate() == pytest.approx(ORCA.mu, rel=0.02)
    c0, c2 = elm.weights[-2:]
    assert c0 == pytest.approx(ORCA.Cr0, rel=0.1)


def test_one_step_prediction_error_falls_as_data_arrive():
    X0, U, X1 = slalom(9.0, seed=1)
    H0, HU, H1 = slalom(4.0, seed=7, v=2.0, amp=0.3, freq=0.6)  # held out
    elm = OnlineELM()
    errs = {}
    for k in range(len(X0)):
        elm.update(X0[k], U[k], X1[k])
        if elm.n_samples in (12, 25, 50, 100, 200, 410) and elm.n_samples not in errs:
            errs[elm.n_samples] = one_step_rms(elm, H0, HU, H1)
    e = {k: float(np.linalg.norm(v[1:] * [1.0, 0.1])) for k, v in errs.items()}  # vy and omega/10
    assert e[25] < e[12] and e[100] < e[25] and e[410] < e[50]
    assert e[410] < 0.5 * e[12]
    # after 8 s the learned model predicts omega one step ahead to < 1 % of its range on new data
    assert errs[410][2] < 0.01 * np.ptp(H1[:, 5])
    # and beats the kinematic model (the collection-phase model) by far
    kin = get_model("kinematic").numpy
    pk = rk4(kin, H0, HU, ORCA.theta, ORCA.fixed, DT, 4)
    e_kin = np.sqrt(np.mean((pk[:, 3:] - H1[:, 3:]) ** 2, axis=0))
    assert errs[410][2] < 0.2 * e_kin[2] and errs[410][1] < 0.2 * e_kin[1]


def test_mu_estimate_before_and_after_sudden_40_percent_drop():
    t_drop, T = 10.0, 30.0
    low = ORCA.scaled(Df=0.6, Dr=0.6)
    X0, U, X1 = slalom(T, seed=2, drop_at=t_drop)
    elm = OnlineELM()
    mus = np.empty(len(X0))
    k_pre = int(t_drop / DT) - 1
    for k in range(len(X0)):
        elm.update(X0[k], U[k], X1[k])
        mus[k] = elm.mu_estimate()
        if k == k_pre:
            err_pre = curve_error_over_seen_range(elm, ORCA)
    assert mus[5] == 1.0  # mu0 before training
    # after 10 s of data, before the drop: the curves are right where the data are (< 1 % of D) ...
    assert err_pre[0] < 0.01 * ORCA.Df and err_pre[1] < 0.01 * ORCA.Dr
    # ... and mu_hat is within 6 % of the truth 0.909 (the peak over |alpha| <= 0.45 rad is not
    # the Pacejka peak, and the rear curve is extrapolated beyond the ~0.28 rad seen)
    assert mus[k_pre] == pytest.approx(ORCA.mu, rel=0.06)
    mu_new = 0.6 * ORCA.mu
    after = mus[k_pre + 1:]
    assert np.all(after < 1.05 * ORCA.mu) and np.all(after > 0.5 * mu_new)  # no wild transient
    # converges with lag: within 10 % of the new truth only after 2 s, but within one window (8.2 s)
    close = np.abs(after - mu_new) <= 0.10 * mu_new
    lag = (np.flatnonzero(~close)[-1] + 1) * DT
    assert 2.0 < lag < 8.2 + 0.5
    err_post = curve_error_over_seen_range(elm, low)
    assert err_post[0] < 0.01 * low.Df and err_post[1] < 0.01 * low.Dr
    assert mus[-1] == pytest.approx(mu_new, rel=0.08)


def test_training_starts_after_min_samples_and_collection_phase():
    X0, U, X1 = slalom(9.0, seed=4)
    elm = OnlineELM()
    assert elm.collecting and not elm.trained
    for k in range(11):
        assert not elm.update(X0[k], U[k], X1[k])
    np.testing.assert_array_equal(elm.params_vector()[:elm.model.n_w], 0.0)
    assert elm.update(X0[11], U[11], X1[11]) and elm.trained
    for k in range(12, 399):
        elm.update(X0[k], U[k], X1[k])
    assert elm.collecting  # 399 * 0.02 s < 8 s
    elm.update(X0[399], U[399], X1[399])
    assert not elm.collecting
    for k in range(400, len(X0)):
        elm.update(X0[k], U[k], X1[k])
    assert elm.n_samples == 410  # the window is full and slides
    # slow transitions are not used for training
    slow = X0[0].copy()
    slow[3] = 0.1
    n = elm.n_samples
    assert not elm.update(slow, U[0], slow) and elm.n_samples == n  # counted, not stored
    assert not OnlineELM().update(slow, U[0], slow)


def test_sliding_window_equals_batch_fit_on_the_last_window():
    X0, U, X1 = slalom(6.0, seed=5)
    s = ELMSettings(window=100)
    online = OnlineELM(s)
    for k in range(len(X0)):
        online.update(X0[k], U[k], X1[k])
    batch = OnlineELM(s)
    batch.update(X0[-100:], U[-100:], X1[-100:])
    np.testing.assert_allclose(online.params_vector(), batch.params_vector(), rtol=1e-9, atol=1e-12)


def test_deterministic_and_seeded():
    X0, U, X1 = slalom(3.0, seed=6)
    a, b, c = OnlineELM(), OnlineELM(), OnlineELM(ELMSettings(seed=1))
    for elm in (a, b, c):
        elm.update(X0, U, X1)
    np.testing.assert_array_equal(a.params_vector(), b.params_vector())
    np.testing.assert_array_equal(a.model.gains, b.model.gains)
    assert not np.allclose(a.model.gains, c.model.gains)
    # another hidden layer, same physics: predictions agree closely on the training data
    ea, ec = one_step_rms(a, X0, U, X1), one_step_rms(c, X0, U, X1)
    scale = np.ptp(X1[:, 3:], axis=0)
    assert np.all(ea < 0.01 * scale) and np.all(ec < 0.01 * scale)
    assert np.all(np.abs(ea - ec) < 0.005 * scale)


def test_bad_input_raises():
    elm = OnlineELM()
    with pytest.raises(LlampcInputError, match="update"):
        elm.update(np.zeros(5), np.zeros(2), np.zeros(5))
    with pytest.raises(LlampcInputError, match="non-finite"):
        elm.update(np.full(6, np.nan), np.zeros(2), np.zeros(6))
    with pytest.raises(LlampcInputError, match="p"):
        elm.model.predict(np.zeros(6), np.zeros(2), np.zeros(3))
    with pytest.raises(ConfigError, match="activation"):
        ELMSettings(activation="relu")
    with pytest.raises(ConfigError, match="unknown key"):
        ELMSettings.from_mapping({"n_hiden": 3})
    with pytest.raises(LlampcInputError, match="mu_slip_floor"):
        ELMSettings(mu_slip_floor=1.0, mu_slip_cap=0.5)
