"""Vehicle dynamics as pure, batch-first functions ``f(x, u, theta) -> xdot``.

One definition, two back ends: every model is written once against a tiny math namespace
(:data:`NUMPY_OPS` or :func:`casadi_ops`), so the numpy bank and the CasADi NMPC evaluate exactly
the same equations.

Layouts
-------
state  ``x = [x, y, psi, vx, vy, omega]``  (m, m, rad, m/s, m/s, rad/s), shape ``(..., 6)``
input  ``u = [d, delta]``                  (PWM duty -, steering rad),   shape ``(..., 2)``
params ``theta = [Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2]``                      shape ``(..., 8)``
consts ``c = [lf, lr, m, Iz, Cm1, Cm2]`` (:attr:`VehicleParams.fixed`), shape ``(6,)``

All leading dimensions broadcast: ``x`` of shape ``(N, 6)`` with ``theta`` of shape ``(N, 8)``
evaluates a bank of ``N`` models in one call; ``x`` of shape ``(6,)`` with ``theta`` ``(N, 8)``
evaluates ``N`` models from one state.

Low and zero speed
------------------
The slip angles of the dynamic model divide by ``vx``. We handle standstill deliberately:

* slip angles use ``vx_s = max(vx, V_SLIP_MIN)`` (``V_SLIP_MIN = 0.1`` m/s) in the ``atan2``, and
  the steering angle enters the front slip scaled by ``clip(vx / V_SLIP_MIN, 0, 1)``: the
  equations are *exactly* the paper's for ``vx >= 0.1`` m/s; below, the lateral tire forces act
  as a bounded damping of ``vy`` and ``omega`` instead of an infinitely stiff one, and turning the
  wheels of a car at rest creates no force;
* rolling resistance opposes motion: ``Cr0 * tanh(vx / V_ROLL)`` with ``V_ROLL = 0.01`` m/s, so a
  car at rest with zero throttle stays at rest (the paper's constant ``Cr0`` would push it
  backwards); for ``vx >= 0.2`` m/s, ``tanh`` equals 1 to double precision;
* drag is ``Cr2 * vx * |vx|`` (equals ``Cr2 vx^2`` for ``vx >= 0``).

No NaN can arise at ``vx = 0`` (``atan2`` has a positive second argument everywhere).
"""

from __future__ import annotations

import types
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .params import NTHETA, NU, NX, VehicleParams

V_SLIP_MIN = 0.1
"""Floor on the longitudinal speed in the slip-angle formulas [m/s]."""
V_ROLL = 0.01
"""Speed scale of the rolling-resistance sign smoothing [m/s]."""

NUMPY_OPS = types.SimpleNamespace(
    sin=np.sin, cos=np.cos, tan=np.tan, atan=np.arctan, atan2=np.arctan2, tanh=np.tanh,
    fmax=np.maximum, fmin=np.minimum, fabs=np.abs,
    stack=lambda cols: np.stack(np.broadcast_arrays(*cols), axis=-1),
)


def casadi_ops() -> types.SimpleNamespace:
    """The math namespace of :data:`NUMPY_OPS` for CasADi symbols (imports CasADi on first use)."""
    import casadi as ca

    return types.SimpleNamespace(
        sin=ca.sin, cos=ca.cos, tan=ca.tan, atan=ca.atan, atan2=ca.atan2, tanh=ca.tanh,
        fmax=ca.fmax, fmin=ca.fmin, fabs=ca.fabs, stack=lambda cols: ca.vertcat(*cols),
    )


def _split(a, n):
    """Components of a ``(..., n)`` numpy array or an ``(n, 1)`` CasADi vector."""
    if isinstance(a, np.ndarray):
        return [a[..., i] for i in range(n)]
    return [a[i] for i in range(n)]


def dynamic_bicycle_forces(x, u, theta, consts, ops=NUMPY_OPS):
    """Tire and drive forces ``(Frx, Ffy, Fry, alpha_f, alpha_r)`` of the dynamic bicycle model."""
    _, _, _, vx, vy, omega = _split(x, NX)
    d, delta = _split(u, NU)
    Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2 = _split(theta, NTHETA)
    lf, lr, m, Iz, Cm1, Cm2 = _split(consts, 6)
    vx_s = ops.fmax(vx, V_SLIP_MIN)
    steer = delta * ops.fmin(ops.fmax(vx / V_SLIP_MIN, 0.0), 1.0)  # wheels at rest steer no force
    alpha_f = steer - ops.atan2(omega * lf + vy, vx_s)
    alpha_r = ops.atan2(omega * lr - vy, vx_s)
    Ffy = Df * ops.sin(Cf * ops.atan(Bf * alpha_f))
    Fry = Dr * ops.sin(Cr * ops.atan(Br * alpha_r))
    Frx = (Cm1 - Cm2 * vx) * d - Cr0 * ops.tanh(vx / V_ROLL) - Cr2 * vx * ops.fabs(vx)
    return Frx, Ffy, Fry, alpha_f, alpha_r


def bicycle_rhs(x, u, Frx, Ffy, Fry, consts, ops=NUMPY_OPS, Ffx=None):
    """The six rigid-body equations of the bicycle model given the forces ``Frx, Ffy, Fry`` [N].

    ``xdot = [vx cos psi - vy sin psi, vx sin psi + vy cos psi, omega,
    (Frx - Ffy sin delta)/m + vy omega, (Fry + Ffy cos delta)/m - vx omega,
    (Ffy lf cos delta - Fry lr)/Iz]``. Any tire model (Pacejka, a learned one) plugs in here.
    ``Ffx``: a longitudinal force of the front wheel [N] (wheel frame, e.g. braking), turned with it
    (None: no such force, and the equations above exactly).
    """
    _, _, psi, vx, vy, omega = _split(x, NX)
    _, delta = _split(u, NU)
    lf, lr, m, Iz, _, _ = _split(consts, 6)
    cpsi, spsi, cdel, sdel = ops.cos(psi), ops.sin(psi), ops.cos(delta), ops.sin(delta)
    if Ffx is None:
        ax, ay, yaw = (Frx - Ffy * sdel) / m, (Fry + Ffy * cdel) / m, (Ffy * lf * cdel - Fry * lr) / Iz
    else:
        ax = (Frx + Ffx * cdel - Ffy * sdel) / m
        ay = (Fry + Ffx * sdel + Ffy * cdel) / m
        yaw = ((Ffy * cdel + Ffx * sdel) * lf - Fry * lr) / Iz
    return ops.stack([
        vx * cpsi - vy * spsi,
        vx * spsi + vy * cpsi,
        omega,
        ax + vy * omega,
        ay - vx * omega,
        yaw,
    ])


def dynamic_bicycle(x, u, theta, consts, ops=NUMPY_OPS):
    """Dynamic bicycle model with Pacejka lateral tires and a PWM motor (paper, Sec. III-A):
    :func:`bicycle_rhs` with the forces of :func:`dynamic_bicycle_forces`."""
    Frx, Ffy, Fry, _, _ = dynamic_bicycle_forces(x, u, theta, consts, ops)
    return bicycle_rhs(x, u, Frx, Ffy, Fry, consts, ops)


KINEMATIC_TAU = 0.02
"""Relaxation time [s] of ``vy`` and ``omega`` to their kinematic values in the kinematic model."""


def kinematic_bicycle(x, u, theta, consts, ops=NUMPY_OPS):
    """Kinematic bicycle on the same 6-state layout (a second model structure, paper remark 2).

    Position and heading follow the no-slip kinematics (side-slip ``beta = atan(lr tan(delta)/L)``
    at the centre of mass); ``vx`` follows the same drive and resistance forces as the dynamic
    model (``theta[6:8]`` = ``Cr0, Cr2``; the tire entries are ignored); ``vy`` and ``omega``
    relax with time constant :data:`KINEMATIC_TAU` to their kinematic values
    ``vx tan(beta)`` and ``vx tan(delta)/L`` so the model predicts the full observed state.
    """
    _, _, psi, vx, vy, omega = _split(x, NX)
    d, delta = _split(u, NU)
    th = _split(theta, NTHETA)
    Cr0, Cr2 = th[6], th[7]
    lf, lr, m, Iz, Cm1, Cm2 = _split(consts, 6)
    L = lf + lr
    tan_beta = lr * ops.tan(delta) / L
    beta = ops.atan(tan_beta)
    v = vx / ops.cos(beta)
    Frx = (Cm1 - Cm2 * vx) * d - Cr0 * ops.tanh(vx / V_ROLL) - Cr2 * vx * ops.fabs(vx)
    return ops.stack([
        v * ops.cos(psi + beta),
        v * ops.sin(psi + beta),
        vx * ops.tan(delta) / L,
        Frx / m,
        (vx * tan_beta - vy) / KINEMATIC_TAU,
        (vx * ops.tan(delta) / L - omega) / KINEMATIC_TAU,
    ])


G = 9.81
"""Gravity [m/s^2] of the static axle loads of :func:`ellipse_bicycle_forces`."""
ELLIPSE_FLOOR = 0.05
"""Share of an axle's lateral force left when its longitudinal force reaches the peak (keeps the
friction ellipse's square root smooth and the steering effective)."""


def ellipse_bicycle_forces(x, u, theta, consts, ops=NUMPY_OPS):
    """Forces ``(Ffx, Frx, Ffy, Fry)`` of the friction-ellipse bicycle (:func:`ellipse_bicycle`)."""
    _, _, _, vx, vy, omega = _split(x, NX)
    d, delta = _split(u, NU)
    Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2 = _split(theta, NTHETA)
    lf, lr, m, Iz, Cm1, Cm2 = _split(consts, 6)
    L = lf + lr
    vx_s = ops.fmax(vx, V_SLIP_MIN)
    steer = delta * ops.fmin(ops.fmax(vx / V_SLIP_MIN, 0.0), 1.0)
    alpha_f = steer - ops.atan2(omega * lf + vy, vx_s)
    alpha_r = ops.atan2(omega * lr - vy, vx_s)
    Fx = (Cm1 - Cm2 * vx) * d - Cr0 * ops.tanh(vx / V_ROLL) - Cr2 * vx * ops.fabs(vx)
    Ffx = ops.fmin(Fx, 0.0) * (lr / L)  # braking on both axles by their static loads, drive at the rear
    Frx = Fx - Ffx
    Ffx = ops.fmin(ops.fmax(Ffx, -Df), Df)
    Frx = ops.fmin(ops.fmax(Frx, -Dr), Dr)
    kf = Bf * (m * G * lr / L) / Df  # stiffness per axle load: B C Fz, whatever the peak D
    kr = Br * (m * G * lf / L) / Dr
    ef = ops.fmax(1.0 - (Ffx / Df) ** 2, ELLIPSE_FLOOR**2) ** 0.5
    er = ops.fmax(1.0 - (Frx / Dr) ** 2, ELLIPSE_FLOOR**2) ** 0.5
    Ffy = ef * Df * ops.sin(Cf * ops.atan(kf * alpha_f))
    Fry = er * Dr * ops.sin(Cr * ops.atan(kr * alpha_r))
    return Ffx, Frx, Ffy, Fry


def ellipse_bicycle(x, u, theta, consts, ops=NUMPY_OPS):
    """Dynamic bicycle with a friction ellipse per axle (a third structure, paper remark 2).

    Differs from :func:`dynamic_bicycle` in three ways, each a property of real tyres the plain model
    lacks: (1) the lateral force of an axle shrinks by ``sqrt(1 - (Fx / D)^2)`` under its longitudinal
    force ``Fx`` (combined slip; at least :data:`ELLIPSE_FLOOR` of it is left); (2) braking acts on
    both axles by their static loads (the drive on the rear), each axle's ``Fx`` within ``+-D``; (3)
    ``B`` is the cornering stiffness per axle load: the slip stiffness is ``B C m g l / L``, so a lower
    peak ``D`` (friction) leaves the linear range as it is, as on the road.
    """
    Ffx, Frx, Ffy, Fry = ellipse_bicycle_forces(x, u, theta, consts, ops)
    return bicycle_rhs(x, u, Frx, Ffy, Fry, consts, ops, Ffx=Ffx)


def stiffness_bicycle(x, u, theta, consts, ops=NUMPY_OPS):
    """Dynamic bicycle with ``B`` as cornering stiffness per axle load (a fourth structure, issue 16).

    :func:`dynamic_bicycle` with ``Bf, Br`` replaced by ``B m g l / (L D)``: the slip stiffness is
    ``B C m g l / L`` whatever the peak ``D``, as :func:`ellipse_bicycle` has it (and the multibody
    plant's tyre, ``K_y = p_ky1 F_z``), but without the friction ellipse: the drive force does not take
    lateral grip. Against the multibody plant the ellipse, fed the bicycle's drive law, removes the
    rear axle's lateral force under part throttle once ``Dr`` is low, which the look-back answers by
    raising ``Dr``; this structure's friction follows the plant's (see benchmarks/README.md).
    """
    Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2 = _split(theta, NTHETA)
    lf, lr, m, _, _, _ = _split(consts, 6)
    L = lf + lr
    kf = Bf * (m * G * lr / L) / Df
    kr = Br * (m * G * lf / L) / Dr
    return dynamic_bicycle(x, u, ops.stack([kf, kr, Cf, Cr, Df, Dr, Cr0, Cr2]), consts, ops)


@dataclass(frozen=True)
class ModelStructure:
    """A model structure: a pure right-hand side written once for both back ends."""

    name: str
    rhs: Callable
    """``rhs(x, u, theta, consts, ops) -> xdot`` (see the module docstring for layouts)."""
    doc: str = ""

    def numpy(self, x, u, theta, consts) -> np.ndarray:
        """Evaluate with numpy (batch-first, broadcasting)."""
        return self.rhs(np.asarray(x, float), np.asarray(u, float), np.asarray(theta, float),
                        np.asarray(consts, float), NUMPY_OPS)

    def casadi(self, x, u, theta, consts):
        """Evaluate symbolically (CasADi SX/MX column vectors; ``consts`` numeric or symbolic)."""
        return self.rhs(x, u, theta, consts, casadi_ops())

    def casadi_function(self, consts=None, name: str | None = None):
        """A ``casadi.Function`` ``f(x[6], u[2], theta[8]) -> xdot[6]`` with the constants embedded."""
        import casadi as ca

        consts = np.asarray(VehicleParams().fixed if consts is None else consts, float)
        x, u, th = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("theta", NTHETA)
        return ca.Function(name or f"f_{self.name}", [x, u, th],
                           [self.casadi(x, u, th, ca.DM(consts))], ["x", "u", "theta"], ["xdot"])


MODELS: dict[str, ModelStructure] = {
    "dynamic": ModelStructure("dynamic", dynamic_bicycle, "dynamic bicycle, Pacejka tires"),
    "kinematic": ModelStructure("kinematic", kinematic_bicycle, "kinematic bicycle, relaxed vy/omega"),
    "ellipse": ModelStructure("ellipse", ellipse_bicycle, "dynamic bicycle, friction ellipse, stiffness per load"),
    "stiffness": ModelStructure("stiffness", stiffness_bicycle, "dynamic bicycle, stiffness per axle load"),
}
"""Registered model structures by name."""


def get_model(name: str) -> ModelStructure:
    """The model structure called ``name`` (clear error listing the known ones otherwise)."""
    try:
        return MODELS[name]
    except KeyError:
        raise KeyError(f"unknown model structure {name!r}; known: {', '.join(MODELS)}") from None
