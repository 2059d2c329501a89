"""Bad track files and polylines: a clear one-line error (CLI exit 2) or a track that works.

Every malformed file of the one catalogue :data:`BAD_FILES` goes through the library
(``load_track``: a one-line ``TrackError`` naming the file) and the CLI (``llampc race --track FILE``:
exit code 2 and that line as ``llampc: error: FILE: <what is wrong>``); the property tests feed random polylines,
widths and CSV text to the library and accept only a working :class:`Track` or a ``TrackError``.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from llampc.errors import TrackError
from llampc.tracks import SHARED_ENV, Track, load_track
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


def _loop(m=60, r=1.0):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return np.column_stack([r * np.cos(th), r * np.sin(th)])


def _rows(lines, bad_at=None, bad_row=None, header=HEADER):
    """CSV text: ``header``, the widths rows ``lines`` and ``bad_row`` inserted before row ``bad_at``."""
    body = list(lines)
    if bad_at is not None:
        body.insert(bad_at, bad_row)
    return "\n".join(([header] if header else []) + body) + "\n"


_BODY = [f"{a},{b},0.2,0.2" for a, b in _loop()]
_TH = np.linspace(0, 2 * np.pi, 120, endpoint=False)


def _borders_crossing(p):
    c = ellipse()
    n = np.c_[np.cos(np.linspace(0, 2 * np.pi, 80, endpoint=False)), 2 * np.sin(np.linspace(0, 2 * np.pi, 80, endpoint=False))]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    inner, outer = c - 0.3 * n, c + 0.3 * n
    inner[5] = c[5] + 0.1 * n[5]          # the inner border crosses over to the outer side
    np.savetxt(p, np.c_[c, inner, outer], delimiter=",", header="x_center,y_center,x_inner,y_inner,x_outer,y_outer",
               comments="")


def _text(content):
    return lambda p: p.write_text(content)


def _widths(centre, w_right=0.3, w_left=0.3):
    return lambda p: write_widths(p, centre, w_right, w_left)


# The one catalogue of bad track files: name -> (writer of the file at a path (None: nothing is
# written), phrases the one-line error must contain). Each goes through the library and the CLI.
BAD_FILES = {
    "missing": (None, ["file not found"]),
    "directory": (lambda p: p.mkdir(), ["is a directory, not a track CSV file"]),
    "empty": (_text(""), ["empty file"]),
    "blank lines only": (_text("\n  \n\n"), ["empty file"]),
    "header only": (_text(HEADER + "\n\n"), ["empty file (no data rows)"]),
    "binary": (lambda p: p.write_bytes(bytes(range(256)) * 4), ["not a CSV text file (binary or not UTF-8)"]),
    "nul bytes in text": (_text(HEADER + "\n1,2,0.3,0.3\x00\n"), ["not a CSV text file (binary data)"]),
    "prose": (_text("This is not a track.\nJust words here\n"), ["not a CSV file (line 1 has no comma-separated columns)"]),
    "unparsable": (_text(_rows(_BODY, 5, "1.0,abc,0.2,0.2")), ["line 7, column 2: cannot parse 'abc' as a number"]),
    "ragged": (_text(_rows(_BODY, 5, "1.0,2.0,0.2")), ["line 7 has 3 columns, expected 4"]),
    "unknown 4 column names": (_text(_rows(_BODY, header="a,b,c,d")), ["wrong columns a,b,c,d"]),
    "unknown 3 column names": (_text("a,b,c\n1,2,3\n4,5,6\n"), ["wrong columns a,b,c"]),
    "5 columns, no header": (_text(_rows([r + ",1" for r in _BODY], header="")), ["wrong columns: 5 columns without a header"]),
    "3 columns, no header": (lambda p: np.savetxt(p, np.c_[ellipse(), np.ones(80)], delimiter=","),
                             ["wrong columns: 3 columns without a header"]),
    "nan": (_text(_rows(_BODY, 5, "nan,1,0.2,0.2")), ["line 7, column 1: 'nan' is not finite"]),
    "inf": (_text(_rows(_BODY, 5, "1,1,inf,0.2")), ["line 7, column 3: 'inf' is not finite"]),
    "too few points": (_widths(_loop(8), 0.2, 0.2), ["only 8 centre points", "need at least"]),
    "figure eight": (_widths(np.column_stack([np.sin(2 * _TH), np.sin(_TH)]), 0.05, 0.05), ["self-intersecting centre line"]),
    "dumbbell border": (_widths(np.column_stack([2 * np.cos(_TH), np.sin(_TH) * (0.15 + 0.85 * np.cos(_TH) ** 2)]), 0.25, 0.25),
                        ["self-intersecting left border"]),
    # straights 0.5 m apart, 0.4 m to each side: the surfaces of the two straights overlap
    "overlapping straights": (_widths(stadium(0.5), 0.4, 0.4), ["self-intersecting"]),
    "zero right width": (_widths(_loop(), np.where(np.arange(60) == 7, 0.0, 0.2), 0.2), ["w_right[7]", "widths must be > 0"]),
    "zero left width at the start": (_widths(ellipse(), 0.3, np.where(np.arange(80) == 0, 0.0, 0.3)),
                                     ["w_left[0]", "widths must be > 0"]),
    "negative width": (_widths(_loop(), 0.2, -0.1), ["widths must be > 0"]),
    "open": (_widths(_loop()[:45], 0.2, 0.2), ["open polyline, cannot be closed"]),
    "tiny": (_widths(_loop(60, 0.05), 0.01, 0.01), ["absurd scale"]),
    "huge": (_widths(ellipse() * 1e5, 1e3, 1e3), ["absurd scale"]),
    "duplicated point": (_widths(np.insert(_loop(), 10, _loop()[10], axis=0), 0.2, 0.2), ["zero-length segment"]),
    "all the same point": (_widths(np.zeros((20, 2))), ["zero-length"]),
    "border crosses the centre": (_borders_crossing, ["crosses the centre line"]),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_track_file_is_one_clear_line_in_the_library_and_the_cli(case, tmp_path, cli_error):
    writer, phrases = BAD_FILES[case]
    path = tmp_path / "bad.csv"
    if writer is not None:
        writer(path)
    with pytest.raises(TrackError) as err:
        load_track(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg      # one line naming the file
    assert all(p in msg for p in phrases), msg                        # and the problem
    out = tmp_path / "out"
    assert cli_error("race", "--track", path, "--out", out, "--no-plots") == f"llampc: error: {msg}"
    assert not out.exists()                                           # nothing was raced, nothing written


def test_unknown_track_name(cli_error):
    msg = cli_error("race", "--track", "ovl")
    assert "unknown track 'ovl'" in msg and "did you mean 'oval'" in msg


@pytest.mark.parametrize("argv", [("track", "plot", "ethz"), ("race", "--track", "ethzmobil")])
def test_a_paper_track_by_name_without_its_data_says_how_to_pass_it(argv, tmp_path, monkeypatch, cli_error):
    monkeypatch.setenv(SHARED_ENV, str(tmp_path))           # a shared folder without tracks/
    monkeypatch.chdir(tmp_path)
    msg = cli_error(*argv, "--out", tmp_path / "out")
    name = "ethz" if "ethz" in argv else "ethzmobil"
    assert f"track {name!r} is a paper track whose data is not shipped" in msg
    assert f"pass the CSV file: --track path/to/{name}.csv, or set {SHARED_ENV}=" in msg
    assert not (tmp_path / "out").exists()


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
