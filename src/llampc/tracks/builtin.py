"""Built-in tracks of our own design, generated procedurally (no data files), deterministic.

Each track is a sequence of straights and circular arcs (signed radius, > 0 turning left) driven
counter-clockwise from the origin heading east. The curvature steps between pieces are smoothed into
linear ramps (clothoid transitions) by a moving average over ``TRANSITION_M`` of arc length, which
never raises the peak curvature, so the smallest radius is the smallest radius of the design. The
loop is closed exactly by adjusting the lengths of two straights and the angle of one arc
(``scipy.optimize.fsolve``) and then sampled every ``SPACING_M``.

All are sized for the 1:43 ORCA car: smallest centre-line radius >= 0.3 m (the car with 0.35 rad of
steering and a 0.062 m wheelbase turns on a 0.17 m radius), width 0.35-0.5 m, length 8-20 m.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.optimize import fsolve

from ..errors import TrackError
from .track import Track

SPACING_M = 0.02
"""Spacing of the centre points of built-in tracks [m]."""
TRANSITION_M = 0.25
"""Length of the curvature ramps between pieces [m]."""


@dataclasses.dataclass(frozen=True)
class TrackDesign:
    """A closed track as pieces ``("S", length)`` or ``("A", radius, angle_deg)`` [m, deg]; a
    positive radius turns left, angles are > 0. ``free`` are the indices of two (non-parallel)
    straights and one arc adjusted to close the loop; when the first straight is free the start line
    is in its middle. ``width`` [m] is constant."""
    name: str
    pieces: tuple
    free: tuple[int, int, int]
    width: float
    description: str


def _curvature_profile(pieces, free_values, free):
    lengths, kappas = [], []
    for i, p in enumerate(pieces):
        if p[0] == "S":
            length = free_values[free.index(i)] if i in free[:2] else p[1]
            lengths.append(length)
            kappas.append(0.0)
        else:
            radius, angle = p[1], p[2]
            if i == free[2]:
                angle = free_values[2]
            lengths.append(abs(np.deg2rad(angle) * radius))
            kappas.append(1.0 / radius)
    return np.array(lengths), np.array(kappas)


def _integrate(pieces, free_values, free, n: int = 20000):
    """Centre points ``(n+1, 2)`` (the last one closes the loop when the design is closed), heading
    ``(n+1,)`` and length of the design with the given free values. Smooth in the free values: the
    averaged curvature is evaluated exactly from the piecewise-linear integral of the curvature."""
    lengths, kappas = _curvature_profile(pieces, free_values, free)
    if np.any(lengths <= 0):
        return None
    bounds = np.concatenate([[0.0], np.cumsum(lengths)])
    turn = np.concatenate([[0.0], np.cumsum(kappas * lengths)])
    total, full = float(bounds[-1]), float(turn[-1])

    def cum_kappa(s):                       # integral of the raw curvature, periodic extension
        k, r = np.divmod(s, total)
        return np.interp(r, bounds, turn) + k * full

    ds = total / n
    s = np.arange(n + 1) * ds
    w = TRANSITION_M
    kappa = (cum_kappa(s + w / 2) - cum_kappa(s - w / 2)) / w
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = 0.5 * (heading[1:] + heading[:-1])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.column_stack([np.cos(mid), np.sin(mid)]) * ds, axis=0)])
    return xy, heading, total


@functools.lru_cache(maxsize=None)
def _centre(design: TrackDesign) -> np.ndarray:
    pieces, free = design.pieces, design.free
    x0 = np.array([pieces[free[0]][1], pieces[free[1]][1], pieces[free[2]][2]], dtype=float)

    def residual(v):
        out = _integrate(pieces, v, free)
        if out is None:
            return np.full(3, 1e3)
        xy, heading, _ = out
        return np.array([xy[-1, 0], xy[-1, 1], heading[-1] - 2 * np.pi])

    v, info, ier, msg = fsolve(residual, x0, full_output=True, xtol=1e-12)
    res = residual(v)
    if np.max(np.abs(res)) > 1e-6:
        raise RuntimeError(f"built-in track {design.name!r} does not close: {msg.strip()} (residual {res})")
    xy, heading, total = _integrate(pieces, v, free)
    m = int(round(total / SPACING_M))
    xy = xy[:-1]
    arc = np.linspace(0.0, total, len(xy), endpoint=False)
    start = 0.5 * float(v[0]) if free[0] == 0 else 0.0      # start line mid-way along the first straight
    target = np.mod(start + np.arange(m) * (total / m), total)
    pts = np.column_stack([np.interp(target, arc, xy[:, 0]), np.interp(target, arc, xy[:, 1])])
    # start at the origin heading east (the curvature ramps tilt the integrated loop slightly)
    psi0 = float(np.interp(start, arc, heading[:-1]))
    rot = np.array([[np.cos(psi0), np.sin(psi0)], [-np.sin(psi0), np.cos(psi0)]])
    pts = (pts - pts[0]) @ rot.T
    pts.flags.writeable = False
    return pts


_DESIGNS = {d.name: d for d in (
    TrackDesign(
        "oval", (("S", 3.6), ("A", 0.9, 180), ("S", 3.6), ("A", 0.9, 180)), (0, 2, 3), 0.50,
        "a 13 m oval: two 3.6 m straights and two 0.9 m-radius half circles (warm-up, steady state)"),
    TrackDesign(
        "kidney",
        (("S", 3.0), ("A", 1.0, 90), ("S", 0.4), ("A", 0.8, 120), ("S", 0.3), ("A", -1.0, 60),
         ("S", 0.3), ("A", 0.8, 120), ("S", 0.4), ("A", 1.0, 90)),
        (0, 2, 9), 0.45,
        "a bean: a long straight, two 120-degree bends and a concave right-hander between them"),
    TrackDesign(
        "switchback",
        (("S", 3.0), ("A", 0.5, 90), ("S", 1.4), ("A", 0.35, 180), ("S", 0.3), ("A", -0.5, 90),
         ("S", 0.4), ("A", -0.6, 90), ("S", 0.8), ("A", 0.5, 90), ("S", 0.8), ("A", 0.6, 90),
         ("S", 1.7), ("A", 0.7, 90)),
        (0, 12, 13), 0.42,
        "a technical 15 m circuit: a 3 m straight, a 0.35 m hairpin, two right-handers, four left-handers"),
    TrackDesign(
        "sprint",
        (("S", 5.0), ("A", 0.9, 90), ("S", 1.3), ("A", 0.45, 180), ("S", 0.3), ("A", -0.6, 90),
         ("S", 1.8), ("A", -0.7, 60), ("A", 0.7, 60), ("S", 0.5), ("A", 1.0, 90), ("S", 0.2),
         ("A", 0.8, 90)),
        (0, 11, 12), 0.45,
        "a fast 17 m circuit: a 5 m straight, a 0.45 m hairpin, a long back straight with a kink"),
)}

DEFAULT_TRACK = "switchback"
"""The built-in track of the default race: technical but fair, about 14 m."""


def list_tracks() -> list[str]:
    """Names of the built-in tracks."""
    return list(_DESIGNS)


def describe_track(name: str) -> str:
    """One-line description of a built-in track."""
    return _design(name).description


def _design(name: str) -> TrackDesign:
    if name not in _DESIGNS:
        from ..settings import suggest
        raise TrackError(f"unknown built-in track {name!r}: choose one of {', '.join(_DESIGNS)}"
                         f"{suggest(name, _DESIGNS)}")
    return _DESIGNS[name]


@functools.lru_cache(maxsize=None)
def builtin_track(name: str) -> Track:
    """The built-in track ``name`` (cached; :class:`Track` is immutable)."""
    design = _design(name)
    half = design.width / 2
    pts = _centre(design)
    return Track(pts, np.full(len(pts), half), np.full(len(pts), half), name)
