import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import llampc
from llampc.errors import TrackError
from llampc.tracks import (
    PAPER_TRACKS,
    SHARED_ENV,
    Track,
    load_track,
    read_track_csv,
    shared_dir,
    shared_file,
    write_track_csv,
)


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
    rows = "\n".join(f"{a},{b},{c},{d}" for a, b, c, d in zip(xy[:, 0], xy[:, 1], wr, wl, strict=True))
    tum.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + rows + "\n")
    bare = tmp_path / "bare.csv"
    bare.write_text(rows + "\n")
    swapped = tmp_path / "named.csv"          # columns found by name, not position
    swapped.write_text("w_left, y, x, w_right\n" + "\n".join(
        f"{d},{b},{a},{c}" for a, b, c, d in zip(xy[:, 0], xy[:, 1], wr, wl, strict=True)) + "\n")
    for p in (tum, bare, swapped):
        t = load_track(p)
        np.testing.assert_allclose(t.centre, xy)
        np.testing.assert_allclose(t.w_right, 0.2) and np.testing.assert_allclose(t.w_left, 0.3)
    _, n = t.project(np.array([[0.0, 1.0 - 0.29]]))       # just inside the left (inner) border
    assert t.is_inside(np.array([0.0, 0.71])) and not t.is_inside(np.array([0.0, 0.69]))


# the catalogue of malformed files (library and CLI) is tests/robustness/test_track_files.py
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


def _loop(m=60, r=1.0):
    th = np.linspace(0, 2 * np.pi, m, endpoint=False)
    return np.column_stack([r * np.cos(th), r * np.sin(th)])


def test_the_duplicated_end_point_is_dropped_and_the_gap_connected():
    c = _loop(50)
    t = Track(np.vstack([c, c[:1]]), 0.2, 0.2, "dup-end")
    assert len(t.centre) == 50
    u = Track(c, 0.2, 0.2, "plain")
    np.testing.assert_allclose(t.s, u.s) and t.length == pytest.approx(u.length)
    assert u.length == pytest.approx(2 * np.pi, rel=1e-4)


def test_load_track_by_name_and_unknown_names():
    assert load_track("oval").name == "oval"
    with pytest.raises(TrackError, match=r"unknown track 'ovall'.*did you mean 'oval'"):
        load_track("ovall")


def test_a_bare_name_is_looked_up_in_the_shared_folder(monkeypatch, tmp_path):
    (tmp_path / "tracks").mkdir()
    write_track_csv(load_track("kidney"), tmp_path / "tracks" / "ethz.csv")
    write_track_csv(load_track("oval"), tmp_path / "tracks" / "mine.csv")
    monkeypatch.setenv(SHARED_ENV, str(tmp_path))
    assert shared_dir() == tmp_path
    assert shared_file("tracks", "mine.csv") == tmp_path / "tracks" / "mine.csv"
    assert shared_file("tracks", "nope.csv") is None
    t = load_track("ethz")
    assert t.name == "ethz" and t.length == pytest.approx(load_track("kidney").length, rel=1e-9)
    assert load_track("mine").length == pytest.approx(load_track("oval").length, rel=1e-9)


@pytest.mark.parametrize("name", PAPER_TRACKS)
def test_a_paper_track_not_there_says_how_to_pass_its_file(name, monkeypatch, tmp_path):
    monkeypatch.setenv(SHARED_ENV, str(tmp_path))           # a shared folder without the file
    monkeypatch.chdir(tmp_path)
    with pytest.raises(TrackError) as err:
        load_track(name)
    msg = str(err.value)
    assert "\n" not in msg and f"track {name!r} is a paper track whose data is not shipped" in msg
    assert f"--track path/to/{name}.csv" in msg and f"{SHARED_ENV}=<folder containing tracks/{name}.csv>" in msg
    assert f"{tmp_path} has no tracks/{name}.csv" in msg


def test_the_paper_track_by_name_is_the_shared_file(ethz_csv, monkeypatch):
    monkeypatch.setenv(SHARED_ENV, str(ethz_csv.parents[1]))
    np.testing.assert_array_equal(load_track("ethz").centre, load_track(ethz_csv).centre)


def test_shared_dir_of_a_source_checkout_is_beside_the_repository(monkeypatch):
    monkeypatch.delenv(SHARED_ENV, raising=False)
    repo = Path(llampc.__file__).resolve().parents[2]
    assert (repo / "pyproject.toml").is_file()           # these tests run from a source checkout
    beside = repo.parent / "shared"
    assert shared_dir() == (beside if beside.is_dir() else None)
    monkeypatch.setenv(SHARED_ENV, "")                      # empty: as if unset
    assert shared_dir() == (beside if beside.is_dir() else None)


def test_an_installed_package_without_shared_data_gives_the_clear_error(tmp_path):
    """A copy of the package outside any checkout (as pip installs it): no shared folder, no crash."""
    site = tmp_path / "site-packages"
    shutil.copytree(Path(llampc.__file__).parent, site / "llampc", ignore=shutil.ignore_patterns("__pycache__"))
    code = textwrap.dedent("""
        import llampc
        from llampc.errors import TrackError
        from llampc.tracks import load_track, shared_dir
        print(llampc.__file__)
        print(shared_dir())
        try:
            load_track("ethz")
        except TrackError as e:
            print(e)
    """)
    env = {k: v for k, v in os.environ.items() if k != SHARED_ENV}
    env["PYTHONPATH"] = str(site)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    where, found, msg = out.stdout.splitlines()
    assert Path(where).is_relative_to(site) and found == "None"
    assert msg.startswith("track 'ethz' is a paper track whose data is not shipped (no shared data folder)")


def test_a_bare_name_is_also_looked_up_among_the_tum_circuits(monkeypatch, tmp_path):
    (tmp_path / "tracks" / "tum").mkdir(parents=True)
    kidney = load_track("kidney")
    rows = "\n".join(f"{x},{y},{r},{lw}" for (x, y), r, lw in
                     zip(kidney.centre * 64, np.asarray(kidney.w_right) * 64,
                         np.asarray(kidney.w_left) * 64, strict=True))
    (tmp_path / "tracks" / "tum" / "Ring.csv").write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + rows + "\n")
    monkeypatch.setenv(SHARED_ENV, str(tmp_path))
    t = load_track("Ring")
    assert t.name == "Ring" and t.length == pytest.approx(64 * kidney.length, rel=1e-6)
