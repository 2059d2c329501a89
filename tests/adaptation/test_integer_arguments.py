"""Integer arguments and settings: one check, ``settings.integer(lo, hi)``, everywhere."""

import numpy as np
import pytest

from llampc.adaptation import (
    FrictionEstimator,
    LookBack,
    LookBackSettings,
    c_available,
    sample_bank,
)
from llampc.adaptation.elm import ELMSettings
from llampc.adaptation.kernels import CKernel, NumpyKernel
from llampc.adaptation.kernels.interface import (
    PredictionKernel,
    WindowKernel,
    check_weights,
    weights_array,
)
from llampc.errors import ConfigError, LlampcInputError
from llampc.settings import check_value, from_mapping, integer


@pytest.mark.parametrize("value", [1, 7, np.int32(3), np.int64(10), np.uint8(1)])
def test_integer_accepts_python_and_numpy_integers_in_range(value):
    assert integer(1, 10)(value) is None


@pytest.mark.parametrize("value", [0, 11, True, False, 2.0, np.float64(3), "3", None, np.bool_(True)])
def test_integer_refuses_bools_floats_and_out_of_range(value):
    assert integer(1, 10)(value) == "must be an integer in [1, 10]"


def test_integer_bounds_are_optional():
    assert integer(1)(10**12) is None and integer(1)(0) == "must be an integer >= 1"
    assert integer(hi=5)(-3) is None and integer(hi=5)(6) == "must be an integer <= 5"
    assert integer()(-3) is None and integer()(1.5) == "must be an integer"


def test_check_value_names_the_argument_and_the_value():
    check_value("n", 3, integer(1))
    with pytest.raises(LlampcInputError, match=r"^n = 2\.5: must be an integer >= 1$"):
        check_value("n", 2.5, integer(1))


@pytest.mark.parametrize("make, phrase", [
    (lambda: sample_bank(0, None, np.random.default_rng(0)), "sample_bank: n = 0: must be an integer in [1, "),
    (lambda: sample_bank(True, None, np.random.default_rng(0)), "sample_bank: n = True"),
    (lambda: FrictionEstimator(K=0), "FrictionEstimator K = 0: must be an integer >= 1"),
    (lambda: FrictionEstimator(K=2.0), "FrictionEstimator K = 2.0"),
    (lambda: ELMSettings(n_hidden=True), "ELMSettings.n_hidden = True: must be an integer >= 1"),
    (lambda: ELMSettings(window=0), "ELMSettings.window = 0"),
])
def test_integer_arguments_are_refused_with_one_line(make, phrase):
    with pytest.raises(LlampcInputError) as e:
        make()
    assert phrase in str(e.value) and "\n" not in str(e.value)


def test_numpy_integers_are_accepted_as_counts():
    assert sample_bank(np.int64(4), None, np.random.default_rng(0)).n == 4
    assert FrictionEstimator(K=np.int32(5)).K == 5
    assert ELMSettings(n_hidden=np.int64(8)).n_hidden == 8
    assert LookBack(sample_bank(4, None, np.random.default_rng(0)), window=np.int64(2)).window == 2


def test_settings_refuse_an_excluded_key_as_unknown():
    with pytest.raises(ConfigError, match=r"unknown key 'window'; known keys: weights, "):
        from_mapping(LookBackSettings, {"window": 3}, exclude=("window", "dt", "backend"))
    assert from_mapping(LookBackSettings, {"window": 3}).window == 3


def test_weights_check_is_the_kernels_and_the_settings():
    assert check_weights((0, 0, 0, 1, 1, 0.01)) is None
    for bad in ((1, 1), (0,) * 6, (1, 1, 1, 1, 1, -1), (1, 1, 1, 1, 1, np.inf), [[1] * 3] * 2, "abcdef"):
        assert check_weights(bad) is not None
        with pytest.raises(LlampcInputError, match="weights = .*: must be 6 finite weights >= 0"):
            weights_array(bad)
        with pytest.raises(ConfigError, match="LookBackSettings.weights"):
            LookBackSettings(weights=bad)
    w = weights_array([1, 2, 3, 4, 5, 6])
    assert w.dtype == np.float64 and w.tolist() == [1, 2, 3, 4, 5, 6]


def test_the_backends_declare_their_optional_capabilities():
    bank = sample_bank(10, None, np.random.default_rng(0))
    numpy_kernel = NumpyKernel(bank.theta, "dynamic", bank.consts, np.ones(6))
    assert not isinstance(numpy_kernel, WindowKernel) and not isinstance(numpy_kernel, PredictionKernel)
    assert not LookBack(bank, backend="numpy32").can_prepare
    if c_available():
        c_kernel = CKernel(bank.theta, "dynamic", bank.consts, np.ones(6))
        assert isinstance(c_kernel, WindowKernel) and isinstance(c_kernel, PredictionKernel)
        assert LookBack(bank, backend="c").can_prepare
