"""Vehicle models: parameters, dynamics (numpy and CasADi from one definition), integrators."""

from .dynamics import (
    MODELS,
    ModelStructure,
    dynamic_bicycle,
    get_model,
    kinematic_bicycle,
)
from .integrators import rk4
from .params import (
    INPUT_NAMES,
    NTHETA,
    NU,
    NX,
    ORCA,
    ORCA_HALF_LENGTH,
    ORCA_HALF_WIDTH,
    ORCA_LIMITS,
    STATE_NAMES,
    THETA_NAMES,
    G,
    InputLimits,
    VehicleParams,
    friction_coefficient,
)

__all__ = [
    "G", "INPUT_NAMES", "NTHETA", "NU", "NX", "ORCA", "ORCA_HALF_LENGTH", "ORCA_HALF_WIDTH", "ORCA_LIMITS", "STATE_NAMES",
    "THETA_NAMES", "InputLimits", "VehicleParams", "friction_coefficient", "MODELS", "ModelStructure",
    "dynamic_bicycle", "kinematic_bicycle", "get_model", "rk4",
]
