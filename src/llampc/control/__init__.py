"""Control: the NMPC (one CasADi solver, model parameters as parameters) and the controllers."""

from .models import PredictionModel
from .mpc import NMPC, Boundary, MPCResult, MPCSettings

__all__ = [
    "PredictionModel",
    "NMPC", "Boundary", "MPCResult", "MPCSettings",
]
