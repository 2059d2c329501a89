"""The plant interface: what the race runner, the metrics, the Gymnasium env and the reproduction need
of a plant, so that the ORCA plant (:class:`~llampc.simulation.Simulator`) and the CommonRoad
multibody plant (:class:`~llampc.simulation.commonroad.CommonRoadPlant`) are interchangeable.

:data:`PLANTS` names the plants of ``llampc race --plant``; :func:`make_plant` builds one and
:func:`plant_vehicle` gives the vehicle preset (:mod:`llampc.vehicle.presets`) the controller uses
with it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import LlampcInputError

PLANTS = ("orca", "commonroad-mb")
"""Plants a race can drive: the 1:43 ORCA car (the controller's own model structure, integrated
accurately) and the CommonRoad multibody model of a full-size car (optional extra
``highfidelity``)."""

PLANT_VEHICLE = {"orca": "orca", "commonroad-mb": "fullsize"}
"""The vehicle preset the controller uses with each plant."""


@runtime_checkable
class Plant(Protocol):
    """A plant on a track under a friction schedule (the truth the controller never sees directly)."""

    dt: float
    """Control period [s]."""
    half_width: float
    """Half-width of the car body for the on-track test [m]."""

    def reset(self, x0, t0: float = 0.0, u0=None) -> np.ndarray:
        """Start from the observed state ``x0 = [x, y, psi, vx, vy, omega]``; returns it."""

    def step(self, u):
        """Apply the controller's command ``u = [d, delta]`` for one period: a ``StepResult``."""

    def clip(self, u) -> np.ndarray:
        """The command that would be applied for ``u`` (the car's limits)."""

    def true_theta(self) -> np.ndarray:
        """The bicycle parameters ``theta`` (8,) that best describe the plant for the next step."""

    def true_mu(self) -> float:
        """The plant's friction coefficient for the next step [-]."""

    def true_params(self):
        """:meth:`true_theta` as ``VehicleParams`` (what an Oracle controller plans with)."""

    @property
    def params(self):
        """The nominal bicycle parameters (geometry, mass, drive) the controller is built with."""

    @property
    def t(self) -> float:
        """Current time [s]."""

    @property
    def x(self) -> np.ndarray:
        """Current observed state ``(6,)``."""


def plant_vehicle(name: str):
    """The :class:`~llampc.vehicle.presets.VehiclePreset` the controller uses with plant ``name``."""
    from ..vehicle.presets import get_preset

    _check(name)
    return get_preset(PLANT_VEHICLE[name])


def _check(name: str) -> None:
    if name not in PLANTS:
        raise LlampcInputError(f"unknown plant {name!r}; known: {', '.join(PLANTS)}")


def make_plant(name: str, schedule=None, track=None, dt: float = 0.02, substeps: int = 10) -> Plant:
    """The plant ``name`` of :data:`PLANTS` with its vehicle preset's nominal car.

    ``commonroad-mb`` needs the optional extra (``pip install llampc[highfidelity]``): without it a
    clear :class:`~llampc.errors.LlampcInputError`."""
    vehicle = plant_vehicle(name)
    if name == "orca":
        from .plant import Simulator

        return Simulator(vehicle.params, vehicle.limits, schedule=schedule, track=track, dt=dt,
                         substeps=substeps, half_width=vehicle.half_width, half_length=vehicle.half_length)
    from .commonroad import CommonRoadPlant

    return CommonRoadPlant(schedule=schedule, track=track, dt=dt, substeps=substeps, vehicle=vehicle)
