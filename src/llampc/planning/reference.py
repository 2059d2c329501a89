"""The MPC reference planner: H points along the race line, spaced by the speed profile at the
current friction estimate, plus the local track corridor for the boundary constraints.

Per step (the hot path) the planner does a local projection of the car onto the race line (a
window of race-line points around the previous match, so a step costs tens of microseconds and
wraps across the start line), then places the ``H`` reference points where a car driving the
speed profile from there would be after ``Ts, 2 Ts, ..., H Ts``: with the profile's travel time
``T(s) = int ds / v`` (trapezoidal in ``1/v``, cached per ``mu``), ``s_k = T^-1(T(s0) + k Ts)``,
vectorised, exact for the piecewise profile and wrapping across the start line. ``v`` is the
library's profile interpolated at the estimated ``mu`` and scaled by ``speed_scale``. The corridor of each reference point comes from the track point the race-line
point projects to (precomputed once).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import LlampcInputError
from ..settings import in_range, non_negative, positive, setting, validate


@dataclass(frozen=True)
class PlannerSettings:
    """Settings of the reference planner."""

    speed_scale: float = setting(0.9, "factor on the planned speed profile (the paper uses 0.9)",
                                 check=in_range(0.0, 2.0, lo_open=True))
    boundary_margin: float = setting(0.01, "extra margin [m] of the MPC corridor beyond the car's half-width",
                                     check=non_negative)
    half_width: float = setting(0.023, "half-width of the car [m] (corridor shrinks by it)", check=non_negative)
    min_speed: float = setting(0.3, "lowest reference speed [m/s] (so the reference always moves on)",
                               check=positive)
    search_window: int = setting(40, "race-line points searched either side of the last match", check=positive)

    def __post_init__(self):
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
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.settings = settings
        self.H, self.dt = int(horizon), float(dt)
        self.xy = np.asarray(raceline.xy, float)
        self.s = np.asarray(raceline.s, float)
        self.length = float(raceline.length)
        self.library = library
        self.K = len(self.s)
        # closed-loop arrays for interpolation across the start line
        self._s_ext = np.append(self.s, self.length)
        self._xy_ext = np.vstack([self.xy, self.xy[:1]])
        seg = np.diff(self._xy_ext, axis=0)
        self._seg = seg
        self._seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-18)
        # corridor of each race-line point, from the track point it projects to
        s_trk, _ = track.project(self.xy)
        c, _, wl, wr = track.interpolate(s_trk)
        n = track.normal(s_trk)
        shrink = settings.half_width + settings.boundary_margin
        self._c, self._n = np.asarray(c), np.asarray(n)
        self._lo, self._hi = -np.asarray(wr) + shrink, np.asarray(wl) - shrink
        self._mu_cached = None
        self._v_cached = None
        self._idx = None

    # -- helpers ----------------------------------------------------------------------------
    def speed_profile(self, mu: float) -> np.ndarray:
        """Scaled speed profile ``(K,)`` at ``mu`` (cached while mu does not change)."""
        if self._mu_cached != mu:
            v = np.asarray(self.library.speed(mu), float) * self.settings.speed_scale
            self._v_cached = np.maximum(v, self.settings.min_speed)
            self._v_ext = np.append(self._v_cached, self._v_cached[0])
            inv = 1.0 / self._v_ext
            self._T_ext = np.concatenate([[0.0], np.cumsum(np.diff(self._s_ext) * 0.5 * (inv[1:] + inv[:-1]))])
            self._mu_cached = mu
        return self._v_cached

    def project(self, xy) -> tuple[float, float]:
        """Arc length on the race line and signed lateral error (left > 0) of a point."""
        xy = np.asarray(xy, float)
        K, w = self.K, self.settings.search_window
        if self._idx is None:
            cand = np.arange(K)
        else:
            cand = (self._idx + np.arange(-w, w + 1)) % K
        rel = xy - self._xy_ext[cand]
        t = np.clip(np.einsum("ij,ij->i", rel, self._seg[cand]) / self._seg_len2[cand], 0.0, 1.0)
        d = rel - t[:, None] * self._seg[cand]
        dist2 = np.einsum("ij,ij->i", d, d)
        j = int(np.argmin(dist2))
        if self._idx is not None and dist2[j] > 0.25:  # lost (> 0.5 m away): global search
            self._idx = None
            return self.project(xy)
        i = int(cand[j])
        self._idx = i
        s = self.s[i] + t[j] * np.sqrt(self._seg_len2[i])
        seg = self._seg[i]
        cross = seg[0] * rel[j, 1] - seg[1] * rel[j, 0]
        e = float(np.sign(cross) * np.sqrt(dist2[j]))
        return float(s % self.length), e

    def reset(self) -> None:
        """Forget the projection hint (call at the start of a race)."""
        self._idx = None

    # -- the reference ----------------------------------------------------------------------
    def reference(self, x, mu: float) -> Reference:
        """Reference for the car in state ``x`` (6,) at friction estimate ``mu``."""
        self.speed_profile(mu)
        s0, e0 = self.project(x[:2])
        L, T_lap = self.length, self._T_ext[-1]
        t = np.interp(s0, self._s_ext, self._T_ext) + self.dt * np.arange(1, self.H + 1)
        laps = np.floor(t / T_lap)
        sw = np.interp(t - laps * T_lap, self._T_ext, self._s_ext)
        s = sw + laps * L
        sw = np.where(sw >= L, sw - L, sw)
        v = np.interp(sw, self._s_ext, self._v_ext)
        xy = np.column_stack([np.interp(sw, self._s_ext, self._xy_ext[:, 0]),
                              np.interp(sw, self._s_ext, self._xy_ext[:, 1])])
        idx = np.searchsorted(self._s_ext, sw, side="right") - 1
        idx = np.clip(idx, 0, self.K - 1)
        # nearest race-line point's corridor (race-line spacing is a few cm)
        nxt = (idx + 1) % self.K
        pick = np.where(sw - self.s[idx] > 0.5 * (self._s_ext[idx + 1] - self.s[idx]), nxt, idx)
        corridor = Boundary(self._c[pick], self._n[pick], self._lo[pick], self._hi[pick])
        return Reference(xy, s, v, s0, e0, corridor)
