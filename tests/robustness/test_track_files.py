"""Bad track files and polylines: a clear one-line error (CLI exit 2) or a track that works.

Every malformed file goes through the CLI (``llampc race --track FILE``) and must give exit code 2
and one line ``llampc: error: FILE: <what is wrong>``; the property tests feed random polylines,
widths and CSV text to the library and accept only a working :class:`Track` or a ``TrackError``.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from llampc.errors import TrackError
from llampc.tracks import Track, load_track
from llampc.tracks.io import read_track_csv

HEADER = "x,y,w_right,w_left"


def ellipse(m=80, a=10.0, b=5.0):
    th = np.linspace(0.0, 2 * np.pi, m, endpoint=False)
    return np.c_[a * np.cos(th), b * np.sin(th)]


def write_widths(path, centre, w_right=0.3, w_left=0.3):
    m = len(centre)
    data = np.c_[centre, np.broadcast_to(w_right, (m,)), np.broadcast_to(w_left, (m,))]
    np.savetxt(path, data, delimiter=",", header=HEADER, comments="")
    return path


def stadium(gap):
    """Two 20 m straights ``gap`` apart joined by half circles (driving anticlockwise)."""
    r = gap / 2
    xs = np.linspace(0.0, 20.0, 60, endpoint=False)
    th = np.linspace(-np.pi / 2, np.pi / 2, 20, endpoint=False)
    bottom = np.c_[xs, np.full_like(xs, -r)]
    right = np.c_[20.0 + r * np.cos(th), r * np.sin(th)]
    top = np.c_[20.0 - xs, np.full_like(xs, r)]
    left = np.c_[-r * np.cos(th), -r * np.sin(th)]
    return np.vstack([bottom, right, top, left])


def _bad_files(tmp):
    """(file, expected phrase) for each kind of malformed track file."""
    c = ellipse()
    cases = []

    def add(name, phrase, writer):
        p = tmp / name
        writer(p)
        cases.append((p, phrase))

    add("empty.csv", "empty file", lambda p: p.write_text(""))
    add("blank.csv", "empty file", lambda p: p.write_text("\n  \n\n"))
    add("header_only.csv", "no data rows", lambda p: p.write_text(HEADER + "\n"))
    add("binary.csv", "not a CSV text file", lambda p: p.write_bytes(bytes(range(256)) * 4))
    add("prose.csv", "not a CSV file", lambda p: p.write_text("this is\nnot a track\n"))
    add("wrong_columns.csv", "wrong columns", lambda p: p.write_text("a,b,c\n1,2,3\n4,5,6\n"))
    add("three_columns.csv", "wrong columns", lambda p: np.savetxt(p, np.c_[c, np.ones(len(c))], delimiter=","))
    add("ragged.csv", "columns, expected 4",
        lambda p: p.write_text(HEADER + "\n" + "\n".join(f"{x},{y},0.3,0.3" for x, y in c[:20]) + "\n1,2,3\n"))
    add("text_value.csv", "cannot parse", lambda p: p.write_text(HEADER + "\n1,2,abc,0.3\n"))

    def with_value(i, j, v):
        def w(p):
            d = np.c_[c, np.full(len(c), 0.3), np.full(len(c), 0.3)]
            d[i, j] = v
            np.savetxt(p, d, delimiter=",", header=HEADER, comments="")
        return w

    add("nan.csv", "not finite", with_value(7, 0, np.nan))
    add("inf.csv", "not finite", with_value(3, 2, np.inf))
    add("few_points.csv", "centre points, need at least", lambda p: write_widths(p, c[::20]))
    add("negative_width.csv", "widths must be > 0", with_value(10, 2, -0.1))
    add("zero_width.csv", "widths must be > 0", with_value(0, 3, 0.0))
    add("open.csv", "open polyline, cannot be closed", lambda p: write_widths(p, c[:50]))
    add("tiny.csv", "absurd scale", lambda p: write_widths(p, c * 1e-4, 1e-5, 1e-5))
    add("huge.csv", "absurd scale", lambda p: write_widths(p, c * 1e5, 1e3, 1e3))
    add("figure_eight.csv", "self-intersecting centre line",
        lambda p: write_widths(p, np.c_[10 * np.sin(np.linspace(0, 2 * np.pi, 100, endpoint=False)),
                                        5 * np.sin(2 * np.linspace(0, 2 * np.pi, 100, endpoint=False))]))
    # straights 0.5 m apart, 0.4 m to each side: the borders of the two straights cross
    add("overlapping.csv", "self-intersecting", lambda p: write_widths(p, stadium(0.5), 0.4, 0.4))
    add("all_same_point.csv", "zero-length", lambda p: write_widths(p, np.zeros((20, 2))))

    def borders_swapped_inside(p):
        n = np.c_[np.cos(np.linspace(0, 2 * np.pi, 80, endpoint=False)), 2 * np.sin(np.linspace(0, 2 * np.pi, 80, endpoint=False))]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        inner, outer = c - 0.3 * n, c + 0.3 * n
        inner[5] = c[5] + 0.1 * n[5]          # the inner border crosses over to the outer side
        d = np.c_[c, inner, outer]
        np.savetxt(p, d, delimiter=",", header="x_center,y_center,x_inner,y_inner,x_outer,y_outer", comments="")

    add("border_crosses_centre.csv", "crosses the centre line", borders_swapped_inside)
    return cases


def test_every_bad_track_file_is_one_clear_line_via_the_cli(tmp_path, cli_error):
    out = tmp_path / "out"
    for path, phrase in _bad_files(tmp_path):
        msg = cli_error("race", "--track", path, "--out", out, "--no-plots")
        assert str(path) in msg, msg                     # names the file
        assert phrase in msg, (path.name, msg)           # and what is wrong with it
    assert not out.exists()                              # nothing was raced, nothing written


def test_missing_file_directory_and_unknown_name(tmp_path, cli_error):
    assert "file not found" in cli_error("race", "--track", tmp_path / "nope.csv")
    assert "is a directory" in cli_error("race", "--track", tmp_path)
    msg = cli_error("race", "--track", "ovl")
    assert "unknown track 'ovl'" in msg and "did you mean 'oval'" in msg


def test_good_files_still_load(tmp_path, ethz_csv):
    t = load_track(ethz_csv)
    assert 5.0 < t.length < 50.0
    t = read_track_csv(write_widths(tmp_path / "ok.csv", stadium(4.0), 0.4, 0.4))
    assert t.length == pytest.approx(40 + 2 * np.pi * 2.0, rel=1e-3)  # straights + circle of r = 2


# ---- properties -------------------------------------------------------------------------------------
def assert_works(track: Track):
    """A track that was accepted must project its own centre points back onto themselves."""
    s, n = track.project(track.centre)
    ds = np.abs((s - track.s + track.length / 2) % track.length - track.length / 2)
    scale = float(np.ptp(track.centre, axis=0).max())
    assert np.all(ds <= 1e-6 * track.length + 1e-9), ds.max()
    assert np.all(np.abs(n) <= 1e-6 * scale + 1e-9), np.abs(n).max()
    assert np.all(track.is_inside(track.centre))
    assert np.all(track.w_left > 0) and np.all(track.w_right > 0)
    assert math.isfinite(track.length) and track.length > 0


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
anyfloat = st.one_of(finite, st.floats(allow_nan=True, allow_infinity=True))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pts=st.lists(st.tuples(anyfloat, anyfloat), min_size=0, max_size=40),
       w=st.one_of(anyfloat, st.lists(anyfloat, min_size=0, max_size=40)))
def test_random_polylines_work_or_raise_track_error(pts, w):
    centre = np.array(pts, float).reshape(-1, 2)
    try:
        track = Track(centre, w, w)
    except TrackError:
        return
    assert_works(track)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(log_scale=st.floats(-5.0, 6.0), m=st.integers(3, 120), dup=st.lists(st.integers(0, 119), max_size=5),
       nan_at=st.lists(st.integers(0, 119), max_size=2), keep=st.floats(0.3, 1.0),
       width=st.floats(-0.5, 2.0), jitter=st.floats(0.0, 0.3), seed=st.integers(0, 2**16))
def test_perturbed_tracks_work_or_raise_track_error(log_scale, m, dup, nan_at, keep, width, jitter, seed):
    rng = np.random.default_rng(seed)
    scale = 10.0 ** log_scale
    c = ellipse(m) * (1 + jitter * rng.standard_normal((m, 1)))
    c = c[: max(1, int(round(keep * m)))]                       # maybe an open polyline
    for i in dup:                                                # duplicated points
        if i < len(c):
            c = np.insert(c, i, c[i], axis=0)
    for i in nan_at:
        if i < len(c):
            c[i, i % 2] = np.nan
    wr = scale * width * (1 + 0.5 * rng.random(len(c)))
    try:
        track = Track(scale * c, scale * width, wr)
    except TrackError:
        return
    assert_works(track)


token = st.one_of(st.sampled_from(["nan", "inf", "-inf", "", "x", "1e309", "0", "-1", "0.3", " 2 "]),
                  finite.map(repr))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(header=st.sampled_from(["", HEADER, "# x_m,y_m,w_tr_right_m,w_tr_left_m",
                               "x_center,y_center,x_inner,y_inner,x_outer,y_outer", "a,b", "x,y"]),
       rows=st.lists(st.lists(token, min_size=1, max_size=7), max_size=30),
       good_rows=st.integers(0, 60))
def test_random_csv_text_works_or_raises_track_error(tmp_path, header, rows, good_rows):
    c = ellipse(max(good_rows, 1))[:good_rows]
    lines = [header] if header else []
    lines += [f"{x!r},{y!r},0.3,0.3" for x, y in c] + [",".join(r) for r in rows]
    p = tmp_path / "random.csv"
    p.write_text("\n".join(lines) + "\n")
    try:
        track = read_track_csv(p)
    except TrackError as e:
        assert str(p) in str(e) and "\n" not in str(e)
        return
    assert_works(track)
