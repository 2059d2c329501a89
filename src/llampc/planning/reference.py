"""The MPC reference planner: H points along the race line, spaced by the speed profile at the
current friction estimate, plus the local track corridor for the boundary constraints.

Per step (the hot path) the planner does a local projection of the car onto the race line (a
window of race-line points around the previous match, wrapping across the start line; its cost:
see benchmarks/README.md), then places the ``H`` reference points where a car driving the
speed profile from there would be after ``Ts, 2 Ts, ..., H Ts``: with the profile's travel time
``T(s) = int ds / v`` (trapezoidal in ``1/v``), ``s_k = T^-1(T(s0) + k Ts)``, vectorised, exact for
the piecewise profile and wrapping across the start line. ``v`` is the library's profile
interpolated at the estimated ``mu`` and scaled by ``speed_scale``; with a
:class:`~llampc.planning.SpeedProfileLibrary` it is interpolated only on the slice of race-line points
the horizon reaches (``mu`` changes every step with LLA-MPC). The corridor of each reference point
comes from the track point the race-line point projects to (precomputed once).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from ..errors import LlampcInputError
from ..settings import (
    in_range,
    integer,
    non_negative,
    one_of,
    positive,
    setting,
    validate,
)
from ..tracks.geometry import ClosedPolyline
from .mintime import MU_FACTORS


def _factors(v):
    try:
        f = [float(x) for x in v]
    except (TypeError, ValueError):
        return "must be a list of numbers"
    if not f or not all(0 < x <= 10 and np.isfinite(x) for x in f) or len(set(f)) != len(f):
        return "must be distinct factors in (0, 10]"
    return None


@dataclass(frozen=True)
class PlannerSettings:
    """Settings of the reference planner."""

    speed_scale: float = setting(1.0, "factor on the planned speed profile (the paper uses 0.9)",
                                 check=in_range(0.0, 2.0, lo_open=True))
    boundary_margin: float = setting(0.02, "extra margin [m] of the MPC corridor beyond the car's half-width "
                                     "(0.02: keeps the whole body inside after a drop; see benchmarks/README.md)",
                                     check=non_negative)
    half_width: float = setting(0.023, "half-width of the car [m] (corridor shrinks by it)", check=non_negative)
    min_speed: float = setting(0.3, "lowest reference speed [m/s] (so the reference always moves on)",
                               check=positive)
    search_window: int = setting(40, "race-line points searched either side of the last match", check=positive)
    reference: str = setting("min-time", "the reference: 'min-time' (minimum-lap-time laps of the MPC's model "
                             "for a friction grid along one path, llampc.planning.mintime; the car starts on "
                             "its path) or 'min-curvature' (the paper's: the minimum-curvature line with a "
                             "quasi-steady-state speed profile; the car starts on the centre line)",
                             check=one_of("min-time", "min-curvature"))
    launch_accel: float = setting(0.0, "cap the reference speed ahead of the car by sqrt(vx^2 + 2 a ds), the "
                                  "speed reachable from the car's own with acceleration a [m/s^2] (a standing "
                                  "start, a slow car after a spin); 0: off", check=non_negative)
    path: str = setting("per-mu", "min-time: 'fixed' (one path, the nominal friction's lap; the other laps are the "
                        "fastest along it) or 'per-mu' (each friction's own lap, interpolated)",
                        check=one_of("fixed", "per-mu"))
    mu_factors: tuple[float, ...] = setting(MU_FACTORS, "min-time: the friction grid, factors "
                                            "on the nominal Df, Dr", check=_factors)
    path_lock: float = setting(0.4, "per-mu min-time path: when the path moves, the current line is held from "
                               "this travel time [s] behind the car to its first crossing with the new line at "
                               "least as far ahead, and driven there at most at its own speeds time-scaled to "
                               "the new friction, x sqrt(mu_new / mu_old) (feasible by construction), so the "
                               "path never jumps under the car; 0: the whole path and speeds move at once",
                               check=non_negative)
    path_hysteresis: float = setting(0.04, "per-mu min-time path: the path moves only when the friction "
                                     "estimate has moved by more than this fraction of the library's top "
                                     "friction (the nominal one) from the path's; the speeds follow every "
                                     "change; with path_lock > 0",
                                     check=in_range(0.0, 1.0))
    path_start_hold: float = setting(1.0, "per-mu min-time path: the path stays the first one for this time [s] "
                                     "from the start (a friction estimate's start-up transient does not move "
                                     "it), driven at most at its own lap's speeds time-scaled to the estimate, "
                                     "x sqrt(mu / mu_path); 0: off; with path_lock > 0", check=non_negative)
    path_window: int = setting(0, "per-mu min-time path: besides path_hysteresis, the path also moves to the "
                               "median of the friction estimates since its last move once there are this many "
                               "of them, if it differs from the path's by more than path_window_hysteresis (a "
                               "move at the bottom of a brief plunge of the estimate is corrected once the "
                               "plunge is over); 0: off; with path_lock > 0", check=integer(0))
    path_window_hysteresis: float = setting(0.04, "per-mu min-time path with path_window: the change of the "
                                            "median (a fraction of the library's top friction) that moves the "
                                            "path", check=in_range(0.0, 1.0))
    path_scaled_speeds: bool = setting(False, "per-mu min-time path: while the estimate is below the path's "
                                       "friction (a change within path_hysteresis), its speeds are at most the "
                                       "path's own lap's time-scaled to the estimate, x sqrt(mu / mu_path) "
                                       "(feasible on that line), not only the lap's at the estimate (on its own "
                                       "line); with path_lock > 0")
    mu_quantile: float = setting(0.5, "plan on this quantile of the friction estimate, mu + z(q) x mu_std for a "
                                 "normal spread mu_std (0.5: the estimate itself; 0.1: 1.28 standard deviations "
                                 "lower, conservative); a controller without a spread plans on its mu",
                                 check=in_range(0.0, 1.0, lo_open=True, hi_open=True))
    allowance: float = setting(0.01, "min-time: clearance of the car body to each border in the planned laps, "
                               "for tracking error [m]", check=non_negative)
    max_slip: float = setting(math.pi / 2, "min-time: bound on the planned laps' body side-slip angle "
                              "|atan(vy / vx)| [rad] (pi / 2: off; at low grip the optimum otherwise drifts "
                              "through slow corners where the MPC cannot follow it)",
                              check=in_range(0.05, math.pi / 2))
    max_lateral_speed: float = setting(0.0, "min-time: bound on the planned laps' lateral speed |vy| [m/s] "
                                       "(0: off; the sliding speed of a drift)", check=non_negative)
    lateral_speed_ratio: float = setting(0.9, "min-time: scale-free bound on the planned laps' lateral speed, "
                                         "|vy| <= ratio x sqrt(mu g w) with each lap's friction mu and the "
                                         "track's local half-width w (0: off; 1: a slide stopped sideways at "
                                         "full grip within half the half-width)", check=non_negative)
    allowance_low: float = setting(-1.0, "min-time: allowance [m] of the laps below the grid's top friction "
                                   "(< 0: allowance); the top lap is also the standing start's",
                                   check=lambda v: None if v >= -1.0 else "must be >= -1")
    steer_margin: float = setting(0.0, "min-time: fraction of the steering bound the planned laps keep in "
                                  "reserve (they steer at most (1 - margin) delta_max), so the MPC can still "
                                  "correct a tracking error in a steering-limited hairpin (0: off)",
                                  check=in_range(0.0, 0.5))

    def __post_init__(self):
        if _factors(self.mu_factors) is None:  # TOML gives a list: store a tuple of floats
            object.__setattr__(self, "mu_factors", tuple(float(x) for x in self.mu_factors))
        validate(self)


@dataclass(frozen=True)
class Boundary:
    """Track corridor of the MPC stages ``k = 1..H``: the planner makes it, the NMPC's soft
    boundary constraint uses it.

    ``lo_k - s_k <= (p_k - c_k) . n_k <= hi_k + s_k`` with ``c`` points (H, 2) [m], unit normals
    ``n`` (H, 2), bounds ``lo``, ``hi`` (H,) [m] (``lo <= hi``).
    """

    c: np.ndarray
    n: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self):
        for name in ("c", "n", "lo", "hi"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))
        H = self.lo.shape[0] if self.lo.ndim == 1 else -1
        if not (self.c.shape == (H, 2) and self.n.shape == (H, 2) and self.lo.shape == (H,)
                and self.hi.shape == (H,)):
            raise LlampcInputError(f"Boundary: need c (H,2), n (H,2), lo (H,), hi (H,); got {self.c.shape}, "
                                   f"{self.n.shape}, {self.lo.shape}, {self.hi.shape}")
        if np.any(self.lo > self.hi):
            raise LlampcInputError("Boundary: lo must be <= hi at every stage")

    @classmethod
    def free(cls, horizon: int) -> "Boundary":
        """No boundary (a constraint ``-1 <= 0 <= 1`` that never binds)."""
        return cls(np.zeros((horizon, 2)), np.zeros((horizon, 2)), -np.ones(horizon), np.ones(horizon))


@dataclass(frozen=True)
class Reference:
    """One step's reference: positions ``xy (H,2)``, their race-line arc lengths ``s (H,)``,
    speeds ``v (H,)`` [m/s], the car's race-line arc length ``s0`` and lateral error ``e0`` [m],
    and the :class:`Boundary` (corridor)."""

    xy: np.ndarray
    s: np.ndarray
    v: np.ndarray
    s0: float
    e0: float
    corridor: Boundary


class Planner:
    """Reference generator over a race line and a speed-profile library.

    Parameters
    ----------
    raceline: object with ``xy (K,2)``, ``s (K,)``, ``length`` (a :class:`~llampc.planning.RaceLine`).
    library: object with ``speed(mu) -> (K,)`` (a :class:`~llampc.planning.SpeedProfileLibrary`).
    track: the :class:`~llampc.tracks.Track` the race line lies on (for the corridor).
    horizon, dt: number of reference points and their time spacing [s].
    """

    def __init__(self, raceline, library, track, horizon: int, dt: float,
                 settings: PlannerSettings = PlannerSettings()):
        if not horizon >= 1:
            raise LlampcInputError(f"Planner: horizon must be >= 1, got {horizon!r}")
        if not dt > 0:
            raise LlampcInputError(f"Planner: dt must be > 0, got {dt!r}")
        self.settings = settings
        self.H, self.dt = int(horizon), float(dt)
        self.library = library
        self._set_path(np.asarray(raceline.xy, float), np.asarray(raceline.s, float), float(raceline.length))
        K = self.K
        nodes = callable(getattr(library, "trajectory", None))  # laps on centre-line nodes (min-time)
        self._moving = nodes and bool(getattr(library, "path_moves", True))
        """A library whose path moves with mu: the path is recomputed when mu changes."""
        self._path_mu = None
        q = settings.mu_quantile
        self._z = 0.0 if q == 0.5 else NormalDist().inv_cdf(q)
        """Standard deviations of the spread added to mu (``mu_quantile``; 0: plan on the estimate)."""
        self._blend = self._moving and settings.path_lock > 0
        """Hold the line under the car until it meets the new mu's line (:meth:`_blend_to`)."""
        self._n_cur = self._held = None
        self._mu_p = self._mu_v = self._target_mu = None
        self._steps = 0
        """Calls of :meth:`_blend_to` since the start (``path_start_hold``)."""
        self._path_recent = deque(maxlen=settings.path_window) if settings.path_window > 0 else None  # since a move
        self._hyst = settings.path_hysteresis * float(np.max(getattr(library, "mus", [1.0])))
        """Friction change [-] that moves a per-mu path (``path_hysteresis`` of the library's top friction)."""
        self._hyst_window = settings.path_window_hysteresis * float(np.max(getattr(library, "mus", [1.0])))
        self._window = 48
        """Race-line segments of the first look-ahead slice (doubled while too short)."""
        # corridor of each race-line point, from the track point it projects to (a moving path's
        # points are offsets of centre-line nodes along the normal: the corridor is the node's)
        s_trk = np.asarray(library.s, float) if nodes else track.project(self.xy)[0]
        c, _, wl, wr = track.interpolate(s_trk)
        n = track.normal(s_trk)
        shrink = settings.half_width + settings.boundary_margin
        self._c, self._n = np.asarray(c), np.asarray(n)
        self._lo, self._hi = -np.asarray(wr) + shrink, np.asarray(wl) - shrink
        self._mu_cached = None
        self._v_cached = None
        self._idx = None
        # a SpeedProfileLibrary's grid in three-lap form: the hot path interpolates in mu only the slice
        # the horizon reaches (mu changes every step with LLA-MPC); any other library: whole profiles
        lib_v = getattr(library, "v", None)
        if callable(getattr(library, "interpolation", None)) and np.shape(lib_v)[-1:] == (K,):
            lib_v = np.asarray(lib_v, float)
            self._lib_v3 = np.concatenate([lib_v, lib_v, lib_v, lib_v[:, :1]], axis=1)
        else:
            self._lib_v3 = None

    # -- helpers ----------------------------------------------------------------------------
    def _set_path(self, xy: np.ndarray, s: np.ndarray, length: float) -> None:
        """The race-line points ``xy (K, 2)`` at arc lengths ``s (K,)`` of a lap of ``length``, and
        their three-lap form: the hot path works on a short slice of it (the reference looks ahead
        from any point of the first lap), never wraps and never touches the whole lap."""
        self.xy, self.s, self.length, self.K = xy, s, length, len(s)
        self._poly = ClosedPolyline(xy)
        self._s3 = np.concatenate([s, s + length, s + 2 * length, [3 * length]])
        xyc = xy[:, 0] + 1j * xy[:, 1]
        self._xy3 = np.concatenate([xyc, xyc, xyc, xyc[:1]])
        self._ds3 = np.diff(self._s3)

    def _set_path_xy(self, xy: np.ndarray) -> None:
        """:meth:`_set_path` of the closed polygon ``xy (K, 2)``, its arc lengths along the chords."""
        seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
        self._set_path(xy, np.concatenate([[0.0], np.cumsum(seg[:-1])]), float(np.sum(seg)))

    def _follow(self, mu: float) -> None:
        """Move a moving library's path to ``mu`` (its points keep their indices, so the
        projection hint stays valid)."""
        if mu == self._path_mu:
            return
        self._set_path_xy(self.library.trajectory(mu)[0])
        self._path_mu = mu

    def _blend_to(self, mu: float, i: int, vx: float) -> None:
        """Move the held trajectory (offsets and speeds of the nodes) towards the lap at ``mu`` by a
        transition that is feasible by construction (see :class:`PlannerSettings` ``path_lock``).

        The target is the lap at the path friction ``mu_p``, which follows ``mu`` (clamped to the grid)
        only when it moves by more than ``path_hysteresis`` (the estimate's jitter does not move the
        path) and not in the first ``path_start_hold`` seconds, or to a settled median (:meth:`_next_path_mu`);
        its speeds are the laps' at ``mu``. When the path moves, the current line is held from
        ``L = path_lock * vx`` behind the car's node ``i`` to where it meets the target's line first at
        least ``L`` ahead (the first crossing of the two, else their closest node), and joined to it
        there; the held nodes behind the car are handed over once they are ``L`` behind it. A held
        node drives at most the lower of the target's speed and its own held speed time-scaled to
        ``mu``: a trajectory of the model feasible at ``mu_h`` stays feasible at ``mu < mu_h`` driven
        ``sqrt(mu / mu_h)`` times as fast
        (slip angles unchanged, every force and acceleration scaled by ``mu / mu_h``)."""
        lib = self.library
        first = self._n_cur is None
        moved = first
        mu_c = min(max(mu, float(lib.mus[0])), float(lib.mus[-1]))  # the laps are clamped at the grid's ends
        self._steps = 0 if first else self._steps + 1
        hold = self._steps * self.dt < self.settings.path_start_hold
        target = self._next_path_mu(mu_c, first, hold)
        if target is not None:
            self._mu_p = target
            n_t = self._target_path(target)
            if first:
                self._n_cur, self._held = n_t, None
            else:
                moved = self._hold_until_lines_meet(n_t, i, vx)
        n_t = self._target_path(self._mu_p)
        v_t = self._target_speeds(mu, hold)
        if self._held is None:
            if not first and mu == self._mu_v:
                return
            v = v_t
        else:
            v, path_moved = self._advance_held(mu, i, n_t, v_t)
            moved = moved or path_moved
        self._v_cur, self._mu_v = v, mu
        if moved:
            self._set_path_xy(lib.centre + self._n_cur[:, None] * lib.normal)
        self._v3 = np.concatenate([v, v, v, v[:1]])
        self._inv3 = 1.0 / self._v3

    def _advance_held(self, mu: float, i: int, n_t: np.ndarray, v_t: np.ndarray) -> tuple[np.ndarray, bool]:
        """One step of a path transition (:meth:`_blend_to`): hand over the held nodes ``nb`` behind the car's
        node ``i`` to the target path ``n_t``; the held ones drive the lower of the target's speeds ``v_t`` and
        their own time-scaled to ``mu``. Returns the speeds and whether the offsets changed."""
        K = len(self.library.s)
        tail, end, nb = self._held
        iu = tail + (i - tail) % K  # the car's node on the held stretch's unwrapped indices
        tail = max(tail, iu - nb) if iu <= end else end + 1
        idx = np.arange(tail, end + 1) % K
        held = np.zeros(K, bool)
        held[idx] = True
        keep = np.maximum(self._v_hold * np.sqrt(min(1.0, mu / self._mu_hold)), self.settings.min_speed)
        v = np.where(held, np.minimum(keep, v_t), v_t)
        n = np.where(held, self._n_cur, n_t)
        moved = not np.array_equal(n, self._n_cur)
        self._n_cur = n
        self._held = (tail, end, nb) if tail <= end else None
        return v, moved

    def _next_path_mu(self, mu: float, first: bool, hold: bool) -> float | None:
        """The path friction the path moves to at this step's (clamped) estimate ``mu``, None to stay:
        ``mu`` at the first call and past ``path_hysteresis``, else the settled median (:meth:`_settled`);
        nothing during ``path_start_hold``."""
        if first or (not hold and abs(mu - self._mu_p) > self._hyst):
            target = mu
        else:
            target = None if hold else self._settled(mu)
        if target is not None and self._path_recent is not None:
            self._path_recent.clear()  # the median counts the estimates since the move
        return target

    def _settled(self, mu: float) -> float | None:
        """``path_window``: the median of the estimates since the path's last move (``mu`` the latest), once
        there are ``path_window`` of them and it differs from the path's friction by more than
        ``path_window_hysteresis``; else None (also when off)."""
        recent = self._path_recent
        if recent is None:
            return None
        recent.append(mu)
        if len(recent) < recent.maxlen:
            return None
        m = float(np.median(recent))
        return m if abs(m - self._mu_p) > self._hyst_window else None

    def _target_speeds(self, mu: float, hold: bool) -> np.ndarray:
        """The laps' speeds at ``mu``; during ``path_start_hold`` (``hold``), and with ``path_scaled_speeds``
        always, at most the path's own lap's, time-scaled to ``mu`` (feasible on that path)."""
        lib = self.library
        a, b, f = lib.interpolation(mu)
        v_t = self._scaled((1 - f) * lib.v[a] + f * lib.v[b])
        if (hold or self.settings.path_scaled_speeds) and mu < self._mu_p:
            v_t = np.minimum(v_t, self._scaled(lib.speed(self._mu_p)) * np.sqrt(mu / self._mu_p))
        return v_t

    def _hold_until_lines_meet(self, n_t: np.ndarray, i: int, vx: float) -> bool:
        """Start a transition to the line ``n_t``: hold the current line from ``L`` behind node ``i``
        to the first node at least ``L`` ahead where the two lines cross (else the closest one), joined
        linearly over the few nodes before it (near a crossing the lines differ little).
        Sets ``_held = (tail, end, nb)`` and the held speeds (the last ones, at the last friction);
        returns whether the path changed."""
        lib = self.library
        K = len(lib.s)
        step = lib.length / K
        lock = max(float(vx), self.settings.min_speed) * self.settings.path_lock
        nb = int(np.ceil(lock / step))
        start = i + nb  # unwrapped node indices ahead of the car, one lap at most
        j = np.arange(start, i + K - nb) % K
        diff = n_t[j] - self._n_cur[j]
        if diff.size < 2:
            self._n_cur, self._held = n_t, None
            return True
        cross = np.nonzero(np.sign(diff[1:]) != np.sign(diff[:-1]))[0]
        k = int(cross[0]) + 1 if cross.size else int(np.argmin(np.abs(diff)))
        end = start + k
        m = min(k, max(2, nb // 4))  # the join: the last m held nodes move linearly onto the target
        tail = i - nb
        n = n_t.copy()
        hold = np.arange(tail, end + 1) % K
        n[hold] = self._n_cur[hold]
        ramp = np.arange(end - m + 1, end + 1) % K
        u = np.arange(1, m + 1) / (m + 1)
        n[ramp] = self._n_cur[ramp] + u * (n_t[ramp] - self._n_cur[ramp])
        moved = not np.array_equal(n, self._n_cur)
        self._n_cur, self._held = n, (tail, end, nb)
        self._v_hold, self._mu_hold = self._v_cur, self._mu_v  # the speeds driven so far, at their friction
        return moved

    def _target_path(self, mu: float) -> np.ndarray:
        """Offsets ``(K,)`` of the library's lap at ``mu`` (cached while ``mu`` does not change)."""
        if mu != self._target_mu:
            a, b, f = self.library.interpolation(mu)
            self._target_n = (1 - f) * self.library.n[a] + f * self.library.n[b]
            self._target_mu = mu
        return self._target_n

    def _scaled(self, v: np.ndarray) -> np.ndarray:
        """A library speed profile (or a slice of one) as the planner uses it: ``speed_scale`` times,
        at least ``min_speed``."""
        return np.maximum(v * self.settings.speed_scale, self.settings.min_speed)

    def speed_profile(self, mu: float) -> np.ndarray:
        """Scaled speed profile ``(K,)`` at ``mu`` (cached while mu does not change)."""
        if self._mu_cached != mu:
            self._v_cached = v = self._scaled(np.asarray(self.library.speed(mu), float))
            self._v3 = np.concatenate([v, v, v, v[:1]])
            self._inv3 = 1.0 / self._v3
            self._mu_cached = mu
        return self._v_cached

    def _speed_slice(self, mu: float, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Speed profile at ``mu`` and its inverse on the three-lap points ``lo..hi-1``: the elements of
        ``speed_profile(mu)``'s three-lap arrays, by the same operations (bit-identical)."""
        if self._blend:  # the held speeds (set with the path by _blend_to)
            return self._v3[lo:hi], self._inv3[lo:hi]
        if self._lib_v3 is None:
            self.speed_profile(mu)
            return self._v3[lo:hi], self._inv3[lo:hi]
        a, b, f = self.library.interpolation(mu)  # as SpeedProfileLibrary.speed, on the slice
        v = self._scaled((1 - f) * self._lib_v3[a, lo:hi] + f * self._lib_v3[b, lo:hi])
        return v, 1.0 / v

    def project(self, xy) -> tuple[float, float]:
        """Arc length on the race line and signed lateral error (left > 0) of a point."""
        s, e, _ = self._project(np.asarray(xy, float))
        return float(s % self.length), e

    def _project(self, xy) -> tuple[float, float, int]:
        """``(s, e, i)``: arc length ``s`` in ``[s_i, s_{i+1}]`` of the nearest segment ``i``, error ``e``.

        The search covers ``search_window`` segments either side of the last match and is global at
        the first call, after :meth:`reset`, and when the car is lost (more than 0.5 m away)."""
        hint = None if self._idx is None else [self._idx]
        i, t, d2 = self._poly.project(xy[None], hint, self.settings.search_window, lost=0.5)
        i = self._idx = int(i[0])
        s = self.s[i] + t[0] * np.sqrt(self._poly.seg_len2[i])
        g, rel = self._poly.seg[i], xy - self.xy[i]
        cross = g[0] * rel[1] - g[1] * rel[0]
        return float(s), float(np.sign(cross) * np.sqrt(d2[0])), i

    def reset(self) -> None:
        """Forget the projection hint and the held path (call at the start of a race)."""
        self._idx = None
        self._n_cur = self._held = None
        self._path_mu = self._mu_p = self._mu_v = None
        if self._path_recent is not None:
            self._path_recent.clear()

    # -- the reference ----------------------------------------------------------------------
    def reference(self, x, mu: float, mu_std: float = float("nan")) -> Reference:
        """Reference for the car in state ``x`` (6,) at friction estimate ``mu`` (with spread ``mu_std``
        and ``mu_quantile`` != 0.5: at that quantile of it, see :class:`PlannerSettings`).

        With the travel time ``T(s) = int ds / v`` (trapezoidal in ``1/v``) counted from the car's
        segment ``i`` onwards, the points are ``s_k = T^-1(T(s0) + k Ts)``; only the segments the
        horizon reaches are touched (a slice of the three-lap arrays, doubled while too short)."""
        if self._z != 0.0 and np.isfinite(mu_std):
            mu = max(mu + self._z * mu_std, 1e-3)
        if self._blend:
            if self._n_cur is None:
                self._blend_to(mu, 0, 0.0)
            s0, e0, i = self._project(np.asarray(x[:2], float))
            self._blend_to(mu, i, x[3])  # the path near the car is held: s0, e0 and i stay valid
        else:
            if self._moving:
                self._follow(mu)
            s0, e0, i = self._project(np.asarray(x[:2], float))
        K, H = self.K, self.H
        a_launch = self.settings.launch_accel
        tk = self.dt * np.arange(1, H + 1)
        m = self._window
        while True:
            hi = min(i + m, 3 * K)
            s_w = self._s3[i:hi + 1]
            v_w, inv = self._speed_slice(mu, i, hi + 1)
            if a_launch > 0:
                v_w, inv = _launch_cap(v_w, inv, s_w - s0, x[3], a_launch)
            T = np.zeros(hi + 1 - i)
            np.cumsum(self._ds3[i:hi] * 0.5 * (inv[1:] + inv[:-1]), out=T[1:])
            t = np.interp(s0, s_w, T) + tk
            if t[-1] <= T[-1]:
                break
            if hi == 3 * K:
                raise LlampcInputError(f"the horizon ({H} x {self.dt} s) is longer than two laps of the "
                                       "speed profile")
            m *= 2
        s = np.interp(t, T, s_w)
        v = np.interp(s, s_w, v_w)
        xyc = np.interp(s, s_w, self._xy3[i:hi + 1])
        xy = np.column_stack([xyc.real, xyc.imag])
        # nearest race-line point's corridor (race-line spacing is a few cm)
        j = np.clip(np.searchsorted(s_w, s, side="right") - 1, 0, len(s_w) - 2)
        j = np.where(s - s_w[j] > 0.5 * (s_w[j + 1] - s_w[j]), j + 1, j)
        pick = (i + j) % K
        corridor = Boundary(self._c[pick], self._n[pick], self._lo[pick], self._hi[pick])
        return Reference(xy, s, v, s0 % self.length, e0, corridor)


def _launch_cap(v, inv, ds, vx, accel):
    """``v`` capped by ``sqrt(vx^2 + 2 accel ds)`` (``ds``: arc length ahead of the car, clipped at 0),
    and its inverse; ``(v, inv)`` themselves where the cap does not bind."""
    cap = np.sqrt(max(float(vx), 0.0) ** 2 + 2.0 * accel * np.maximum(ds, 0.0))
    if np.all(v <= cap):
        return v, inv
    v = np.minimum(v, cap)
    return v, 1.0 / v
