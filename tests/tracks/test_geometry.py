import numpy as np
import pytest

from llampc.tracks.geometry import (
    ClosedPolyline,
    chord_knots,
    periodic_spline,
    segments_intersect,
)


def ellipse(m=120, a=2.0, b=1.0):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return np.column_stack([a * np.cos(th), b * np.sin(th)])


def dense_nearest(v, p, per_segment=400):
    """Brute force on a dense sampling of every segment: (distance, segment) of the nearest sample."""
    a, b = v, np.roll(v, -1, axis=0)
    u = np.linspace(0, 1, per_segment + 1)
    pts = a[:, None, :] + u[None, :, None] * (b - a)[:, None, :]             # (M, U, 2)
    d = np.linalg.norm(pts[None] - p[:, None, None, :], axis=-1)            # (N, M, U)
    flat = d.reshape(len(p), -1)
    k = np.argmin(flat, axis=1)
    return flat[np.arange(len(p)), k], k // (per_segment + 1)


def test_global_projection_is_the_nearest_point():
    v = ellipse()
    poly = ClosedPolyline(v)
    rng = np.random.default_rng(0)
    p = rng.uniform([-2.5, -1.5], [2.5, 1.5], (200, 2))
    i, t, d2 = poly.project(p)
    foot = v[i] + t[:, None] * poly.seg[i]
    np.testing.assert_allclose(np.linalg.norm(foot - p, axis=1), np.sqrt(d2), rtol=0, atol=1e-12)
    d_dense, _ = dense_nearest(v, p)
    assert np.all(np.sqrt(d2) <= d_dense + 1e-12)                          # never worse than brute force
    assert np.max(d_dense - np.sqrt(d2)) < 1e-4                             # and as good (sampling step)
    assert np.all((t >= 0) & (t <= 1)) and i.dtype.kind == "i"


def test_vertices_only_is_the_nearest_vertex():
    v = ellipse()
    poly = ClosedPolyline(v)
    p = np.random.default_rng(1).uniform(-2.5, 2.5, (100, 2))
    i, t, d2 = poly.project(p, vertices_only=True)
    d_all = np.sum((v[None] - p[:, None]) ** 2, axis=-1)
    np.testing.assert_array_equal(i, np.argmin(d_all, axis=1))
    np.testing.assert_array_equal(t, 0.0)
    np.testing.assert_allclose(d2, d_all.min(axis=1), rtol=1e-15)


def test_window_across_the_seam_matches_the_global_search():
    v = ellipse()
    m = len(v)
    poly = ClosedPolyline(v)
    # points near vertices m-2 .. 2 (across the closing segment), hints on the other side of the seam
    th = np.linspace(-0.1, 0.1, 20)                    # (not exactly on vertex 0: a tie of 119 and 0)
    p = np.column_stack([2.1 * np.cos(th), 1.05 * np.sin(th)])
    for hint in (m - 3, m - 1, 0, 2):
        for vo in (False, True):
            got = poly.project(p, np.full(len(p), hint), 5, vertices_only=vo)
            want = poly.project(p, vertices_only=vo)
            for g, w in zip(got, want, strict=True):
                np.testing.assert_array_equal(g, w)


def test_edge_and_lost_rules_fall_back_to_the_global_search():
    v = ellipse()
    poly = ClosedPolyline(v)
    p = v[30:31] * 1.01                                   # near vertex 30
    far = np.array([60])                                  # the window 55 .. 65 faces away from p
    i, _, _ = poly.project(p, far, 5)                     # no fallback: best of the far window
    assert int(i[0]) == 55
    i, _, _ = poly.project(p, far, 5, edge_is_lost=True)  # best is on the window's edge: global
    assert int(i[0]) in (29, 30)
    i, _, _ = poly.project(p, far, 5, lost=0.5)           # farther than 0.5 m: global
    assert int(i[0]) in (29, 30)
    i2, _, _ = poly.project(p, np.array([30]), 5, edge_is_lost=True, lost=0.5)
    np.testing.assert_array_equal(i2, i)                  # a good hint needs no fallback
    # a window that would cover the loop searches globally
    small = ClosedPolyline(ellipse(m=9))
    np.testing.assert_array_equal(small.project(p, far % 9, 4)[0], small.project(p)[0])


def test_ties_go_to_the_first_candidate_in_window_order():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    poly = ClosedPolyline(square)
    centre = np.array([[0.5, 0.5]])                        # equidistant from all four segments
    assert int(poly.project(centre)[0][0]) == 0
    assert int(poly.project(centre, np.array([2]), 1)[0][0]) == 1   # window 1, 2, 3: first is 1


def test_rows_are_independent_of_their_batch():
    v = ellipse()
    poly = ClosedPolyline(v)
    rng = np.random.default_rng(2)
    p = rng.uniform(-2.5, 2.5, (50, 2))
    hint = rng.integers(0, len(v), 50)
    i, t, d2 = poly.project(p, hint, 6, edge_is_lost=True)
    for k in range(0, 50, 7):
        i1, t1, d1 = poly.project(p[k:k + 1], hint[k:k + 1], 6, edge_is_lost=True)
        assert (i1[0], t1[0], d1[0]) == (i[k], t[k], d2[k])


def test_periodic_spline_interpolates_and_closes_smoothly():
    v = ellipse(m=40)
    knots = chord_knots(v)
    assert knots[0] == 0 and knots.shape == (41,)
    assert knots[-1] == pytest.approx(np.sum(np.linalg.norm(np.roll(v, -1, 0) - v, axis=1)), rel=1e-15)
    cs = periodic_spline(v)
    np.testing.assert_allclose(cs(knots[:-1]), v, atol=1e-12)
    for order in (0, 1, 2):                                  # C2 across the seam
        np.testing.assert_allclose(cs(knots[-1], order), cs(knots[0], order), atol=1e-9)


def test_segments_intersect_finds_a_figure_eight():
    th = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    eight = np.column_stack([np.sin(th), np.sin(th) * np.cos(th)])
    assert segments_intersect(eight) is not None
    assert segments_intersect(ellipse()) is None
