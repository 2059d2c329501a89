"""Vehicle presets: the controller's car (bicycle parameters, actuator limits, body size) per plant.

``orca``: the 1:43 ORCA car (:data:`~llampc.vehicle.ORCA`), the default.

``fullsize``: a full-size car matching the ``commonroad-mb`` plant (CommonRoad vehicle 2, BMW 320i):
the same dynamic-bicycle structure with the input mapping of :mod:`llampc.simulation.commonroad`
(``d`` = fraction of the car's 11.5 m/s^2, ``delta`` = front-wheel angle). Its drive law
``(Cm1 - Cm2 vx) d - Cr0 - Cr2 vx^2`` is the bicycle's, fitted to the plant's straight-line runs:
the resistance to coasting (the multibody model has none), ``Cm1`` to its ABS-limited braking
(the plant's power limit above 7.3 m/s then makes the drive an overestimate at speed); the tyre parameters come from its
quasi-steady cornering; geometry and mass are the car's (the fit and its quality:
``benchmarks/fit_fullsize.py``, benchmarks/README.md). Its LLA bank holds the friction-ellipse
bicycle (structure ``ellipse``: it predicts the multibody car's one-step motion far better than
the plain bicycle, see benchmarks/README.md), ``Df, Dr`` in ``[0.3, 1.2]`` x nominal, the
other six within ``+-10 %``: in that structure the cornering stiffness does not move with the
friction, so the shape's prior can be narrow (with the plain bicycle, ``B`` must move as ``1 / f``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..errors import LlampcInputError
from .params import (
    ORCA,
    ORCA_HALF_LENGTH,
    ORCA_HALF_WIDTH,
    ORCA_LIMITS,
    InputLimits,
    VehicleParams,
)


@dataclass(frozen=True)
class VehiclePreset:
    """A car as the controller knows it."""

    name: str
    params: VehicleParams
    """Nominal bicycle parameters."""
    limits: InputLimits
    """Actuator limits of the commands ``[d, delta]``."""
    half_width: float
    """Half of the body's width [m] (on-track test, planner corridor)."""
    half_length: float
    """Half of the body's length [m] (on-track test: every corner of the body inside the borders)."""
    commonroad_vehicle: int = 0
    """CommonRoad parameter set the plant uses (0: none)."""
    bank_tires: tuple[float, float] = (0.3, 1.3)
    """Relative bounds of ``Df, Dr`` in the LLA bank."""
    bank_others: float = 0.1
    """Relative half-range of the other six parameters in the LLA bank."""
    bank_structure: str = "dynamic"
    """Model structure of the LLA bank (:data:`~llampc.vehicle.MODELS`)."""

    def bank_bounds(self):
        """The :class:`~llampc.adaptation.BankBounds` of this car's default bank prior."""
        from ..adaptation import BankBounds

        bounds = BankBounds.uniform(self.bank_tires, self.bank_others)
        if self.bank_structure == "dynamic":
            return bounds
        return dataclasses.replace(bounds, structures={self.bank_structure: 1.0})


FULLSIZE = VehicleParams(
    lf=1.156, lr=1.423, m=1093.3, Iz=1791.6,  # CommonRoad vehicle 2 (a, b, m, I_z)
    Cm1=10748.0, Cm2=0.0, Cr0=0.0, Cr2=0.0,  # fitted drive law: ABS braking, no resistance (coasting)
    Bf=19.19, Br=18.74, Cf=1.3507, Cr=1.3507, Df=6206.0, Dr=5041.0,  # cornering fit + tyre peaks
)
"""Nominal bicycle of the full-size car (``benchmarks/fit_fullsize.py``): the drive law and the axles'
cornering stiffness ``B C D`` are fitted to the plant; the shape ``C`` is the tyre's ``p_cy1`` and the
peaks ``D`` are its ``p_dy1`` times the static axle loads (the cornering ramps spin the car before
the fit can identify the peaks); ``B`` follows from the fitted stiffness. ``mu`` = 1.049."""

FULLSIZE_LIMITS = InputLimits(d_min=-0.6, d_max=1.0, delta_max=0.5, delta_rate_max=0.4)
"""Limits of the full-size car: ``d`` in ``[-0.6, 1]`` (of 11.5 m/s^2: braking up to 6.9 m/s^2, which
leaves the tyres lateral grip while braking into a turn: the bicycle knows no combined slip), the
front wheels within 0.5 rad (the car allows 1.066) at most 0.4 rad/s (the car's limit)."""

PRESETS = {
    "orca": VehiclePreset("orca", ORCA, ORCA_LIMITS, ORCA_HALF_WIDTH, ORCA_HALF_LENGTH),
    "fullsize": VehiclePreset("fullsize", FULLSIZE, FULLSIZE_LIMITS, 1.61 / 2, 4.508 / 2, commonroad_vehicle=2,
                              bank_tires=(0.3, 1.2), bank_others=0.1, bank_structure="ellipse"),
}
"""Vehicle presets by name."""


def get_preset(name: str) -> VehiclePreset:
    """The preset ``name`` of :data:`PRESETS` (a clear error listing the known ones otherwise)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise LlampcInputError(f"unknown vehicle preset {name!r}; known: {', '.join(PRESETS)}") from None
