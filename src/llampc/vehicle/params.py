"""Vehicle parameters: frozen dataclasses that hold scalars *or* arrays.

A :class:`VehicleParams` whose tire fields are arrays of shape ``(N,)`` describes a whole bank of
``N`` models; every function in :mod:`llampc.vehicle.dynamics` broadcasts over them, so a bank is
one vectorised call, never a list of ``N`` objects.

Units (SI throughout):

============  ==========  ===========================================================
field         unit        meaning
============  ==========  ===========================================================
lf, lr        m           distance from the centre of mass to the front / rear axle
m             kg          mass
Iz            kg m^2      yaw moment of inertia
Cm1           N           motor gain (force per unit PWM duty cycle at standstill)
Cm2           N s/m       motor back-EMF term (force reduction per m/s per unit duty)
Bf, Br        1/rad       Pacejka stiffness factors
Cf, Cr        -           Pacejka shape factors
Df, Dr        N           Pacejka peak lateral forces (per axle)
Cr0           N           rolling resistance
Cr2           N s^2/m^2   aerodynamic drag coefficient (the paper's ``C_d``)
============  ==========  ===========================================================

The adapted parameter vector is ``theta = [Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2]`` (order of the
paper, :data:`THETA_NAMES`).

Friction coefficient: ``mu = (Df + Dr) / (m g)``. The paper prints ``2 m g`` in the denominator;
since ``Df`` and ``Dr`` are the *per-axle* peak forces, their sum already carries the whole weight
of the car, so we divide by ``m g`` (nominal ORCA: 0.909).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

G = 9.81
"""Gravitational acceleration [m/s^2]."""

THETA_NAMES: tuple[str, ...] = ("Bf", "Br", "Cf", "Cr", "Df", "Dr", "Cr0", "Cr2")
"""Names of the adapted parameters, in the order of the parameter vector ``theta``."""

STATE_NAMES: tuple[str, ...] = ("x", "y", "psi", "vx", "vy", "omega")
"""State layout ``[x, y, psi, vx, vy, omega]`` (m, m, rad, m/s, m/s, rad/s)."""

INPUT_NAMES: tuple[str, ...] = ("d", "delta")
"""Input layout ``[d, delta]``: PWM duty cycle (-), steering angle (rad)."""

NX = len(STATE_NAMES)
NU = len(INPUT_NAMES)
NTHETA = len(THETA_NAMES)


def _as_param(value):
    arr = np.asarray(value, dtype=float)
    return float(arr) if arr.ndim == 0 else arr


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of a car (or, with array-valued tire fields, of a bank of cars).

    Geometry, mass and motor (``lf, lr, m, Iz, Cm1, Cm2``) are scalars; the adapted fields
    (``Bf ... Cr2``, see :data:`THETA_NAMES`) may be scalars or arrays of one common shape ``(N,)``.
    """

    lf: float = 0.029
    lr: float = 0.033
    m: float = 0.041
    Iz: float = 27.8e-6
    Cm1: float = 0.287
    Cm2: float = 0.0545
    Bf: float | np.ndarray = 2.579
    Br: float | np.ndarray = 3.3852
    Cf: float | np.ndarray = 1.2
    Cr: float | np.ndarray = 1.2691
    Df: float | np.ndarray = 0.192
    Dr: float | np.ndarray = 0.1737
    Cr0: float | np.ndarray = 0.0518
    Cr2: float | np.ndarray = 0.00035

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _as_param(getattr(self, f.name)))
        for name in ("lf", "lr", "m", "Iz", "Cm1"):
            v = getattr(self, name)
            if not (np.ndim(v) == 0 and np.isfinite(v) and v > 0):
                raise ValueError(f"VehicleParams.{name} must be a positive finite scalar, got {v!r}")
        shapes = {np.shape(getattr(self, n)) for n in THETA_NAMES} - {()}
        if len(shapes) > 1:
            raise ValueError(f"VehicleParams: tire/drag arrays have different shapes {sorted(shapes)}")

    # -- parameter vector -------------------------------------------------------------------
    @property
    def theta(self) -> np.ndarray:
        """The adapted parameters as an array of shape ``(..., 8)`` (order :data:`THETA_NAMES`)."""
        return np.stack(np.broadcast_arrays(*[np.asarray(getattr(self, n)) for n in THETA_NAMES]), axis=-1)

    def with_theta(self, theta) -> "VehicleParams":
        """A copy with the adapted parameters replaced by ``theta`` (shape ``(8,)`` or ``(N, 8)``)."""
        theta = np.asarray(theta, dtype=float)
        if theta.shape[-1] != NTHETA or theta.ndim > 2:
            raise ValueError(f"theta must have shape (8,) or (N, 8), got {theta.shape}")
        return dataclasses.replace(self, **{n: theta[..., i] for i, n in enumerate(THETA_NAMES)})

    def scaled(self, **factors) -> "VehicleParams":
        """A copy with fields multiplied by factors, e.g. ``p.scaled(Df=0.6, Dr=0.6)``."""
        unknown = set(factors) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise KeyError(f"unknown VehicleParams fields {sorted(unknown)}")
        return dataclasses.replace(self, **{k: getattr(self, k) * v for k, v in factors.items()})

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    @property
    def mu(self):
        """Friction coefficient ``(Df + Dr) / (m g)`` (scalar or array)."""
        return friction_coefficient(self.Df, self.Dr, self.m)

    @property
    def fixed(self) -> np.ndarray:
        """The non-adapted constants ``[lf, lr, m, Iz, Cm1, Cm2]``."""
        return np.array([self.lf, self.lr, self.m, self.Iz, self.Cm1, self.Cm2])


def friction_coefficient(Df, Dr, m: float):
    """``mu = (Df + Dr) / (m g)``; see the module docstring for why not ``2 m g``."""
    return (np.asarray(Df) + np.asarray(Dr)) / (m * G)


@dataclass(frozen=True)
class InputLimits:
    """Actuator limits of the car."""

    d_min: float = -0.1
    """Lowest PWM duty cycle (-); negative values brake."""
    d_max: float = 1.0
    """Highest PWM duty cycle (-)."""
    delta_max: float = 0.35
    """Steering bound |delta| <= delta_max (rad)."""
    delta_rate_max: float = 5.0
    """Steering-rate bound |d delta / dt| <= delta_rate_max (rad/s)."""

    def __post_init__(self):
        if not (self.d_min < self.d_max):
            raise ValueError(f"InputLimits: d_min ({self.d_min}) must be < d_max ({self.d_max})")
        if not (self.delta_max > 0 and self.delta_rate_max > 0):
            raise ValueError("InputLimits: delta_max and delta_rate_max must be > 0")

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.d_min, -self.delta_max])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.d_max, self.delta_max])

    def clip(self, u, u_prev=None, dt: float | None = None) -> np.ndarray:
        """Clip ``u`` to the box and, given the previous input and the period, the steering rate."""
        u = np.clip(np.asarray(u, dtype=float), self.lower, self.upper)
        if u_prev is not None and dt is not None:
            step = self.delta_rate_max * dt
            u = u.copy()
            u[..., 1] = np.clip(u[..., 1], np.asarray(u_prev)[..., 1] - step, np.asarray(u_prev)[..., 1] + step)
        return u


ORCA = VehicleParams()
"""The 1:43 ORCA car of Liniger et al. (2015), nominal parameters."""

ORCA_LIMITS = InputLimits()
"""Actuator limits of the ORCA car."""

ORCA_HALF_WIDTH = 0.023
"""Half of the ORCA car's body width [m] (the 1:43 car is about 46 mm wide)."""

ORCA_HALF_LENGTH = 0.0475
"""Half of the ORCA car's body length [m] (about 95 mm long)."""
