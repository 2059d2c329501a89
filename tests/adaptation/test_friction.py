import numpy as np
import pytest

from llampc.adaptation import DEFAULT_GAMMA, FrictionEstimator, LookBack, ModelBank
from llampc.errors import LlampcInputError
from llampc.vehicle import ORCA


def test_stays_mu0_until_first_selection_then_follows_the_recurrence():
    est = FrictionEstimator(gamma=0.25, mu0=1.0)
    assert est.update(None) == 1.0 and est.update(float("nan")) == 1.0
    mu_bar = [0.9, 0.6, 0.6, 0.55]
    ref = 1.0
    for m in mu_bar:
        ref = 0.25 * m + 0.75 * ref
        assert est.update(m) == pytest.approx(ref, abs=1e-15)
    # constant input: closed form mu_k = c + (mu0 - c)(1 - gamma)^k
    est = FrictionEstimator(gamma=0.3, mu0=1.0)
    for _ in range(12):
        est.update(0.5)
    assert est.mu == pytest.approx(0.5 + 0.5 * 0.7**12, rel=1e-12)
    est.reset()
    assert est.mu == 1.0 and est.mu_bar is None and 0 < DEFAULT_GAMMA <= 1


def test_update_from_lookback_mean_of_k_best():
    scales = np.array([1.0, 0.8, 0.6, 0.5])
    bank = ModelBank(np.array([ORCA.scaled(Df=s, Dr=s).theta for s in scales]), 0)
    look = LookBack(bank, window=1, backend="numpy64")

    class Fixed:  # errors rank models 2 < 1 < 3 < 0
        dtype, name, weights = np.dtype(np.float64), "fixed", np.ones(6)

        def step(self, *a, out=None):
            out[...] = [4.0, 2.0, 1.0, 3.0]
            return out

    look.kernel = Fixed()
    est1, est2 = FrictionEstimator(gamma=1.0, K=1), FrictionEstimator(gamma=1.0, K=2)
    assert est1.update_from(look) == 1.0  # not ready: mu0
    look.update(np.zeros(6), np.zeros(2), np.zeros(6))
    assert est1.update_from(look) == pytest.approx(0.6 * ORCA.mu)
    assert est2.update_from(look) == pytest.approx(0.7 * ORCA.mu)


@pytest.mark.parametrize("kw", [dict(gamma=0.0), dict(gamma=1.5), dict(mu0=-1.0), dict(K=0), dict(mu0=float("inf"))])
def test_rejects_bad_settings(kw):
    with pytest.raises(LlampcInputError):
        FrictionEstimator(**kw)


@pytest.mark.parametrize("K", [1, 2, 7, 8, 100, 129, 1000])
def test_update_from_gives_np_mean_bit_for_bit(K):
    """The estimate is the mean mu of the K best models, computed as np.mean computes it."""
    from llampc.adaptation import sample_bank

    bank = sample_bank(3000, None, np.random.default_rng(K))
    look = LookBack(bank, window=2)
    rng = np.random.default_rng(0)
    est = FrictionEstimator(gamma=1.0, K=K)  # no smoothing: mu is mu_bar
    for _ in range(6):
        x = np.r_[0, 0, rng.uniform(-3, 3), rng.uniform(0.5, 3), rng.normal(0, 0.2, 2)]
        u = np.r_[rng.uniform(-0.1, 1), rng.uniform(-0.3, 0.3)]
        look.update(x, u, x + rng.normal(0, 0.01, 6))
        if look.ready:
            idx = look.best_k(K)
            assert est.update_from(look) == float(np.mean(bank.mu[idx]))
