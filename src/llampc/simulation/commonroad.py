"""The high-fidelity plant: the CommonRoad multibody model of a full-size car (``--plant commonroad-mb``).

The plant is the multibody model (``MB``) of the CommonRoad vehicle models (PyPI
``commonroad-vehicle-models``, optional extra ``highfidelity``): 29 states (body, roll, pitch,
suspension of each axle, four wheel speeds), PAC2002-style combined-slip tyres, the parameter set of
a real car (vehicle 2, BMW 320i, by default). The bank and the MPC never see it.

Input mapping (the controller commands ``u = [d, delta]`` of the dynamic bicycle):

* ``d`` in ``[-1, 1]`` is the demanded longitudinal acceleration as a fraction of the car's
  ``a_max``: ``a = d a_max``; the model's own acceleration constraints (its power limit above
  ``v_switch``, its top speed) then act inside it;
* the car's ABS and traction control (the plant's, :meth:`MBModel.wheel_gains`) reduce each
  wheel's brake or drive torque while its longitudinal slip exceeds 5 % (the model has none: full
  braking locks its wheels, full throttle at low speed spins the rear ones);
* ``delta`` is the demanded front-wheel angle; after the box and rate limits of the preset (the
  car's steering range and its steering-velocity limit ``v_max``) the plant's steering velocity is
  ``(delta - delta_plant) / dt``, so the wheels reach the command at the end of the period.

Integration: classical RK4 with ``substeps`` steps per period on the zero-order-held inputs; the
step is chosen by the convergence check ``benchmarks/plant_convergence.py`` (see
benchmarks/README.md).

Friction: the schedule's factor on ``Df, Dr`` (their mean when they differ) multiplies the tyres'
peak friction coefficients ``p_dx1`` (longitudinal) and ``p_dy1`` (lateral); the other factors
have no counterpart in the tyre model and are refused.

Truth given to an Oracle: the bicycle of the vehicle preset refitted at the current friction. The
tyre model's cornering stiffness ``K_y = p_ky1 F_z`` does not depend on ``p_dy1``, so a friction
factor ``f`` scales the fitted peaks ``Df, Dr`` by ``f`` and the stiffness factors ``Bf, Br`` by
``1/f`` (``B C D`` kept); ``benchmarks/fit_fullsize.py`` checks this rule against refits at
``f = 0.6, 0.8``. ``mu_true`` is that bicycle's ``(Df + Dr) / (m g)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import LlampcInputError
from ..vehicle import G, VehicleParams
from .friction import FrictionSchedule
from .plant import SimulationError, StepResult, _PlantClock, _Progress

NMB = 29
"""States of the multibody model."""
_BODY = (0, 1, 4, 3, 10, 5)
"""Indices of ``[x, y, psi, vx, vy, omega]`` in the multibody state."""
SLIP_START, SLIP_END = 0.05, 0.15
"""Longitudinal wheel slip at which the ABS / traction control starts to cut the demanded
acceleration, and at which it has cut all of it (the tyre's force peaks near 0.1)."""


def _vehiclemodels():
    try:
        import vehiclemodels  # noqa: F401
        from vehiclemodels.init_mb import init_mb
        from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
    except ImportError:
        raise LlampcInputError("the commonroad-mb plant needs the optional package commonroad-vehicle-models: "
                               "pip install 'llampc[highfidelity]'") from None
    return init_mb, vehicle_dynamics_mb


def vehicle_parameters(number: int = 2):
    """The CommonRoad parameter set of vehicle ``number`` (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon)."""
    _vehiclemodels()
    import importlib

    if number not in (1, 2, 3):
        raise LlampcInputError(f"CommonRoad vehicle must be 1, 2 or 3, got {number!r}")
    mod = importlib.import_module(f"vehiclemodels.parameters_vehicle{number}")
    return getattr(mod, f"parameters_vehicle{number}")()


def oracle_theta(nominal: VehicleParams, factor: float) -> np.ndarray:
    """The bicycle ``theta`` at a friction factor ``factor`` of the plant (module doc: ``Df, Dr x f``,
    ``Bf, Br / f``)."""
    th = np.array(nominal.theta, float)
    th[[0, 1]] /= factor
    th[[4, 5]] *= factor
    return th


class MBModel:
    """The multibody right-hand side with a friction factor on the tyres, and an RK4 step."""

    def __init__(self, vehicle: int = 2):
        self._init, self._rhs = _vehiclemodels()
        self.p = vehicle_parameters(vehicle)
        self._p_dx1, self._p_dy1 = float(self.p.tire.p_dx1), float(self.p.tire.p_dy1)
        self.factor = 1.0

    def set_friction(self, factor: float) -> None:
        """Scale the tyres' peak friction coefficients by ``factor`` (of nominal)."""
        self.factor = float(factor)
        self.p.tire.p_dx1 = self._p_dx1 * self.factor
        self.p.tire.p_dy1 = self._p_dy1 * self.factor

    def initial(self, body, delta: float = 0.0) -> np.ndarray:
        """The 29-state at body ``[x, y, psi, vx, vy, omega]`` in equilibrium (CommonRoad ``init_mb``)."""
        x, y, psi, vx, vy, omega = (float(v) for v in body)
        v = math.hypot(vx, vy)
        beta = math.atan2(vy, vx) if v > 0 else 0.0
        return np.array(self._init([x, y, delta, v, psi, omega, beta], self.p), float)

    def f(self, x, u) -> np.ndarray:
        """The right-hand side with the car's per-wheel ABS and traction control (:meth:`wheel_gains`)."""
        xdot = np.array(self._rhs(x, u, self.p), float)
        acc = float(u[1])
        if acc != 0.0:
            from vehiclemodels.utils.acceleration_constraints import (
                acceleration_constraints,
            )

            acc = acceleration_constraints(float(x[3]), acc, self.p.longitudinal)
            split = self.p.T_sb if acc < 0 else self.p.T_se
            shares = 0.5 * np.array([split, split, 1.0 - split, 1.0 - split])
            torque = shares * self.p.m * self.p.R_w * acc  # the model's torque on each wheel
            xdot[23:27] += (self.wheel_gains(x, acc) - 1.0) * torque / self.p.I_y_w
        return xdot

    def wheel_gains(self, x, acc: float) -> np.ndarray:
        """ABS / traction control per wheel: the fraction of its brake or drive torque each wheel gets,
        1 while its longitudinal slip is below :data:`SLIP_START`, falling linearly to 0 at
        :data:`SLIP_END` (locking under braking, spinning under drive)."""
        v = max(float(x[3]), 1.0)
        slips = 1.0 - self.p.R_w * np.asarray(x[23:27]) / v  # > 0 braking, < 0 driving
        worst = slips if acc < 0 else -slips
        return np.clip((SLIP_END - worst) / (SLIP_END - SLIP_START), 0.0, 1.0)

    def step(self, x, u, dt: float, substeps: int) -> np.ndarray:
        """RK4 over ``dt`` in ``substeps`` steps with the input ``u = [steering velocity, acceleration]``."""
        h = dt / substeps
        for _ in range(substeps):
            k1 = self.f(x, u)
            k2 = self.f(x + 0.5 * h * k1, u)
            k3 = self.f(x + 0.5 * h * k2, u)
            k4 = self.f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x


class CommonRoadPlant(_PlantClock):
    """The multibody car on a track with a friction schedule (the :class:`~llampc.simulation.interface.Plant`
    interface; same stepping, progress and on-track semantics as :class:`~llampc.simulation.Simulator`).

    ``vehicle``: the :class:`~llampc.vehicle.presets.VehiclePreset` of the controller (its limits
    clip the commands, its bicycle is the Oracle's truth); ``substeps``: RK4 steps per period.
    """

    def __init__(self, schedule: FrictionSchedule | None = None, track=None, dt: float = 0.02,
                 substeps: int = 4, vehicle=None):
        from ..vehicle.presets import get_preset

        if not (isinstance(substeps, int) and substeps >= 1):
            raise LlampcInputError(f"substeps must be an integer >= 1, got {substeps!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise LlampcInputError(f"dt must be a positive finite time step [s], got {dt!r}")
        self.vehicle = vehicle if vehicle is not None else get_preset("fullsize")
        self.model = MBModel(self.vehicle.commonroad_vehicle)
        self.limits, self.half_width = self.vehicle.limits, float(self.vehicle.half_width)
        self.half_length = float(self.vehicle.half_length)
        self.schedule = schedule if schedule is not None else FrictionSchedule()
        if set(self.schedule.applies_to) - {"Df", "Dr"} or any(set(p.applies_to) - {"Df", "Dr"}
                                                               for p in self.schedule.patches):
            raise LlampcInputError("the commonroad-mb plant's friction acts on the tyres' peak factors: "
                                   "a scenario may scale only Df and Dr")
        if self.schedule.patches and track is None:
            raise LlampcInputError("friction patches need a track (arc length); pass track=...")
        self.track, self.dt, self.substeps = track, float(dt), substeps
        self._length = float(track.length) if track is not None else None
        self._mb = None

    @property
    def params(self) -> VehicleParams:
        return self.vehicle.params

    def reset(self, x0, t0: float = 0.0, u0=None) -> np.ndarray:
        """Start from body state ``x0`` (6,) at ``t0`` in the model's equilibrium for it."""
        x0 = np.array(x0, dtype=float).reshape(-1)
        if x0.shape != (6,) or not np.all(np.isfinite(x0)):
            raise LlampcInputError(f"x0 must be 6 finite numbers [x, y, psi, vx, vy, omega], got {x0!r}")
        self._u_prev = np.zeros(2) if u0 is None else np.array(u0, float).reshape(2)
        self._sched_state = self.schedule.start()
        self._t0, self._k = float(t0), 0
        self._progress = _Progress(self.track, x0[:2]) if self.track is not None else None
        self._s = self._progress.s if self._progress is not None else 0.0
        self._lap = self._progress.lap if self._progress is not None else 0
        self._refresh()
        self._mb = self.model.initial(x0, float(self._u_prev[1]))
        return x0.copy()

    def _refresh(self) -> None:
        self._sched_state, f = self.schedule.advance(self._sched_state, self.t, self._s, self._lap, self._length)
        self._factor = 0.5 * float(f[4] + f[5])
        self.model.set_friction(self._factor)
        self._theta = oracle_theta(self.params, self._factor)

    @property
    def x(self) -> np.ndarray:
        self._require()
        return self._mb[list(_BODY)].copy()

    @property
    def mb_state(self) -> np.ndarray:
        """The full 29-state of the multibody model (copy)."""
        self._require()
        return self._mb.copy()

    @property
    def friction_factor(self) -> float:
        """The factor on the tyres' nominal peak friction for the next step."""
        return self._factor

    def _require(self):
        if self._mb is None:
            raise RuntimeError("call CommonRoadPlant.reset(x0) before stepping")

    def true_theta(self) -> np.ndarray:
        self._require()
        return self._theta.copy()

    def true_params(self) -> VehicleParams:
        return self.params.with_theta(self.true_theta())

    def true_mu(self) -> float:
        return float((self._theta[4] + self._theta[5]) / (self.params.m * G))

    def clip(self, u) -> np.ndarray:
        """The command applied for ``u = [d, delta]``: the preset's box, then its steering rate."""
        u = np.asarray(u, float).reshape(-1)
        if u.shape != (2,) or not np.all(np.isfinite(u)):
            raise LlampcInputError(f"u must be 2 finite numbers [d, delta], got {u!r}")
        return self.limits.clip(u, self._u_prev, self.dt)

    def mb_input(self, u) -> list[float]:
        """The multibody input ``[steering velocity, acceleration]`` for an applied command ``u``."""
        a_max = self.model.p.longitudinal.a_max
        v_max = self.model.p.steering.v_max
        v_delta = min(max((float(u[1]) - float(self._mb[2])) / self.dt, -v_max), v_max)
        return [v_delta, float(u[0]) * a_max]

    def step(self, u) -> StepResult:
        """Apply command ``u = [d, delta]`` for one period ``dt`` and advance the plant."""
        self._require()
        u = self.clip(u)
        theta = self._theta
        with np.errstate(all="ignore"):
            mb = self.model.step(self._mb, self.mb_input(u), self.dt, self.substeps)
        if not np.all(np.isfinite(mb)):
            raise SimulationError(f"non-finite multibody state at t = {self.t + self.dt:.3f} s (step {self._k}): "
                                  f"the car was sliding at vx {self._mb[3]:.1f}, vy {self._mb[10]:.1f} m/s "
                                  "(the model's wheel slip is undefined once a wheel moves sideways)")
        x_prev, x_next = self._mb[list(_BODY)], mb[list(_BODY)]
        s_prev = self._s
        if self._progress is not None:
            self._s, self._lap, on_track = self._progress.update(x_next[:2], self.half_width, x_next[2],
                                                                 self.half_length)
        else:
            self._s, on_track = s_prev + float(np.hypot(*(x_next[:2] - x_prev[:2]))), True
        k = self._k
        self._mb, self._u_prev, self._k = mb, u, k + 1
        result = StepResult(t=self.t, x=x_next.copy(), u_applied=u, theta=theta,
                            mu_true=float((theta[4] + theta[5]) / (self.params.m * G)), s=self._s,
                            lap=self._lap, on_track=on_track, progress=self._s - s_prev, step=k,
                            base=self.params)
        self._refresh()
        return result
