import numpy as np
import pytest

from llampc.adaptation import BankBounds, ModelBank, sample_bank
from llampc.errors import ConfigError, LlampcInputError
from llampc.settings import from_mapping
from llampc.vehicle import MODELS, ORCA, THETA_NAMES


def test_samples_lie_in_relative_bounds_and_fill_them():
    b = BankBounds.uniform((0.3, 1.3), 0.2)
    bank = sample_bank(50000, b, np.random.default_rng(0))
    lo, hi = b.box()
    assert bank.theta.shape == (50000, 8) and np.all(bank.theta >= lo) and np.all(bank.theta <= hi)
    # uniform and independent per parameter: mean in the middle, corner fraction ~ product
    np.testing.assert_allclose(bank.theta.mean(0), (lo + hi) / 2, rtol=0.01)
    u = (bank.theta - lo) / (hi - lo)
    assert abs(np.mean((u[:, 4] < 0.5) & (u[:, 0] < 0.5)) - 0.25) < 0.01
    np.testing.assert_allclose(lo[4:6], [0.3 * ORCA.Df, 0.3 * ORCA.Dr])


def test_absolute_bounds():
    b = BankBounds(mode="absolute", **{n: (1.0 + i, 1.5 + i) for i, n in enumerate(THETA_NAMES)})
    bank = sample_bank(1000, b, np.random.default_rng(1))
    assert np.all(bank.theta >= np.arange(8) + 1.0) and np.all(bank.theta <= np.arange(8) + 1.5)


def test_default_bounds_contain_the_scenario_truths_with_margin():
    b = BankBounds()
    truths = np.array([ORCA.scaled(Df=s, Dr=s).theta for s in np.linspace(0.4, 1.2, 9)])
    assert b.contains(truths).all()
    assert not b.contains(ORCA.scaled(Df=0.25, Dr=0.25).theta)


def test_same_seed_same_bank_other_seed_other_bank():
    a = sample_bank(100, None, np.random.default_rng(7))
    b = sample_bank(100, None, np.random.default_rng(7))
    c = sample_bank(100, None, np.random.default_rng(8))
    np.testing.assert_array_equal(a.theta, b.theta)
    assert not np.allclose(a.theta, c.theta)


def test_mixed_structures_and_include():
    bank = sample_bank(10, None, np.random.default_rng(0), structures=("dynamic", "kinematic"), include=ORCA.theta)
    assert bank.structures == ("dynamic", "kinematic")
    np.testing.assert_array_equal(bank.structure, [0] * 5 + [1] * 5)
    np.testing.assert_array_equal(bank.theta[0], ORCA.theta)
    assert bank.structure_name(7) == "kinematic" and bank.params(0).Df == ORCA.Df
    frac = sample_bank(7, None, np.random.default_rng(0), structures={"dynamic": 0.75, "kinematic": 0.25})
    assert np.bincount(frac.structure).tolist() == [5, 2]
    assert set(MODELS) >= set(frac.structures)


def test_n_one_and_one_million():
    assert sample_bank(1, None, np.random.default_rng(0)).n == 1
    big = sample_bank(10**6, None, np.random.default_rng(0))
    assert big.theta.shape == (10**6, 8) and big.mu.shape == (10**6,)


def test_bank_mu_is_friction_coefficient():
    bank = ModelBank(np.array([ORCA.theta, ORCA.scaled(Df=0.5, Dr=0.5).theta]), 0)
    np.testing.assert_allclose(bank.mu, [ORCA.mu, 0.5 * ORCA.mu])


def test_bank_is_read_only():
    bank = sample_bank(3, None, np.random.default_rng(0))
    with pytest.raises(ValueError):
        bank.theta[0, 0] = 1.0


@pytest.mark.parametrize("kw, match", [
    (dict(Df=(1.2, 0.8)), "lo <= hi"),
    (dict(Bf=(0.0, 1.0)), "lo must be > 0"),
    (dict(Cr0=(-0.1, 1.0)), ">= 0"),
    (dict(mode="percent"), "must be one of"),
    (dict(Dr=(0.5, float("inf"))), "finite"),
])
def test_bounds_validation(kw, match):
    with pytest.raises(ConfigError if "lo must" not in match else LlampcInputError, match=match):
        BankBounds(**kw)


def test_bounds_from_toml_mapping():
    b = from_mapping(BankBounds, {"Df": [0.4, 1.1], "mode": "relative"}, where="[bank]")
    assert b.Df == (0.4, 1.1)
    with pytest.raises(ConfigError, match="did you mean 'Df'"):
        from_mapping(BankBounds, {"Dff": [0.4, 1.1]}, where="[bank]")


@pytest.mark.parametrize("args", [(0, None, np.random.default_rng(0)), (5, None, None), (2.5, None, np.random.default_rng(0))])
def test_sample_bank_rejects_bad_arguments(args):
    with pytest.raises(LlampcInputError):
        sample_bank(*args)


def test_model_bank_rejects_bad_arrays():
    with pytest.raises(LlampcInputError, match="row 1 is not finite"):
        ModelBank(np.array([ORCA.theta, ORCA.theta * np.nan]), 0)
    with pytest.raises(LlampcInputError, match="shape"):
        ModelBank(np.ones((3, 7)), 0)
    with pytest.raises(LlampcInputError, match="unknown model structure"):
        ModelBank(np.ones((3, 8)), 0, ("dynamc",))
    with pytest.raises(LlampcInputError, match="index"):
        ModelBank(np.ones((3, 8)), [0, 1, 0])


def test_bounds_structures_choose_the_bank_structures():
    b = from_mapping(BankBounds, {"structures": {"dynamic": 0.5, "ellipse": 0.5}}, where="[bank]")
    bank = sample_bank(10, b, np.random.default_rng(0))
    assert bank.structures == ("dynamic", "ellipse") and list(bank.structure) == [0] * 5 + [1] * 5
    # the default is the dynamic bank, drawn exactly as before the option
    a, c = (sample_bank(50, bb, np.random.default_rng(3)) for bb in (BankBounds(), None))
    d = sample_bank(50, None, np.random.default_rng(3), structures=("dynamic",))
    assert a.structures == c.structures == d.structures == ("dynamic",)
    np.testing.assert_array_equal(a.theta, d.theta)
    for bad in ({"bicycle": 1.0}, {"dynamic": -1.0}, {}):
        with pytest.raises(LlampcInputError, match="structures"):
            from_mapping(BankBounds, {"structures": bad}, where="[bank]")
