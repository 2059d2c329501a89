"""Model bank, look-back selection, friction estimate and bank kernels (numpy, compiled C).

Typical use::

    rng = np.random.default_rng(0)
    bank = sample_bank(20000, BankBounds(), rng)
    look = LookBack(bank, window=10)             # backend "auto": C if compiled, else numpy32
    est = FrictionEstimator()
    j = look.update(x_prev, u_prev, x_obs)       # None during the first W steps
    mu = est.update_from(look)
"""

from .bank import MAX_BANK, BankBounds, ModelBank, sample_bank
from .friction import DEFAULT_GAMMA, FamilyFrictionEstimator, FrictionEstimator
from .kernels import (
    BACKENDS,
    BankKernel,
    CKernel,
    GroupedKernel,
    NumpyKernel,
    available_backends,
    c_available,
    c_build_info,
    make_kernel,
    resolve_backend,
)
from .lookback import DEFAULT_WEIGHTS, DEFAULT_WINDOW, LookBack, LookBackSettings

__all__ = [
    "MAX_BANK", "BankBounds", "ModelBank", "sample_bank", "DEFAULT_GAMMA", "FrictionEstimator", "FamilyFrictionEstimator",
    "BACKENDS", "BankKernel", "CKernel", "GroupedKernel", "NumpyKernel", "available_backends",
    "c_available", "c_build_info", "make_kernel", "resolve_backend", "DEFAULT_WEIGHTS",
    "DEFAULT_WINDOW", "LookBack", "LookBackSettings",
]
