"""The plant: the true car, integrated accurately, with a friction schedule and a track.

:class:`Simulator` integrates the same model definition the controllers use
(:mod:`llampc.vehicle.dynamics`) with the schedule's true parameters, zero-order hold on the input
and on the parameters over each period ``dt``, in ``substeps`` classical RK4 steps
(:func:`llampc.vehicle.rk4`). Two back ends evaluate that one definition:

* ``backend="casadi"`` (default): :func:`llampc.vehicle.rk4` applied to the CasADi form of the
  model once, giving one expression graph ``x_next = F(x, u, theta)`` per ``(model, dt,
  substeps)`` (cached); about 30x cheaper per step than numpy for a single car;
* ``backend="numpy"``: :func:`llampc.vehicle.rk4` on :meth:`ModelStructure.numpy` at every step
  (the reference; the test suite checks both agree to 1e-12).

Timing convention: step ``k`` integrates ``[t_k, t_k + dt]`` with the parameters the schedule gives
at the sample ``(t_k, s_k, lap_k)`` (the state at the start of the step); ``t_k = t0 + k dt`` is
computed, not accumulated. :meth:`Simulator.true_params` returns the parameters the *next* step
will use (what an Oracle controller should plan with); :class:`StepResult` reports those the step
just used.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import LlampcInputError
from ..tracks.geometry import body_corners
from ..vehicle import (
    NX,
    ORCA,
    ORCA_HALF_LENGTH,
    ORCA_HALF_WIDTH,
    ORCA_LIMITS,
    G,
    InputLimits,
    VehicleParams,
    get_model,
    rk4,
)
from .friction import FrictionSchedule, apply_factors

BACKENDS = ("casadi", "numpy")


class SimulationError(RuntimeError):
    """The integrator produced a non-finite state (the simulation cannot go on)."""


@dataclass(frozen=True)
class StepResult:
    """Outcome of one plant step (all at the *end* of the step unless said otherwise)."""

    t: float
    """Time at the end of the step [s]."""
    x: np.ndarray
    """State ``[x, y, psi, vx, vy, omega]`` at ``t``, shape ``(6,)``."""
    u_applied: np.ndarray
    """Input actually applied over the step after box and steering-rate clipping, shape ``(2,)``."""
    theta: np.ndarray
    """True ``theta = [Bf, Br, Cf, Cr, Df, Dr, Cr0, Cr2]`` used over the step, shape ``(8,)``."""
    mu_true: float
    """True friction coefficient ``(Df + Dr)/(m g)`` over the step [-]."""
    s: float
    """Unwrapped progress along the centre line at ``t`` [m], from the start line ``s = 0`` (as
    ``llampc.tracks.ProgressTracker``; odometer from the start position when there is no track)."""
    lap: int
    """Laps completed at ``t``."""
    on_track: bool
    """Whether the car's body (``half_width`` x ``half_length`` about the centre of mass, as
    ``Track.body_inside``) is inside the borders at ``t``."""
    progress: float
    """Progress made over the step [m] (``s`` minus the previous ``s``)."""
    step: int
    """Index of the step (0 for the first step after a reset)."""
    base: VehicleParams = field(default=ORCA, repr=False)
    """Nominal parameters of the plant (geometry, mass, motor of :attr:`params`)."""

    @functools.cached_property
    def params(self) -> VehicleParams:
        """True parameters used over the step (built on first access: cheap steps)."""
        return self.base.with_theta(self.theta)


@functools.lru_cache(maxsize=32)
def _casadi_stepper(model_name: str, consts: tuple, dt: float, substeps: int):
    import casadi as ca

    model = get_model(model_name)
    x, u, th = ca.SX.sym("x", NX), ca.SX.sym("u", 2), ca.SX.sym("theta", 8)
    xn = rk4(model.casadi, x, u, th, ca.DM(np.array(consts)), dt, substeps)
    # one stacked input [x; u; theta]: one numpy->DM conversion per call (about 2x cheaper than three)
    return ca.Function(f"plant_{model_name}_{substeps}", [ca.vertcat(x, u, th)], [xn])


def make_stepper(model: str = "dynamic", consts=None, dt: float = 0.02, substeps: int = 10,
                 backend: str = "casadi"):
    """``step(x (6,), u (2,), theta (8,)) -> x_next (6,)``: ZOH RK4 over ``dt`` in ``substeps``."""
    consts = np.asarray(ORCA.fixed if consts is None else consts, float)
    if backend == "numpy":
        f = get_model(model).numpy

        def step(x, u, theta):
            return rk4(f, x, u, theta, consts, dt, substeps)
        return step
    if backend == "casadi":
        F = _casadi_stepper(model, tuple(map(float, consts)), float(dt), int(substeps))

        def step(x, u, theta):
            return F.call([np.concatenate((x, u, theta))])[0].full().reshape(NX)
        return step
    raise LlampcInputError(f"unknown plant backend {backend!r}; known: {', '.join(BACKENDS)}")


class _Progress:
    """Unwrapped progress and completed laps, with the semantics of ``llampc.tracks.ProgressTracker``.

    The start line is ``s = 0``; the first position sets the unwrapped arc length to its ``s``
    wrapped into ``[-length/2, length/2)``; each update adds the wrapped change of ``s``, so backward
    motion subtracts; ``lap = max(0, floor(s_unwrapped / length))``. Unlike ``ProgressTracker``
    this keeps the lateral offset of its one projection per step (previous ``s`` as hint) for the
    on-track test ``-w_right(s) + half_width <= n <= w_left(s) - half_width`` (as
    ``Track.is_inside``), so a plant step costs one projection, not two; with a body length the
    four corners of the body must be inside too (as ``Track.body_inside``, one batched projection
    more). A test checks both agree.
    """

    def __init__(self, track, xy):
        self.track = track
        self.length = float(track.length)
        s, _ = track.project(np.asarray(xy, float))
        self.s_wrapped = float(s)
        self.s = (self.s_wrapped + 0.5 * self.length) % self.length - 0.5 * self.length
        # widths are linear in s between centre points (as Track.is_inside): closed-loop tables
        self._xp = np.append(np.asarray(track.s, float), self.length)
        self._wl = np.append(track.w_left, track.w_left[0]).astype(float)
        self._wr = np.append(track.w_right, track.w_right[0]).astype(float)

    def update(self, xy, half_width: float, psi: float = 0.0,
               half_length: float = 0.0) -> tuple[float, int, bool]:
        """Advance to position ``xy`` with heading ``psi``: ``(unwrapped progress, laps, car body inside
        the borders)``; ``half_length = 0``: the disc of ``half_width`` only."""
        xy = np.asarray(xy, float)
        s, n = self.track.project(xy, s_hint=self.s_wrapped)
        s, n = float(s), float(n)
        self.s += (s - self.s_wrapped + 0.5 * self.length) % self.length - 0.5 * self.length
        self.s_wrapped = s
        wl, wr = np.interp(s, self._xp, self._wl), np.interp(s, self._xp, self._wr)
        inside = (n <= wl - half_width) and (n >= -wr + half_width)
        if inside and half_length > 0.0:
            sc, nc = self.track.project(body_corners(xy, psi, half_width, half_length), s_hint=s)
            wl, wr = np.interp(sc, self._xp, self._wl), np.interp(sc, self._xp, self._wr)
            inside = bool(np.all((nc <= wl) & (nc >= -wr)))
        return self.s, self.lap, bool(inside)

    @property
    def lap(self) -> int:
        return max(0, int(math.floor(self.s / self.length)))


def start_state(track, v0: float = 0.1, path=None) -> np.ndarray:
    """State ``(6,)`` at the track's first centre point, heading along the track, ``vx = v0`` [m/s];
    with ``path`` (a race line: ``xy (K, 2)``, ``psi (K,)``), at its first point along its heading."""
    if path is not None:
        xy, heading = np.asarray(path.xy[0], float), float(np.asarray(path.psi)[0])
        return np.array([xy[0], xy[1], heading, float(v0), 0.0, 0.0])
    xy, heading, _, _ = track.interpolate(np.array(0.0))
    xy = np.asarray(track.centre[0], float)
    return np.array([xy[0], xy[1], float(heading), float(v0), 0.0, 0.0])


class _PlantClock:
    """Time, progress, laps and last applied input of a plant (shared by every plant class): the
    plant sets ``_t0``, ``_k``, ``dt``, ``_s``, ``_lap`` and ``_u_prev``."""

    @property
    def t(self) -> float:
        """Current time [s]."""
        return self._t0 + self._k * self.dt

    @property
    def s(self) -> float:
        """Unwrapped progress along the track [m]."""
        return self._s

    @property
    def lap(self) -> int:
        """Completed laps."""
        return self._lap

    @property
    def u_prev(self) -> np.ndarray:
        """The input applied in the last step (copy)."""
        return self._u_prev.copy()


class Simulator(_PlantClock):
    """The true car on a track with a friction schedule.

    Parameters
    ----------
    params, limits : nominal parameters (scaled by the schedule) and actuator limits.
    schedule : :class:`FrictionSchedule` (default: constant friction).
    track : a ``llampc.tracks.Track`` (or anything with ``length``, ``s``, ``w_left``, ``w_right``,
        ``project``, ``interpolate``);
        ``None``: progress is the odometer (distance driven), ``lap = 0``, always on track.
    dt : control period [s]; substeps : RK4 steps per period; model : ``"dynamic"`` or
        ``"kinematic"``; backend : ``"casadi"`` or ``"numpy"`` (same equations, see module doc).
    half_width, half_length : half of the car body's width and length for the on-track test [m]
        (every corner of the body inside the borders; ``half_length = 0``: a disc of ``half_width``).
    """

    def __init__(self, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                 schedule: FrictionSchedule | None = None, track=None, dt: float = 0.02,
                 substeps: int = 10, model: str = "dynamic", backend: str = "casadi",
                 half_width: float = ORCA_HALF_WIDTH, half_length: float = ORCA_HALF_LENGTH):
        if not (isinstance(substeps, int) and substeps >= 1):
            raise LlampcInputError(f"substeps must be an integer >= 1, got {substeps!r}")
        if not (dt > 0 and math.isfinite(dt)):
            raise LlampcInputError(f"dt must be a positive finite time step [s], got {dt!r}")
        if np.ndim(params.Df) != 0:
            raise LlampcInputError("Simulator needs scalar VehicleParams (one car), not a bank")
        try:
            get_model(model)
        except KeyError as e:
            raise LlampcInputError(str(e.args[0])) from None
        self.params, self.limits = params, limits
        self.schedule = schedule if schedule is not None else FrictionSchedule()
        self.track, self.dt, self.substeps, self.model = track, float(dt), substeps, model
        self.half_width, self.half_length = float(half_width), float(half_length)
        self._length = float(track.length) if track is not None else None
        if self.schedule.patches and track is None:
            raise LlampcInputError("friction patches need a track (arc length); pass track=...")
        self._step = make_stepper(model, params.fixed, dt, substeps, backend)
        self._theta0 = params.theta
        self._x = None

    # -- lifecycle -------------------------------------------------------------------------
    def reset(self, x0, t0: float = 0.0, u0=None) -> np.ndarray:
        """Start from state ``x0`` (6,) at time ``t0`` [s]; ``u0`` is the previous input for the
        steering-rate limit (default: zero steering). Returns a copy of the state."""
        x0 = np.array(x0, dtype=float).reshape(-1)
        if x0.shape != (NX,) or not np.all(np.isfinite(x0)):
            raise LlampcInputError(f"x0 must be 6 finite numbers [x, y, psi, vx, vy, omega], got {x0!r}")
        self._x, self._t0, self._k = x0, float(t0), 0
        self._u_prev = np.zeros(2) if u0 is None else np.array(u0, float).reshape(2)
        self._sched_state = self.schedule.start()
        if self.track is not None:
            self._progress = _Progress(self.track, x0[:2])
            self._s, self._lap = self._progress.s, self._progress.lap
        else:
            self._progress, self._s, self._lap = None, 0.0, 0
        self._refresh_factors()
        return x0.copy()

    def _refresh_factors(self):
        """Schedule sample at the current (t, s, lap): parameters for the next step."""
        self._sched_state, f = self.schedule.advance(self._sched_state, self.t, self._s, self._lap, self._length)
        self._factors = f
        th = self._theta0.copy()
        th[:6] *= f
        self._theta = th

    @property
    def x(self) -> np.ndarray:
        """Current state (copy), shape ``(6,)``."""
        self._require()
        return self._x.copy()

    def _require(self):
        if self._x is None:
            raise RuntimeError("call Simulator.reset(x0) before stepping")

    def true_params(self) -> VehicleParams:
        """True parameters the next step will use (at the current time and progress)."""
        self._require()
        return apply_factors(self.params, self._factors)

    def true_theta(self) -> np.ndarray:
        """``theta`` (8,) of :meth:`true_params`."""
        self._require()
        return self._theta.copy()

    def true_mu(self) -> float:
        """True friction coefficient for the next step [-]."""
        p = self.params
        return float((self._theta[4] + self._theta[5]) / (p.m * G))

    def clip(self, u) -> np.ndarray:
        """The input that would be applied for command ``u`` (box, then steering rate)."""
        u = np.asarray(u, float).reshape(-1)
        if u.shape != (2,):
            raise LlampcInputError(f"u must be [d, delta], got shape {u.shape}")
        d, delta = float(u[0]), float(u[1])
        if not (math.isfinite(d) and math.isfinite(delta)):
            raise LlampcInputError(f"u must be finite, got {u!r}")
        lim = self.limits  # same as InputLimits.clip(u, u_prev, dt), on floats (cheap)
        d = min(max(d, lim.d_min), lim.d_max)
        delta = min(max(delta, -lim.delta_max), lim.delta_max)
        rate, prev = lim.delta_rate_max * self.dt, float(self._u_prev[1])
        delta = min(max(delta, prev - rate), prev + rate)
        return np.array([d, delta])

    def step(self, u) -> StepResult:
        """Apply command ``u = [d, delta]`` for one period ``dt`` and advance the plant."""
        self._require()
        u = self.clip(u)
        theta = self._theta
        x_next = self._step(self._x, u, theta)
        if not np.all(np.isfinite(x_next)):
            def fmt(a):
                return np.array2string(a, precision=3, separator=", ", max_line_width=10**6)

            raise SimulationError(f"non-finite state at t = {self.t + self.dt:.3f} s (step {self._k}) "
                                  f"applying u = {fmt(u)} from x = {fmt(self._x)}")
        s_prev = self._s
        if self._progress is not None:
            self._s, self._lap, on_track = self._progress.update(x_next[:2], self.half_width, x_next[2],
                                                                 self.half_length)
        else:
            self._s = s_prev + float(np.hypot(*(x_next[:2] - self._x[:2])))
            on_track = True
        k = self._k
        self._x, self._u_prev, self._k = x_next, u, k + 1
        result = StepResult(t=self.t, x=x_next.copy(), u_applied=u, theta=theta,
                            mu_true=float((theta[4] + theta[5]) / (self.params.m * G)),
                            s=self._s, lap=self._lap, on_track=on_track, progress=self._s - s_prev, step=k,
                            base=self.params)
        self._refresh_factors()
        return result
