"""Per-friction speed-profile library along a race line (what *this* car can do).

Each profile is a minimum-time speed profile ``v(s)`` for one friction coefficient ``mu`` (the
Pacejka peaks ``Df, Dr`` scaled by ``mu / params.mu``), built from three limits of the dynamic
bicycle model (:func:`llampc.vehicle.dynamic_bicycle`), see ``shared/reference/time_optimal_laps.md``:

1. **Cornering** (quasi steady state). For a longitudinal speed ``vx`` and yaw rate ``omega`` the
   steady-state equations ``vx' = vy' = omega' = 0`` of the model are solved in closed form up to
   one scalar root: the yaw-moment and lateral balances give ``Fry = m vx omega lf / L`` and
   ``Ffy cos(delta) = m vx omega lr / L``; the rear slip follows by inverting the Pacejka curve on its
   rising branch, then ``vy = omega lr - vx tan(alpha_r)``, the steering ``delta`` is the root of the
   front balance, and the duty ``d`` holding ``vx`` follows from ``vx' = 0``. A state is feasible when
   ``|delta| <= delta_max``, the rear force is below its peak and ``d <= d_max``. The largest feasible
   yaw rate at each speed gives the largest curvature ``kappa_max(V) = omega / V``,
   ``V = sqrt(vx^2 + vy^2)`` (steering-limited at low speed, tyre-limited at high speed); inverted, it
   is the cornering speed limit ``v_corner(kappa)``.
2. **Acceleration**: what the motor has left at full throttle after rolling resistance, drag and the
   steady-state cornering resistance ``Ffy sin(delta) - m vy omega`` at the current lateral use
   ``r = |kappa| / kappa_max(v)``; optionally (``friction_ellipse``) also
   ``<= mu g sqrt(1 - r^2)``.
3. **Braking** is actuator-limited: ``((Cm1 - Cm2 v) d_min - Cr0 - Cr2 v^2) / m`` (about 2 m/s^2 at
   ``d = -0.1``), not ``mu g`` (and also ``<= mu g sqrt(1 - r^2)`` with the ellipse). By default no
   credit is taken for the cornering drag (``corner_drag_braking``), so planned decelerations never
   exceed the straight-line actuator limit.
4. An optional global ``safety_factor`` multiplies the final speeds.

The periodic forward (acceleration) and backward (braking) passes integrate ``d(v^2)/ds = 2 a``
with RK4 over each segment (curvature linear in between) for two laps each, so the profile is
consistent across the start line. All ``L`` profiles are computed together (vectorised over mu).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import in_range, positive, setting, validate
from ..vehicle import ORCA, ORCA_LIMITS, G, InputLimits, VehicleParams
from .raceline import RaceLine


@dataclass(frozen=True)
class SpeedProfileSettings:
    """Settings of :func:`build_library`."""

    mu_min: float = setting(0.3, "lowest friction coefficient of the library grid", check=positive)
    mu_max: float = setting(1.2, "highest friction coefficient of the library grid", check=positive)
    mu_step: float = setting(0.05, "spacing of the friction grid", check=positive)
    safety_factor: float = setting(1.0, "global factor on all planned speeds (1 = none)",
                                   check=in_range(0.0, 1.0, lo_open=True))
    friction_ellipse: bool = setting(True, "limit |a_long| <= mu g sqrt(1 - r^2) with the lateral use r "
                                     "(the model itself has no friction ellipse)")
    sustained: bool = setting(False, "cornering limit also needs d <= d_max to hold the speed (else the "
                              "motor shortfall only shows as a deceleration)")
    corner_drag_braking: bool = setting(False, "count the steady-state cornering resistance as extra "
                                        "deceleration when braking (off: straight-line actuator "
                                        "braking only, conservative; on: faster laps but "
                                        "profiles no longer monotone in mu)")
    v_max: float = setting(5.0, "top of the speed grid of the cornering analysis [m/s]", check=positive)
    n_speed: int = setting(100, "points of the speed grid of the cornering analysis", check=positive)
    n_omega: int = setting(160, "yaw-rate grid points per speed when locating the cornering limit",
                           check=positive)
    substeps: int = setting(1, "RK4 substeps per race-line segment in the forward/backward passes",
                            check=positive)

    def __post_init__(self):
        validate(self)
        if self.mu_max < self.mu_min:
            raise LlampcInputError(f"SpeedProfileSettings: mu_max ({self.mu_max}) < mu_min ({self.mu_min})")

    @property
    def mus(self) -> np.ndarray:
        """The friction grid ``mu_min, mu_min + mu_step, ..., mu_max`` (mu_max included)."""
        n = int(np.floor((self.mu_max - self.mu_min) / self.mu_step + 1e-9)) + 1
        mus = self.mu_min + self.mu_step * np.arange(n)
        if self.mu_max - mus[-1] > 1e-9:
            mus = np.r_[mus, self.mu_max]
        return np.round(mus, 12)


MAX_LAPS = 12
"""Most laps of each periodic pass (they stop as soon as the start-line speed is converged)."""

V_MIN_GRID = 0.15
"""Lowest longitudinal speed of the cornering analysis [m/s] (above the model's V_SLIP_MIN)."""


# ---------------------------------------------------------------------------------------------
# steady-state cornering of the dynamic bicycle model
# ---------------------------------------------------------------------------------------------
def _scale(params: VehicleParams, mu):
    """``(Df, Dr)`` scaled to friction ``mu`` (arrays broadcast with ``mu``)."""
    f = np.asarray(mu, float) / float(params.mu)
    return params.Df * f, params.Dr * f


def steady_state_corner(vx, omega, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                        mu=None, n_bisect: int = 50) -> dict:
    """Steady-state cornering of the dynamic bicycle model at ``vx`` [m/s] and yaw rate ``omega``
    [rad/s] (>= 0, a left turn; right turns are symmetric).

    All inputs broadcast; ``mu`` (default ``params.mu``) scales ``Df, Dr``. Returns a dict of arrays:
    ``vy`` [m/s], ``delta`` [rad], ``d`` (duty holding ``vx``), ``V`` path speed [m/s], ``kappa``
    path curvature [1/m], ``F_corner`` cornering resistance ``Ffy sin(delta) - m vy omega`` [N],
    ``feasible`` (a solution with ``|delta| <= delta_max``, rear force below its peak, ``d <= d_max``).
    """
    p = params
    mu = p.mu if mu is None else mu
    Df, Dr = _scale(p, mu)
    vx, omega, Df, Dr = np.broadcast_arrays(np.asarray(vx, float), np.asarray(omega, float), Df, Dr)
    L = p.lf + p.lr
    fry = p.m * vx * omega * p.lf / L
    ffy_cos = p.m * vx * omega * p.lr / L
    y = fry / Dr
    rear_ok = y <= np.sin(min(p.Cr, 1.0) * np.pi / 2) - 1e-12
    alpha_r = np.tan(np.arcsin(np.clip(y, 0.0, np.sin(min(p.Cr, 1.0) * np.pi / 2) - 1e-12)) / p.Cr) / p.Br
    vy = omega * p.lr - vx * np.tan(alpha_r)
    beta_f = np.arctan2(omega * p.lf + vy, vx)
    dmax = limits.delta_max

    def g(delta):
        return Df * np.sin(p.Cf * np.arctan(p.Bf * (delta - beta_f))) * np.cos(delta) - ffy_cos

    front_ok = (g(np.full_like(vx, dmax)) >= 0) & (g(np.full_like(vx, -dmax)) <= 0)
    lo, hi = np.full_like(vx, -dmax), np.full_like(vx, dmax)
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        pos = g(mid) >= 0
        hi = np.where(pos, mid, hi)
        lo = np.where(pos, lo, mid)
    delta = 0.5 * (lo + hi)
    ffy = ffy_cos / np.cos(delta)
    f_corner = ffy * np.sin(delta) - p.m * vy * omega
    d = (f_corner + p.Cr0 + p.Cr2 * vx ** 2) / (p.Cm1 - p.Cm2 * vx)
    V = np.hypot(vx, vy)
    return dict(vy=vy, delta=delta, d=d, V=V, kappa=omega / V, F_corner=f_corner,
                feasible=rear_ok & front_ok & (d <= limits.d_max), lateral_ok=rear_ok & front_ok)


@dataclass(frozen=True)
class CorneringTable:
    """Cornering limits on a common uniform speed grid, one row per friction value.

    ``mus (L,)``; ``v (NV,)`` uniform path-speed grid [m/s]; ``kappa_max (L, NV)`` largest steady-state
    curvature [1/m] at each speed; ``r (NR,)`` uniform lateral-use grid in [0, 1];
    ``F_corner (L, NV, NR)`` cornering resistance [N] at lateral use ``r`` (curvature
    ``r kappa_max``).
    """

    mus: np.ndarray
    v: np.ndarray
    kappa_max: np.ndarray
    r: np.ndarray
    F_corner: np.ndarray

    def kappa_max_at(self, v) -> np.ndarray:
        """``kappa_max`` at speeds ``v (L, ...)`` (linear, clamped to the grid)."""
        v = np.asarray(v, float)
        i, f = _uniform_index(v, self.v)
        rows = np.arange(len(self.mus)).reshape((-1,) + (1,) * (v.ndim - 1))
        return self.kappa_max[rows, i] * (1 - f) + self.kappa_max[rows, i + 1] * f

    def corner_force_at(self, v, r) -> np.ndarray:
        """``F_corner`` at speeds ``v (L, ...)`` and lateral use ``r`` (same shape), bilinear."""
        v, r = np.broadcast_arrays(np.asarray(v, float), np.asarray(r, float))
        i, f = _uniform_index(v, self.v)
        j, h = _uniform_index(r, self.r)
        rows = np.arange(len(self.mus)).reshape((-1,) + (1,) * (v.ndim - 1))
        F = self.F_corner
        return ((F[rows, i, j] * (1 - h) + F[rows, i, j + 1] * h) * (1 - f)
                + (F[rows, i + 1, j] * (1 - h) + F[rows, i + 1, j + 1] * h) * f)

    def corner_speed(self, kappa) -> np.ndarray:
        """Cornering speed limit ``v_corner (L, K)`` [m/s] for curvatures ``kappa (K,)``: the largest
        grid speed (linearly refined) whose ``kappa_max`` still reaches ``|kappa|``; where no speed
        does, the speed of the largest ``kappa_max``."""
        k = np.abs(np.asarray(kappa, float))
        km = self.kappa_max[:, None, :]                      # (L, 1, NV)
        ok = km >= k[None, :, None]                          # (L, K, NV)
        nv = len(self.v)
        last = nv - 1 - np.argmax(ok[:, :, ::-1], axis=2)    # last feasible index
        none = ~ok.any(axis=2)
        j = np.minimum(last, nv - 2)
        rows = np.arange(len(self.mus))[:, None]
        k0, k1 = self.kappa_max[rows, j], self.kappa_max[rows, j + 1]
        frac = np.clip((k0 - k[None, :]) / np.where(k0 - k1 > 0, k0 - k1, np.inf), 0.0, 1.0)
        v = self.v[j] + frac * (self.v[1] - self.v[0])
        v = np.where(last == nv - 1, self.v[-1], v)
        v_best = self.v[np.argmax(self.kappa_max, axis=1)][:, None]
        return np.where(none, v_best, v)


def _uniform_index(x, grid):
    dx = grid[1] - grid[0]
    t = np.clip((x - grid[0]) / dx, 0.0, len(grid) - 1 - 1e-9)
    i = np.floor(t).astype(int)
    return i, t - i


def cornering_table(mus, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                    settings: SpeedProfileSettings | None = None, n_r: int = 21) -> CorneringTable:
    """Tabulate the steady-state cornering limits of the model for the friction values ``mus (L,)``."""
    st = settings or SpeedProfileSettings()
    key = "feasible" if st.sustained else "lateral_ok"
    mus = np.atleast_1d(np.asarray(mus, float))
    L = params.lf + params.lr
    vx = np.linspace(V_MIN_GRID, st.v_max, st.n_speed)
    Df, Dr = _scale(params, mus)
    # yaw-rate search range: rear-peak bound and a generous kinematic bound
    w_hi = np.minimum(Dr[:, None] * L / (params.m * vx[None, :] * params.lf),
                      vx[None, :] * 4.0 * np.tan(limits.delta_max) / L)            # (L, NV)
    q = np.linspace(0.0, 1.0, st.n_omega)
    omega = w_hi[:, :, None] * q[None, None, :]
    ss = steady_state_corner(vx[None, :, None], omega, params, limits, mus[:, None, None])
    feas = ss[key]
    feas[..., 0] = True
    first_bad = np.where(feas.all(axis=2), st.n_omega, np.argmin(feas, axis=2))  # (L, NV)
    lo = omega[..., 0] * 0 + w_hi * q[np.maximum(first_bad - 1, 0)]
    hi = np.where(first_bad >= st.n_omega, w_hi, w_hi * q[np.minimum(first_bad, st.n_omega - 1)])
    for _ in range(30):  # refine the boundary between the last feasible and first infeasible rate
        mid = 0.5 * (lo + hi)
        ok = steady_state_corner(vx[None, :], mid, params, limits, mus[:, None])[key]
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    w_max = lo
    r = np.linspace(0.0, 1.0, n_r)
    ss_q = steady_state_corner(vx[None, :, None], w_max[:, :, None] * r[None, None, :], params, limits,
                               mus[:, None, None])
    V_lim = ss_q["V"][..., -1]                                   # (L, NV) path speed at the limit
    k_lim = ss_q["kappa"][..., -1]
    # resample onto a common uniform path-speed grid and lateral use r = kappa / kappa_max
    v_grid = np.linspace(V_MIN_GRID, st.v_max, st.n_speed)
    kappa_max = np.empty((len(mus), len(v_grid)))
    F = np.empty((len(mus), len(v_grid), n_r))
    for q_mu in range(len(mus)):
        order = np.argsort(V_lim[q_mu])
        kappa_max[q_mu] = np.interp(v_grid, V_lim[q_mu][order], k_lim[q_mu][order])
        Fr = np.empty((len(vx), n_r))
        for i in range(len(vx)):
            k_row = ss_q["kappa"][q_mu, i]
            Fr[i] = np.interp(r * k_row[-1], k_row, ss_q["F_corner"][q_mu, i])
        for j in range(n_r):
            F[q_mu, :, j] = np.interp(v_grid, vx, Fr[:, j])
    return CorneringTable(mus=mus, v=v_grid, kappa_max=kappa_max, r=r, F_corner=F)


# ---------------------------------------------------------------------------------------------
# longitudinal limits
# ---------------------------------------------------------------------------------------------
def motor_acceleration(v, params: VehicleParams = ORCA, d=None, limits: InputLimits = ORCA_LIMITS):
    """Straight-line acceleration ``((Cm1 - Cm2 v) d - Cr0 - Cr2 v^2) / m`` [m/s^2] at duty ``d``
    (default ``limits.d_max``; ``limits.d_min`` gives the actuator braking, negative)."""
    p = params
    d = limits.d_max if d is None else d
    v = np.asarray(v, float)
    return ((p.Cm1 - p.Cm2 * v) * d - p.Cr0 - p.Cr2 * v ** 2) / p.m


def braking_deceleration(v, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS):
    """Largest straight-line deceleration of the car [m/s^2, > 0] at speed ``v``: ``d = d_min``."""
    return -motor_acceleration(v, params, limits.d_min, limits)


# ---------------------------------------------------------------------------------------------
# library
# ---------------------------------------------------------------------------------------------
def grid_interpolation(mus: np.ndarray, mu: float) -> tuple[int, int, float]:
    """``(i, j, f)`` of linear interpolation at ``mu`` on the increasing grid ``mus (L,)``: the value
    is ``(1 - f) a[i] + f a[j]``, clamped at the grid's ends (:class:`LlampcInputError` if not finite)."""
    mu = float(mu)
    if not np.isfinite(mu):
        raise LlampcInputError(f"mu must be finite, got {mu!r}")
    if len(mus) == 1 or mu <= mus[0]:
        return 0, 0, 0.0
    if mu >= mus[-1]:
        return len(mus) - 1, len(mus) - 1, 0.0
    j = int(np.searchsorted(mus, mu)) - 1
    return j, j + 1, (mu - mus[j]) / (mus[j + 1] - mus[j])


@dataclass(frozen=True)
class SpeedProfileLibrary:
    """Speed profiles along a race line for a grid of friction coefficients.

    ``mus (L,)`` increasing; ``s (K,)`` arc length of the race-line points [m]; ``length`` [m];
    ``v (L, K)`` planned speed [m/s]; ``v_corner (L, K)`` the cornering limit alone [m/s].
    """

    mus: np.ndarray
    s: np.ndarray
    length: float
    v: np.ndarray
    v_corner: np.ndarray

    def __post_init__(self):
        for name in ("mus", "s", "v", "v_corner"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "length", float(self.length))
        if self.v.shape != (len(self.mus), len(self.s)):
            raise LlampcInputError(f"SpeedProfileLibrary.v must have shape {(len(self.mus), len(self.s))}, "
                                   f"got {self.v.shape}")
        if len(self.mus) > 1 and np.any(np.diff(self.mus) <= 0):
            raise LlampcInputError("SpeedProfileLibrary.mus must be strictly increasing")

    def interpolation(self, mu: float) -> tuple[int, int, float]:
        """``(i, j, f)``: the profile at ``mu`` is ``(1 - f) v[i] + f v[j]`` (clamped at the grid ends)."""
        return grid_interpolation(self.mus, mu)

    def speed(self, mu: float) -> np.ndarray:
        """Profile ``(K,)`` [m/s] for friction ``mu``: linear in mu, clamped at the grid ends."""
        i, j, f = self.interpolation(mu)
        return (1 - f) * self.v[i] + f * self.v[j]

    def speed_at(self, mu: float, s) -> np.ndarray:
        """Planned speed [m/s] at arc length(s) ``s (...)`` (wraps) for friction ``mu``."""
        return np.interp(np.mod(np.asarray(s, float), self.length), self.s, self.speed(mu),
                         period=self.length)

    def lap_time(self, mu: float) -> float:
        """Lap time [s] of the profile for ``mu`` (constant acceleration within each segment)."""
        return profile_lap_time(self.speed(mu), self.length)


def profile_lap_time(v, length: float) -> float:
    """``sum ds * 2 / (v_k + v_{k+1})`` over the closed profile ``v (..., K)`` of a loop of ``length``."""
    v = np.asarray(v, float)
    ds = length / v.shape[-1]
    return np.sum(2.0 * ds / (v + np.roll(v, -1, axis=-1)), axis=-1)


class _Rates:
    """Longitudinal limits along the line for all ``L`` profiles at once: ``acc(v, kappa)`` (full
    throttle less the cornering resistance) and ``dec(v, kappa)`` (actuator braking) [m/s^2]."""

    def __init__(self, table: CorneringTable, params: VehicleParams, limits: InputLimits,
                 st: SpeedProfileSettings):
        self.table, self.p, self.limits, self.st = table, params, limits, st
        self.grip = table.mus * G

    def lat_use(self, v, k):
        return np.clip(np.abs(k) / np.maximum(self.table.kappa_max_at(v), 1e-9), 0.0, 1.0)

    def acc(self, v, k):
        v = np.maximum(v, V_MIN_GRID)
        r = self.lat_use(v, k)
        a = motor_acceleration(v, self.p, self.limits.d_max, self.limits) - self.table.corner_force_at(v, r) / self.p.m
        if self.st.friction_ellipse:
            a = np.minimum(a, self.grip * np.sqrt(1.0 - r ** 2))
        return a

    def dec(self, v, k):
        v = np.maximum(v, V_MIN_GRID)
        b = braking_deceleration(v, self.p, self.limits)
        if self.st.corner_drag_braking:
            b = b + self.table.corner_force_at(v, self.lat_use(v, k)) / self.p.m
        if self.st.friction_ellipse:
            b = np.minimum(b, self.grip * np.sqrt(1.0 - self.lat_use(v, k) ** 2))
        return b


def _rk4_segment(v0, k0, k1, rate, ds: float, substeps: int):
    """Speed at the end of one segment of length ``ds``: RK4 on ``w = v^2``,
    ``dw/ds = 2 rate(sqrt(w), kappa(s))`` with the curvature linear from ``k0`` to ``k1``."""
    w = v0 ** 2
    h = ds / substeps
    for m in range(substeps):
        ka, kb = k0 + (k1 - k0) * m / substeps, k0 + (k1 - k0) * (m + 1) / substeps
        km = 0.5 * (ka + kb)
        f1 = 2 * rate(np.sqrt(np.maximum(w, 0)), ka)
        f2 = 2 * rate(np.sqrt(np.maximum(w + 0.5 * h * f1, 0)), km)
        f3 = 2 * rate(np.sqrt(np.maximum(w + 0.5 * h * f2, 0)), km)
        f4 = 2 * rate(np.sqrt(np.maximum(w + h * f3, 0)), kb)
        w = w + h / 6 * (f1 + 2 * f2 + 2 * f3 + f4)
    return np.sqrt(np.maximum(w, V_MIN_GRID ** 2))


def _periodic_pass(cap, kappa, rate, ds: float, substeps: int, forward: bool):
    """One periodic pass ``(L, K)`` under the speed cap ``cap (L, K)``, from point 0 forwards
    (accelerating, ``rate = acc``) or backwards (braking, ``rate = dec``), repeated lap after lap
    until the speed at the start line stops changing (at most :data:`MAX_LAPS`)."""
    K = len(kappa)
    pairs = ([(k, (k + 1) % K) for k in range(K)] if forward
             else [(k % K, (k - 1) % K) for k in range(K, 0, -1)])
    out = cap.copy()
    v = cap[:, 0].copy()
    for lap in range(MAX_LAPS):
        v_start = v.copy()
        for a, b in pairs:
            v = np.minimum(_rk4_segment(v, kappa[a], kappa[b], rate, ds, substeps), cap[:, b])
            out[:, b] = v
        if lap >= 1 and np.max(np.abs(v - v_start)) < 1e-10:
            break
    return out


def _passes(kappa, ds, v_corner, table: CorneringTable, params, limits, st: SpeedProfileSettings):
    """Periodic forward (acceleration) then backward (braking) passes for all L profiles."""
    rates = _Rates(table, params, limits, st)
    v_f = _periodic_pass(v_corner, kappa, rates.acc, ds, st.substeps, forward=True)
    return _periodic_pass(v_f, kappa, rates.dec, ds, st.substeps, forward=False)


def build_library(raceline: RaceLine, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                  mus=None, settings: SpeedProfileSettings | None = None,
                  table: CorneringTable | None = None) -> SpeedProfileLibrary:
    """Minimum-time speed profiles along ``raceline`` for the friction values ``mus (L,)``
    (default: ``settings.mus``, 0.3 ... 1.2 step 0.05). See the module docstring for the limits."""
    st = settings or SpeedProfileSettings()
    mus = st.mus if mus is None else np.atleast_1d(np.asarray(mus, float))
    if mus.ndim != 1 or len(mus) == 0 or not np.all(np.isfinite(mus)) or np.any(mus <= 0):
        raise LlampcInputError(f"mus must be a non-empty 1-D array of positive numbers, got {mus!r}")
    mus = np.unique(mus)
    if table is None or not np.array_equal(table.mus, mus):
        table = cornering_table(mus, params, limits, st)
    kappa = np.asarray(raceline.kappa, float)
    v_corner = table.corner_speed(kappa)                         # (L, K)
    v = _passes(kappa, raceline.ds, v_corner, table, params, limits, st) * st.safety_factor
    return SpeedProfileLibrary(mus=mus, s=raceline.s, length=raceline.length, v=v, v_corner=v_corner)


__all__ = ["CorneringTable", "SpeedProfileLibrary", "SpeedProfileSettings", "braking_deceleration",
           "build_library", "cornering_table", "motor_acceleration", "profile_lap_time",
           "steady_state_corner"]
