import hashlib
import subprocess
import sys

import numpy as np
import pytest

from llampc.errors import TrackError
from llampc.tracks import (
    DEFAULT_TRACK,
    builtin_track,
    describe_track,
    list_tracks,
    load_track,
)
from llampc.vehicle import ORCA, ORCA_LIMITS

WHEELBASE = ORCA.lf + ORCA.lr


def circumradius(p):
    """Discrete radius of curvature at each vertex of a closed polyline (independent of the spline)."""
    a, b, c = np.roll(p, 1, 0), p, np.roll(p, -1, 0)
    cross = (b - a)[:, 0] * (c - b)[:, 1] - (b - a)[:, 1] * (c - b)[:, 0]
    return np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1) / (
        2 * np.abs(cross) + 1e-300)


def brute_force_crossings(p):
    a, b = p, np.roll(p, -1, 0)
    m = len(p)
    def orient(o, q, r):
        return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (r[..., 0] - o[..., 0])
    A, B = a[:, None], b[:, None]
    C, D = a[None], b[None]
    hit = (orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0)
    i, j = np.nonzero(np.triu(hit, 2))
    return [(x, y) for x, y in zip(i, j, strict=True) if not (x == 0 and y == m - 1)]


def test_list_and_default():
    names = list_tracks()
    assert len(names) >= 3 and DEFAULT_TRACK in names
    assert all(describe_track(n) for n in names)
    with pytest.raises(TrackError, match="did you mean 'kidney'"):
        builtin_track("kidny")


@pytest.mark.parametrize("name", list_tracks())
def test_builtin_tracks_fit_the_car(name):
    t = load_track(name)
    width = t.w_left + t.w_right
    assert 8.0 <= t.length <= 20.0
    assert 0.35 <= width.min() and width.max() <= 0.5
    r_spline = 1 / np.max(np.abs(t.curvature(np.linspace(0, t.length, 20000))))
    r_discrete = np.min(circumradius(t.centre))
    assert r_spline >= 0.3 and r_discrete >= 0.3
    assert r_spline > 1.5 * WHEELBASE / np.tan(ORCA_LIMITS.delta_max)     # kinematic turning radius 0.17 m
    for poly in (t.centre, *t.border_polylines()):
        assert brute_force_crossings(poly) == []
    # parts of the track far apart along the centre line do not overlap
    d = np.linalg.norm(t.centre[:, None] - t.centre[None], axis=-1)
    sep = np.abs(t.s[:, None] - t.s[None])
    sep = np.minimum(sep, t.length - sep)
    assert np.min(d[sep > 2.0]) > width.max() + 0.1
    # starts at the origin heading east, on a straight
    xy, heading, _, _ = t.interpolate(np.array([0.0, 0.3]))
    np.testing.assert_allclose(xy[0], 0, atol=1e-9)
    assert abs(heading[0]) < 1e-9 and abs(t.curvature(0.0)) < 1e-6


def test_default_is_technical_but_fair():
    t = load_track(DEFAULT_TRACK)
    assert 12 <= t.length <= 16
    k = np.abs(t.curvature(np.linspace(0, t.length, 5000)))
    assert 1 / k.max() < 0.4                 # has a hairpin
    assert np.mean(k < 0.05) > 0.25          # and straights


def _digest(centre) -> str:
    return hashlib.sha256(np.ascontiguousarray(centre, dtype=np.float64).tobytes()).hexdigest()


def test_builtins_are_deterministic():
    """A fresh process (no cache) builds every built-in track bit for bit the same."""
    code = ("import hashlib, numpy as np; from llampc.tracks import builtin_track, list_tracks\n"
            "for n in list_tracks():\n"
            "    print(n, hashlib.sha256(np.ascontiguousarray(builtin_track(n).centre, dtype=np.float64).tobytes()).hexdigest())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    fresh = dict(line.split() for line in out.stdout.splitlines())
    assert fresh == {name: _digest(builtin_track(name).centre) for name in list_tracks()}
