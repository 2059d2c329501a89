import numpy as np
import pytest

from llampc.errors import TrackError
from llampc.tracks import Track, load_track


def circle_track(radius=1.5, m=240, w=0.2):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return Track(np.column_stack([radius * np.cos(th), radius * np.sin(th)]), w, w, "circle")


def wrap(ds, length):
    return (ds + length / 2) % length - length / 2


def offsets_within_radius(track, s, rng, frac=0.8, cap=None):
    """Random offsets n with |n| < frac * (smallest radius within 0.5 m of s) and within the widths."""
    grid = np.linspace(0, track.length, 4000, endpoint=False)
    r = 1 / np.maximum(np.abs(track.curvature(grid)), 1e-9)
    idx = np.searchsorted(grid, s)
    win = int(0.5 / (grid[1] - grid[0]))
    local = np.array([np.min(np.take(r, np.arange(i - win, i + win), mode="wrap")) for i in idx])
    _, _, wl, wr = track.interpolate(s)
    lim_l = np.minimum(frac * local, wl)
    lim_r = np.minimum(frac * local, wr)
    u = rng.uniform(-1, 1, len(s))
    return np.where(u > 0, u * lim_l, u * lim_r)


def test_circle_matches_analytic_geometry():
    R = 1.5
    t = circle_track(R)
    assert t.length == pytest.approx(2 * np.pi * R, rel=1e-7)
    assert t.s[0] == 0 and np.all(np.diff(t.s) > 0)
    np.testing.assert_allclose(t.curvature(), 1 / R, rtol=2e-4)   # cubic-spline error, spacing 4 cm
    s = np.linspace(-3, 20, 101)                   # wraps on both sides
    xy, heading, wl, wr = t.interpolate(s)
    th = s / R
    np.testing.assert_allclose(xy, R * np.column_stack([np.cos(th), np.sin(th)]), atol=1e-6)
    np.testing.assert_allclose(np.cos(heading - (th + np.pi / 2)), 1.0, atol=1e-10)
    np.testing.assert_allclose(wl, 0.2) and np.testing.assert_allclose(wr, 0.2)
    nrm = t.normal(s)                              # counter-clockwise: left is the centre of the circle
    np.testing.assert_allclose(nrm, -xy / R, atol=1e-6)
    left, right = t.border_polylines()
    np.testing.assert_allclose(np.linalg.norm(left, axis=1), R - 0.2, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(right, axis=1), R + 0.2, atol=1e-6)


def test_shapes_of_vectorised_calls():
    t = circle_track()
    s = np.zeros((3, 4))
    xy, h, wl, wr = t.interpolate(s)
    assert xy.shape == (3, 4, 2) and h.shape == wl.shape == wr.shape == (3, 4)
    assert t.normal(s).shape == (3, 4, 2)
    ps, pn = t.project(xy)
    assert ps.shape == pn.shape == (3, 4)
    assert t.is_inside(xy).shape == (3, 4)
    assert np.ndim(t.project(np.array([1.5, 0.0]), s_hint=0.1)[0]) == 0
    with pytest.raises(TrackError, match="shape"):
        t.project(np.zeros((3, 3)))


@pytest.mark.parametrize("which", ["ethz", "ethzmobil", "switchback"])
def test_project_inverts_offset_points(which, request):
    track = load_track(request.getfixturevalue(f"{which}_csv") if which != "switchback" else which)
    rng = np.random.default_rng(7)
    L = track.length
    s = np.concatenate([rng.uniform(0, L, 400), rng.uniform(-0.1, 0.1, 100) % L])   # and the start line
    n = offsets_within_radius(track, s, rng)
    p = track.interpolate(s)[0] + n[:, None] * track.normal(s)
    s_glob, n_glob = track.project(p)
    assert np.max(np.abs(wrap(s_glob - s, L))) < 1e-6
    assert np.max(np.abs(n_glob - n)) < 1e-8
    assert np.all((s_glob >= 0) & (s_glob < L))
    # with hints (vectorised and single-point), also from across the start line
    hint = (s + rng.uniform(-0.3, 0.3, len(s))) % L
    s_h, n_h = track.project(p, s_hint=hint)
    np.testing.assert_allclose(wrap(s_h - s_glob, L), 0, atol=1e-9)
    np.testing.assert_allclose(n_h, n_glob, atol=1e-9)
    for k in range(0, len(s), 10):
        s1, n1 = track.project(p[k], s_hint=float(hint[k]))
        assert abs(wrap(s1 - s_glob[k], L)) < 1e-9 and n1 == pytest.approx(n_glob[k], abs=1e-9)


def test_project_with_a_bad_hint_falls_back_to_the_global_search():
    t = load_track("switchback")
    p = t.interpolate(5.0)[0] + 0.1 * t.normal(5.0)
    s, n = t.project(p, s_hint=12.0)       # hint on the far side of the track
    assert s == pytest.approx(5.0, abs=1e-8) and n == pytest.approx(0.1, abs=1e-9)
    s, n = t.project(p[None], s_hint=np.array([12.0]))
    assert s[0] == pytest.approx(5.0, abs=1e-8)


def test_project_is_the_nearest_point_brute_force():
    t = load_track("switchback")
    rng = np.random.default_rng(3)
    lo, hi = t.centre.min(0) - 0.5, t.centre.max(0) + 0.5
    p = rng.uniform(lo, hi, (300, 2))
    s, n = t.project(p)
    dense = np.linspace(0, t.length, 200_000, endpoint=False)
    c = t.interpolate(dense)[0]
    for k in range(len(p)):
        d = np.min(np.linalg.norm(c - p[k], axis=1))
        assert abs(n[k]) <= d + 1e-6       # never farther than the true nearest point (1e-6: grid)
        assert abs(n[k]) == pytest.approx(d, abs=2e-4)


def test_is_inside_hand_cases():
    t = load_track("oval")                   # starts at the origin heading east, 0.25 m each side
    assert t.interpolate(0.0)[0] == pytest.approx([0, 0], abs=1e-12)
    pts = np.array([[0, 0], [0, 0.24], [0, -0.24], [0, 0.26], [0, -0.26], [0.5, 0.8], [100, 100]])
    np.testing.assert_array_equal(t.is_inside(pts), [True, True, True, False, False, False, False])
    np.testing.assert_array_equal(t.is_inside(pts, half_width=0.023),
                                  [True, False, False, False, False, False, False])
    assert t.is_inside(np.array([0, 0.226]), half_width=0.023)
    assert not t.is_inside(np.array([0, 0.228]), half_width=0.023)
    s, n = t.project(np.array([[1.0, 0.2], [1.0, -0.1]]))
    np.testing.assert_allclose(s, 1.0, atol=1e-9)
    np.testing.assert_allclose(n, [0.2, -0.1], atol=1e-9)


@pytest.mark.parametrize("psi", [0.0, 0.3, -0.6, 1.2, np.pi / 2, np.pi - 0.2])
def test_body_inside_against_the_rectangle_on_a_straight(psi):
    """On the oval's straight (border at n = +-0.25 m) the body reaches ``hw |cos psi| + hl |sin psi|``
    sideways: 1 mm less is inside, 1 mm more is not, where the centre's disc test still says inside."""
    t = load_track("oval")
    hw, hl = 0.023, 0.0475
    reach = hw * abs(np.cos(psi)) + hl * abs(np.sin(psi))
    for side in (1, -1):
        xy = np.array([[0.5, side * (0.25 - reach - 1e-3)], [0.5, side * (0.25 - reach + 1e-3)]])
        np.testing.assert_array_equal(t.body_inside(xy, [psi, psi], hw, hl), [True, False])
        assert bool(t.is_inside(xy[1], hw)) == (reach - hw > 1e-3)  # the disc misses the corner
    np.testing.assert_array_equal(t.body_inside(xy, [psi, psi], hw, 0.0), t.is_inside(xy, hw))


def test_track_is_immutable_and_picklable():
    import pickle
    t = load_track("kidney")
    with pytest.raises(AttributeError):
        t.length = 3.0
    with pytest.raises(ValueError):
        t.centre[0, 0] = 1.0
    u = pickle.loads(pickle.dumps(t))
    np.testing.assert_array_equal(u.centre, t.centre)
    assert u.length == t.length and u.name == t.name


def test_resampled_is_uniform_and_stays_on_the_line(ethz_csv):
    t = load_track(ethz_csv)
    r = t.resampled(0.05, smoothing=0.0)
    seg = np.linalg.norm(np.diff(np.vstack([r.centre, r.centre[:1]]), axis=0), axis=1)
    assert len(r.centre) == round(t.length / 0.05)
    assert np.max(np.abs(seg / np.mean(seg) - 1)) < 0.02
    assert r.length == pytest.approx(t.length, rel=2e-3)
    _, n = t.project(r.centre)
    assert np.max(np.abs(n)) < 5e-3
    np.testing.assert_allclose(r.w_left + r.w_right, 0.37, atol=2e-3)
    smooth = t.resampled(0.02, smoothing=1e-3)
    assert np.max(np.abs(smooth.curvature())) < 0.6 * np.max(np.abs(t.curvature()))
    _, n = t.project(smooth.centre)
    assert np.max(np.abs(n)) < 0.02
    with pytest.raises(TrackError, match="ds"):
        t.resampled(-1.0)


def test_curvature_sign_and_heading_continuity():
    t = load_track("oval")                   # counter-clockwise: left turns only
    k = t.curvature(np.linspace(0, t.length, 1000))
    assert np.all(k > -0.01) and np.max(k) == pytest.approx(1 / 0.9, rel=0.02)
    h = t.interpolate(np.linspace(0, t.length, 5000))[1]
    assert np.max(np.abs(np.angle(np.exp(1j * np.diff(h))))) < 0.01


def test_single_points_agree_with_batches():
    t = load_track("switchback")
    rng = np.random.default_rng(11)
    s = np.concatenate([rng.uniform(-2 * t.length, 3 * t.length, 200), t.s[:5], [t.length, -1e-12, 0.0]])
    xy, h, wl, wr = t.interpolate(s)
    for k in range(len(s)):
        a = t.interpolate(float(s[k]))
        np.testing.assert_allclose(a[0], xy[k], atol=1e-12)
        assert np.cos(a[1] - h[k]) == pytest.approx(1.0, abs=1e-12)
        assert a[2] == pytest.approx(wl[k], abs=1e-12) and a[3] == pytest.approx(wr[k], abs=1e-12)
    # projection: one implementation; in a batch Newton runs until all points have converged, which
    # may move a point's last bits, never by more than 1e-12
    p = xy + rng.uniform(-0.15, 0.15, xy.shape)
    hint = s + rng.uniform(-0.3, 0.3, len(s))
    for h in (None, hint):
        s_v, n_v = t.project(p, s_hint=h)
        for k in range(len(s)):
            s1, n1 = t.project(p[k], s_hint=None if h is None else float(h[k]))
            assert abs(wrap(s1 - s_v[k], t.length)) < 1e-12 and abs(n1 - n_v[k]) < 1e-12
