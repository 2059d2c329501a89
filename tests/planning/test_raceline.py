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


# ---------------------------------------------------------------------------------------------
# planning at any scale
# ---------------------------------------------------------------------------------------------
def _small_tracks():
    from llampc.tracks import list_tracks, load_track, shared_file

    tracks = [load_track(n) for n in list_tracks()]
    tracks += [load_track(p) for p in (shared_file("tracks", "ethz.csv"), shared_file("tracks", "ethzmobil.csv"))
               if p is not None]
    return tracks


def _scaled(track, factor):
    from llampc.tracks import Track

    return Track(track.centre * factor, np.asarray(track.w_left) * factor,
                 np.asarray(track.w_right) * factor, f"{track.name}x{factor:g}")


def _plan(track, margin, settings=None):
    return min_curvature_line(track.centre, track.w_left, track.w_right, margin=margin,
                              settings=settings, borders=track.border_polylines())


def test_defaults_resolve_to_the_former_constants_on_the_1_43_tracks():
    from llampc.planning import track_scale

    for track in _small_tracks():
        assert track_scale(track.centre, track.w_left, track.w_right) == 1.0, track.name
        st = resolve_settings(RaceLineSettings(), track.centre, track.w_left, track.w_right)
        assert (st.step, st.trust, st.tol, st.length_weight, st.homotopy, st.qp_solver) == \
            (0.04, 0.05, 1e-4, 3.0, (3.0, 0.3), "osqp"), track.name


def test_defaults_follow_the_track_scale():
    from llampc.planning import track_scale
    from llampc.tracks import load_track

    big = _scaled(load_track("kidney"), 43.0)        # 43 rounds to the power of two 32
    assert track_scale(big.centre, big.w_left, big.w_right) == 32.0
    st = resolve_settings(RaceLineSettings(), big.centre, big.w_left, big.w_right)
    assert st.step == pytest.approx(0.04 * 32) and st.trust == pytest.approx(0.05 * 32)
    assert st.tol == pytest.approx(1e-4 * 32) and st.length_weight == pytest.approx(3.0 / 32 ** 3)
    assert st.homotopy == pytest.approx((3.0 / 32 ** 3, 0.3 / 32 ** 3)) and st.qp_solver == "active-set"
    # explicit values are kept as given; a long track's automatic spacing keeps <= max_nodes nodes
    explicit = RaceLineSettings(step=0.5, trust=2.0, tol=1e-3, length_weight=0.0, homotopy=(), qp_solver="osqp")
    assert resolve_settings(explicit, big.centre, big.w_left, big.w_right) == explicit
    capped = resolve_settings(RaceLineSettings(max_nodes=100), big.centre, big.w_left, big.w_right)
    assert capped.step == pytest.approx(big.length / 100, rel=0.01)


@pytest.mark.parametrize("bad", [dict(step=0.0), dict(trust=-1.0), dict(tol=0.0), dict(length_weight=-1.0),
                                 dict(homotopy=(1.0, -0.5)), dict(qp_solver="ipopt"), dict(max_nodes=0)])
def test_bad_scale_settings_are_rejected(bad):
    from llampc.errors import ConfigError

    with pytest.raises(ConfigError):
        RaceLineSettings(**bad)


def test_a_track_scaled_by_a_power_of_two_plans_to_exactly_the_scaled_line():
    from llampc.tracks import load_track

    small = load_track("kidney")
    st = RaceLineSettings(qp_solver="active-set", length_weight=3.0, homotopy=(3.0, 0.3))
    line = _plan(small, 0.04, st)
    big = _plan(_scaled(small, 64.0), 0.04 * 64,
                RaceLineSettings(qp_solver="active-set", length_weight=3.0 / 64 ** 2,
                                 homotopy=(3.0 / 64 ** 2, 0.3 / 64 ** 2)))
    np.testing.assert_allclose(big.xy, 64 * line.xy, rtol=0, atol=1e-9 * 64)
    assert big.curvature_cost * 64 == pytest.approx(line.curvature_cost, rel=1e-9)


def test_the_active_set_qp_reaches_the_osqp_line_on_a_1_43_track():
    from llampc.tracks import load_track

    track = load_track("switchback")
    a = _plan(track, 0.04)
    b = _plan(track, 0.04, RaceLineSettings(qp_solver="active-set"))
    assert b.curvature_cost == pytest.approx(a.curvature_cost, rel=0.01)
    assert np.max(np.abs(b.offset - a.offset)) < 0.1 * 0.42      # a tenth of the width
    assert min_border_distance(b.xy, *track.border_polylines()) >= 0.04 - 1e-9


def test_defaults_on_a_track_scaled_x43_give_the_pure_minimum_curvature_line():
    # the length weight fades with the scale (lambda sigma^2 = 3 / sigma): the x43 line is the
    # scaled pure minimum-curvature line of the original, within 1 %
    from llampc.tracks import load_track

    small = load_track("sprint")
    pure = _plan(small, 0.04, RaceLineSettings(length_weight=0.0, homotopy=()))
    default = _plan(small, 0.04)
    big = _plan(_scaled(small, 43.0), 0.04 * 43)
    assert big.curvature_cost * 43 == pytest.approx(pure.curvature_cost, rel=0.01)
    assert big.curvature_cost * 43 < default.curvature_cost
    assert min_border_distance(big.xy, *_scaled(small, 43.0).border_polylines()) >= 0.04 * 43 - 1e-6


def test_a_tum_circuit_plans_fast_below_tums_published_line():
    import time

    from llampc.tracks import load_track, shared_file

    csv, ref = shared_file("tracks", "tum", "BrandsHatch.csv"), shared_file("tracks", "tum", "racelines", "BrandsHatch.csv")
    if csv is None or ref is None:
        pytest.skip("no shared/tracks/tum/BrandsHatch.csv")
    track = load_track(csv)
    t0 = time.perf_counter()
    line = _plan(track, 0.62)
    assert time.perf_counter() - t0 < 60          # ~1.5 s; generous for a loaded machine
    tum = np.loadtxt(ref, delimiter=",", comments="#")
    ours = RaceLine.from_points(line.xy, step=2.0).curvature_cost
    assert ours <= RaceLine.from_points(tum, step=2.0).curvature_cost
    assert ours < 0.7 * RaceLine.from_points(track.centre, step=2.0).curvature_cost
    assert min_border_distance(line.xy, *track.border_polylines()) >= 0.62 - 1e-6
    assert 800 <= len(line.s) <= 1200


def test_from_points_without_a_step_keeps_the_inputs_point_count():
    c, _ = annulus(m=200)
    for factor in (1.0, 1000.0):
        line = RaceLine.from_points(c * factor)
        assert len(line.s) == 200
        assert line.ds == pytest.approx(2 * np.pi * 0.75 * factor / 200, rel=1e-3)
        assert centre_line(c * factor).length == pytest.approx(line.length, rel=1e-12)


def test_scale_settings_are_config_keys():
    from llampc.errors import ConfigError
    from llampc.planning import PlanningSettings
    from llampc.settings import from_mapping

    ps = from_mapping(PlanningSettings, {"raceline": {"step": 2, "trust": 2.0, "length_weight": 0,
                                                      "homotopy": [], "qp_solver": "active-set"}})
    assert (ps.raceline.step, ps.raceline.trust, ps.raceline.length_weight) == (2.0, 2.0, 0.0)
    assert ps.raceline.homotopy == () and ps.raceline.tol is None
    with pytest.raises(ConfigError, match="max_nodes"):
        from_mapping(PlanningSettings, {"raceline": {"max_nodes": -3}})
