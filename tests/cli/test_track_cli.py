import json

import numpy as np
import pytest

from llampc.cli.main import main


@pytest.fixture
def cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("LLAMPC_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "track-cli-cache"))


def test_track_list(capsys):
    assert main(["track", "list"]) == 0
    out = capsys.readouterr().out.split()
    assert "switchback" in out and len(out) >= 2


def test_track_show_json(cache, capsys, ethzmobil_csv):
    assert main(["track", "show", str(ethzmobil_csv), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("length_m", "min_width_m", "raceline_length_m", "raceline_min_margin_m",
                "raceline_curvature_cost", "centerline_curvature_cost", "planned_lap_time_s"):
        assert key in data
    assert data["length_m"] == pytest.approx(12.85, abs=0.05)
    assert data["min_width_m"] == pytest.approx(0.46, abs=0.01)
    assert data["raceline_min_margin_m"] >= 0.04
    assert data["raceline_curvature_cost"] < data["centerline_curvature_cost"]
    laps = data["planned_lap_time_s"]
    assert set(laps) == {"0.5", "0.7", "0.909", "1"}
    assert laps["0.5"] > laps["0.7"] > laps["0.909"] > laps["1"] > 5.32


def test_track_plot_writes_png(cache, tmp_path, capsys, ethzmobil_csv):
    out = tmp_path / "t.png"
    assert main(["track", "plot", str(ethzmobil_csv), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_track_is_a_one_line_error(capsys):
    assert main(["track", "show", "no-such-track"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("llampc: error:") and "\n" not in err


def one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("llampc: error: --out "), captured.err
    assert "Traceback" not in captured.err + captured.out and captured.out == ""
    return lines[0]


@pytest.mark.parametrize("out,phrase", [
    ("/proc/llampc-no-such/oval.png", "cannot write into /proc/llampc-no-such"),
    ("{tmp}/file/oval.png", "file is a file, not a folder"),
    ("{tmp}/oval.foo", "unsupported file type '.foo'"),
    ("{tmp}/oval", "no file type"),
    ("{tmp}/file", "no file type"),                          # an existing file without a figure suffix
])
def test_track_plot_bad_out_is_one_line_before_planning(capsys, tmp_path, monkeypatch, out, phrase):
    (tmp_path / "file").write_text("x")

    def no_planning(*a, **k):
        raise AssertionError("planned before checking --out")

    monkeypatch.setattr("llampc.planning.plan_track", no_planning)
    msg = one_line_error(capsys, ["track", "plot", "oval", "--out", out.format(tmp=tmp_path)])
    assert phrase in msg, msg


def test_track_plot_into_a_folder_prints_the_written_path(cache, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "figs").mkdir()
    assert main(["track", "plot", "oval", "--out", "figs"]) == 0
    assert capsys.readouterr().out.strip() == "figs/oval.png"
    assert (tmp_path / "figs" / "oval.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["track", "plot", "oval", "--out", "new/sub/o.svg"]) == 0   # missing folders are created
    assert capsys.readouterr().out.strip() == "new/sub/o.svg"
    assert b"<svg" in (tmp_path / "new" / "sub" / "o.svg").read_bytes()[:500]
    assert main(["track", "plot", "oval"]) == 0                             # default: ./TRACK.png
    assert capsys.readouterr().out.strip() == "oval.png" and (tmp_path / "oval.png").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figs", "new", "oval.png"]   # no leftovers


def test_track_figure_has_labelled_equal_axes_start_and_direction(cache):
    from llampc.cli.track import track_figure
    from llampc.tracks import load_track

    track = load_track("oval")
    fig = track_figure(track, mu=0.7)
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x [m]", "y [m]")
    assert ax.get_aspect() == 1.0
    assert "mu = 0.7" in ax.get_title()
    start = [ln for ln in ax.get_lines() if ln.get_label() == "start"]
    assert len(start) == 1 and np.allclose(start[0].get_xydata()[0], track.centre[0])
    arrows = [t for t in ax.texts if getattr(t, "arrow_patch", None) is not None]
    assert len(arrows) == 1
    # it points the way the car drives: along the track's direction at the start
    assert np.dot(np.subtract(arrows[0].xy, arrows[0].xyann), track.centre[5] - track.centre[0]) > 0
    assert any("planned speed [m/s]" in a.get_ylabel() for a in fig.axes[1:])  # the colour bar


def test_export_writes_the_reference_one_row_per_node(tmp_path):
    import csv

    from llampc.cli.main import main
    from llampc.planning import plan_track
    from llampc.tracks import load_track

    out = tmp_path / "oval.csv"
    assert main(["track", "export", "oval", "--out", str(out), "--mu", "0.7"]) == 0
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps"]
    data = np.array(rows[1:], float)
    line, lib = plan_track(load_track("oval"))
    assert data.shape == (len(line.s), 6)
    np.testing.assert_allclose(data[:, 1:3], line.xy, rtol=1e-15)
    np.testing.assert_allclose(data[:, 5], lib.speed(0.7), rtol=1e-15)
    # a wider clearance moves the line inwards from the borders
    assert main(["track", "export", "oval", "--out", str(out), "--margin", "0.15"]) == 0
    wide = np.array(list(csv.reader(out.open()))[1:], float)
    assert not np.allclose(wide[: len(data), 1:3], data[: len(wide), 1:3])


@pytest.mark.parametrize("argv, message", [
    (["--out", "x.txt"], "must be a .csv file"),
    (["--out", "missing/x.csv"], "does not exist"),
    (["--out", "x.csv", "--margin", "-1"], "--margin -1.0: must be >= 0"),
])
def test_export_bad_arguments_are_one_line(argv, message, tmp_path, monkeypatch, capsys):
    from llampc.cli.main import main

    monkeypatch.chdir(tmp_path)
    assert main(["track", "export", "oval", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def _tum_format_csv(path, name="kidney", factor=64.0):
    """A built-in track scaled to full size, written in the TUM format (comment header)."""
    from llampc.tracks import load_track

    t = load_track(name)
    data = np.column_stack([t.centre * factor, np.asarray(t.w_right) * factor, np.asarray(t.w_left) * factor])
    np.savetxt(path, data, delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m", fmt="%.9f")
    return path


def test_track_show_a_full_size_tum_file_with_margin(cache, capsys, tmp_path):
    csv = _tum_format_csv(tmp_path / "Big.csv")
    assert main(["track", "show", str(csv), "--json", "--margin", "1.5"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    for key in ("length_m", "min_width_m", "raceline_length_m", "raceline_min_margin_m",
                "raceline_curvature_cost", "centerline_curvature_cost", "planned_lap_time_s",
                "planned_top_speed_mps"):
        assert key in data
    assert data["length_m"] == pytest.approx(64 * 10.866, rel=1e-3)
    assert data["raceline_min_margin_m"] >= 1.5 - 1e-6
    assert data["raceline_curvature_cost"] < 0.8 * data["centerline_curvature_cost"]
    assert "planning race line" in captured.err and "track scale 64" in captured.err
    # a wider clearance: the line keeps it
    assert main(["track", "show", str(csv), "--json", "--margin", "4"]) == 0
    assert json.loads(capsys.readouterr().out)["raceline_min_margin_m"] >= 4 - 1e-6


def test_track_export_a_full_size_tum_file(cache, tmp_path):
    import csv as csvmod

    src = _tum_format_csv(tmp_path / "Big.csv")
    out = tmp_path / "ref.csv"
    assert main(["track", "export", str(src), "--out", str(out), "--margin", "1.5"]) == 0
    rows = list(csvmod.reader(out.open()))
    assert rows[0] == ["s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps"]
    data = np.array(rows[1:], float)
    # nodes every 0.04 sigma = 2.56 m (the track's scale is 64), positive planned speeds
    np.testing.assert_allclose(np.diff(data[:, 0]), 0.04 * 64, rtol=0.03)
    assert np.all(data[:, 5] > 0)


@pytest.mark.parametrize("margin", ["-1", "nan"])
def test_track_show_bad_margin_is_one_line(margin, capsys):
    assert main(["track", "show", "oval", "--margin", margin]) == 2
    err = capsys.readouterr().err.strip()
    assert "--margin" in err and "\n" not in err
