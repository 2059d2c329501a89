import numpy as np
import pytest

from llampc.errors import TrackError
from llampc.planning import (
    DEFAULT_MARGIN,
    RaceLine,
    RaceLineSettings,
    centre_line,
    min_border_distance,
    min_curvature_line,
    resolve_settings,
)


def annulus(r_in=0.5, r_out=1.0, m=200):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    rc = 0.5 * (r_in + r_out)
    return np.c_[rc * np.cos(th), rc * np.sin(th)], np.full(m, 0.5 * (r_out - r_in))


@pytest.mark.parametrize("margin", [0.04, 0.1])
def test_annulus_line_is_outer_circle_minus_margin(margin):
    # analytic oracle: among closed curves in an annulus, int kappa^2 ds = 2 pi / R is smallest
    # for the largest circle, radius r_out - margin
    c, w = annulus()
    line = min_curvature_line(c, w, w, margin=margin, settings=RaceLineSettings(length_weight=0.0))
    r = np.linalg.norm(line.xy, axis=1)
    assert np.all(np.abs(r - (1.0 - margin)) < 1.5e-3)
    np.testing.assert_allclose(line.kappa, 1.0 / (1.0 - margin), rtol=5e-3)
    assert line.curvature_cost == pytest.approx(2 * np.pi / (1.0 - margin), rel=5e-3)
    np.testing.assert_allclose(line.offset, -(0.25 - margin), atol=1.5e-3)  # ccw: outward = right


def test_length_weight_moves_annulus_line_inwards():
    # the length term is lambda L^2 / L_centre: on a circle of radius R around a centre line of
    # radius Rc the cost 2 pi / R + lambda 2 pi R^2 / Rc is smallest at R = (Rc / (2 lambda))^(1/3)
    c, w = annulus()
    for lam in (1.0, 2.0):
        line = min_curvature_line(c, w, w, margin=0.04, settings=RaceLineSettings(length_weight=lam))
        r = np.linalg.norm(line.xy, axis=1)
        assert np.all(np.abs(r - (0.75 / (2 * lam)) ** (1 / 3)) < 1.5e-3)


def test_ethz_line_beats_centre_line_and_keeps_margin(planned, ethz_csv):
    track, line, _ = planned(ethz_csv)       # plan_track: min_curvature_line with the track's borders
    st = resolve_settings(RaceLineSettings(), track.centre, track.w_left, track.w_right)
    left, right = track.border_polylines()
    centre = centre_line(track.centre, st.step)
    assert line.curvature_cost < 0.6 * centre.curvature_cost
    assert min_border_distance(line.xy, left, right) >= DEFAULT_MARGIN
    # the whole car stays inside the track along the line
    assert np.all(track.is_inside(line.xy, half_width=0.023))
    assert np.all(np.diff(line.s) > 0) and line.s[0] == 0
    np.testing.assert_allclose(np.diff(line.s), line.ds, rtol=1e-9)


def test_raceline_interpolation_wraps():
    c, w = annulus()
    line = RaceLine.from_points(c, step=0.05)
    s = np.array([0.1, 1.3, 2.7])
    np.testing.assert_allclose(line.xy_at(s + line.length), line.xy_at(s), atol=1e-12)
    np.testing.assert_allclose(line.xy_at(s - 3 * line.length), line.xy_at(s), atol=1e-9)
    np.testing.assert_allclose(np.cos(line.psi_at(s + line.length) - line.psi_at(s)), 1.0, atol=1e-12)
    # on a circle of radius 0.75 the interpolated points lie on it and the heading is tangent
    xy, psi, kappa = line.interpolate(s)
    np.testing.assert_allclose(np.linalg.norm(xy, axis=1), 0.75, atol=5e-4)  # chord error
    ang = np.arctan2(xy[:, 1], xy[:, 0]) + np.pi / 2
    np.testing.assert_allclose(np.cos(psi - ang), 1.0, atol=1e-5)
    np.testing.assert_allclose(kappa, 1 / 0.75, rtol=1e-3)
    # projection of a point returns its arc length
    assert line.project(line.xy_at(1.3)) == pytest.approx(1.3, abs=1e-9)
    assert line.project(line.xy_at(1.3) * 1.05) == pytest.approx(1.3, abs=2e-3)


def test_bad_input():
    c, w = annulus()
    with pytest.raises(TrackError, match="narrower"):
        min_curvature_line(c, w, w, margin=0.3)
    with pytest.raises(TrackError, match="shape"):
        min_curvature_line(c, w[:-1], w)
    with pytest.raises(TrackError, match="> 0"):
        min_curvature_line(c, -w, w)
