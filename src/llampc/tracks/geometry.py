"""Geometry of closed curves shared by :mod:`llampc.tracks` and :mod:`llampc.planning`.

- :func:`periodic_spline`: the periodic cubic spline through a closed polygon.
- :class:`ClosedPolyline`: the projection of points onto a closed polyline (nearest point of its
  segments, or nearest vertex), global or in a window around a hint, batch-first.
- :func:`segments_intersect`: the first pair of crossing segments of a closed polyline.

Conventions: a closed polyline has vertices ``v (M, 2)`` [m], the first not repeated at the end;
segment ``i`` runs from ``v[i]`` to ``v[(i + 1) % M]`` (segment ``M - 1`` closes the loop), and all
indices wrap modulo ``M``.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

_CHUNK = 256
"""Points per block of the brute-force global search (memory ``_CHUNK x M``)."""


def chord_knots(points: np.ndarray) -> np.ndarray:
    """Cumulative chord length ``(M + 1,)`` [m] around the closed polygon ``points (M, 2)``:
    ``0, |p1 - p0|, ..., length`` (the last entry closes the loop back to ``points[0]``)."""
    closed = np.vstack([points, points[:1]])
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])


def periodic_spline(points: np.ndarray, knots: np.ndarray | None = None) -> CubicSpline:
    """The periodic cubic spline ``(M + 1 knots, values (2,))`` through the closed polygon
    ``points (M, 2)`` at the parameters ``knots (M + 1,)`` (default :func:`chord_knots`); the
    spline passes through ``points[i]`` at ``knots[i]`` and returns to ``points[0]`` at ``knots[M]``."""
    knots = chord_knots(points) if knots is None else knots
    return CubicSpline(knots, np.vstack([points, points[:1]]), bc_type="periodic", axis=0)


class ClosedPolyline:
    """A closed polyline ``vertices (M, 2)`` [m] and the projection of points onto it.

    Attributes: ``vertices (M, 2)``; ``seg (M, 2)`` segment vectors ``v[i+1] - v[i]``;
    ``seg_len2 (M,)`` their squared lengths [m^2] (at least 1e-18, so no division by zero).
    """

    def __init__(self, vertices):
        self.vertices = np.asarray(vertices, dtype=float)
        self.seg = np.roll(self.vertices, -1, axis=0) - self.vertices
        self.seg_len2 = np.maximum(self.seg[:, 0] * self.seg[:, 0] + self.seg[:, 1] * self.seg[:, 1], 1e-18)
        self._tree = None
        self._offsets = {}

    def project(self, p, hint=None, window: int = 0, *, vertices_only: bool = False,
                edge_is_lost: bool = False, lost: float | None = None):
        """Nearest point of the polyline to each point ``p (N, 2)`` [m] -> ``(i (N,) int, t (N,),
        d2 (N,))``: the nearest point is ``v[i] + t seg[i]`` with ``t`` in ``[0, 1]``, at squared
        distance ``d2`` [m^2]. With ``vertices_only`` it is the nearest vertex ``v[i]`` (``t = 0``).

        Search: without ``hint`` global (every segment; the nearest vertex by a k-d tree). With
        ``hint (N,)`` (segment indices, e.g. the previous ``i``) only the segments ``hint - window ..
        hint + window`` (with ``vertices_only`` their end vertices ``hint - window .. hint + window +
        1``); a row is searched globally again when its best candidate is the first or the last of
        its window (``edge_is_lost``: the nearest point may lie beyond it) or farther than ``lost``
        [m], and every row when the window would cover the loop (``2 window + 1 >= M``).

        Ties go to the first candidate in window order (from ``hint - window`` up; globally: the
        lowest segment index, the k-d tree's choice among equidistant vertices). Rows are independent
        of each other. Arithmetic per candidate: ``r = p - v[j]``, ``t = clip(r . seg / |seg|^2, 0, 1)``,
        ``d2 = |r - t seg|^2``, each dot product as ``a0 b0 + a1 b1``.
        """
        p = np.asarray(p, dtype=float).reshape(-1, 2)
        m = len(self.vertices)
        if hint is None or 2 * window + 1 >= m:
            return self._global(p, vertices_only)
        offs = self._offsets.get((window, vertices_only))
        if offs is None:
            offs = self._offsets[window, vertices_only] = np.arange(-window, window + 1 + vertices_only)
        cand = (np.asarray(hint).reshape(-1, 1) + offs) % m                       # (N, W)
        j, t, d2 = self._best(p, cand, vertices_only)
        rows = np.arange(len(p))
        i = cand[rows, j]
        redo = np.zeros(len(p), dtype=bool)
        if edge_is_lost:
            redo |= (j == 0) | (j == len(offs) - 1)
        if lost is not None:
            redo |= d2 > lost * lost
        if np.any(redo):
            i, t, d2 = i.copy(), t.copy(), d2.copy()
            i[redo], t[redo], d2[redo] = self._global(p[redo], vertices_only)
        return i, t, d2

    def _best(self, p, cand, vertices_only: bool):
        """Best of the candidate segments / vertices ``cand (N, W)`` of each row: ``(j, t, d2)``
        with ``j`` the position in ``cand`` (first of equal distances)."""
        rel = p[:, None, :] - self.vertices[cand]                                # (N, W, 2)
        if vertices_only:
            t = np.zeros(cand.shape)
            d = rel
        else:
            seg = self.seg[cand]
            dot = rel[..., 0] * seg[..., 0] + rel[..., 1] * seg[..., 1]
            t = np.minimum(np.maximum(dot / self.seg_len2[cand], 0.0), 1.0)
            d = rel - t[..., None] * seg
        dist2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
        j = np.argmin(dist2, axis=1)
        rows = np.arange(len(p))
        return j, t[rows, j], dist2[rows, j]

    def _global(self, p, vertices_only: bool):
        if vertices_only:
            if self._tree is None:
                self._tree = cKDTree(self.vertices)
            _, i = self._tree.query(p)
            i = np.asarray(i, dtype=np.int64).reshape(-1)
            rel = p - self.vertices[i]
            return i, np.zeros(len(p)), rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]
        m = len(self.vertices)
        i, t, d2 = np.empty(len(p), dtype=np.int64), np.empty(len(p)), np.empty(len(p))
        everything = np.arange(m)
        for lo in range(0, len(p), _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            cand = np.broadcast_to(everything, (len(p[sl]), m))
            j, t[sl], d2[sl] = self._best(p[sl], cand, False)
            i[sl] = j
        return i, t, d2


def body_corners(xy, psi, half_width: float, half_length: float) -> np.ndarray:
    """The four corners ``(*S, 4, 2)`` [m] of a ``2 half_length`` x ``2 half_width`` rectangle about each
    centre ``xy (*S, 2)`` with heading ``psi (*S,)`` [rad] (front left, front right, rear left, rear right)."""
    xy, psi = np.asarray(xy, dtype=float), np.asarray(psi, dtype=float)
    c, sn = np.cos(psi), np.sin(psi)
    fwd = np.stack([c, sn], axis=-1) * half_length
    left = np.stack([-sn, c], axis=-1) * half_width
    return np.stack([xy + fwd + left, xy + fwd - left, xy - fwd + left, xy - fwd - left], axis=-2)


def _orient(o, q, r):
    return (q[:, 0] - o[:, 0]) * (r[:, 1] - o[:, 1]) - (q[:, 1] - o[:, 1]) * (r[:, 0] - o[:, 0])


def segments_intersect(p: np.ndarray, s: np.ndarray | None = None, period: float = 0.0,
                       min_sep: float = 0.0) -> tuple[int, int] | None:
    """First pair ``(i, j)`` of non-adjacent segments of the closed polyline ``p (M, 2)`` that cross
    (proper crossings or touching), or ``None``. Candidate pairs come from a k-d tree on the segment
    midpoints, so this is ``O(M log M)`` for well-spread polylines. With ``s (M,)`` (a parameter of
    period ``period``), pairs closer than ``min_sep`` in ``s`` are ignored (local folds)."""
    m = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    seg_len = np.linalg.norm(b - a, axis=1)
    mid = 0.5 * (a + b)
    pairs = cKDTree(mid).query_pairs(float(seg_len.max()) * (1 + 1e-9), output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.abs(i - j)
    keep = (gap != 1) & (gap != m - 1)
    if s is not None and min_sep > 0:
        sep = np.abs(s[i] - s[j])
        keep &= np.minimum(sep, period - sep) >= min_sep
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return None
    eps = 1e-12 * float(np.max(np.ptp(p, axis=0))) ** 2
    d1, d2 = _orient(a[j], b[j], a[i]), _orient(a[j], b[j], b[i])
    d3, d4 = _orient(a[i], b[i], a[j]), _orient(a[i], b[i], b[j])
    hit = (d1 * d2 <= eps) & (d3 * d4 <= eps)
    # exclude collinear non-overlapping pairs (all four orientations ~0 but disjoint boxes)
    lo_i, hi_i = np.minimum(a[i], b[i]), np.maximum(a[i], b[i])
    lo_j, hi_j = np.minimum(a[j], b[j]), np.maximum(a[j], b[j])
    hit &= np.all((lo_i <= hi_j) & (lo_j <= hi_i), axis=1)
    if not np.any(hit):
        return None
    k = int(np.argmax(hit))
    return int(i[k]), int(j[k])


__all__ = ["ClosedPolyline", "chord_knots", "periodic_spline", "segments_intersect"]
