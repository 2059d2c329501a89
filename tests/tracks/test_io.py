import numpy as np
import pytest

from llampc.errors import TrackError
from llampc.tracks import Track, load_track, read_track_csv, write_track_csv


def shoelace(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


@pytest.mark.parametrize("fixture, length, width", [("ethz_csv", 17.8, 0.37), ("ethzmobil_csv", 12.8, 0.46)])
def test_paper_tracks_load_with_plausible_numbers(fixture, length, width, request):
    path = request.getfixturevalue(fixture)
    t = load_track(path)
    raw = np.loadtxt(path, delimiter=",", skiprows=1)
    assert t.name == path.stem
    assert t.length == pytest.approx(length, abs=0.1)
    np.testing.assert_allclose(t.w_left + t.w_right, width, atol=0.005)
    assert len(t.centre) == len(raw)            # the 3 cm gap is connected, no point dropped
    np.testing.assert_array_equal(t.centre, raw[:, :2])
    # orientation oracle: on a counter-clockwise loop the left border is the inner (smaller) one
    ccw = shoelace(t.centre) > 0
    inner, outer = raw[:, 2:4], raw[:, 4:6]
    small, big = (inner, outer) if abs(shoelace(inner)) < abs(shoelace(outer)) else (outer, inner)
    left_file = small if ccw else big
    left, right = t.border_polylines()
    assert np.median(np.linalg.norm(left - left_file, axis=1)) < 2e-3
    assert abs(shoelace(left)) < abs(shoelace(right)) if ccw else abs(shoelace(left)) > abs(shoelace(right))
    # the file's left border points project to n = +w_left, the right ones to -w_right
    _, n = t.project(left_file)
    assert np.median(n) == pytest.approx(width / 2, abs=0.005)
    # the start pose of the research code: heading -pi/4 on ETHZ, 0 on ETHZMobil
    heading = t.interpolate(0.0)[1]
    expected = -np.pi / 4 if "ethz_" in fixture else 0.0
    assert np.cos(heading - expected) > 0.99


def test_left_right_found_by_geometry_not_by_column_name(ethz_csv, tmp_path):
    raw = np.loadtxt(ethz_csv, delimiter=",", skiprows=1)
    ref = load_track(ethz_csv)
    swapped = raw[:, [0, 1, 4, 5, 2, 3]]
    p = tmp_path / "swapped.csv"
    np.savetxt(p, swapped, delimiter=",", header="x_center,y_center,x_inner,y_inner,x_outer,y_outer", comments="")
    t = load_track(p)
    np.testing.assert_allclose(t.w_left, ref.w_left) and np.testing.assert_allclose(t.w_right, ref.w_right)
    rev = raw[::-1]                               # driving the other way: left and right swap
    p = tmp_path / "reversed.csv"
    np.savetxt(p, rev, delimiter=",", header="x_center,y_center,x_inner,y_inner,x_outer,y_outer", comments="")
    t = load_track(p)
    np.testing.assert_allclose(t.w_left, ref.w_right[::-1])
    np.testing.assert_allclose(t.w_right, ref.w_left[::-1])


def test_widths_round_trip(tmp_path):
    t = load_track("kidney")
    p = write_track_csv(t, tmp_path / "kidney.csv")
    assert p.read_text().splitlines()[0] == "x,y,w_right,w_left"
    u = read_track_csv(p)
    np.testing.assert_array_equal(u.centre, t.centre)
    np.testing.assert_array_equal(u.w_left, t.w_left)
    np.testing.assert_array_equal(u.w_right, t.w_right)
    assert u.length == t.length


def test_widths_formats_tum_comment_header_and_no_header(tmp_path):
    th = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    xy = np.column_stack([2 * np.cos(th), np.sin(th)])
    wr, wl = np.full(100, 0.2), np.full(100, 0.3)
    tum = tmp_path / "tum.csv"
    rows = "\n".join(f"{a},{b},{c},{d}" for a, b, c, d in zip(xy[:, 0], xy[:, 1], wr, wl))
    tum.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + rows + "\n")
    bare = tmp_path / "bare.csv"
    bare.write_text(rows + "\n")
    swapped = tmp_path / "named.csv"          # columns found by name, not position
    swapped.write_text("w_left, y, x, w_right\n" + "\n".join(
        f"{d},{b},{a},{c}" for a, b, c, d in zip(xy[:, 0], xy[:, 1], wr, wl)) + "\n")
    for p in (tum, bare, swapped):
        t = load_track(p)
        np.testing.assert_allclose(t.centre, xy)
        np.testing.assert_allclose(t.w_right, 0.2) and np.testing.assert_allclose(t.w_left, 0.3)
    _, n = t.project(np.array([[0.0, 1.0 - 0.29]]))       # just inside the left (inner) border
    assert t.is_inside(np.array([0.0, 0.71])) and not t.is_inside(np.array([0.0, 0.69]))


def _loop(m=60, r=1.0):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return np.column_stack([r * np.cos(th), r * np.sin(th)])


def _write(tmp_path, name, xy, wr=0.2, wl=0.2, header="x,y,w_right,w_left"):
    wr = np.broadcast_to(wr, len(xy))
    wl = np.broadcast_to(wl, len(xy))
    lines = [header] if header else []
    lines += [f"{a},{b},{c},{d}" for (a, b), c, d in zip(xy, wr, wl)]
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def _bad_files(tmp_path):
    c = _loop()
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    eight = np.column_stack([np.sin(2 * th), np.sin(th)])
    dumbbell = np.column_stack([2 * np.cos(th), np.sin(th) * (0.15 + 0.85 * np.cos(th) ** 2)])
    arc = _loop(60)[:45]                                    # 270 degrees of a circle: open
    dup = np.insert(c, 10, c[10], axis=0)
    cases = {
        "missing": (tmp_path / "nope.csv", "file not found"),
        "empty": (tmp_path / "empty.csv", "empty"),
        "header only": (tmp_path / "header.csv", "empty"),
        "binary": (tmp_path / "binary.csv", "not a CSV"),
        "not csv": (tmp_path / "prose.csv", "not a CSV"),
        "unparsable": (tmp_path / "unparsable.csv", "cannot parse 'abc'"),
        "ragged": (tmp_path / "ragged.csv", "has 3 columns, expected 4"),
        "wrong columns header": (tmp_path / "cols.csv", "wrong columns"),
        "wrong columns count": (tmp_path / "cols5.csv", "wrong columns"),
        "nan": (tmp_path / "nan.csv", "not finite"),
        "inf": (tmp_path / "inf.csv", "not finite"),
        "too few": (_write(tmp_path, "few.csv", _loop(8)), "only 8 centre points"),
        "self-intersecting": (_write(tmp_path, "eight.csv", eight, 0.05, 0.05), "self-intersecting centre line"),
        "border": (_write(tmp_path, "dumbbell.csv", dumbbell, 0.25, 0.25), "self-intersecting left border"),
        "zero width": (_write(tmp_path, "zero.csv", c, np.where(np.arange(60) == 7, 0.0, 0.2)), "w_right[7]"),
        "negative width": (_write(tmp_path, "neg.csv", c, 0.2, -0.1), "widths must be > 0"),
        "open": (_write(tmp_path, "open.csv", arc), "open polyline, cannot be closed"),
        "tiny": (_write(tmp_path, "tiny.csv", _loop(60, 0.05), 0.01, 0.01), "absurd scale"),
        "huge": (_write(tmp_path, "huge.csv", _loop(60, 1e4), 2, 2), "absurd scale"),
        "zero-length": (_write(tmp_path, "dup.csv", dup), "zero-length segment"),
    }
    (tmp_path / "empty.csv").write_text("")
    (tmp_path / "header.csv").write_text("x,y,w_right,w_left\n\n")
    (tmp_path / "binary.csv").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "prose.csv").write_text("This is not a track.\nJust words here\n")
    body = [f"{a},{b},0.2,0.2" for a, b in c]
    (tmp_path / "unparsable.csv").write_text("x,y,w_right,w_left\n" + "\n".join(body[:5] + ["1.0,abc,0.2,0.2"] + body[5:]))
    (tmp_path / "ragged.csv").write_text("x,y,w_right,w_left\n" + "\n".join(body[:5] + ["1.0,2.0,0.2"] + body[5:]))
    (tmp_path / "cols.csv").write_text("a,b,c,d\n" + "\n".join(body))
    (tmp_path / "cols5.csv").write_text("\n".join(f"{a},{b},0.2,0.2,1" for a, b in c))
    (tmp_path / "nan.csv").write_text("x,y,w_right,w_left\n" + "\n".join(body[:5] + ["nan,1,0.2,0.2"] + body[5:]))
    (tmp_path / "inf.csv").write_text("x,y,w_right,w_left\n" + "\n".join(body[:5] + ["1,1,inf,0.2"] + body[5:]))
    return cases


CASES = ["missing", "empty", "header only", "binary", "not csv", "unparsable", "ragged",
         "wrong columns header", "wrong columns count", "nan", "inf", "too few", "self-intersecting",
         "border", "zero width", "negative width", "open", "tiny", "huge", "zero-length"]


@pytest.mark.parametrize("case", CASES)
def test_malformed_files_raise_a_one_line_track_error(case, tmp_path):
    path, problem = _bad_files(tmp_path)[case]
    with pytest.raises(TrackError) as err:
        load_track(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(path) in msg, msg                    # names the file
    assert problem in msg, msg                      # and the problem


def test_borders_format_errors(tmp_path, ethz_csv):
    raw = np.loadtxt(ethz_csv, delimiter=",", skiprows=1)
    header = "x_center,y_center,x_inner,y_inner,x_outer,y_outer"
    bad = raw.copy()
    bad[100, 2:4] = bad[100, 4:6] + (bad[100, 4:6] - bad[100, 0:2])      # inner point moved to the outer side
    p = tmp_path / "crossing.csv"
    np.savetxt(p, bad, delimiter=",", header=header, comments="")
    with pytest.raises(TrackError, match=r"crossing.csv: a border crosses the centre line at point 100"):
        load_track(p)
    bad = raw.copy()
    bad[200:203, 2:4] = bad[200:203, 2:4][::-1]        # a twist in the inner border
    bad[201, 2:4] = bad[199, 2:4] + 3 * (bad[203, 2:4] - bad[199, 2:4])
    p = tmp_path / "twisted.csv"
    np.savetxt(p, bad, delimiter=",", header=header, comments="")
    with pytest.raises(TrackError, match=r"twisted.csv: .*self-intersecting"):
        load_track(p)


def test_the_duplicated_end_point_is_dropped_and_the_gap_connected():
    c = _loop(50)
    t = Track(np.vstack([c, c[:1]]), 0.2, 0.2, "dup-end")
    assert len(t.centre) == 50
    u = Track(c, 0.2, 0.2, "plain")
    np.testing.assert_allclose(t.s, u.s) and t.length == pytest.approx(u.length)
    assert u.length == pytest.approx(2 * np.pi, rel=1e-4)


def test_load_track_by_name_and_unknown_names(monkeypatch, ethz_csv):
    assert load_track("oval").name == "oval"
    with pytest.raises(TrackError, match=r"unknown track 'ovall'.*did you mean 'oval'"):
        load_track("ovall")
    monkeypatch.setenv("LLAMPC_SHARED", str(ethz_csv.parents[1]))
    assert load_track("ethz").length == pytest.approx(17.8, abs=0.1)
