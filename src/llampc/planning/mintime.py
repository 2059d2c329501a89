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
steering rate's bounds of :class:`~llampc.vehicle.InputLimits` (the steering angle optionally
``steer_margin`` inside its bound, a reserve for the MPC in steering-limited corners); the car's body, a rectangle of
``half_width`` x ``half_length`` about its centre of mass, at least ``allowance`` inside each
border; ``|chi| <= max_heading_error`` (the model's Pacejka curves keep rising to unrealistic slip
angles, so without this bound the optimum drifts; see ``shared/reference/time_optimal_laps.md``);
optionally the body side-slip ``|atan(vy / vx)| <= max_slip`` (at low grip the optimum drifts through
slow corners even within the heading bound; see benchmarks/README.md) and the lateral speed
(:func:`lateral_speed_bound`); ``vx >= v_min``. IPOPT minimises the lap time. This is the formulation of Christ et al. (2019)
and TUM's ``mintime`` planner, on the MPC's own model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import in_range, positive, setting, validate
from ..vehicle import ORCA, ORCA_LIMITS, InputLimits, VehicleParams
from ..vehicle.dynamics import casadi_ops, dynamic_bicycle
from ..vehicle.params import G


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
    max_slip: float = setting(math.pi / 2, "bound on the body side-slip angle |atan(vy / vx)| [rad] (pi / 2: off); "
                              "the low-grip optimum otherwise drifts through slow corners at side-slips the "
                              "MPC cannot follow", check=in_range(0.05, math.pi / 2))
    max_lateral_speed: float = setting(0.0, "bound on the body's lateral speed |vy| [m/s] (0: off): the sliding "
                                       "speed of a drift, long drifts at speed being the ones the MPC loses",
                                       check=lambda v: None if v >= 0 else "must be >= 0")
    lateral_speed_ratio: float = setting(0.0, "scale-free bound on the lateral speed: |vy| <= ratio x sqrt(mu g w) "
                                         "with the lap's friction mu and the track's local half-width w (0: "
                                         "off); ratio 1: a slide stopped sideways at full grip within half the "
                                         "half-width", check=lambda v: None if v >= 0 else "must be >= 0")
    allowance_low: float = setting(-1.0, "allowance [m] of the laps below the grid's top friction (< 0: "
                                   "allowance); the top lap also serves the standing start",
                                   check=lambda v: None if v >= -1.0 else "must be >= -1")
    steer_margin: float = setting(0.0, "fraction of the steering bound kept in reserve: the laps steer at most "
                                  "(1 - margin) delta_max, so the MPC keeps steering authority to correct a "
                                  "tracking error in the steering-limited hairpins (0: off)", check=in_range(0.0, 0.5))
    path: str = setting("fixed", "library: 'fixed' (one path, the nominal friction's lap; the other laps are "
                        "the fastest along it, so a changing estimate changes only the speed) or 'per-mu' "
                        "(each friction's own lap, interpolated)", check=lambda v: None if v in ("fixed", "per-mu")
                        else "must be 'fixed' or 'per-mu'")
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
    xdot = dynamic_bicycle(x6, ca.vertcat(d, delta), ca.DM(params.theta), ca.DM(params.fixed), casadi_ops())
    sdot = (vx * ca.cos(chi) - vy * ca.sin(chi)) / (1 - n * kap)
    dz = ca.vertcat((vx * ca.sin(chi) + vy * ca.cos(chi)) / sdot, om / sdot - kap,
                    xdot[3] / sdot, xdot[4] / sdot, xdot[5] / sdot, r / sdot)
    return ca.Function("f_s", [z, w, kap], [dz, 1 / sdot])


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


def lateral_speed_bound(settings: MinTimeSettings, mu: float, wl, wr) -> np.ndarray | None:
    """Bound on ``|vy|`` at each node [m/s] (``None``: none): the smaller of ``max_lateral_speed``
    and ``lateral_speed_ratio x sqrt(mu g w)`` (``w``: the half-width ``(wl + wr) / 2`` there). The
    ratio's form is scale-free and follows the time scaling of a lap with friction (speeds ~ sqrt(mu));
    see benchmarks/README.md."""
    bounds = []
    if settings.max_lateral_speed > 0:
        bounds.append(np.full(np.size(wl), settings.max_lateral_speed))
    if settings.lateral_speed_ratio > 0:
        w = 0.5 * (np.asarray(wl, float) + np.asarray(wr, float))
        bounds.append(settings.lateral_speed_ratio * np.sqrt(float(mu) * G * np.maximum(w, 0.0)))
    return np.minimum.reduce(bounds) if bounds else None


def _path_constraints(Z, settings: MinTimeSettings, wl, wr, kappa, mu):
    """``(g, lbg, ubg)`` of the node states ``Z (6, K)``: the car body ``allowance`` inside each
    border (half-widths ``wl, wr (K,)``), the offset on the regular side of the centre of curvature
    (``kappa (K,)``), with ``max_slip`` below pi / 2 ``|vy| <= tan(max_slip) vx`` (two linear
    constraints: smooth for IPOPT; ``vx >= v_min > 0``) and ``|vy|`` within
    :func:`lateral_speed_bound` (friction ``mu``)."""
    import casadi as ca

    K = Z.shape[1]
    n, chi = Z[0, :], Z[1, :]
    ext = settings.half_width * ca.cos(chi) + settings.half_length * ca.sqrt(ca.sin(chi) ** 2 + 1e-8)
    g = [n + ext - ca.DM(wl).T, -n + ext - ca.DM(wr).T, n * ca.DM(kappa).T]  # left, right, singularity
    ub = [np.full(2 * K, -settings.allowance), np.full(K, 0.98)]
    if settings.max_slip < math.pi / 2:
        tv = math.tan(settings.max_slip) * Z[2, :]
        g += [Z[3, :] - tv, -Z[3, :] - tv]
        ub.append(np.zeros(2 * K))
    vy_max = lateral_speed_bound(settings, mu, wl, wr)
    if vy_max is not None:
        g += [Z[3, :], -Z[3, :]]
        ub.append(np.concatenate([vy_max, vy_max]))
    ub = np.concatenate(ub)
    return ca.vertcat(*[ca.vec(x) for x in g]), np.full(ub.size, -np.inf), ub


def min_time_lap(track, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                 settings: MinTimeSettings = MinTimeSettings(), warm: MinTimeLap | None = None,
                 path_n: np.ndarray | None = None) -> MinTimeLap:
    """Solve the minimum-lap-time problem of the module docstring on ``track`` for ``params``.

    ``warm``: a solution on the same grid to start from (e.g. the neighbouring friction's).
    ``path_n (K,)``: fix the lateral offsets (the fastest way along a given path) instead of
    choosing them.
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
    g_path, lb_path, ub_path = _path_constraints(Z, settings, wl, wr, kap[:, 0], params.mu)
    g = ca.vertcat(ca.vec(g_dyn), g_path)
    lbg = np.concatenate([np.zeros(6 * K), lb_path])
    ubg = np.concatenate([np.zeros(6 * K), ub_path])

    x = ca.vertcat(ca.vec(Z), ca.vec(W))
    lbx, ubx = _variable_bounds(settings, limits, K, path_n)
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


def _variable_bounds(settings: MinTimeSettings, limits: InputLimits, K: int, path_n) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``(lbx, ubx)`` of the decision vector ``[vec(Z), vec(W)]``: heading error, minimum speed and
    steering margin on the states, the drive and steering-rate limits on the inputs, and the lateral offsets
    fixed to ``path_n`` when given."""
    big, steer = np.inf, limits.delta_max * (1.0 - settings.steer_margin)
    zlo = np.array([-big, -settings.max_heading_error, settings.v_min, -big, -big, -steer])
    zhi = np.array([big, settings.max_heading_error, big, big, big, steer])
    wlo = np.array([limits.d_min, -limits.delta_rate_max])
    whi = np.array([limits.d_max, limits.delta_rate_max])
    lbx = np.concatenate([np.tile(zlo, K), np.tile(wlo, K)])
    ubx = np.concatenate([np.tile(zhi, K), np.tile(whi, K)])
    if path_n is not None:
        lbx[0:6 * K:6] = ubx[0:6 * K:6] = np.asarray(path_n, float)
    return lbx, ubx


def _lap(track, s, zs, ws, dt, success, status, iters) -> MinTimeLap:
    centre, heading, _, _ = track.interpolate(s)
    xy = centre + zs[:, :1] * track.normal(s)
    t = np.concatenate([[0.0], np.cumsum(dt)[:-1]])
    return MinTimeLap(success, status, float(np.sum(dt)), s, zs[:, 0], zs[:, 1], zs[:, 2], zs[:, 3], zs[:, 4],
                      zs[:, 5], ws[:, 0], ws[:, 1], t, xy, heading + zs[:, 1], iters)


# ---------------------------------------------------------------------------------------------
# a library of laps over a friction grid
# ---------------------------------------------------------------------------------------------
MU_FACTORS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4)
"""Default friction grid of :func:`build_min_time_library`, as factors on the nominal ``Df, Dr``
(steps of 0.1: on the 0.15-step grid 1.0 .. 0.4 the per-mu Oracle's constant x 0.6 laps were 8.784-8.788 s on
ETHZ against 8.763-8.769 s with a lap at 0.6 itself, the cost of interpolating two laps' lines).
Above the nominal friction the library holds the nominal lap (the trajectory is clamped at the
grid's ends): along the nominal lap's path IPOPT reported the lap at x1.2 infeasible after 300-400
iterations (a local failure: more grip cannot make a path infeasible), and racing an estimate
above the nominal grip at the nominal lap's speed is the safe side."""


@dataclass(frozen=True)
class MinTimeLibrary:
    """Minimum-time laps for a grid of friction coefficients, on one grid of centre-line nodes.

    ``s (K,)`` centre-line arc length of the nodes [m]; ``centre (K, 2)``, ``normal (K, 2)`` the
    centre points and left unit normals there; ``length`` [m]; ``mus (L,)`` increasing; ``n (L, K)``
    lateral offsets [m] and ``v (L, K)`` speeds over ground [m/s] of the laps; ``lap_times (L,)``
    [s]. The trajectory at any ``mu`` is the linear interpolation in ``mu`` of the neighbouring
    laps' offsets and speeds, node by node (clamped at the grid's ends), so it moves continuously
    as a friction estimate moves.
    """

    s: np.ndarray
    centre: np.ndarray
    normal: np.ndarray
    length: float
    mus: np.ndarray
    n: np.ndarray
    v: np.ndarray
    lap_times: np.ndarray

    def __post_init__(self):
        for name in ("s", "centre", "normal", "mus", "n", "v", "lap_times"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        L, K = len(self.mus), len(self.s)
        if self.n.shape != (L, K) or self.v.shape != (L, K) or self.centre.shape != (K, 2):
            raise LlampcInputError(f"MinTimeLibrary: need n, v of shape {(L, K)} and centre (K, 2)")
        if L > 1 and np.any(np.diff(self.mus) <= 0):
            raise LlampcInputError("MinTimeLibrary.mus must be strictly increasing")

    def interpolation(self, mu: float) -> tuple[int, int, float]:
        """``(i, j, f)``: the lap at ``mu`` is ``(1 - f) lap[i] + f lap[j]`` (clamped at the ends)."""
        from .speed_profile import grid_interpolation

        return grid_interpolation(self.mus, mu)

    @property
    def path_moves(self) -> bool:
        """Whether the path depends on mu (false for a one-path library: only the speed does)."""
        return bool(np.any(self.n != self.n[:1]))

    def trajectory(self, mu: float) -> tuple[np.ndarray, np.ndarray]:
        """``(xy (K, 2) [m], v (K,) [m/s])`` of the lap at ``mu``."""
        a, b, f = self.interpolation(mu)
        n = (1 - f) * self.n[a] + f * self.n[b]
        v = (1 - f) * self.v[a] + f * self.v[b]
        return self.centre + n[:, None] * self.normal, v

    def speed(self, mu: float) -> np.ndarray:
        """Speeds ``(K,)`` of the lap at ``mu`` (the interface of a speed-profile library)."""
        return self.trajectory(mu)[1]


def build_min_time_library(track, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                           settings: MinTimeSettings = MinTimeSettings(), factors=MU_FACTORS,
                           progress=None) -> MinTimeLibrary:
    """Solve :func:`min_time_lap` at each friction factor of ``factors`` (on ``Df, Dr``), each
    warm-started from the solved one nearest to it. A factor whose solve fails is left out (with a warning); a
    library needs at least one. ``progress(i, total, text)`` is called after each solve."""
    import warnings

    laps, mus, solved = [], [], {}
    path_n = None
    if settings.path == "fixed":  # the nominal lap first: its path is every lap's
        factors = sorted(factors, key=lambda f: (abs(f - 1.0), -f))
    for i, f in enumerate(factors):
        p = params.scaled(Df=f, Dr=f)
        st = _lap_settings(settings, f < max(factors))
        # warm start from the solved friction nearest to this one (a far one can leave IPOPT infeasible)
        warm = solved[min(solved, key=lambda g: abs(g - f))] if solved else None
        lap = min_time_lap(track, p, limits, st, warm=warm, path_n=path_n)
        if not lap.success and warm is not None:  # a poor warm start: try cold once
            lap = min_time_lap(track, p, limits, st, path_n=path_n)
        if lap.success:
            laps.append(lap)
            mus.append(float(p.mu))
            solved[f] = lap
            if settings.path == "fixed" and path_n is None:
                path_n = lap.n
        else:
            warnings.warn(f"minimum-time lap at Df, Dr x {f} did not converge ({lap.status}); left out",
                          RuntimeWarning, stacklevel=2)
        if progress is not None:
            progress(i + 1, len(factors), f"min-time lap at mu = {p.mu:.3f}: {lap.lap_time:.3f} s")
    if not laps:
        raise LlampcInputError(f"no minimum-time lap converged on track {getattr(track, 'name', '?')!r}")
    order = np.argsort(mus)
    s = laps[0].s
    centre, _, _, _ = track.interpolate(s)
    return MinTimeLibrary(s=s, centre=centre, normal=track.normal(s), length=track.length,
                          mus=np.asarray(mus)[order], n=np.stack([laps[i].n for i in order]),
                          v=np.stack([np.hypot(laps[i].vx, laps[i].vy) for i in order]),
                          lap_times=np.array([laps[i].lap_time for i in order]))


def _lap_settings(settings: MinTimeSettings, below_top: bool) -> MinTimeSettings:
    """The settings of one lap of a library: ``allowance_low`` (when set) below the top friction."""
    import dataclasses

    if below_top and settings.allowance_low >= 0:
        return dataclasses.replace(settings, allowance=settings.allowance_low)
    return settings


MIN_TIME_CACHE_FORMAT = 1
"""Version of the min-time cache-entry layout (bump to invalidate old entries)."""


def min_time_cache_key(track, params: VehicleParams, limits: InputLimits, settings: MinTimeSettings,
                       factors) -> str:
    """Hex SHA-256 of every input of :func:`build_min_time_library` and of the package version."""
    import dataclasses
    import hashlib

    from .. import __version__
    from ..settings import to_dict
    from .cache import feed_digest

    h = hashlib.sha256()
    feed_digest(h, {"kind": "min-time", "format": MIN_TIME_CACHE_FORMAT, "version": __version__})
    feed_digest(h, [np.asarray(track.centre), np.asarray(track.w_left), np.asarray(track.w_right)])
    feed_digest(h, {f.name: np.asarray(getattr(params, f.name)).tolist() for f in dataclasses.fields(params)})
    feed_digest(h, dataclasses.asdict(limits))
    fields = to_dict(settings)
    for name, off in _KEY_OFF.items():  # options added later: off, they keep the entries made before them
        if fields.get(name) == off:
            fields.pop(name)
    feed_digest(h, fields)
    feed_digest(h, [float(f) for f in factors])
    return h.hexdigest()


_KEY_OFF = {"lateral_speed_ratio": 0.0, "allowance_low": -1.0, "steer_margin": 0.0}
"""Settings left out of the cache key at these (off) values."""

_LIB_ARRAYS = ("s", "centre", "normal", "mus", "n", "v", "lap_times")


def plan_min_time(track, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                  settings: MinTimeSettings = MinTimeSettings(), factors=MU_FACTORS, use_cache: bool = True,
                  progress=None) -> MinTimeLibrary:
    """:func:`build_min_time_library`, from the on-disk cache when an entry for exactly these
    inputs exists (``$LLAMPC_CACHE_DIR/planning/mintime-*.npz``, written atomically; an entry
    that cannot be read or is for another key is rebuilt)."""
    from ..fileio import atomic_write
    from .cache import cache_dir

    key = min_time_cache_key(track, params, limits, settings, factors)
    path = cache_dir() / "planning" / f"mintime-{key[:32]}.npz"
    if use_cache:
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return MinTimeLibrary(length=float(z["length"]), **{k: z[k] for k in _LIB_ARRAYS})
        except Exception:  # missing, corrupt, truncated or foreign: rebuild
            pass
    lib = build_min_time_library(track, params, limits, settings, factors, progress)
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, lambda f: np.savez(f, key=np.array(key), length=np.array(lib.length),
                                                  **{k: getattr(lib, k) for k in _LIB_ARRAYS}))
        except OSError:  # a read-only or full cache folder must not stop a race
            pass
    return lib


def raceline_of(library: MinTimeLibrary, mu: float):
    """The lap at ``mu`` as a :class:`~llampc.planning.RaceLine` (its points are the library's
    nodes, so a planner built on it keeps their indices; ``offset`` is the lateral offset)."""
    from .raceline import RaceLine

    xy, _ = library.trajectory(mu)
    closed = np.vstack([xy, xy[:1]])
    seg = np.diff(closed, axis=0)
    ds = np.linalg.norm(seg, axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds[:-1])])
    psi = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = np.angle(np.exp(1j * (heading - np.roll(heading, 1))))  # turn at each point [rad]
    kappa = turn / (0.5 * (ds + np.roll(ds, 1)))
    a, b, f = library.interpolation(mu)
    offset = (1 - f) * library.n[a] + f * library.n[b]
    return RaceLine(xy=xy, s=s, psi=psi, kappa=kappa, length=float(ds.sum()), offset=offset)


def plan_reference(track, settings=None, params: VehicleParams = ORCA, limits: InputLimits = ORCA_LIMITS,
                   progress: bool = False):
    """``(raceline, library)`` of the planner's reference mode (``settings``: a
    :class:`~llampc.planning.reference.PlannerSettings`, default its defaults):

    * ``"min-time"``: :func:`plan_min_time` with the car body of ``settings.half_width`` (and
      :class:`MinTimeSettings`' half length) kept ``settings.allowance`` inside the borders; the
      race line is the lap at the nominal friction (for plots and metrics), the library the laps;
    * ``"min-curvature"``: :func:`~llampc.planning.plan_track` (race line + speed-profile library).

    ``progress``: report the planning of laps not found in the cache on stderr."""
    from ..progress import progress as reporter
    from .cache import plan_track
    from .reference import PlannerSettings

    settings = settings or PlannerSettings()
    if settings.reference == "min-curvature":
        return plan_track(track, params=params, limits=limits, progress=progress)
    mt = MinTimeSettings(half_width=settings.half_width, allowance=settings.allowance, path=settings.path,
                         max_slip=settings.max_slip, max_lateral_speed=settings.max_lateral_speed,
                         lateral_speed_ratio=settings.lateral_speed_ratio, allowance_low=settings.allowance_low,
                         steer_margin=settings.steer_margin)
    factors = settings.mu_factors
    with reporter(len(factors), f"planning min-time laps of {getattr(track, 'name', 'track')}",
                  unit="laps", enabled=progress) as bar:
        lib = plan_min_time(track, params, limits, mt, factors, progress=lambda i, n, text: bar.update(1))
    return raceline_of(lib, float(params.mu)), lib
