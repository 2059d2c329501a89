"""Minimum-lap-time periodic trajectories of the dynamic bicycle model (spatial-domain optimal control).

The car is described in curvilinear coordinates along the track's centre line: arc length ``s``
[m], lateral offset ``n`` [m] (positive left) and heading error ``chi = psi - psi_c(s)`` [rad].
With ``sdot = (vx cos chi - vy sin chi) / (1 - n kappa(s))`` the time dynamics of
:func:`~llampc.vehicle.dynamics.dynamic_bicycle` become dynamics in ``s``::

    dn/ds     = (vx sin chi + vy cos chi) / sdot
    dchi/ds   = omega / sdot - kappa(s)
    dv/ds     = (dv/dt) / sdot               for v in (vx, vy, omega)
    ddelta/ds = r / sdot                     r: steering rate [rad/s]
    dt/ds     = 1 / sdot                     (the lap time is its integral)

State ``z = [n, chi, vx, vy, omega, delta]``, control ``w = [d, r]`` (PWM duty, steering rate),
piecewise constant on ``intervals`` equal steps of ``s``, one RK4 step each (multiple shooting),
periodic (the state after the last interval is the first). Constraints: the inputs' and the
steering rate's bounds of :class:`~llampc.vehicle.InputLimits`; the car's body, a rectangle of
``half_width`` x ``half_length`` about its centre of mass, at least ``allowance`` inside each
border; ``|chi| <= max_heading_error`` (the model's Pacejka curves keep rising to unrealistic slip
angles, so without this bound the optimum drifts; see ``shared/reference/time_optimal_laps.md``);
``vx >= v_min``. IPOPT minimises the lap time. This is the formulation of Christ et al. (2019)
and TUM's ``mintime`` planner, on the MPC's own model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import in_range, positive, setting, validate
from ..vehicle import ORCA, ORCA_LIMITS, InputLimits, VehicleParams
from ..vehicle.dynamics import dynamic_bicycle


@dataclass(frozen=True)
class MinTimeSettings:
    """Settings of the minimum-lap-time problem (TOML table ``[planner.mintime]`` once wired in)."""

    intervals: int = setting(400, "number of equal arc-length intervals of the lap", check=in_range(20, 100_000))
    half_width: float = setting(0.023, "half of the car body's width [m]", check=lambda v: None if v >= 0 else "must be >= 0")
    half_length: float = setting(0.05, "half of the car body's length [m]", check=lambda v: None if v >= 0 else "must be >= 0")
    allowance: float = setting(0.01, "clearance of the body to each border, for tracking error [m]",
                               check=lambda v: None if v >= 0 else "must be >= 0")
    substeps: int = setting(4, "RK4 steps per interval (the tyre dynamics are stiff: one step of a slow "
                            "interval is inaccurate, and the optimiser exploits the error)", check=in_range(1, 100))
    max_heading_error: float = setting(1.0, "bound on |psi - psi_centre| [rad]", check=in_range(0.05, math.pi))
    v_min: float = setting(0.3, "lowest longitudinal speed [m/s] (keeps the slip angles regular)", check=positive)
    max_iter: int = setting(3000, "most IPOPT iterations", check=in_range(1, 100_000))
    tol: float = setting(1e-8, "IPOPT tolerance", check=positive)

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class MinTimeLap:
    """A minimum-time lap: node values at ``s`` (``(K,)``, the first node not repeated).

    ``success`` IPOPT converged; ``lap_time`` [s]; ``status`` IPOPT's return status; ``s, n, chi``
    [m, m, rad]; ``vx, vy, omega`` [m/s, m/s, rad/s]; ``delta`` [rad] (states); ``d`` [-], ``r``
    [rad/s] (controls of the interval starting at the node); ``t`` [s] time at each node;
    ``xy`` ``(K, 2)`` [m] and ``psi`` [rad] global pose; ``iterations``.
    """

    success: bool
    status: str
    lap_time: float
    s: np.ndarray
    n: np.ndarray
    chi: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    omega: np.ndarray
    delta: np.ndarray
    d: np.ndarray
    r: np.ndarray
    t: np.ndarray
    xy: np.ndarray
    psi: np.ndarray
    iterations: int

    @property
    def z(self) -> np.ndarray:
        """States ``(K, 6)`` ``[n, chi, vx, vy, omega, delta]`` (a warm start for a neighbour)."""
        return np.stack([self.n, self.chi, self.vx, self.vy, self.omega, self.delta], axis=1)

    @property
    def w(self) -> np.ndarray:
        """Controls ``(K, 2)`` ``[d, r]``."""
        return np.stack([self.d, self.r], axis=1)


def _spatial_rhs(params: VehicleParams):
    """CasADi ``f(z[6], w[2], kappa) -> (dz/ds [6], dt/ds)``."""
    import casadi as ca

    z, w, kap = ca.SX.sym("z", 6), ca.SX.sym("w", 2), ca.SX.sym("kappa")
    n, chi, vx, vy, om, delta = (z[i] for i in range(6))
    d, r = w[0], w[1]
    x6 = ca.vertcat(0, 0, chi, vx, vy, om)  # position is irrelevant to the body dynamics
    xdot = dynamic_bicycle(x6, ca.vertcat(d, delta), ca.DM(params.theta), ca.DM(params.fixed), _ops())
    sdot = (vx * ca.cos(chi) - vy * ca.sin(chi)) / (1 - n * kap)
    dz = ca.vertcat((vx * ca.sin(chi) + vy * ca.cos(chi)) / sdot, om / sdot - kap,
                    xdot[3] / sdot, xdot[4] / sdot, xdot[5] / sdot, r / sdot)
    return ca.Function("f_s", [z, w, kap], [dz, 1 / sdot])


def _ops():
    from ..vehicle.dynamics import _casadi_ops

    return _casadi_ops()


def _rk4_interval(f, h: float, substeps: int):
    """CasADi ``F(z, w, kappa[2 m + 1]) -> (z_next, dt)``: ``m = substeps`` RK4 steps over ``h``
    metres (``kappa`` at the start, middle and end of each step, shared between neighbours)."""
    import casadi as ca

    m = int(substeps)
    z0, w, k = ca.SX.sym("z", 6), ca.SX.sym("w", 2), ca.SX.sym("k", 2 * m + 1)
    z, hs, t = z0, h / m, 0
    for i in range(m):
        ka, kb, kc = k[2 * i], k[2 * i + 1], k[2 * i + 2]
        k1, t1 = f(z, w, ka)
        k2, t2 = f(z + hs / 2 * k1, w, kb)
        k3, t3 = f(z + hs / 2 * k2, w, kb)
        k4, t4 = f(z + hs * k3, w, kc)
        z = z + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t = t + hs / 6 * (t1 + 2 * t2 + 2 * t3 + t4)
    return ca.Function("F", [z0, w, k], [z, t])


def _initial_guess(kappa: np.ndarray, v0: float) -> tuple[np.ndarray, np.ndarray]:
    K = kappa.size
    z = np.zeros((K, 6))
    z[:, 2] = v0
    return z, np.tile([0.3, 0.0], (K, 1))


def min_time_lap(track, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                 settings: MinTimeSettings = MinTimeSettings(), warm: MinTimeLap | None = None) -> MinTimeLap:
    """Solve the minimum-lap-time problem of the module docstring on ``track`` for ``params``.

    ``warm``: a solution on the same grid to start from (e.g. the neighbouring friction's).
    Returns a :class:`MinTimeLap`; ``success`` is false when IPOPT did not converge (the iterate
    it stopped at is returned, never a silent wrong answer: check ``success``).
    """
    import casadi as ca

    K = int(settings.intervals)
    h = track.length / K
    s = np.arange(K) * h
    m = int(settings.substeps)
    kap = track.curvature(s[:, None] + (h / (2 * m)) * np.arange(2 * m + 1)[None, :])  # (K, 2m + 1)
    _, _, wl, wr = track.interpolate(s)
    if warm is not None and warm.s.size != K:
        raise LlampcInputError(f"warm start has {warm.s.size} nodes, the problem {K}")
    F = _rk4_interval(_spatial_rhs(params), h, m).map(K)

    Z, W = ca.MX.sym("Z", 6, K), ca.MX.sym("W", 2, K)
    znext, dts = F(Z, W, ca.DM(kap.T))
    g_dyn = znext - ca.horzcat(Z[:, 1:], Z[:, :1])  # periodic multiple shooting
    n, chi = Z[0, :], Z[1, :]
    ext = settings.half_width * ca.cos(chi) + settings.half_length * ca.sqrt(ca.sin(chi) ** 2 + 1e-8)
    g_left = n + ext - ca.DM(wl).T           # <= -allowance
    g_right = -n + ext - ca.DM(wr).T          # <= -allowance
    g_sing = n * ca.DM(kap[:, 0]).T           # <= 0.98: stays on the regular side of the centre of curvature
    g = ca.vertcat(ca.vec(g_dyn), ca.vec(g_left), ca.vec(g_right), ca.vec(g_sing))
    ng = 6 * K
    lbg = np.concatenate([np.zeros(ng), np.full(3 * K, -np.inf)])
    ubg = np.concatenate([np.zeros(ng), np.full(2 * K, -settings.allowance), np.full(K, 0.98)])

    big = np.inf
    zlo = np.array([-big, -settings.max_heading_error, settings.v_min, -big, -big, -limits.delta_max])
    zhi = np.array([big, settings.max_heading_error, big, big, big, limits.delta_max])
    wlo = np.array([limits.d_min, -limits.delta_rate_max])
    whi = np.array([limits.d_max, limits.delta_rate_max])
    x = ca.vertcat(ca.vec(Z), ca.vec(W))
    lbx = np.concatenate([np.tile(zlo, K), np.tile(wlo, K)])
    ubx = np.concatenate([np.tile(zhi, K), np.tile(whi, K)])
    z0, w0 = (warm.z, warm.w) if warm is not None else _initial_guess(kap[:, 0], 1.0)
    x0 = np.concatenate([z0.reshape(-1), w0.reshape(-1)])

    opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "max_iter": settings.max_iter,
                                            "tol": settings.tol, "mu_strategy": "adaptive"}}
    solver = ca.nlpsol("mintime", "ipopt", {"x": x, "f": ca.sum2(dts), "g": g}, opts)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    xv = np.asarray(sol["x"]).reshape(-1)
    zs = xv[:6 * K].reshape(K, 6)
    ws = xv[6 * K:].reshape(K, 2)
    dt = np.asarray(ca.Function("dts", [x], [dts])(xv)).reshape(-1)
    return _lap(track, s, zs, ws, dt, bool(stats["success"]), str(stats["return_status"]),
                int(stats.get("iter_count", -1)))


def _lap(track, s, zs, ws, dt, success, status, iters) -> MinTimeLap:
    centre, heading, _, _ = track.interpolate(s)
    xy = centre + zs[:, :1] * track.normal(s)
    t = np.concatenate([[0.0], np.cumsum(dt)[:-1]])
    return MinTimeLap(success, status, float(np.sum(dt)), s, zs[:, 0], zs[:, 1], zs[:, 2], zs[:, 3], zs[:, 4],
                      zs[:, 5], ws[:, 0], ws[:, 1], t, xy, heading + zs[:, 1], iters)
