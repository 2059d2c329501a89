"""The paper prior preset, in-place model replacement and the bank refiner (issue 15)."""

import dataclasses

import numpy as np
import pytest

from llampc.adaptation import (
    BankBounds,
    FrictionEstimator,
    LookBack,
    available_backends,
    sample_bank,
)
from llampc.adaptation.bank import PAPER_PRIOR
from llampc.adaptation.refine import (
    BankRefiner,
    RefineSettings,
    log_weights,
    systematic,
)
from llampc.errors import ConfigError, LlampcInputError
from llampc.settings import from_mapping
from llampc.vehicle import ORCA, THETA_NAMES, get_model, rk4

F = get_model("dynamic").numpy
BACKENDS = ["numpy32", "numpy64"] + (["c"] if "c" in available_backends() else [])


def samples(steps, seed=0, true=None, switch=None):
    """Closed-loop-like samples (x_prev, u, x_obs) of a plant with the parameters ``true`` (from sample
    ``switch[0]`` on: ``switch[1]``)."""
    rng = np.random.default_rng(seed)
    true = ORCA.scaled(Df=0.8, Dr=0.8).theta if true is None else true
    x = np.array([0.0, 0.0, 0.3, 1.5, 0.0, 0.0])
    out = []
    for k in range(steps):
        if switch is not None and k == switch[0]:
            true = switch[1]
        u = np.array([0.5 + 0.3 * np.sin(0.15 * k), 0.3 * np.sin(0.25 * k + rng.uniform(0, 0.2))])
        xn = rk4(F, x, u, true, ORCA.fixed, 0.02, 10)
        out.append((x, u, xn))
        x = xn
    return out


# -- the prior preset ------------------------------------------------------------------------------
def test_paper_prior_sets_every_bound_and_explicit_bounds_override():
    b = BankBounds(prior="paper")
    assert all(getattr(b, n) == PAPER_PRIOR for n in THETA_NAMES)
    lo, hi = b.box()
    np.testing.assert_allclose(lo, 0.1 * np.asarray(ORCA.theta))
    np.testing.assert_allclose(hi, 2.5 * np.asarray(ORCA.theta))
    c = from_mapping(BankBounds, {"prior": "paper", "Df": [0.2, 2.0]}, where="[bank]")
    assert c.Df == (0.2, 2.0) and c.Dr == PAPER_PRIOR
    assert BankBounds() == BankBounds(prior="default")
    assert BankBounds().Df == (0.3, 1.3) and BankBounds().Bf == (0.9, 1.1)


def test_prior_errors():
    with pytest.raises(ConfigError, match="prior"):
        from_mapping(BankBounds, {"prior": "wide"}, where="[bank]")
    with pytest.raises(LlampcInputError, match="absolute"):
        BankBounds(mode="absolute", Df=(0.1, 0.2))


def test_sampled_paper_bank_covers_the_prior():
    bank = sample_bank(5000, BankBounds(prior="paper"), np.random.default_rng(1))
    rel = bank.theta / np.asarray(ORCA.theta)
    assert rel.min() >= 0.1 and rel.max() <= 2.5
    assert np.all(rel.min(axis=0) < 0.15) and np.all(rel.max(axis=0) > 2.45)


# -- replacing models ------------------------------------------------------------------------------
def test_replace_rows_updates_theta_and_mu():
    bank = sample_bank(50, None, np.random.default_rng(0))
    mu_before = bank.mu.copy()
    new = np.tile(ORCA.theta, (2, 1))
    bank.replace_rows(np.array([3, 7]), new)
    np.testing.assert_array_equal(bank.theta[[3, 7]], new)
    assert bank.mu[3] == pytest.approx(ORCA.mu) and bank.mu[0] == mu_before[0]
    assert not bank.theta.flags.writeable and not bank.mu.flags.writeable
    with pytest.raises(LlampcInputError):
        bank.replace_rows(np.array([1]), np.full((1, 8), np.nan))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("prepare", [False, True])
def test_replaced_models_inherit_the_window_and_the_kernel_sees_them(backend, prepare):
    n, w = 3000, 5
    data = samples(14)
    look = LookBack(sample_bank(n, None, np.random.default_rng(2)), window=w, backend=backend, threads=1)
    for x, u, xo in data[:8]:
        look.update(x, u, xo)
    before = look.window_errors
    rows, parents = np.array([0, 10, 2999]), np.array([5, 10, 0])
    theta = np.tile(ORCA.scaled(Df=0.8, Dr=0.8).theta, (3, 1))
    if prepare:
        look.prepare(*data[8][:2])  # dropped by the replacement: the next update recomputes
    look.replace_models(rows, theta, parents)
    np.testing.assert_array_equal(look.window_errors[rows], before[parents])
    np.testing.assert_array_equal(look.bank.theta[rows], theta)
    x, u, xo = data[8]
    look.update(x, u, xo)
    fresh = LookBack(look.bank, window=w, backend=backend, threads=1).kernel.step(x, u, xo, 0.02)
    np.testing.assert_array_equal(look.newest_errors[rows], fresh[rows])
    # exact bookkeeping: once the inherited entries have left the window, the sums are the models' own
    rows_own = []
    for x, u, xo in data[9:9 + w - 1]:
        look.update(x, u, xo)
        rows_own.append(look.newest_errors.copy())
    own = np.sum([fresh] + rows_own, axis=0, dtype=np.float64)
    np.testing.assert_allclose(look.window_errors, own, rtol=1e-6)


# -- the refiner -----------------------------------------------------------------------------------
def test_log_weights_and_systematic_resampling():
    e = np.array([2.0, 1.0, np.inf, 3.0])
    lw = log_weights(e, 10, 1.0)
    assert lw[1] == 0.0 and lw[2] == -np.inf and lw[0] == pytest.approx(-(1.0) / (2 * 0.1))
    idx = systematic(np.array([0.0, 1.0, 0.0, 3.0]), 8, 0.5)
    assert sorted(set(idx)) == [1, 3] and np.sum(idx == 3) == 6


REFINE = RefineSettings(enabled=True, method="particles", memory=50.0)


def run_refined(seed, steps=60, n=4000, settings=REFINE):
    bounds = BankBounds(prior="paper")
    look = LookBack(sample_bank(n, bounds, np.random.default_rng(seed)), window=10, backend="numpy32")
    ref = BankRefiner(settings, bounds.box(), np.random.default_rng([seed, 15]))
    reserve = look.bank.theta[: int(np.ceil(settings.reserve * n))].copy()
    posts = []
    for x, u, xo in samples(steps):
        look.update(x, u, xo)
        posts.append(ref.step(look))
    return look, ref, reserve, posts


def test_refiner_is_deterministic_keeps_the_reserve_and_stays_in_the_prior():
    a, ra, reserve, posts = run_refined(0)
    b, rb, _, _ = run_refined(0)
    np.testing.assert_array_equal(a.bank.theta, b.bank.theta)
    assert ra.posterior.mu == rb.posterior.mu and np.array_equal(ra.posterior.theta, rb.posterior.theta)
    np.testing.assert_array_equal(a.bank.theta[: reserve.shape[0]], reserve)
    lo, hi = BankBounds(prior="paper").box()
    assert np.all(a.bank.theta >= lo) and np.all(a.bank.theta <= hi)
    assert all(p is None for p in posts[:9]) and all(p is not None for p in posts[9:])
    assert 0.0 <= posts[-1].mu_std < 1.0 and np.all(np.isfinite(posts[-1].theta))


def test_refinement_concentrates_the_bank_on_good_models():
    """The refined models predict the plant better than the fixed sample of the prior they started as."""
    look, _, reserve, posts = run_refined(3, steps=80)
    first = reserve.shape[0]
    err = look.window_errors
    assert np.median(err[first:]) < 0.2 * np.median(err[:first])
    assert posts[-1].mu_std < posts[9].mu_std


def test_refine_settings_are_validated():
    with pytest.raises(ConfigError):
        RefineSettings(reserve=1.0)
    with pytest.raises(ConfigError, match="unknown key"):
        from_mapping(RefineSettings, {"enable": True}, where="[refine]")
    assert dataclasses.replace(RefineSettings(), enabled=True).enabled


def test_estimator_reports_the_top_k_spread():
    look = LookBack(sample_bank(2000, None, np.random.default_rng(4)), window=5, backend="numpy32")
    est = FrictionEstimator(K=20)
    for x, u, xo in samples(6):
        look.update(x, u, xo)
        est.update_from(look)
    mu = look.bank.mu[look.best_k(20)]
    assert est.mu_std == pytest.approx(np.std(mu), rel=1e-12, abs=1e-15)
    est1 = FrictionEstimator(K=1)
    est1.update_from(look)
    assert est1.mu_std == 0.0


# -- the local fit ---------------------------------------------------------------------------------
def run_fit(data, n=3000, seed=5):
    from llampc.adaptation.fit import WindowFit

    bounds = BankBounds(prior="paper")
    look = LookBack(sample_bank(n, bounds, np.random.default_rng(seed)), window=10, backend="numpy32")
    fit = WindowFit(RefineSettings(enabled=True), bounds.box(), look.bank.consts, look.weights, 0.02)
    mus = []
    for k, (x, u, xo) in enumerate(data):
        if k < fit.settings.warmup:
            assert not fit.ready
        look.update(x, u, xo)
        post = fit.observe(look, x, u, xo)
        mus.append(np.nan if post is None else post.mu)
    return fit, np.array(mus)


def test_fit_finds_the_friction_the_window_argmin_misses():
    true = ORCA.scaled(Df=0.8, Dr=0.8)
    fit, mus = run_fit(samples(200, true=true.theta))
    assert np.all(np.isnan(mus[:9])) and np.all(np.isfinite(mus[10:]))
    assert abs(mus[-1] - true.mu) < 0.01 and fit.posterior.mu_std < 0.05 and fit.ready
    np.testing.assert_allclose(fit.posterior.theta, true.theta, rtol=0.05)


def test_fit_follows_a_sudden_drop_and_is_deterministic():
    a, b = ORCA.scaled(Df=0.8, Dr=0.8), ORCA.scaled(Df=0.5, Dr=0.5)
    data = samples(260, true=a.theta, switch=(200, b.theta))
    fit, mus = run_fit(data)
    assert fit.changes == 1 and abs(mus[199] - a.mu) < 0.01
    # detected at once; Df, Dr alone follow within the hold (the full fit then drifts a little on this
    # open-loop excitation: 0.4 against 0.455 at the end)
    assert abs(mus[225] - b.mu) < 0.03 and abs(mus[-1] - b.mu) < 0.08
    fit2, mus2 = run_fit(data)
    np.testing.assert_array_equal(mus, mus2)
    fit.reset()
    assert fit.posterior is None and fit.log_theta is None


def test_fit_keeps_the_shape_during_the_hold_whatever_the_bank_selects():
    from llampc.adaptation.fit import WindowFit

    a, b = ORCA.scaled(Df=0.8, Dr=0.8), ORCA.scaled(Df=0.5, Dr=0.5)
    data = samples(222, true=a.theta, switch=(200, b.theta))  # the hold: 25 samples
    bounds = BankBounds(prior="paper")
    fit = WindowFit(RefineSettings(enabled=True), bounds.box(), ORCA.fixed, np.ones(6), 0.02)
    wrong = ORCA.scaled(Bf=2.0, Br=2.0, Cf=0.5, Cr=0.5, Df=0.5, Dr=0.5).theta  # a valley model
    shapes, before = [], None
    for k, (x, u, xo) in enumerate(data):
        fit.add(x, u, xo)
        post = fit.step(a.theta if k < 200 else wrong)  # after the drop the bank proposes a valley model
        before = fit.changes if k == 199 else before
        if k >= 200 and fit.changes > before:
            shapes.append(post.theta[[0, 1, 2, 3, 6, 7]])
    assert len(shapes) > 15
    for sh in shapes[1:]:  # the hold fits Df, Dr alone: no restart at the valley model
        np.testing.assert_array_equal(sh, shapes[0])
    assert abs(post.mu - b.mu) < 0.05


def test_fit_steps_every_lm_every_samples_once_trusted():
    from llampc.adaptation.fit import WindowFit

    true = ORCA.scaled(Df=0.8, Dr=0.8)
    data = samples(200, true=true.theta)
    bounds = BankBounds(prior="paper")
    look = LookBack(sample_bank(3000, bounds, np.random.default_rng(5)), window=10, backend="numpy32")
    fits = {k: WindowFit(RefineSettings(enabled=True, lm_every=k), bounds.box(), look.bank.consts, look.weights, 0.02)
            for k in (1, 3)}
    moves = {1: 0, 3: 0}
    for x, u, xo in data:
        look.update(x, u, xo)
        for k, fit in fits.items():
            before, was_ready = fit.posterior, fit.ready
            post = fit.observe(look, x, u, xo)
            moves[k] += bool(was_ready and post is not before)
    trusted = sum(1 for _ in data) - 60  # trusted from about sample 40-60 on
    assert moves[1] > trusted and moves[3] < 0.5 * moves[1]
    for fit in fits.values():
        assert abs(fit.posterior.mu - true.mu) < 0.01 and fit.ready


def test_fit_detects_changes_only_once_trusted():
    """A change before the estimate was first trusted is no change of a learned shape: the fit goes on
    fitting all eight parameters (trusted at once, the same data trigger a detection)."""
    from llampc.adaptation.fit import WindowFit

    a, b = ORCA.scaled(Df=0.8, Dr=0.8), ORCA.scaled(Df=0.5, Dr=0.5)
    data = samples(150, true=a.theta, switch=(15, b.theta))
    bounds = BankBounds(prior="paper")
    changes = {}
    for name, kw in (("default", {}), ("trusted at once", {"warmup": 0, "trust": 1e9})):
        look = LookBack(sample_bank(3000, bounds, np.random.default_rng(5)), window=10, backend="numpy32")
        fit = WindowFit(RefineSettings(enabled=True, **kw), bounds.box(), look.bank.consts, look.weights, 0.02)
        trusted_at = None
        for k, (x, u, xo) in enumerate(data):
            look.update(x, u, xo)
            fit.observe(look, x, u, xo)
            trusted_at = k if trusted_at is None and fit.ready else trusted_at
        changes[name] = fit.changes
        assert trusted_at is not None and abs(fit.posterior.mu - b.mu) < 0.02
    assert changes == {"default": 0, "trusted at once": 1}
