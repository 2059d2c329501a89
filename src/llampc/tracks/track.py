"""The :class:`Track`: a closed centre line with left/right widths, and its geometry.

The centre line is the periodic cubic spline through the centre points, parameterised by its own
arc length ``s`` [m] (refitted until the parameter is the arc length to ~1e-9 relative), so the
position, heading and normal are continuous and ``project`` is exact: a point ``c(s) + n N(s)``
projects back to ``(s, n)`` whenever ``|n|`` is below the local radius of curvature. Widths are
interpolated linearly and periodically in ``s``.

Conventions: ``left`` is left of the driving direction (the direction of increasing point index),
``n > 0`` is left of the centre line, the unit normal ``N = (-sin psi, cos psi)`` points left.
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np
from scipy.interpolate import make_smoothing_spline
from scipy.spatial import cKDTree

from ..errors import TrackError
from .geometry import (
    ClosedPolyline,
    body_corners,
    chord_knots,
    periodic_spline,
    segments_intersect,
)

MIN_POINTS = 10
"""Fewest centre points a track may have."""
MIN_LENGTH_M = 0.5
MAX_LENGTH_M = 50_000.0
"""Plausible range of the centre-line length [m]; outside it the units are almost surely wrong."""
OPEN_GAP_SPACINGS = 5.0
OPEN_GAP_FRACTION = 0.005
"""A loop whose end is farther than ``5 x`` the median spacing *and* ``0.5 %`` of the length from its
start is an open polyline, not a closed track."""
DUPLICATE_END_SPACINGS = 0.25
"""An end point closer than ``0.25 x`` the median spacing to the start repeats it and is dropped."""

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_SEARCH_WINDOW_M = 1.0   # half-width of the local search around ``s_hint`` [m]
_NEWTON_ITERS = 30


def _fail(where: str, problem: str):
    raise TrackError(f"{where}: {problem}")


def _surface_overlap(c, wl, wr, s, length, min_sep, normal):
    """First pair ``(i, j, distance, facing widths)`` of centre points farther apart than ``min_sep``
    along the track whose track surfaces overlap (the distance between them is less than the sum of
    the half-widths that face each other), or ``None``."""
    reach = 2.0 * float(np.max(np.maximum(wl, wr)))
    pairs = cKDTree(c).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    sep = np.abs(s[i] - s[j])
    keep = np.minimum(sep, length - sep) > min_sep
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return None
    d = c[j] - c[i]
    dist = np.linalg.norm(d, axis=1)
    wi = np.where(np.einsum("ij,ij->i", d, normal[i]) > 0, wl[i], wr[i])
    wj = np.where(np.einsum("ij,ij->i", -d, normal[j]) > 0, wl[j], wr[j])
    bad = np.flatnonzero(dist < wi + wj)
    if len(bad) == 0:
        return None
    k = bad[np.argmin(dist[bad] / (wi + wj)[bad])]
    return int(min(i[k], j[k])), int(max(i[k], j[k])), float(dist[k]), float(wi[k] + wj[k])


def _coefficients(points: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """Coefficients ``(M, 4, 2)`` of :func:`periodic_spline` through ``points (M, 2)`` at ``knots``;
    on segment ``i`` with ``t = s - knots[i]``: ``c = ((a t + b) t + c1) t + d``."""
    return np.ascontiguousarray(np.transpose(periodic_spline(points, knots).c, (1, 0, 2)))


def _segment_arc_lengths(coef: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Arc length of each spline segment ``(M,)`` by 8-point Gauss-Legendre quadrature."""
    t = 0.5 * h[:, None] * (_GL_X[None, :] + 1.0)               # (M, 8)
    a, b, c = coef[:, 0, None, :], coef[:, 1, None, :], coef[:, 2, None, :]
    d = (3 * a * t[..., None] + 2 * b) * t[..., None] + c         # (M, 8, 2)
    speed = np.linalg.norm(d, axis=-1)
    return 0.5 * h * (speed @ _GL_W)


def _close_loop(points: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate a centre polyline and return ``(points, keep)``: the closed loop without a repeated
    end point and the indices kept. Raises :class:`TrackError` for an open or degenerate loop."""
    if points.ndim != 2 or points.shape[1] != 2:
        _fail(where, f"centre line must have shape (M, 2), got {points.shape}")
    if not np.all(np.isfinite(points)):
        row = int(np.argmax(~np.all(np.isfinite(points), axis=1)))
        _fail(where, f"centre point {row} is not finite (NaN or inf)")
    m = len(points)
    if m < MIN_POINTS:
        _fail(where, f"only {m} centre points, need at least {MIN_POINTS}")
    keep = np.arange(m)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    med = float(np.median(seg))
    if med <= 0:
        _fail(where, "zero-length segments: most consecutive centre points coincide")
    gap = float(np.linalg.norm(points[-1] - points[0]))
    if gap < DUPLICATE_END_SPACINGS * med:
        points, keep = points[:-1], keep[:-1]
        if len(points) < MIN_POINTS:
            _fail(where, f"only {len(points)} distinct centre points, need at least {MIN_POINTS}")
    else:
        total = float(seg.sum()) + gap
        if gap > OPEN_GAP_SPACINGS * med and gap > OPEN_GAP_FRACTION * total:
            _fail(where, f"open polyline, cannot be closed: its end is {gap:.3g} m from its start "
                         f"({gap / med:.0f} x the median spacing {med:.3g} m)")
    seg = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    zero = np.flatnonzero(seg <= 1e-9 * max(med, 1e-300))
    if len(zero):
        i = int(zero[0])
        _fail(where, f"zero-length segment: centre points {i} and {(i + 1) % len(points)} coincide "
                     f"({len(zero)} such segment{'s' if len(zero) > 1 else ''})")
    length = float(seg.sum())
    if not (MIN_LENGTH_M <= length <= MAX_LENGTH_M):
        _fail(where, f"absurd scale: centre-line length {length:.4g} m is outside "
                     f"[{MIN_LENGTH_M}, {MAX_LENGTH_M:.0f}] m (wrong units?)")
    return points, keep


def _checked_widths(w, side: str, n: int, keep: np.ndarray, where: str) -> np.ndarray:
    """The widths ``w`` (scalar or ``(n,)``) of the centre points kept by :func:`_close_loop`,
    checked finite and > 0."""
    w = np.asarray(w, dtype=float)
    if w.ndim == 0:
        w = np.full(n, float(w))
    if w.shape != (n,):
        _fail(where, f"{side} must have shape ({n},) like the centre line, got {w.shape}")
    w = w[keep]
    if not np.all(np.isfinite(w)):
        _fail(where, f"{side}[{int(np.argmax(~np.isfinite(w)))}] is not finite (NaN or inf)")
    if np.any(w <= 0):
        i = int(np.argmax(w <= 0))
        _fail(where, f"{side}[{i}] = {w[i]:.4g} m: widths must be > 0")
    return w


def _refuse_crossings(poly: np.ndarray, where: str, what: str, s=None, period: float = 0.0,
                      min_sep: float = 0.0, why: str = "") -> None:
    """Raise :class:`TrackError` when the closed polyline ``poly`` crosses itself (see
    :func:`~llampc.tracks.geometry.segments_intersect` for ``s``, ``period``, ``min_sep``)."""
    hit = segments_intersect(poly, s, period, min_sep)
    if hit is not None:
        x, y = poly[hit[0]]
        _fail(where, f"self-intersecting {what}: segments {hit[0]} and {hit[1]} cross "
                     f"near ({x:.3f}, {y:.3f}){why}")


class Track:
    """A closed race track: centre line, widths to the left and right border, arc length.

    Attributes (read-only arrays):
        name: str
        centre: (M, 2) centre points [m], closed loop, the first point is not repeated at the end.
        w_left, w_right: (M,) distances from the centre to the left / right border [m], > 0.
        s: (M,) arc length of the centre line at each centre point [m], ``s[0] = 0``.
        length: total length of the closed centre line [m].

    ``Track(centre, w_left, w_right, name)`` validates and closes the loop (an end point that repeats
    the start is dropped, a small gap is connected, a large one is refused) and refuses
    self-intersecting centre lines or borders. See :meth:`from_borders`, :meth:`from_widths` and
    :func:`llampc.tracks.load_track` for file formats.
    """

    __slots__ = ("name", "centre", "w_left", "w_right", "s", "length", "_coef", "_coef_rows", "_knots",
                 "_seg_len", "_win", "_poly", "_where", "_knots_py", "_w_py")

    def __init__(self, centre, w_left, w_right, name: str = "track", *, where: str | None = None):
        where = where or f"track {name!r}"
        centre = np.asarray(centre, dtype=float)
        points, keep = _close_loop(centre, where)
        w_left, w_right = (_checked_widths(w, side, len(centre), keep, where)
                           for side, w in (("w_left", w_left), ("w_right", w_right)))
        set_ = object.__setattr__
        set_(self, "_where", where)
        set_(self, "name", str(name))
        coef, knots = self._fit(points)
        m = len(points)
        self._set_arrays(points, w_left, w_right, knots[:-1])
        set_(self, "length", float(knots[-1]))
        set_(self, "_coef", coef)
        set_(self, "_knots", knots)
        set_(self, "_knots_py", knots.tolist())
        set_(self, "_w_py", (self.w_left.tolist(), self.w_right.tolist()))
        set_(self, "_seg_len", np.diff(knots))
        set_(self, "_coef_rows", [tuple(r) for r in coef.transpose(0, 2, 1).reshape(m, 8).tolist()])
        set_(self, "_win", int(min(m // 2 - 2, math.ceil(_SEARCH_WINDOW_M / float(np.min(np.diff(knots)))))))
        set_(self, "_poly", ClosedPolyline(points))
        self._refuse_overlaps()

    def _refuse_overlaps(self):
        """Raise :class:`TrackError` when the centre line, a border or the track surface overlaps
        itself.

        Borders offset from the centre line fold locally where a bend is tighter than the width
        (ETHZ has 0.17 m radii with 0.185 m half-width); only crossings between parts of the border
        that are far apart along the track (overlapping track) are refused."""
        _refuse_crossings(self.centre, self._where, "centre line")
        left, right = self.border_polylines()
        fold = 4.0 * float(np.max(self.w_left + self.w_right))
        for side, poly in (("left", left), ("right", right)):
            _refuse_crossings(poly, self._where, f"{side} border", self.s, self.length, fold,
                              ": the track overlaps itself")
        hit = _surface_overlap(self.centre, self.w_left, self.w_right, self.s, self.length, fold,
                               self.normal(self.s))
        if hit is not None:
            i, j, d, w = hit
            _fail(self._where, f"self-intersecting track surface: centre points {i} and {j} are {d:.3g} m "
                               f"apart but their facing half-widths add up to {w:.3g} m: the track "
                               "overlaps itself")

    # -- construction helpers -------------------------------------------------------------------
    def _set_arrays(self, centre, w_left, w_right, s):
        for k, v in (("centre", centre), ("w_left", w_left), ("w_right", w_right), ("s", s)):
            v = np.array(v, dtype=float)
            v.flags.writeable = False
            object.__setattr__(self, k, v)

    @staticmethod
    def _fit(points: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Periodic cubic through ``points``, refitted until its parameter is its arc length.
        Returns ``(coef (M,4,2), knots (M+1,))``."""
        knots = chord_knots(points)
        for _ in range(iterations):
            coef = _coefficients(points, knots)
            arcs = _segment_arc_lengths(coef, np.diff(knots))
            new = np.concatenate([[0.0], np.cumsum(arcs)])
            done = np.max(np.abs(new - knots)) < 1e-12 * new[-1]
            knots = new
            if done:
                break
        return _coefficients(points, knots), knots

    def __setattr__(self, key, value):
        raise AttributeError(f"Track is immutable (cannot set {key!r})")

    def __repr__(self):
        return (f"Track({self.name!r}, {len(self.centre)} points, length={self.length:.3f} m, "
                f"width {float(np.min(self.w_left + self.w_right)):.3f}-"
                f"{float(np.max(self.w_left + self.w_right)):.3f} m)")

    def __reduce__(self):
        return (_rebuild, (self.centre, self.w_left, self.w_right, self.name))

    @classmethod
    def from_borders(cls, centre, inner, outer, name: str = "track", *, where: str | None = None) -> "Track":
        """Track from a centre line and two border polylines at the same indices (the format of the
        ETHZ ``x_center,y_center,x_inner,y_inner,x_outer,y_outer`` files), all ``(M, 2)`` [m].

        Which border is on the left is decided by geometry (the side each border lies on relative to
        the driving direction), not by its name. Widths are the distances centre -> border point."""
        where = where or f"track {name!r}"
        c, bi, bo = (np.asarray(a, dtype=float) for a in (centre, inner, outer))
        for label, a in (("centre", c), ("inner border", bi), ("outer border", bo)):
            if a.ndim != 2 or a.shape[1] != 2:
                _fail(where, f"{label} must have shape (M, 2), got {a.shape}")
            if a.shape != c.shape:
                _fail(where, f"{label} has {len(a)} points but the centre line has {len(c)}")
            if not np.all(np.isfinite(a)):
                row = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
                _fail(where, f"{label} point {row} is not finite (NaN or inf)")
        pts, keep = _close_loop(c, where)
        tangent = np.roll(pts, -1, axis=0) - np.roll(pts, 1, axis=0)
        sides = []
        for b in (bi[keep], bo[keep]):
            off = b - pts
            cross = tangent[:, 0] * off[:, 1] - tangent[:, 1] * off[:, 0]
            sides.append(np.sign(cross))
        left_is_inner = np.median(sides[0]) > 0
        left, right = (bi, bo) if left_is_inner else (bo, bi)
        sign_left, sign_right = (sides[0], sides[1]) if left_is_inner else (sides[1], sides[0])
        if np.median(sign_left) <= 0 or np.median(sign_right) >= 0:
            _fail(where, "inner and outer borders lie on the same side of the centre line")
        bad = np.flatnonzero((sign_left <= 0) | (sign_right >= 0))
        if len(bad):
            _fail(where, f"a border crosses the centre line at point {int(keep[bad[0]])}: widths must be > 0")
        w_left = np.linalg.norm(left - c, axis=1)
        w_right = np.linalg.norm(right - c, axis=1)
        track = cls(c, w_left, w_right, name, where=where)
        for label, b in (("inner", bi[keep]), ("outer", bo[keep])):
            _refuse_crossings(b, where, f"{label} border")
        return track

    @classmethod
    def from_widths(cls, centre, w_right, w_left, name: str = "track", *, where: str | None = None) -> "Track":
        """Track from a centre line ``(M, 2)`` and widths ``(M,)`` to the right and left border [m]
        (the argument order of the TUM / F1TENTH ``x, y, w_right, w_left`` format)."""
        return cls(centre, w_left, w_right, name, where=where)

    # -- evaluation -----------------------------------------------------------------------------
    def _locate(self, s):
        s = np.mod(np.asarray(s, dtype=float), self.length)
        idx = np.minimum(np.maximum(self._knots.searchsorted(s, "right") - 1, 0), len(self.centre) - 1)
        return idx, s - self._knots[idx]

    def _eval(self, s, order: int = 1):
        """Position, first (and second) derivative of the centre spline at ``s``, each ``(..., 2)``."""
        idx, t = self._locate(s)
        c = self._coef[idx]                       # (..., 4, 2)
        t = t[..., None]
        a, b, c1, d = c[..., 0, :], c[..., 1, :], c[..., 2, :], c[..., 3, :]
        pos = ((a * t + b) * t + c1) * t + d
        d1 = (3 * a * t + 2 * b) * t + c1
        if order == 1:
            return pos, d1
        return pos, d1, 6 * a * t + 2 * b

    def _widths(self, s):
        s = np.mod(np.asarray(s, dtype=float), self.length)
        xp = self._knots
        wl = np.interp(s, xp, np.append(self.w_left, self.w_left[0]))
        wr = np.interp(s, xp, np.append(self.w_right, self.w_right[0]))
        return wl, wr

    def interpolate(self, s):
        """Centre point, heading and widths at arc length ``s`` (any shape ``S``, wraps modulo
        ``length``) -> ``(xy (*S, 2) [m], heading (*S,) [rad], w_left (*S,) [m], w_right (*S,) [m])``."""
        if np.ndim(s) == 0:                      # scalar fast path (plain floats)
            m, kl = len(self.centre), self._knots_py
            s = float(s) % self.length
            k = min(max(bisect_right(kl, s) - 1, 0), m - 1)
            ax, bx, cx, dx, ay, by, cy, dy = self._coef_rows[k]
            t = s - kl[k]
            f = t / (kl[k + 1] - kl[k])
            k1 = (k + 1) % m
            wl, wr = self._w_py
            return (np.array([((ax * t + bx) * t + cx) * t + dx, ((ay * t + by) * t + cy) * t + dy]),
                    np.float64(math.atan2((3 * ay * t + 2 * by) * t + cy, (3 * ax * t + 2 * bx) * t + cx)),
                    np.float64(wl[k] + f * (wl[k1] - wl[k])), np.float64(wr[k] + f * (wr[k1] - wr[k])))
        pos, d1 = self._eval(s)
        heading = np.arctan2(d1[..., 1], d1[..., 0])
        wl, wr = self._widths(s)
        return pos, heading, wl, wr

    def normal(self, s):
        """Unit normal of the centre line pointing left, ``(*S, 2)``, at arc length ``s`` [m]."""
        _, d1 = self._eval(s)
        d1 = d1 / np.linalg.norm(d1, axis=-1, keepdims=True)
        return np.stack([-d1[..., 1], d1[..., 0]], axis=-1)

    def curvature(self, s=None):
        """Signed curvature of the centre line [1/m] (> 0 turning left) at the centre points
        ``(M,)``, or at arc lengths ``s`` (any shape)."""
        _, d1, d2 = self._eval(self.s if s is None else s, order=2)
        cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        return cross / np.linalg.norm(d1, axis=-1) ** 3

    def border_polylines(self):
        """``(left (M, 2), right (M, 2))``: the borders at the centre points [m]."""
        nrm = self.normal(self.s)
        return self.centre + self.w_left[:, None] * nrm, self.centre - self.w_right[:, None] * nrm

    # -- projection -----------------------------------------------------------------------------
    def _newton(self, p: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """Newton on ``|c(s) - p|^2`` for ``p (N, 2)`` from the knots of the centre points ``seg (N,)``
        -> ``s (N,)`` in ``[0, length)``; steps clipped to twice the length of the start segment.

        The batch iterates until every point's step is below ``1e-12 length``, so a point that has
        converged may take further sub-ulp steps while others finish: its last bits (a few 1e-16 m)
        can depend on its batch. Kept so on purpose: the planner's corridor comes from one batch
        call, and stopping each point on its own moves some of those by an ulp, which changes race
        results. A single point takes exactly the steps of the per-step (race) path."""
        L, m, knots = self.length, len(self.centre), self._knots
        s = knots[seg]
        hmax = self._seg_len[seg] * 2.0
        for _ in range(_NEWTON_ITERS):
            k = np.minimum(np.maximum(knots.searchsorted(s, "right") - 1, 0), m - 1)
            c = self._coef[k]                                                  # (N, 4, 2)
            t = (s - knots[k])[:, None]
            a, b = c[:, 0], c[:, 1]
            r = ((a * t + b) * t + c[:, 2]) * t + c[:, 3] - p                   # (N, 2): c(s) - p
            d1 = (3 * a * t + 2 * b) * t + c[:, 2]
            d2 = 6 * a * t + 2 * b
            x, y, x1, y1 = r[:, 0], r[:, 1], d1[:, 0], d1[:, 1]
            v2 = x1 * x1 + y1 * y1
            h = v2 + x * d2[:, 0] + y * d2[:, 1]
            h = np.where(h < 0.1 * v2, v2, h)
            step = np.minimum(np.maximum(-(x * x1 + y * y1) / h, -hmax), hmax)
            s = np.mod(s + step, L)
            if np.abs(step).max() < 1e-12 * L:
                break
        return s

    def _signed(self, p: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Signed distance ``(N,)`` of ``p (N, 2)`` from the centre line along the normal at ``s (N,)``
        (> 0 left). The norm of the tangent is :func:`math.hypot` (correctly rounded, unlike numpy's
        hypot or norm, so a point gives the same bits alone or in a batch)."""
        pos, d1 = self._eval(s)
        x, y = p[:, 0] - pos[:, 0], p[:, 1] - pos[:, 1]
        x1, y1 = d1[:, 0], d1[:, 1]
        speed = np.fromiter(map(math.hypot, x1.tolist(), y1.tolist()), dtype=float, count=len(s))
        return (x1 * y - y1 * x) / speed

    def _project(self, p: np.ndarray, s_hint) -> tuple[np.ndarray, np.ndarray]:
        """``p (N, 2)``, ``s_hint (N,)`` or ``None`` -> ``(s (N,), n (N,))``: the nearest centre
        point (in the window around the hint's segment, see :meth:`ClosedPolyline.project`), then
        Newton on the spline."""
        hint = None
        if s_hint is not None:
            hint = np.searchsorted(self._knots, np.mod(s_hint, self.length), side="right") - 1
        seg, _, _ = self._poly.project(p, hint, self._win, vertices_only=True, edge_is_lost=True)
        s = self._newton(p, seg)
        return s, self._signed(p, s)

    def project(self, xy, s_hint=None):
        """Arc length and signed lateral offset of points ``xy (*S, 2)`` [m] -> ``(s (*S,), n (*S,))``,
        ``s`` in ``[0, length)``, ``n > 0`` left of the centre line. The foot point is the nearest
        point of the centre line (from the nearest centre point, refined by Newton on the spline);
        in a batch a point's result can differ from its result alone by a few 1e-16 m (see
        :meth:`_newton`).

        With ``s_hint`` (scalar or ``(*S,)``, e.g. the previous ``s``) the search is local (within
        about 1 m of arc length around the hint) and falls back to a global search when the nearest
        centre point lies at the edge of that window (see benchmarks/README.md for its cost).
        """
        xy = np.asarray(xy, dtype=float)
        if xy.shape[-1:] != (2,):
            raise TrackError(f"{self._where}: project() needs points of shape (..., 2), got {xy.shape}")
        shape = xy.shape[:-1]
        hint = None if s_hint is None else np.broadcast_to(np.asarray(s_hint, dtype=float), shape).reshape(-1)
        s, n = self._project(xy.reshape(-1, 2), hint)
        if not shape:
            return np.float64(s[0]), np.float64(n[0])
        return s.reshape(shape), n.reshape(shape)

    def is_inside(self, xy, half_width: float = 0.0, s_hint=None):
        """Whether a disc of radius ``half_width`` [m] centred at each point ``xy (*S, 2)`` lies
        inside both borders -> bool ``(*S,)``: ``-w_right(s) + half_width <= n <= w_left(s) - half_width``."""
        s, n = self.project(xy, s_hint)
        wl, wr = self._widths(s)
        return (n <= wl - half_width) & (n >= -wr + half_width)

    def body_inside(self, xy, psi, half_width: float, half_length: float, s_hint=None):
        """Whether the car body, a ``2 half_length`` x ``2 half_width`` [m] rectangle about its centre
        of mass ``xy (*S, 2)`` with heading ``psi (*S,)`` [rad], lies inside both borders -> bool ``(*S,)``:
        its four corners inside and the disc test of :meth:`is_inside` at the centre (which covers the
        sides' middles, where a border bulging into a turn's apex would first touch)."""
        xy = np.asarray(xy, dtype=float)
        inside = self.is_inside(xy, half_width, s_hint)
        if half_length <= 0.0:
            return inside
        corners = body_corners(xy, psi, half_width, half_length)
        hint = None if s_hint is None else np.asarray(s_hint, dtype=float)[..., None]
        return inside & np.all(self.is_inside(corners, 0.0, hint), axis=-1)

    # -- derived tracks -------------------------------------------------------------------------
    def resampled(self, ds: float, smoothing: float = 1e-5, name: str | None = None) -> "Track":
        """A copy with centre points spaced uniformly by about ``ds`` [m] along the arc.

        The new centre line is a periodic smoothing spline of ``x(s), y(s)``: the penalised
        cubic spline of :func:`scipy.interpolate.make_smoothing_spline` with weight ``smoothing``
        (``lam`` [m^3]; 0: this track's interpolating spline; larger values move the line more and
        lower its peak curvature, figures in benchmarks/README.md), made periodic by fitting a copy
        padded with a third of the loop on each side. Widths are interpolated at the new points' arc lengths."""
        if not (isinstance(ds, (int, float)) and math.isfinite(ds) and ds > 0):
            raise TrackError(f"{self._where}: resampled(ds={ds!r}): ds must be a finite number > 0")
        if not (isinstance(smoothing, (int, float)) and math.isfinite(smoothing) and smoothing >= 0):
            raise TrackError(f"{self._where}: resampled(smoothing={smoothing!r}): must be a finite number >= 0")
        n_new = int(round(self.length / ds))
        if n_new < MIN_POINTS:
            raise TrackError(f"{self._where}: resampled(ds={ds}) would leave {n_new} points, "
                             f"need at least {MIN_POINTS}")
        L = self.length
        dense_s = np.linspace(0.0, L, 20 * n_new + 1)
        if smoothing > 0:
            m = len(self.s)
            k = max(m // 3, 4)
            sp = np.concatenate([self.s[-k:] - L, self.s, self.s[:k] + L])
            pts = np.vstack([self.centre[-k:], self.centre, self.centre[:k]])
            fx = make_smoothing_spline(sp, pts[:, 0], lam=smoothing)
            fy = make_smoothing_spline(sp, pts[:, 1], lam=smoothing)
            dense = np.column_stack([fx(dense_s), fy(dense_s)])
            dense[-1] = dense[0]
        else:
            dense = self._eval(dense_s)[0]
            dense[-1] = dense[0]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        target = np.arange(n_new) * (arc[-1] / n_new)
        s_old = np.interp(target, arc, dense_s)
        xy = np.column_stack([np.interp(target, arc, dense[:, 0]), np.interp(target, arc, dense[:, 1])])
        wl, wr = self._widths(s_old)
        return Track(xy, wl, wr, self.name if name is None else name)


def _rebuild(centre, w_left, w_right, name):
    return Track(centre, w_left, w_right, name)
