"""Vehicle models: parameters, dynamics (numpy and CasADi from one definition), integrators."""

from .dynamics import MODELS, ModelStructure, dynamic_bicycle, get_model, kinematic_bicycle
from .integrators import INTEGRATORS, euler, rk4
from .params import (G, INPUT_NAMES, NTHETA, NU, NX, ORCA, ORCA_HALF_WIDTH, ORCA_LIMITS,
                     STATE_NAMES, THETA_NAMES, InputLimits, VehicleParams, friction_coefficient)

__all__ = [
    "G", "INPUT_NAMES", "NTHETA", "NU", "NX", "ORCA", "ORCA_HALF_WIDTH", "ORCA_LIMITS", "STATE_NAMES",
    "THETA_NAMES", "InputLimits", "VehicleParams", "friction_coefficient", "MODELS", "ModelStructure",
    "dynamic_bicycle", "kinematic_bicycle", "get_model", "INTEGRATORS", "euler", "rk4",
]
