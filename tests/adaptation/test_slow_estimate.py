"""Options for a slowly smoothed friction estimate (``[lookback] mu_warmup``, ``mu_gamma_drop``,
``model_friction``; benchmarks/README.md, "The x 0.6 hairpins: a slow friction estimate")."""

import math

import numpy as np
import pytest

from llampc.adaptation import FrictionEstimator, LookBack, sample_bank
from llampc.adaptation.friction import DropDetector
from llampc.adaptation.lookback import PLAIN_ESTIMATE
from llampc.control.controllers import LLAController, Observation, StepDiagnostics
from llampc.errors import ConfigError, LlampcInputError
from llampc.experiments.runner import validate_tables
from llampc.vehicle import ORCA, friction_coefficient, get_model, rk4


def test_warmup_takes_the_plain_mean_until_gamma():
    est = FrictionEstimator(gamma=0.25, mu0=1.0, warmup=True)
    assert est.update(None) == 1.0 and est.n_updates == 0  # no selection: not counted
    seen, want = [0.6, 0.8, 0.7], [0.6, 0.7, 0.7]  # the plain mean of the first ones (1/n >= gamma)
    for m, w in zip(seen, want, strict=True):
        assert est.update(m) == pytest.approx(w, abs=1e-15)
    assert est.update(0.5) == pytest.approx(0.25 * 0.5 + 0.75 * 0.7, abs=1e-15)  # n = 4: 1/n = gamma
    assert est.update(0.9) == pytest.approx(0.25 * 0.9 + 0.75 * 0.65, abs=1e-15)  # then gamma
    est.reset()
    assert est.n_updates == 0 and est.update(0.4) == 0.4
    plain = FrictionEstimator(gamma=0.25, mu0=1.0)  # the paper's: mu0 weighs in from the first update
    assert plain.update(0.6) == pytest.approx(0.9)
    assert plain.update(0.6, gamma=1.0) == 0.6  # a step's own factor
    with pytest.raises(LlampcInputError, match="warmup must be true or false"):
        FrictionEstimator(warmup="yes")


def test_lookback_table_checks_the_new_options():
    validate_tables({"lookback": {"mu_warmup": True, "mu_gamma_drop": 0.6, "model_friction": "estimate"}})
    for key, bad in (("mu_warmup", 1), ("mu_gamma_drop", 1.5), ("model_friction", "bank")):
        with pytest.raises(ConfigError, match=key):
            validate_tables({"lookback": {key: bad}})


def test_detector_counts_the_steps_since_its_last_detection(short_look):
    look, est = short_look, FrictionEstimator(gamma=0.5, mu0=1.0)
    drop = DropDetector(window=2, threshold=0.05, hold=3, z=0.0)
    for _ in range(DropDetector.WARMUP + 1):
        est.update(1.0)
        drop.update(look, est)
    assert drop.since_detection == math.inf
    look.mu_recent = 0.6
    est.update(1.0)
    drop.update(look, est)
    assert drop.since_detection == 0
    look.mu_recent = 1.0
    for k in range(1, 5):
        est.update(1.0)
        drop.update(look, est)
        assert drop.since_detection == k
    drop.reset()
    assert drop.since_detection == math.inf


def _sudden(t):  # grip 1.0 for 2 s, then x (1 - 1/22) per step for 10 steps, then held
    return 1.0 if t < 2.0 else (1.0 - 1.0 / 22.0) ** min(10, int(round((t - 2.0) / 0.02)) + 1)


OFF = PLAIN_ESTIMATE
"""The four options off (the defaults are on since 2026-12-17): each test turns on the ones it checks."""


def _controller_race(grip, steps, gamma, model_top_k=100, **lookback):
    """Open-loop racing inputs on the true plant with friction ``grip(t)`` through
    :meth:`LLAController.adapt`: the friction error, estimate and MPC model per step (the options of
    ``lookback`` on, the others off)."""
    look = LookBack(sample_bank(20000, None, np.random.default_rng(0)), drop_noise_samples=0, **{**OFF, **lookback})
    ctrl = LLAController(None, None, look, FrictionEstimator(gamma=gamma, K=100, warmup=look.settings.mu_warmup),
                         model_top_k=model_top_k)
    F = get_model("dynamic").numpy
    x = np.array([0, 0, 0, 1.0, 0, 0])
    u = np.zeros(2)
    err, mus, thetas = [], [], []
    for k in range(steps):
        t = 0.02 * k
        theta, mu, _ = ctrl.adapt(Observation(t, x, u), StepDiagnostics())
        err.append(mu - ORCA.mu * grip(t))
        mus.append(mu)
        thetas.append(np.array(theta, float))
        u = np.array([0.55 + 0.25 * np.sin(2 * np.pi * 0.3 * t + 1.0),
                      (0.2 + 0.1 * np.sin(2 * np.pi * 0.13 * t)) * np.sin(2 * np.pi * 0.7 * t)])
        x = rk4(F, x, u, ORCA.scaled(Df=grip(t), Dr=grip(t)).theta, ORCA.fixed, 0.02, 10)
    return np.array(err), np.array(mus), thetas, ctrl


def test_a_slow_estimate_follows_a_detected_drop_fast_with_mu_gamma_drop():
    slow, _, _, c1 = _controller_race(_sudden, 150, 0.05, mu_warmup=True)
    fast, _, _, c2 = _controller_race(_sudden, 150, 0.05, mu_warmup=True, mu_gamma_drop=0.6)
    assert c1.drop.detections > 0 and c2.drop.detections > 0
    after = slice(126, 150)  # the detector's hold is over: the slow estimate still trails the drop
    assert np.mean(np.abs(fast[after])) < 0.5 * np.mean(np.abs(slow[after]))
    assert np.mean(np.abs(fast[after])) < 0.005
    np.testing.assert_array_equal(slow[:100], fast[:100])  # before any detection: the same estimate


def test_model_friction_estimate_gives_the_mpc_the_planners_friction():
    _, mus, thetas, ctrl = _controller_race(lambda t: 0.7, 30, 0.3, model_friction="estimate")
    _, mus_w, thetas_w, _ = _controller_race(lambda t: 0.7, 30, 0.3)
    np.testing.assert_array_equal(mus, mus_w)  # the estimate itself does not change
    g = ctrl.lookback.bank.consts[2]
    ready = [k for k in range(30) if k >= ctrl.lookback.window]
    for k in ready:
        th, th_w = thetas[k], thetas_w[k]
        assert float(friction_coefficient(th[4], th[5], g)) == pytest.approx(mus[k], rel=1e-12)
        np.testing.assert_allclose(th[4] / th_w[4], th[5] / th_w[5], rtol=1e-12)  # both peaks, one factor
        np.testing.assert_array_equal(np.delete(th, [4, 5]), np.delete(th_w, [4, 5]))  # the shape stays
    assert any(abs(thetas[k][4] - thetas_w[k][4]) > 1e-6 for k in ready)  # smoothed: not the window's own


def test_mu_gamma_sets_the_banks_smoothing_not_the_estimators():
    _, mus, _, ctrl = _controller_race(lambda t: 0.7, 30, 0.05, mu_gamma=1.0)  # the race's gamma 0.05
    assert ctrl.estimator.gamma == 0.05 and ctrl.estimator.mu == ctrl.estimator.mu_bar  # the raw estimate
    _, same, _, _ = _controller_race(lambda t: 0.7, 30, 1.0)  # the race's gamma 1.0, no mu_gamma
    np.testing.assert_array_equal(mus, same)
    _, slow, _, _ = _controller_race(lambda t: 0.7, 30, 0.05)
    assert np.max(np.abs(slow[15:] - mus[15:])) > 1e-3
