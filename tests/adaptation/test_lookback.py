import numpy as np
import pytest

from llampc.adaptation import (
    DEFAULT_WEIGHTS,
    DEFAULT_WINDOW,
    FrictionEstimator,
    LookBack,
    LookBackSettings,
    ModelBank,
    c_available,
    make_kernel,
    sample_bank,
)
from llampc.errors import ConfigError, LlampcInputError
from llampc.experiments.runner import validate_tables
from llampc.vehicle import ORCA, G, get_model, rk4

needs_c = pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")
F = get_model("dynamic").numpy


class ScriptedKernel:
    """Stands in for a bank kernel: returns pre-drawn error rows (incl. NaN/inf) in order."""

    def __init__(self, rows):
        self.rows, self.i = rows, 0
        self.dtype = rows.dtype
        self.name = "scripted"
        self.weights = np.ones(6)

    def step(self, x_prev, u_prev, x_obs, dt, out=None):
        out[...] = self.rows[self.i]
        self.i += 1
        return out


def drive(theta_true, steps, substeps=10, seed=0):
    """Samples (x_prev, u, x_obs) of the true plant under sinusoidal racing inputs."""
    rng = np.random.default_rng(seed)
    x = np.array([0.5, -1.0, 0.3, 1.5, 0.0, 0.0])
    out = []
    for k in range(steps):
        u = np.array([0.6 + 0.2 * np.sin(0.1 * k), 0.25 * np.sin(0.2 * k + rng.uniform(0, 0.1))])
        xn = rk4(F, x, u, theta_true, ORCA.fixed, 0.02, substeps)
        out.append((x, u, xn))
        x = xn
    return out


@pytest.mark.parametrize("backend, substeps", [("numpy64", 1), pytest.param("c", 10, marks=needs_c),
                                               ("numpy32", 10)])
def test_selection_recovers_true_parameters_exactly(backend, substeps):
    rng = np.random.default_rng(3)
    true = ORCA.scaled(Df=0.62, Dr=0.58, Bf=1.1).theta
    bank = sample_bank(500, None, rng)
    j_true = 137
    theta = bank.theta.copy()
    theta[j_true] = true
    bank = ModelBank(theta, 0)
    look = LookBack(bank, window=5, backend=backend)
    picks = [look.update(*s) for s in drive(true, 30, substeps)]
    assert picks[:4] == [None] * 4  # k < W: no selection
    assert all(p == j_true for p in picks[4:])
    assert look.best_k(3)[0] == j_true
    est = FrictionEstimator(gamma=1.0)
    assert est.update_from(look) == pytest.approx((true[4] + true[5]) / (ORCA.m * G), abs=1e-12)


@pytest.mark.parametrize("window, steps", [(1, 6), (3, 17), (7, 40)])
def test_window_bookkeeping_equals_brute_force(window, steps):
    rng = np.random.default_rng(window)
    n = 50
    rows = rng.exponential(1.0, (steps, n)).astype(np.float32)
    rows[rng.random((steps, n)) < 0.03] = np.nan
    rows[rng.random((steps, n)) < 0.02] = np.inf
    rows[5, :] = np.nan  # a step where every model is bad
    look = LookBack(sample_bank(n, None, rng), window=window, backend="numpy32", resync_every=5)
    look.kernel = ScriptedKernel(rows)
    z = np.zeros(6)
    for k in range(steps):
        best = look.update(z, np.zeros(2), z)
        w = rows[max(0, k + 1 - window): k + 1].astype(np.float64)
        excluded = ~np.all(np.isfinite(w), axis=0)
        ref = np.where(excluded, np.inf, np.where(np.isfinite(w), w, 0).sum(0))
        if k + 1 < window:
            assert best is None
            continue
        np.testing.assert_allclose(look.window_errors, ref, rtol=1e-12, atol=0)
        if np.all(excluded):
            assert best is None
        else:
            assert best == int(np.argmin(ref)) and not excluded[best]  # NaN/inf models never win
            order = np.lexsort((np.arange(n), ref))
            expect = [j for j in order[:4] if np.isfinite(ref[j])]
            np.testing.assert_array_equal(look.best_k(4), expect)


@pytest.mark.parametrize("backend", ["numpy32", pytest.param("c", marks=needs_c)])
def test_recent_errors_are_the_sum_of_the_last_m_samples(backend):
    rng = np.random.default_rng(5)
    n, W, steps = 40, 6, 15
    rows = rng.exponential(1.0, (steps, n)).astype(np.float32)
    rows[9, 3] = np.inf  # model 3 diverged once: out of every short window that holds step 9
    look = LookBack(sample_bank(n, None, rng), window=W, backend="numpy32")
    look.kernel = ScriptedKernel(rows)
    look._c_topk = backend == "c"  # the compiled top-K, as with the C kernel
    z = np.zeros(6)
    assert look.recent_best_k(3, 2).size == 0  # no sample yet
    for k in range(steps):
        look.update(z, np.zeros(2), z)
        for m in (1, 2, 5, W + 3):
            ref = rows[max(0, k + 1 - min(m, W)): k + 1].astype(np.float64).sum(0)
            np.testing.assert_allclose(look.recent_errors(m), ref, rtol=1e-12)
            order = [j for j in np.lexsort((np.arange(n), ref)) if np.isfinite(ref[j])][:4]
            np.testing.assert_array_equal(look.recent_best_k(4, m), order)
    with pytest.raises(LlampcInputError):
        look.recent_errors(0)


def test_nan_model_is_excluded_while_in_window_then_returns():
    n, W = 4, 3
    rows = np.ones((8, n), np.float32)
    rows[:, 2] = 0.1  # model 2 is best ...
    rows[3, 2] = np.nan  # ... except for one NaN error at step 3
    look = LookBack(sample_bank(n, None, np.random.default_rng(0)), window=W, backend="numpy32")
    look.kernel = ScriptedKernel(rows)
    z = np.zeros(6)
    picks = [look.update(z, np.zeros(2), z) for _ in range(8)]
    assert picks == [None, None, 2, 0, 0, 0, 2, 2]


def test_non_finite_samples_are_rejected_and_flagged():
    true = ORCA.theta
    bank = ModelBank(np.vstack([sample_bank(20, None, np.random.default_rng(1)).theta, true]), 0)
    look = LookBack(bank, window=3, backend="numpy64")
    samples = drive(true, 6, substeps=1)
    for s in samples[:3]:
        look.update(*s)
    before = look.window_errors.copy()
    bad_x = samples[3][2].copy()
    bad_x[4] = np.nan
    assert look.update(samples[3][0], samples[3][1], bad_x) == 20
    assert look.last_rejected and look.n_rejected == 1 and look.count == 3
    np.testing.assert_array_equal(look.window_errors, before)  # nothing was added
    assert look.update(samples[3][0], np.array([np.inf, 0.0]), samples[3][2]) == 20 and look.n_rejected == 2
    assert look.update(*samples[3]) == 20 and not look.last_rejected and look.count == 4


@pytest.mark.parametrize("n", [1, 10**6])
def test_bank_sizes_one_and_one_million(n):
    bank = sample_bank(n, None, np.random.default_rng(0))
    look = LookBack(bank, window=1)
    s = drive(ORCA.theta, 1)[0]
    j = look.update(*s)
    assert 0 <= j < n and np.isfinite(look.window_errors).all()


def test_same_seed_same_selection():
    picks = []
    for _ in range(2):
        look = LookBack(sample_bank(300, None, np.random.default_rng(11)), window=4)
        picks.append([look.update(*s) for s in drive(ORCA.scaled(Df=0.7, Dr=0.7).theta, 12)])
    assert picks[0] == picks[1]


def test_mixed_structures_pick_the_right_structure():
    # plant = kinematic model with the bank's parameters: a kinematic model must win
    bank = sample_bank(40, None, np.random.default_rng(4), structures=("dynamic", "kinematic"))
    j_kin = 33
    fk = get_model("kinematic").numpy
    x, samples = np.array([0, 0, 0, 1.2, 0, 0.0]), []
    for k in range(8):
        u = np.array([0.5, 0.2 * np.sin(0.3 * k)])
        xn = rk4(fk, x, u, bank.theta[j_kin], bank.consts, 0.02)
        samples.append((x, u, xn))
        x = xn
    look = LookBack(bank, window=4, weights=np.ones(6))
    picks = [look.update(*s) for s in samples]
    assert picks[3:] == [j_kin] * 5 and bank.structure_name(j_kin) == "kinematic"


def test_lookback_input_errors():
    bank = sample_bank(5, None, np.random.default_rng(0))
    with pytest.raises(LlampcInputError, match="window"):
        LookBack(bank, window=0)
    with pytest.raises(LlampcInputError, match="ModelBank"):
        LookBack(bank.theta)
    look = LookBack(bank, weights=DEFAULT_WEIGHTS)
    with pytest.raises(LlampcInputError, match="x_prev"):
        look.update(np.zeros(4), np.zeros(2), np.zeros(6))
    for bad in (0, 2.0, True):
        with pytest.raises(LlampcInputError, match=f"k = {bad!r}: must be an integer >= 1"):
            look.best_k(bad)
    assert look.best_k(np.int64(3)).size == 0  # not ready yet (a numpy integer is an integer)


@pytest.mark.parametrize("option, value, phrase", [
    ("window", 0, "window = 0: must be an integer >= 1"),
    ("window", 2.5, "window = 2.5: must be an integer >= 1"),
    ("window", True, "window = True: must be an integer"),
    ("weights", (1, 1, 1), "weights = (1, 1, 1): must be 6 finite weights"),
    ("weights", np.zeros(6), "not all 0"),
    ("weights", "abcdef", "weights = 'abcdef'"),
    ("backend", "cuda", "backend = 'cuda': must be one of"),
    ("dt", 0.0, "dt = 0.0: must be > 0"),
    ("dt", float("nan"), "dt = nan: must be finite"),
    ("dt", "0.02", "dt = '0.02': has the wrong type (str)"),
    ("substeps", 0, "substeps = 0: must be an integer in [1, 1000]"),
    ("threads", 1.0, "threads = 1.0: must be an integer in [1, 1024]"),
    ("resync_every", -1, "resync_every = -1: must be an integer >= 1"),
    ("prepare_ahead", 1, "prepare_ahead = 1: must be true, false or 'auto'"),
    ("drop_samples", -1, "drop_samples = -1: must be an integer >= 0"),
    ("drop_threshold", 0.0, "drop_threshold = 0.0: must be in (0.0, 10.0]"),
    ("drop_z", -1.0, "drop_z = -1.0: must be in [0.0, 100.0]"),
    ("drop_hold", 0, "drop_hold = 0: must be an integer >= 1"),
    ("model_mean", "median", "model_mean = 'median': must be one of 'geometric', 'arithmetic'"),
    ("mu_mean", "median", "mu_mean = 'median': must be one of 'geometric', 'arithmetic'"),
])
def test_lookback_options_are_checked_by_its_settings(option, value, phrase):
    bank = sample_bank(5, None, np.random.default_rng(0))
    for make in (lambda: LookBack(bank, **{option: value}), lambda: LookBackSettings(**{option: value})):
        with pytest.raises(ConfigError) as e:
            make()
        assert phrase in str(e.value) and "\n" not in str(e.value)


def test_lookback_settings_are_its_options():
    bank = sample_bank(5, None, np.random.default_rng(0))
    s = LookBackSettings(window=3, weights=np.array([0, 0, 1, 1, 1, 0.5]), backend="numpy64", threads=1,
                         prepare_ahead=False)
    assert s.weights == (0.0, 0.0, 1.0, 1.0, 1.0, 0.5)  # any sequence of 6 numbers: stored as floats
    look = LookBack.from_settings(bank, s)
    assert look.settings == s and look.window == 3 and look.backend_name == "numpy-float64"
    np.testing.assert_array_equal(look.weights, s.weights)
    assert not look.prepare_ahead
    default = LookBack(bank)
    assert default.settings == LookBackSettings()  # LookBack's defaults are the settings' defaults
    assert default.window == DEFAULT_WINDOW and default.settings.weights == DEFAULT_WEIGHTS


def test_lookback_table_keys_and_errors():
    # a race's [lookback] table: every option but the top-level window, dt and backend
    validate_tables({"lookback": {"weights": [1, 1, 1, 1, 1, 2], "substeps": 2, "threads": 1,
                                  "resync_every": 10, "prepare_ahead": "auto"}})
    with pytest.raises(ConfigError, match=r"unknown key 'windw'; known keys: weights, substeps, threads, "
                                          r"resync_every, prepare_ahead, drop_samples, drop_threshold, drop_z, "
                                          r"drop_hold, drop_noise_samples, drop_noise_k, drop_noise_h, drop_release, "
                                          r"drop_residual_h, drop_residual_k, drop_residual_load, drop_residual_step, "
                                          r"model_mean, mu_mean, mu_family, mu_memory, mu_gate, "
                                          r"mu_warmup, mu_gamma, mu_gamma_drop, model_friction, mu_correct, "
                                          r"mu_correct_samples, mu_correct_iters, mu_correct_noisy, mu_correct_jit$"):
        validate_tables({"lookback": {"windw": 3}})
    for key, top in (("window", "window"), ("dt", "dt"), ("backend", "bank_backend")):
        with pytest.raises(ConfigError, match=f"set the top-level '{top}' instead"):
            validate_tables({"lookback": {key: 3}})
    with pytest.raises(ConfigError, match=r"\[lookback\]\.threads = True: expected int, got bool"):
        validate_tables({"lookback": {"threads": True}})
    with pytest.raises(ConfigError, match=r"\[lookback\]: LookBackSettings\.substeps = 0: must be an integer"):
        validate_tables({"lookback": {"substeps": 0}})


def test_defaults_track_a_sudden_friction_drop_within_0p05():
    # the study's scenario, shortened: grip 1.0 for 2 s, drop to 0.6 over 0.2 s, then -2 %/s
    def grip(t):
        return 1.0 if t < 2.0 else (1.0 - 2.0 * (t - 2.0) if t < 2.2 else 0.6 - 0.02 * (t - 2.2))

    look = LookBack(sample_bank(20000, None, np.random.default_rng(0)))
    est = FrictionEstimator()
    x = np.array([0, 0, 0, 1.0, 0, 0])
    errs = {}
    for k in range(136):
        t = 0.02 * k
        u = np.array([0.55 + 0.25 * np.sin(2 * np.pi * 0.3 * t + 1.0),
                      (0.2 + 0.1 * np.sin(2 * np.pi * 0.13 * t)) * np.sin(2 * np.pi * 0.7 * t)])
        xn = rk4(F, x, u, ORCA.scaled(Df=grip(t), Dr=grip(t)).theta, ORCA.fixed, 0.02, 10)
        look.update(x, u, xn)
        mu = est.update_from(look)
        errs[k + 1] = abs(mu - ORCA.mu * grip(t + 0.02))
        x = xn
    assert errs[5] == pytest.approx(1.0 - ORCA.mu)  # mu0 until W samples
    assert errs[135] < 0.05  # 0.5 s after the drop ended
    assert np.mean([errs[k] for k in range(25, 100)]) < 0.05  # 0.5-2 s (single open-loop steps reach ~0.1)


@pytest.mark.skipif(not c_available(), reason="compiled bank kernel not built")
@pytest.mark.parametrize("threads", [1, 2])
def test_fused_c_window_equals_the_numpy_bookkeeping(threads):
    # the compiled one-pass window (errors + sum + non-finite counts + argmin) against the numpy path
    # on the same kernel, with a diverging model (NaN/inf errors) entering and leaving the window
    rng = np.random.default_rng(11)
    bank = sample_bank(2600, None, rng)  # > 2 chunks: threads, the tail chunk and the tie rule across chunks
    theta = bank.theta.copy()
    theta[[5, 2000]] = theta[[1234, 1234]]  # exact ties with a model in another chunk
    theta[77, 4] = 1e20  # a huge (float32-representable) D_f: its float32 errors overflow to inf
    bank = ModelBank(theta, bank.structure, bank.structures, bank.consts)
    fused = LookBack(bank, window=3, backend="c", threads=threads, resync_every=7)
    # the numpy bookkeeping (a float32 kernel without the one-pass window) on the C kernel's errors
    plain = LookBack(bank, window=3, backend="numpy32", threads=threads, resync_every=7)
    plain.kernel = make_kernel(bank, DEFAULT_WEIGHTS, "c", threads=threads)
    assert fused.can_prepare and not plain.can_prepare  # only the first one uses the C kernel's window pass
    x = np.array([0.0, 0.0, 0.3, 1.5, 0.05, 0.8])
    for i in range(20):
        u = np.array([0.5, 0.2 * np.sin(i)])
        xo = rk4(get_model("dynamic").numpy, x, u, bank.theta[1234], bank.consts, 0.02, 1)
        assert fused.update(x, u, xo) == plain.update(x, u, xo)
        assert fused.window_errors.tobytes() == plain.window_errors.tobytes()  # sums and exclusions
        if fused.ready:
            np.testing.assert_array_equal(fused.best_k(50), plain.best_k(50))
        x = xo
    assert fused.best == 5 and np.isinf(fused.window_errors[77])


def _valley_bank(n=41):
    """Models along the valley ``Bf Cf Df = nominal``: ``Bf, Cf`` spread +-10 %, ``Df`` compensates."""
    g = np.linspace(0.9, 1.1, n)
    theta = np.tile(ORCA.theta, (n * n, 1))
    b, c = np.meshgrid(g, g[::-1])
    theta[:, 0] *= b.ravel()
    theta[:, 2] *= c.ravel()
    theta[:, 4] /= (b * c).ravel()
    theta[:, 6] *= np.linspace(0.5, 1.5, n * n)  # a resistance: averaged plainly
    return ModelBank(theta, 0)


@pytest.mark.parametrize("mean", ["geometric", "arithmetic"])
def test_mean_model_of_a_product_valley(mean):
    """The best models of a window lie along a product of the tyre factors (here ``Bf Cf Df``, the front
    cornering stiffness); the geometric mean stays on it, the arithmetic one leaves it with ``Df``
    too high (Jensen's inequality)."""
    bank = _valley_bank()
    look = LookBack(bank, window=3, backend="numpy64", model_mean=mean)
    assert look.mean_model(bank.n) is None  # before W samples
    for sample in drive(ORCA.theta, 3):
        look.update(*sample)
    theta = look.mean_model(bank.n)  # every model of the bank
    stiffness = theta[0] * theta[2] * theta[4] / (ORCA.Bf * ORCA.Cf * ORCA.Df)
    assert theta[6] == pytest.approx(bank.theta[:, 6].mean(), rel=1e-12)  # Cr0: arithmetic either way
    np.testing.assert_allclose(theta[[1, 3, 5, 7]], ORCA.theta[[1, 3, 5, 7]], rtol=1e-12)
    if mean == "geometric":
        assert stiffness == pytest.approx(1.0, abs=1e-12)
        assert theta[4] / ORCA.Df == pytest.approx(np.exp(-2 * np.log(np.linspace(0.9, 1.1, 41)).mean()), rel=1e-12)
    else:
        np.testing.assert_allclose(theta, bank.theta.mean(axis=0), rtol=1e-13)
        assert stiffness > 1.003  # off the valley
        assert theta[4] / ORCA.Df > 1.006  # E[1/B] E[1/C] over +-10 %


def test_mean_model_of_one_model_is_the_best_and_k_is_checked():
    bank = _valley_bank(5)
    look = LookBack(bank, window=2, backend="numpy64")
    for sample in drive(ORCA.theta, 2):
        look.update(*sample)
    np.testing.assert_array_equal(look.mean_model(1), bank.theta[look.best])
    theta = look.mean_model(4)
    best = bank.theta[look.best_k(4)]
    np.testing.assert_allclose(theta[:6], np.exp(np.log(best[:, :6]).mean(axis=0)), rtol=1e-14)
    with pytest.raises(LlampcInputError, match=r"^LookBack.mean_model: k = 0: must be an integer >= 1$"):
        look.mean_model(0)


def test_an_unknown_lookback_option_is_named():
    bank = sample_bank(5, None, np.random.default_rng(0))
    with pytest.raises(LlampcInputError, match="unknown option\\(s\\) 'mu_gama'; known: .*mu_gamma, "):
        LookBack(bank, mu_gama=0.1)
