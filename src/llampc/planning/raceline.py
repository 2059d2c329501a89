"""Minimum-curvature race line (after Heilmeier et al. 2020), our own QP formulation.

The closed centre line is resampled uniformly in arc length (periodic cubic spline, spacing
``step``); node ``i`` may move along the centre line's left normal ``n_i`` by a lateral offset
``alpha_i`` (m, > 0 to the left), bounded so that the line keeps ``margin`` to each border:
``-(w_right_i - margin) <= alpha_i <= w_left_i - margin``.

Objective: the discrete integral of squared curvature ``F(alpha) = sum_i kappa_i^2 ds_i`` of the
closed polygon ``p_i = c_i + alpha_i n_i`` plus an optional length term
``lambda / h sum_i |p_{i+1} - p_i|^2`` (``= lambda L^2 / L_centre`` for evenly spaced nodes; a
Braghin-style compromise towards the shortest path, :data:`DEFAULT_LENGTH_WEIGHT`), with the curvature of node ``i`` from central
differences in the node index (parameterisation invariant to first order):
``a_i = (p_{i+1} - p_{i-1}) / 2``, ``b_i = p_{i+1} - 2 p_i + p_{i-1}``,
``kappa_i = (a_i x b_i) / |a_i|^3``, ``ds_i = |a_i|``.

Each iteration linearises ``kappa(alpha)`` around the current line (Gauss-Newton: the Jacobian is
periodic tridiagonal) and solves the convex QP ``min sum_i ds_i (kappa_i + J_i dalpha)^2`` (its
linear term corrected to the exact gradient, which includes ``d ds_i / d alpha``) over the
step ``dalpha`` inside the offset bounds and a trust region, with OSQP (sparse). A backtracking line
search on the true ``F`` keeps every accepted step a descent step; iterations stop when the offsets
change by less than ``tol``. The optimiser works in track units (lengths divided by the track's
scale ``sigma``, :func:`track_scale`), where every track looks 1:43-sized; on 1:43 tracks
(``sigma = 1``) each QP is solved with OSQP as the committed results were, elsewhere with an exact
primal-dual active-set method (OSQP stalls at its iteration cap on the long, ill-conditioned QPs of
full-size circuits). After convergence the distance of the (spline-interpolated) line to the
border polylines is checked, and nodes that come closer than ``margin`` get tightened bounds.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import osqp
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import LlampcInputError, TrackError
from ..settings import one_of, positive, setting, validate
from ..tracks.geometry import ClosedPolyline, chord_knots, periodic_spline

DEFAULT_MARGIN = 0.04
"""Default clearance [m] of the race line (the car's centre of mass) to each border.

The car's half-width is ``ORCA_HALF_WIDTH = 0.023`` m; a good MPC tracks the line within about
1-2 cm, so ``0.023 + 0.017 = 0.04`` m keeps the whole body on the track for tracking errors up to
~1.7 cm while giving away only ~15 mm of the 0.185 m half-width of ETHZ (the physical-limit laps in
``time_optimal_laps.md`` use 0.025 m, i.e. no tracking allowance)."""


DEFAULT_LENGTH_WEIGHT = 3.0
"""Default weight [1/m^2] of the length term (0: the paper's pure minimum-curvature line).

A small weight pulls the line a little towards the shortest path (Braghin et al. 2008): about the
same planned lap, and a line the closed-loop MPC follows much more closely, because the pure line
runs wide where the MPC's horizon prefers to cut (figures: benchmarks/README.md). Set 0 for the
pure minimum-curvature line.

This is the value on 1:43 tracks (track scale ``sigma = 1``); the automatic weight is
``DEFAULT_LENGTH_WEIGHT / sigma^3``, i.e. a dimensionless weight ``lambda sigma^2 = 3 / sigma`` that
fades with the scale: the term is a tracking aid for the small car's MPC, and on full-size
circuits (corners far wider than the track) even ``lambda sigma^2 = 3`` gives away the curvature a
minimum-curvature line is for (Brands Hatch above TUM's line; see benchmarks/README.md)."""


REFERENCE_SCALE_M = 2.45
"""Square root of the surface area [m] of the 1:43 tracks the defaults were tuned on (2.2-2.7 m:
the built-in ones and the paper's ETHZ and ETHZMobil); see :func:`track_scale`."""

DEFAULT_MAX_NODES = 1200
"""Most nodes the automatic node spacing gives (see :attr:`RaceLineSettings.step`): the QP's
conditioning, and with it OSQP's time per iteration, grows quickly with the node count."""

# the defaults in track units (metres on a track of scale 1, see track_scale)
_UNIT_STEP, _UNIT_TRUST, _UNIT_TOL = 0.04, 0.05, 1e-4
_UNIT_HOMOTOPY = (3.0, 0.3)


def _nonneg(v):
    return None if v >= 0 else "must be >= 0"


def _nonneg_all(v):
    return None if all(x >= 0 for x in v) else "must all be >= 0"


@dataclass(frozen=True)
class RaceLineSettings:
    """Settings of :func:`min_curvature_line`.

    ``None`` (the default of the length-dimensioned fields) resolves from the track's scale
    ``sigma`` (:func:`track_scale`, 1 on the 1:43 tracks) in :func:`resolve_settings`; on the 1:43
    tracks the resolved values are exactly the former constants 0.04 m, 0.05 m, 1e-4 m, 3.0 and
    (3.0, 0.3) 1/m^2. Explicit values are in metres (1/m^2 for the weights) on any track."""

    margin: float = setting(DEFAULT_MARGIN, "clearance of the line to each border [m]", check=_nonneg)
    step: float | None = setting(None, "node spacing of the resampled centre line and of the output "
                                 "[m]; None: 0.04 sigma, widened where needed to keep at most "
                                 "max_nodes nodes", check=positive)
    max_iter: int = setting(60, "most Gauss-Newton QP iterations", check=positive)
    tol: float | None = setting(None, "stop when the offsets change by less than this [m]; "
                                "None: 1e-4 sigma", check=positive)
    trust: float | None = setting(None, "largest offset change per iteration [m]; None: 0.05 sigma",
                                  check=positive)
    homotopy: tuple[float, ...] | None = setting(
        None, "length weights [1/m^2] solved first, in order, each warm-starting the next (those "
        "above length_weight only): a continuation from near the shortest path that avoids poor "
        "local minima; None: (3.0, 0.3) / sigma^3", check=_nonneg_all)
    length_weight: float | None = setting(
        None, "weight lambda [1/m^2] of the length term lambda L^2 / L_centre added to the "
        "curvature integral (0 = pure minimum curvature); None: "
        "DEFAULT_LENGTH_WEIGHT / sigma^3", check=_nonneg)
    qp_solver: str | None = setting(None, "solver of each Gauss-Newton QP: 'osqp' (ADMM) or "
                                    "'active-set' (exact sparse solves, far faster on long "
                                    "tracks); None: 'osqp' at sigma = 1, where the committed "
                                    "results were made with it, else 'active-set'",
                                    check=one_of("osqp", "active-set"))
    max_nodes: int = setting(DEFAULT_MAX_NODES, "most nodes of the automatic node spacing "
                             "(step = None)", check=positive)

    def __post_init__(self):
        validate(self)


def track_scale(centre, w_left, w_right) -> float:
    """The track's scale ``sigma``: ``sqrt(area) / REFERENCE_SCALE_M`` rounded to a power of two.

    ``area`` is the centre polygon's length times the mean width. The automatic settings are
    today's 1:43 constants in units of ``sigma`` metres, and the optimiser works in those units, so
    a track scaled by a power of two plans to exactly the scaled line. Rounding keeps all 1:43
    tracks (sqrt(area) 2.2-2.7 m) at ``sigma = 1``, where the settings are the former constants."""
    c = np.asarray(centre, float)
    seg = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    area = float(np.sum(seg)) * float(np.mean(np.asarray(w_left, float) + np.asarray(w_right, float)))
    if not (np.isfinite(area) and area > 0):
        raise TrackError(f"track scale: the track's area must be finite and > 0, got {area!r}")
    return float(2.0 ** round(np.log2(np.sqrt(area) / REFERENCE_SCALE_M)))


def _pick(value, auto):
    return auto if value is None else value


def resolve_settings(settings: RaceLineSettings, centre, w_left, w_right) -> RaceLineSettings:
    """``settings`` with every ``None`` replaced by its value for this track (see
    :class:`RaceLineSettings`); the margin and explicit values are kept as given."""
    sigma = track_scale(centre, w_left, w_right)
    lam = DEFAULT_LENGTH_WEIGHT / sigma ** 3
    step = settings.step
    if step is None:
        c = np.asarray(centre, float)
        length = float(np.sum(np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)))
        step = max(_UNIT_STEP * sigma, length / settings.max_nodes)
    return replace(settings, step=step, tol=_pick(settings.tol, _UNIT_TOL * sigma),
                   trust=_pick(settings.trust, _UNIT_TRUST * sigma),
                   length_weight=_pick(settings.length_weight, lam),
                   homotopy=_pick(settings.homotopy, tuple(h / sigma ** 3 for h in _UNIT_HOMOTOPY)),
                   qp_solver=_pick(settings.qp_solver, "osqp" if sigma == 1.0 else "active-set"))


# ---------------------------------------------------------------------------------------------
# closed curves
# ---------------------------------------------------------------------------------------------
def _as_closed_xy(xy, name="centre") -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 4:
        raise TrackError(f"{name} must have shape (M, 2) with M >= 4, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise TrackError(f"{name} contains non-finite values")
    if np.linalg.norm(xy[0] - xy[-1]) < 1e-9:  # first point repeated at the end
        xy = xy[:-1]
    seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    if np.any(seg < 1e-9):
        raise TrackError(f"{name} has repeated consecutive points")
    return xy


def _periodic_spline(xy: np.ndarray):
    """:func:`~llampc.tracks.geometry.periodic_spline` through the closed polygon ``xy (M, 2)`` and
    its chord-length knots ``(M + 1,)``."""
    t = chord_knots(xy)
    return periodic_spline(xy, t), t


def _arc_length_table(spline, t_end: float, n_dense: int):
    u = np.linspace(0.0, t_end, n_dense + 1)
    speed = np.linalg.norm(spline(u, 1), axis=1)
    # trapezoid on a dense grid (error ~ 1e-9 relative for smooth curves)
    s = np.r_[0.0, np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(u))]
    return u, s


def resample_closed(xy, step: float, n: int | None = None):
    """Uniform arc-length resampling of a closed curve.

    Returns ``(points (K,2), s (K,), length, u (K,), spline)`` where ``u`` are the spline
    parameters of the points (for evaluating derivatives) and ``K = n`` or ``round(length/step)``.
    """
    xy = _as_closed_xy(xy)
    spline, t = _periodic_spline(xy)
    u_d, s_d = _arc_length_table(spline, t[-1], 20 * len(xy))
    length = float(s_d[-1])
    k = int(n) if n is not None else max(8, int(round(length / step)))
    s = np.arange(k) * (length / k)
    u = np.interp(s, s_d, u_d)
    return spline(u), s, length, u, spline


# ---------------------------------------------------------------------------------------------
# RaceLine
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RaceLine:
    """A closed race line sampled uniformly in arc length.

    Attributes (``K`` points, the first not repeated at the end):
    ``xy (K,2)`` [m]; ``s (K,)`` arc length from the first point, ``s[0] = 0`` [m]; ``psi (K,)``
    heading of the tangent [rad, continuous/unwrapped]; ``kappa (K,)`` signed curvature [1/m]
    (> 0 turning left); ``length`` total length [m]; ``offset (K,)`` lateral offset from the
    centre line [m] (> 0 left of it; zeros for a centre line).
    """

    xy: np.ndarray
    s: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray
    length: float
    offset: np.ndarray

    def __post_init__(self):
        k = len(self.s)
        for name, shape in (("xy", (k, 2)), ("psi", (k,)), ("kappa", (k,)), ("offset", (k,))):
            if np.shape(getattr(self, name)) != shape:
                raise LlampcInputError(f"RaceLine.{name} must have shape {shape}, "
                                       f"got {np.shape(getattr(self, name))}")
        for name in ("xy", "s", "psi", "kappa", "offset"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "length", float(self.length))

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_points(cls, xy, step: float | None = None, offset_nodes=None, n: int | None = None) -> "RaceLine":
        """Race line through the closed polygon ``xy (M,2)`` (periodic cubic spline), resampled at
        ``step`` [m] (or to ``n`` points; neither: to as many points as ``xy`` has, a spacing that
        follows the input's scale). ``offset_nodes (M,)`` are lateral offsets at the input
        points, interpolated along the line (zeros when omitted)."""
        xy = _as_closed_xy(xy, "xy")
        if step is None and n is None:
            n = len(xy)
        pts, s, length, u, spline = resample_closed(xy, step, n)
        d1, d2 = spline(u, 1), spline(u, 2)
        psi = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        if offset_nodes is None:
            off = np.zeros(len(s))
        else:
            offset_nodes = np.asarray(offset_nodes, float)
            _, t = _periodic_spline(xy)
            u_d, s_d = _arc_length_table(spline, t[-1], 20 * len(xy))
            s_nodes = np.interp(t[:-1], u_d, s_d)
            off = np.interp(s, s_nodes, offset_nodes, period=length)
        return cls(xy=pts, s=s, psi=psi, kappa=kappa, length=length, offset=off)

    # -- queries --------------------------------------------------------------------------
    @property
    def ds(self) -> float:
        """Uniform spacing of the points [m]."""
        return self.length / len(self.s)

    @property
    def curvature_cost(self) -> float:
        """``integral kappa^2 ds`` over the closed line [1/m]."""
        return float(np.sum(self.kappa ** 2) * self.ds)

    def wrap(self, s) -> np.ndarray:
        """Arc length(s) wrapped into ``[0, length)``."""
        return np.mod(np.asarray(s, float), self.length)

    def _interp(self, s, values):
        return np.interp(self.wrap(s), self.s, values, period=self.length)

    def xy_at(self, s) -> np.ndarray:
        """Position(s) at arc length ``s (...)`` (wraps), shape ``(..., 2)``; linear between points."""
        s = np.asarray(s, float)
        return np.stack([self._interp(s, self.xy[:, 0]), self._interp(s, self.xy[:, 1])], axis=-1)

    def psi_at(self, s) -> np.ndarray:
        """Heading(s) [rad] at ``s (...)`` (wraps), wrapped to ``(-pi, pi]``."""
        # interpolate unit vectors: robust to the 2 pi jump of the unwrapped heading at the seam
        c, si = self._interp(s, np.cos(self.psi)), self._interp(s, np.sin(self.psi))
        return np.arctan2(si, c)

    def kappa_at(self, s) -> np.ndarray:
        """Curvature(s) [1/m] at ``s (...)`` (wraps)."""
        return self._interp(s, self.kappa)

    def offset_at(self, s) -> np.ndarray:
        """Lateral offset(s) from the centre line [m] at ``s (...)`` (wraps)."""
        return self._interp(s, self.offset)

    def interpolate(self, s):
        """``(xy (...,2), psi (...), kappa (...))`` at arc length ``s`` (wraps)."""
        return self.xy_at(s), self.psi_at(s), self.kappa_at(s)

    def project(self, xy) -> np.ndarray:
        """Arc length ``(...)`` of the nearest line point to each ``xy (..., 2)``: the exact nearest
        point of the polyline through ``self.xy`` (global search,
        :meth:`~llampc.tracks.geometry.ClosedPolyline.project`), ``s_i + t ds`` as in :meth:`xy_at`."""
        xy = np.asarray(xy, float)
        i, t, _ = ClosedPolyline(self.xy).project(xy.reshape(-1, 2))
        return self.wrap(self.s[i] + t * self.ds).reshape(xy.shape[:-1])


def centre_line(centre, step: float | None = None) -> RaceLine:
    """The centre line itself as a :class:`RaceLine` (offset 0), for comparisons; ``step`` [m]
    as in :meth:`RaceLine.from_points` (None: as many points as ``centre``)."""
    return RaceLine.from_points(centre, step)


# ---------------------------------------------------------------------------------------------
# geometry helpers
# ---------------------------------------------------------------------------------------------
def distance_to_polyline(points, poly, closed: bool = True) -> np.ndarray:
    """Euclidean distance of each ``points (N,2)`` to the polyline ``poly (M,2)`` [m], shape (N,)."""
    p = np.asarray(points, float).reshape(-1, 2)
    a = np.asarray(poly, float)
    b = np.roll(a, -1, axis=0) if closed else a[1:]
    a = a if closed else a[:-1]
    ab = b - a
    l2 = np.maximum(np.sum(ab * ab, -1), 1e-300)
    out = np.empty(len(p))
    for lo in range(0, len(p), 256):  # chunks keep memory at 256 x M
        q = p[lo:lo + 256, None, :]
        t = np.clip(np.sum((q - a) * ab, -1) / l2, 0.0, 1.0)
        out[lo:lo + 256] = np.sqrt(np.min(np.sum((a + t[..., None] * ab - q) ** 2, -1), axis=1))
    return out


def min_border_distance(xy, left, right) -> float:
    """Smallest distance [m] of the points ``xy (N,2)`` to the closed border polylines."""
    return float(min(distance_to_polyline(xy, left).min(), distance_to_polyline(xy, right).min()))


def _normals(d1: np.ndarray) -> np.ndarray:
    t = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _curvature_and_jacobian(c, n, alpha):
    """Discrete curvature ``kappa (M,)``, weights ``ds (M,)`` and the sparse Jacobians
    ``d kappa / d alpha`` and ``d ds / d alpha`` (M, M) of the closed polygon ``c + alpha n``."""
    p = c + alpha[:, None] * n
    pn, pp = np.roll(p, -1, 0), np.roll(p, 1, 0)
    a = 0.5 * (pn - pp)
    b = pn - 2.0 * p + pp
    na2 = np.sum(a * a, 1)
    na = np.sqrt(na2)
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    kappa = cross / na ** 3
    # gradients of kappa with respect to a and b
    g_a = np.stack([b[:, 1], -b[:, 0]], 1) / na[:, None] ** 3 - 3.0 * (kappa / na2)[:, None] * a
    g_b = np.stack([-a[:, 1], a[:, 0]], 1) / na[:, None] ** 3
    m = len(c)
    i = np.arange(m)
    d_next = np.sum((0.5 * g_a + g_b) * np.roll(n, -1, 0), 1)
    d_prev = np.sum((-0.5 * g_a + g_b) * np.roll(n, 1, 0), 1)
    d_self = np.sum(-2.0 * g_b * n, 1)
    J = sp.csc_matrix((np.r_[d_prev, d_self, d_next],
                       (np.r_[i, i, i], np.r_[(i - 1) % m, i, (i + 1) % m])), shape=(m, m))
    # d ds_i / d alpha: ds_i = |a_i|, a_i = (p_{i+1} - p_{i-1}) / 2
    t = a / na[:, None]
    Jw = sp.csc_matrix((np.r_[-0.5 * np.sum(t * np.roll(n, 1, 0), 1), 0.5 * np.sum(t * np.roll(n, -1, 0), 1)],
                        (np.r_[i, i], np.r_[(i - 1) % m, (i + 1) % m])), shape=(m, m))
    return kappa, na, J, Jw


def _cost(c, n, alpha, lam_h: float = 0.0) -> float:
    p = c + alpha[:, None] * n
    pn, pp = np.roll(p, -1, 0), np.roll(p, 1, 0)
    a = 0.5 * (pn - pp)
    b = pn - 2.0 * p + pp
    na = np.linalg.norm(a, axis=1)
    kappa = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / na ** 3
    return float(np.sum(kappa ** 2 * na) + lam_h * np.sum((pn - p) ** 2))


def _difference_operator(c, n):
    """``(Bx, By, dc)`` with ``p_{i+1} - p_i = dc_i + (B alpha)_i`` per coordinate (sparse)."""
    m = len(c)
    i = np.arange(m)
    rows, cols = np.r_[i, i], np.r_[(i + 1) % m, i]
    Bx = sp.csc_matrix((np.r_[n[(i + 1) % m, 0], -n[:, 0]], (rows, cols)), shape=(m, m))
    By = sp.csc_matrix((np.r_[n[(i + 1) % m, 1], -n[:, 1]], (rows, cols)), shape=(m, m))
    return Bx, By, np.roll(c, -1, 0) - c


_OSQP_MAJOR = int(str(osqp.__version__).split(".")[0])
_POLISH = "polishing" if _OSQP_MAJOR >= 1 else "polish"      # renamed in OSQP 1.0
_SOLVE_KW = {"raise_error": False} if _OSQP_MAJOR >= 1 else {}


def _osqp_box_qp(P, q, lo, hi, eye):
    """``argmin 1/2 x'Px + q'x`` over ``lo <= x <= hi`` with OSQP (the 1:43 tracks' solver)."""
    prob = osqp.OSQP()
    prob.setup(sp.triu(P, format="csc"), q, eye, lo, hi, verbose=False, eps_abs=1e-6,
               eps_rel=1e-6, max_iter=4000, **{_POLISH: True})
    res = prob.solve(**_SOLVE_KW)
    return np.clip(np.nan_to_num(np.asarray(res.x, float)), lo, hi)


_BOX_QP_MAX_ITER = 60
"""Most active-set changes of :func:`_box_qp` before it gives up (then OSQP solves the QP)."""


def _box_qp(P, q, lo, hi):
    """``argmin 1/2 x'Px + q'x`` over ``lo <= x <= hi`` (P sparse positive definite) by a
    primal-dual active-set method (Hintermueller, Ito & Kunisch 2002): exact sparse solves on the
    free set until the active sets repeat; ``None`` when they do not settle."""
    P = sp.csr_matrix(P)
    d = P.diagonal()
    x = np.clip(np.zeros_like(q), lo, hi)
    g = P @ x + q
    seen = None
    for _ in range(_BOX_QP_MAX_ITER):
        z = x - g / d
        at_hi, at_lo = z >= hi, z <= lo
        key = (at_hi.tobytes(), at_lo.tobytes())
        if key == seen:
            return np.clip(x, lo, hi)
        seen = key
        free = ~(at_hi | at_lo)
        x = np.where(at_hi, hi, lo)
        if free.any():
            Pf = P[free]
            x[free] = spla.spsolve(Pf[:, free].tocsc(), -(q[free] + Pf[:, ~free] @ x[~free]))
        g = P @ x + q
    return None


def _gauss_newton(c, n, lb, ub, alpha, settings: RaceLineSettings, length_weight: float):
    """Gauss-Newton / OSQP iterations on the offsets; returns ``(alpha, iterations)``."""
    m = len(c)
    eye = sp.identity(m, format="csc")
    trust = settings.trust
    # length term lambda / h * sum |p_{i+1} - p_i|^2 = lambda L^2 / L_centre for evenly spaced
    # nodes (h the centre spacing): an exact quadratic in alpha, ~ lambda L near the centre length
    h = float(np.mean(np.linalg.norm(np.roll(c, -1, 0) - c, axis=1)))
    lam_h = length_weight / h
    Bx, By, dc = _difference_operator(c, n)
    P_len = 2.0 * lam_h * (Bx.T @ Bx + By.T @ By)
    f = _cost(c, n, alpha, lam_h)
    for it in range(1, settings.max_iter + 1):
        kappa, w, J, Jw = _curvature_and_jacobian(c, n, alpha)
        WJ = sp.diags(w) @ J
        # tiny Levenberg term keeps P positive definite (the objective is invariant to nothing,
        # but J can be rank deficient on straights)
        P = 2.0 * (J.T @ WJ) + 2e-6 * float(np.max(w)) * eye
        q = 2.0 * (WJ.T @ kappa) + Jw.T @ (kappa ** 2)   # exact gradient of sum kappa^2 ds
        if lam_h > 0:
            P = P + P_len
            q = q + 2.0 * lam_h * (Bx.T @ (dc[:, 0] + Bx @ alpha) + By.T @ (dc[:, 1] + By @ alpha))
        lo = np.maximum(lb - alpha, -trust)
        hi = np.minimum(ub - alpha, trust)
        step = _box_qp(P, q, lo, hi) if settings.qp_solver == "active-set" else None
        if step is None:
            step = _osqp_box_qp(P, q, lo, hi, eye)
        t, accepted = 1.0, False
        for _ in range(12):
            f_new = _cost(c, n, alpha + t * step, lam_h)
            if f_new <= f:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            return alpha, it
        alpha = np.clip(alpha + t * step, lb, ub)
        f = f_new
        if np.max(np.abs(t * step)) < settings.tol:
            return alpha, it
    return alpha, settings.max_iter


@dataclass(frozen=True)
class RaceLineResult:
    """Diagnostics of :func:`min_curvature_line`: iterations and the bound-tightening rounds."""

    iterations: int
    tightening_rounds: int
    min_margin: float


def min_curvature_line(centre, w_left, w_right, margin: float | None = None,
                       settings: RaceLineSettings | None = None, borders=None,
                       return_info: bool = False):
    """Minimum-curvature race line of a closed track.

    Parameters
    ----------
    centre : (M, 2) closed centre line [m], driving order, first point not repeated at the end
    w_left, w_right : (M,) distances from the centre to the left / right border [m] (> 0)
    margin : clearance of the line to each border [m]; overrides ``settings.margin``
        (default :data:`DEFAULT_MARGIN` = 0.04 m, see there for why)
    settings : :class:`RaceLineSettings`
    borders : optional ``(left (N,2), right (N,2))`` closed border polylines to check the margin
        against (e.g. ``Track.border_polylines()``); default: the implied borders ``centre +- w n``
    return_info : also return a :class:`RaceLineResult`

    Returns
    -------
    :class:`RaceLine` sampled every ``settings.step`` metres (resolved from the track by
    :func:`resolve_settings` when None), and the info when asked.
    The offset bounds use ``centre +- w n`` (n the unit left normal); after convergence the
    distance of the line to the border polylines is checked and, where it is below ``margin``,
    the bounds of the nearby nodes are tightened and the QP iterations resumed (<= 5 rounds).
    """
    settings = settings or RaceLineSettings()
    margin = settings.margin if margin is None else float(margin)
    centre, w_left, w_right = _checked_track(centre, w_left, w_right, margin)
    settings = resolve_settings(settings, centre, w_left, w_right)
    sigma = track_scale(centre, w_left, w_right)
    if borders is not None:
        borders = tuple(np.asarray(b, float) for b in borders)
    if sigma == 1.0:
        line, info = _solve(centre, w_left, w_right, margin, settings, borders)
    else:  # solve in track units (exact for a power of two), so OSQP sees a 1:43-sized problem
        unit = replace(settings, step=settings.step / sigma, tol=settings.tol / sigma,
                       trust=settings.trust / sigma, length_weight=settings.length_weight * sigma ** 2,
                       homotopy=tuple(h * sigma ** 2 for h in settings.homotopy))
        line, info = _solve(centre / sigma, w_left / sigma, w_right / sigma, margin / sigma, unit,
                            None if borders is None else tuple(b / sigma for b in borders))
        line = RaceLine(xy=line.xy * sigma, s=line.s * sigma, psi=line.psi, kappa=line.kappa / sigma,
                        length=line.length * sigma, offset=line.offset * sigma)
        info = replace(info, min_margin=info.min_margin * sigma)
    return (line, info) if return_info else line


def _solve(centre, w_left, w_right, margin: float, settings: RaceLineSettings, borders):
    """:func:`min_curvature_line` on a checked track with resolved settings: ``(line, info)``."""
    c, n, lb, ub = _corridor(centre, w_left, w_right, settings.step, margin)
    if borders is None:
        left_border, right_border = _implied_borders(centre, w_left, w_right, settings.step, 4 * len(c))
    else:
        left_border, right_border = borders

    alpha = np.clip(np.zeros(len(c)), lb, ub)
    total_it = 0
    for lam in settings.homotopy:
        if lam > settings.length_weight:
            alpha, it = _gauss_newton(c, n, lb, ub, alpha, settings, lam)
            total_it += it
    rounds = 0
    while True:
        alpha, it = _gauss_newton(c, n, lb, ub, alpha, settings, settings.length_weight)
        total_it += it
        line = RaceLine.from_points(c + alpha[:, None] * n, settings.step, offset_nodes=alpha)
        dl = distance_to_polyline(line.xy, left_border)
        dr = distance_to_polyline(line.xy, right_border)
        d = np.minimum(dl, dr)
        if d.min() >= margin or rounds == _MAX_TIGHTENING:
            break
        _tighten(c, line.xy, alpha, lb, ub, dl, dr, margin)
        alpha = np.clip(alpha, lb, ub)
        rounds += 1
    return line, RaceLineResult(iterations=total_it, tightening_rounds=rounds, min_margin=float(d.min()))


_MAX_TIGHTENING = 5
"""Most rounds of bound tightening after the first convergence of :func:`min_curvature_line`."""


def _checked_track(centre, w_left, w_right, margin: float):
    """``(centre, w_left, w_right)`` as float arrays of a closed track without a repeated end point;
    :class:`TrackError` / :class:`LlampcInputError` for bad shapes, widths or margin."""
    if not (np.isfinite(margin) and margin >= 0):
        raise LlampcInputError(f"margin must be a finite number >= 0, got {margin!r}")
    centre = np.asarray(centre, float)
    w_left, w_right = np.asarray(w_left, float), np.asarray(w_right, float)
    if centre.ndim != 2 or centre.shape[1] != 2:
        raise TrackError(f"centre must have shape (M, 2), got {centre.shape}")
    if w_left.shape != (len(centre),) or w_right.shape != (len(centre),):
        raise TrackError(f"w_left and w_right must have shape ({len(centre)},), "
                         f"got {w_left.shape} and {w_right.shape}")
    if not (np.all(w_left > 0) and np.all(w_right > 0)):
        raise TrackError("track widths w_left and w_right must be > 0 everywhere")
    if np.linalg.norm(centre[0] - centre[-1]) < 1e-9:
        centre, w_left, w_right = centre[:-1], w_left[:-1], w_right[:-1]
    return _as_closed_xy(centre), w_left, w_right


def _resampled_widths(centre, w_left, w_right, step: float, n: int | None = None):
    """The centre line resampled uniformly (:func:`resample_closed`), with ``(points, s, unit left
    normals, w_left, w_right)`` at the new points (widths linear in the spline parameter)."""
    c, s, _, u, spline = resample_closed(centre, step, n)
    _, t = _periodic_spline(centre)
    wl = np.interp(u, t, np.r_[w_left, w_left[0]])
    wr = np.interp(u, t, np.r_[w_right, w_right[0]])
    return c, s, _normals(spline(u, 1)), wl, wr


def _corridor(centre, w_left, w_right, step: float, margin: float):
    """Nodes ``c (K, 2)``, unit left normals ``n (K, 2)`` and offset bounds ``lb, ub (K,)`` that keep
    ``margin`` to the implied borders; :class:`TrackError` where the track is narrower than that."""
    c, s_c, n, wl, wr = _resampled_widths(centre, w_left, w_right, step)
    lb, ub = -(wr - margin), wl - margin
    if np.any(lb > ub):
        i = int(np.argmax(lb - ub))
        raise TrackError(f"track is narrower than 2 x margin = {2 * margin:.3f} m at s = {s_c[i]:.2f} m "
                         f"(width {wl[i] + wr[i]:.3f} m)")
    return c, n, lb, ub


def _implied_borders(centre, w_left, w_right, step: float, n: int):
    """The borders ``centre +- w n`` sampled at ``n`` points: ``(left (n, 2), right (n, 2))``."""
    cf, _, nf, wlf, wrf = _resampled_widths(centre, w_left, w_right, step, n)
    return cf + wlf[:, None] * nf, cf - wrf[:, None] * nf


def _tighten(c, xy, alpha, lb, ub, dl, dr, margin: float) -> None:
    """Tighten in place the bounds ``lb, ub`` of the nodes nearest to the line points ``xy`` that
    come closer than ``margin`` to a border (``dl``, ``dr``: their distances to the left / right)."""
    d = np.minimum(dl, dr)
    bad = np.flatnonzero(d < margin)
    node = np.argmin(np.sum((c[None, :, :] - xy[bad, None, :]) ** 2, -1), axis=1)
    m = len(c)
    for b_i, j in zip(bad, node, strict=True):
        deficit = margin - d[b_i] + 1e-4
        for jj in ((j - 1) % m, j, (j + 1) % m):
            if dl[b_i] < dr[b_i]:
                ub[jj] = max(lb[jj], min(ub[jj], alpha[jj] - deficit))
            else:
                lb[jj] = min(ub[jj], max(lb[jj], alpha[jj] + deficit))


__all__ = ["DEFAULT_MARGIN", "RaceLine", "RaceLineResult", "RaceLineSettings", "centre_line",
           "distance_to_polyline", "min_border_distance", "min_curvature_line", "resample_closed",
           "resolve_settings", "track_scale"]
